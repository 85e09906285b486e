//! Depth refinement stage (one per component): conventional pose + its rays → refined pose
//! (Eq. (4) along F→G, Durand–Kerner minimum, LM again; Sec. II-D2).

use nalgebra::{Point2, Vector2};

use crate::contours::ContourPoint;
use crate::imaging::Fluoroscope;
use crate::model::Component;
use crate::pipeline::messages::{PoseHeader, PoseWire, RayWire, Reason, Status};
use crate::pipeline::stages::registration::DivergenceLimits;
use crate::registration::cost::RayCost;
use crate::registration::distance_map::DistanceMap;
use crate::registration::{RegistrationParams, refine_registration};

/// The depth stage of one component.
pub struct DepthStage {
    component: Component,
    scope: Fluoroscope,
    map: DistanceMap,
    params: RegistrationParams,
    limits: DivergenceLimits,
}

impl DepthStage {
    /// A stage for `component` with its distance map.
    pub fn new(
        component: Component,
        scope: Fluoroscope,
        map: DistanceMap,
        params: RegistrationParams,
        limits: DivergenceLimits,
    ) -> Self {
        Self {
            component,
            scope,
            map,
            params,
            limits,
        }
    }

    /// The component.
    pub fn component(&self) -> Component {
        self.component
    }

    /// Refines a conventional pose; a message without a pose passes through with its reason.
    pub fn process(&self, conventional: &PoseHeader, rays: &[RayWire]) -> PoseHeader {
        let mut h = *conventional;
        if conventional.status() != Status::Ok {
            return h;
        }
        let (Some(pose), Some(start)) = (
            conventional.pose.to_pose(),
            conventional.start.start.to_pose(),
        ) else {
            h.status = Status::Failed as u32;
            h.reason = Reason::new("the conventional pose is not a rigid motion");
            return h;
        };
        let points: Vec<ContourPoint> = rays
            .iter()
            .map(|r| ContourPoint {
                pixel: Point2::new(r.pixel[0], r.pixel[1]),
                image_mm: Point2::new(r.image_mm[0], r.image_mm[1]),
                normal_px: Vector2::zeros(),
                strength: 1.0,
            })
            .collect();
        let lambdas: Vec<[f64; 2]> = rays.iter().map(|r| r.lambda).collect();
        let mut cost = RayCost::new(&self.map, &self.scope, &points);
        match refine_registration(
            &mut cost,
            &pose,
            &lambdas,
            conventional.iterations as usize,
            0,
            &self.params,
        ) {
            Ok(r) => {
                // A component searched for after a lost track or a gap may have moved in
                // depth by more than a frame's motion since its start's depth was measured:
                // then only the in-plane motion and the turn are held to the limits.
                let mut judged = r.pose;
                if conventional.start.needs_search(conventional.frame_index) {
                    judged.translation.vector.z = start.translation.vector.z;
                }
                if let Some(why) = self.limits.check(&start, &judged) {
                    h.status = Status::Failed as u32;
                    h.reason = Reason::new(&format!("depth refinement {why}"));
                    return h;
                }
                if let Some(d) = r.depth.as_ref().filter(|d| d.mirrored) {
                    tracing::debug!(
                        frame = conventional.frame_index,
                        component = self.component.name(),
                        offset_mm = d.offset_mm,
                        "depth refinement started from the near mirror pose"
                    );
                }
                h.pose = PoseWire::from(&r.pose);
                h.rmsd_mm = r.rmsd_mm;
                h.iterations = r.iterations as u32;
            }
            Err(e) => {
                h.status = Status::Failed as u32;
                h.reason = Reason::new(&format!("depth refinement: {e}"));
            }
        }
        h
    }
}
