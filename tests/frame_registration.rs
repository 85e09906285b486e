//! Registration from detected contours of synthetic frames with the robust weights the tracker
//! uses (Huber→Tukey), through `register_frame` as `fluorotrack register` and
//! `experiment frames-check` run it.
//!
//! Detected contours hold a few spurious points and some sub-pixel noise, so two ray searches
//! (the warm one LM iterates with and the sparse global one that confirms the result) can
//! disagree by micrometres on a ray's minimum. A solve that went on after every such
//! confirmation used to end at its iteration limit at a settled pose, and the fit was refused
//! (`experiment frames-check --robust huber-then-tukey`: frames 3 and 9 of the chair rise; all
//! six components of the real JTML frames).

use fluorotrack::contours::detect::DetectorParams;
use fluorotrack::experiment::frames_check::perturbed_start;
use fluorotrack::imaging::calibration::distortion_fit::{
    DistortionFitParams, calibrate_distortion,
};
use fluorotrack::imaging::correction::Undistorter;
use fluorotrack::model::Component;
use fluorotrack::pose::PoseError;
use fluorotrack::registration::RegistrationParams;
use fluorotrack::registration::distance_map::{DistanceMap, DistanceMapParams};
use fluorotrack::registration::frame::{ComponentInput, register_frame};
use fluorotrack::registration::lm::Robust;
use fluorotrack::synthetic::world::{SynthSettings, SyntheticWorld};

#[test]
fn robust_fits_of_detected_tibial_contours_settle_within_the_iteration_limit() {
    // As frames-check runs it: distortion on, corrected by the pipeline's own calibration.
    let settings = SynthSettings {
        frames: 29,
        ..SynthSettings::default()
    };
    let mut world = SyntheticWorld::new(settings.clone()).expect("default world");
    let scope = *world.renderer().scope();
    let [grid, _] = world.phantoms();
    let grid_frame = world.render_phantom(&grid, 0).expect("grid renders");
    let fit = calibrate_distortion(
        &grid_frame,
        "bead-grid frame",
        grid.truth.pitch_mm,
        &DistortionFitParams::default(),
    )
    .expect("grid calibrates");
    let undistorter = Undistorter::new(&fit.calibration).expect("calibration inverts");
    let detector = DetectorParams {
        response_gamma: settings.xray.gamma,
        offset_dn: settings.xray.offset_dn,
        ..DetectorParams::default()
    };
    let femoral_map = DistanceMap::build(world.femoral_mesh(), &DistanceMapParams::default())
        .expect("femoral map");
    let tibial_map =
        DistanceMap::build(world.tibial_mesh(), &DistanceMapParams::default()).expect("tibial map");
    let mut params = RegistrationParams::default();
    params.lm.robust = Robust::HuberThenTukey;
    for k in [3, 9] {
        let raw = world.render_frame(k).expect("frame renders");
        let frame = undistorter.undistort(&raw).expect("frame corrects");
        let truth = world.truth()[k];
        let previous = world.truth()[k - 1];
        let inputs = [
            ComponentInput {
                component: Component::Femoral,
                mesh: world.femoral_mesh(),
                map: &femoral_map,
                start: perturbed_start(&previous.camera_from_femoral),
            },
            ComponentInput {
                component: Component::Tibial,
                mesh: world.tibial_mesh(),
                map: &tibial_map,
                start: perturbed_start(&previous.camera_from_tibial),
            },
        ];
        let (outcomes, _) =
            register_frame(&frame, &scope, &detector, &inputs, &params).expect("frame fits");
        for (outcome, true_pose) in outcomes
            .iter()
            .zip([truth.camera_from_femoral, truth.camera_from_tibial])
        {
            let name = outcome.component.name();
            let reg = match &outcome.result {
                Ok(reg) => reg,
                Err(e) => panic!("frame {k}, {name}: refused: {e}"),
            };
            let e = PoseError::between(&reg.pose, &true_pose);
            let rotation_deg = e.angle_rad().to_degrees();
            assert!(
                e.in_plane_mm() < 0.5 && rotation_deg < 1.0 && e.translation_mm.z.abs() < 5.0,
                "frame {k}, {name}: in-plane {:.3} mm, rotation {rotation_deg:.3}°, depth {:.2} mm",
                e.in_plane_mm(),
                e.translation_mm.z
            );
        }
    }
}
