//! The stages' logic, without any transport: each takes one message and returns the next.
//! Tested directly (`cargo test pipeline::stages`); [`super::runner`] wraps them in the
//! transport loops, in threads or processes alike.

pub mod contours;
pub mod correction;
pub mod depth;
pub mod predictor;
pub mod recorder;
pub mod registration;
