//! Synthetic data for the computer-simulation test (Sec. III-B1): exact, noise-free silhouettes
//! of a mesh at a known pose and their contour points.

pub mod silhouette;
