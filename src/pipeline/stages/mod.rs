//! The stages' logic, without any transport: each takes one message and returns the next.
//! Tested directly (`cargo test pipeline::stages`); [`super::runner`] wraps them in the
//! transport loops, in threads or processes alike.

pub mod contours;
pub mod correction;
pub mod depth;
pub mod predictor;
pub mod recorder;
pub mod registration;

/// A refined-pose message of `component` for frame `k`: `Ok` with `pose`, `Failed` without.
#[cfg(test)]
pub(crate) fn pose_message(
    component: crate::model::Component,
    k: u64,
    pose: Option<crate::pose::Pose>,
) -> crate::pipeline::messages::PoseHeader {
    use crate::pipeline::messages::{PoseHeader, PoseWire, Status, component_index};
    PoseHeader {
        frame_index: k,
        component: component_index(component) as u32,
        status: if pose.is_some() {
            Status::Ok as u32
        } else {
            Status::Failed as u32
        },
        pose: pose.map(|p| PoseWire::from(&p)).unwrap_or_default(),
        ..Default::default()
    }
}
