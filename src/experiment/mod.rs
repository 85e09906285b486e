//! Experiments: the paper's simulation test, evaluation curves, and checks on real data.

pub mod curves;
pub mod jtml;
pub mod paper_sim;
pub mod stats;
