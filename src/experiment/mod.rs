//! Experiments: the paper's simulation test, evaluation curves, checks on real data, and
//! checks of the synthetic renderer.

pub mod acquisition;
pub mod calibration_check;
pub mod contour_check;
pub mod curves;
pub mod frames_check;
pub mod jtml;
pub mod jtml_frames;
pub mod paper_sim;
pub mod render_check;
pub mod stats;
