//! # fluorotrack
//!
//! 6-DOF pose of knee-implant components from single-plane X-ray fluoroscopy, after
//! Yamazaki et al., "Improvement of depth position in 2-D/3-D registration of knee implants
//! using single-plane fluoroscopy", IEEE TMI 23(5), 2004.
//!
//! The modules follow the method:
//! * [`imaging`] — the fluoroscope geometry and its calibration files (Sec. II-B);
//! * [`model`] — implant meshes (STL, checks, built-in parametric components);
//! * [`contours`] — silhouette edge points (Sec. II-C);
//! * [`registration`] — distance map, ray-to-surface cost, Levenberg–Marquardt (Sec. II-D1);
//! * [`depth`] — depth refinement along the focus→centroid line (Sec. II-D2, III-A3);
//! * [`synthetic`] — exact synthetic silhouettes and contours (Sec. III-B1), and realistic 12-bit fluoroscopy of a chair rise with ground truth;
//! * [`kinematics`] — knee joint angles and translations between the components (Grood & Suntay 1983);
//! * [`recording`] — MCAP session files (frames, poses, metadata, attachments) for Foxglove and replay;
//! * [`pipeline`] — the streaming tracker: capture adapters (live synthetic, image folders, MCAP replay, watched folders);
//! * [`experiment`] — the paper's simulation test, evaluation curves and renderer checks.

pub mod contours;
pub mod depth;
pub mod evaluate;
pub mod experiment;
pub mod files;
pub mod imaging;
pub mod kinematics;
pub mod model;
pub mod parallel;
pub mod pipeline;
pub mod pose;
pub mod recording;
pub mod registration;
pub mod rng;
pub mod rounding;
pub mod synthetic;
