//! Scratch: runs the stage logic in sequence over a synthetic chair rise and prints errors and times.
use fluorotrack::contours::detect::DetectorParams;
use fluorotrack::imaging::calibration::distortion_fit::{
    DistortionFitParams, calibrate_distortion,
};
use fluorotrack::imaging::correction::Undistorter;
use fluorotrack::model::Component;
use fluorotrack::pipeline::messages::*;
use fluorotrack::pipeline::stages::{
    contours::ContourStage,
    correction::CorrectionStage,
    depth::DepthStage,
    predictor::Predictor,
    registration::{DivergenceLimits, RegistrationStage},
};
use fluorotrack::pose::PoseError;
use fluorotrack::registration::RegistrationParams;
use fluorotrack::registration::distance_map::{DistanceMap, DistanceMapParams};
use fluorotrack::synthetic::world::{SynthSettings, SyntheticWorld};
use std::time::Instant;

fn main() {
    let frames: usize = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(29);
    let band: f64 = std::env::args()
        .nth(2)
        .and_then(|s| s.parse().ok())
        .unwrap_or(15.0);
    let settings = SynthSettings {
        frames,
        ..SynthSettings::default()
    };
    let mut world = SyntheticWorld::new(settings.clone()).unwrap();
    let scope = *world.renderer().scope();
    let [grid, _] = world.phantoms();
    let grid_frame = world.render_phantom(&grid, 0).unwrap();
    let fit = calibrate_distortion(
        &grid_frame,
        "grid",
        grid.truth.pitch_mm,
        &DistortionFitParams::default(),
    )
    .unwrap();
    let corr = CorrectionStage::new(
        Undistorter::new(&fit.calibration).unwrap(),
        scope.width_px,
        scope.height_px,
        12,
    );
    let params = DetectorParams {
        response_gamma: settings.xray.gamma,
        offset_dn: settings.xray.offset_dn,
        band_px: band,
        ..DetectorParams::default()
    };
    let meshes = [world.femoral_mesh().clone(), world.tibial_mesh().clone()];
    let contours = ContourStage::new(scope, params, meshes.clone(), 30.0);
    let mp = DistanceMapParams::default();
    let cache = std::env::temp_dir().join("ft_probe_cache");
    std::fs::create_dir_all(&cache).unwrap();
    let lm = |i: usize| {
        DistanceMap::load_or_build(&meshes[i], &mp, Some(&cache))
            .unwrap()
            .0
    };
    let mut rp = RegistrationParams::tracking();
    rp.lm.max_iterations = std::env::args()
        .nth(3)
        .and_then(|s| s.parse().ok())
        .unwrap_or(30);
    let cold = RegistrationParams::default();
    let mut regs: Vec<RegistrationStage> = (0..2)
        .map(|i| {
            RegistrationStage::new(
                COMPONENTS[i],
                scope,
                meshes[i].clone(),
                lm(i),
                rp,
                cold,
                DivergenceLimits::default(),
                30,
            )
        })
        .collect();
    let depths: Vec<DepthStage> = (0..2)
        .map(|i| DepthStage::new(COMPONENTS[i], scope, lm(i), rp, DivergenceLimits::default()))
        .collect();
    let t0 = world.truth()[0];
    let init = [
        fluorotrack::experiment::frames_check::perturbed_start(&t0.camera_from_femoral),
        fluorotrack::experiment::frames_check::perturbed_start(&t0.camera_from_tibial),
    ];
    let mut pred = Predictor::new(init, true);
    let mut out = vec![0u16; corr.output_len()];
    for k in 0..frames {
        let raw = world.render_frame(k).unwrap();
        let truth = world.truth()[k];
        let h = FrameHeader {
            frame_index: k as u64,
            width: raw.width,
            height: raw.height,
            bits: raw.bits as u32,
            ..Default::default()
        };
        let a = Instant::now();
        let ch = corr.process(&h, &raw.pixels, &mut out);
        let b = Instant::now();
        let p = [
            pred.predict(Component::Femoral, k as u64),
            pred.predict(Component::Tibial, k as u64),
        ];
        let (chd, pts) = contours.process(&ch, &out, p);
        let c = Instant::now();
        let mut line = format!(
            "k={k:2} corr {:4.1} cont {:5.1}",
            (b - a).as_secs_f64() * 1e3,
            (c - b).as_secs_f64() * 1e3
        );
        for i in 0..2 {
            let r0 = Instant::now();
            let (ph, rays) = regs[i].process(&chd, &pts);
            let r1 = Instant::now();
            let refined = depths[i].process(&ph, &rays);
            let r2 = Instant::now();
            pred.observe(&refined);
            let t = if i == 0 {
                truth.camera_from_femoral
            } else {
                truth.camera_from_tibial
            };
            let sp = p[i].start.to_pose().unwrap();
            let se = PoseError::between(&sp, &t).as_mm_deg();
            if refined.status() == Status::Ok {
                let e = PoseError::between(&refined.pose.to_pose().unwrap(), &t).as_mm_deg();
                let ec = PoseError::between(&ph.pose.to_pose().unwrap(), &t).as_mm_deg();
                line += &format!(
                    " | {} n{:4} reg {:5.1} dep {:5.1} it{:3} start z{:+5.2} conv z{:+6.2} ref xyz {:+5.2} {:+5.2} {:+5.2} rot {:+4.2} {:+4.2} {:+4.2}",
                    ["F", "T"][i],
                    ph.points,
                    (r1 - r0).as_secs_f64() * 1e3,
                    (r2 - r1).as_secs_f64() * 1e3,
                    refined.iterations,
                    se[2],
                    ec[2],
                    e[0],
                    e[1],
                    e[2],
                    e[3],
                    e[4],
                    e[5]
                );
            } else {
                line += &format!(
                    " | {} FAIL n{} {}",
                    ["F", "T"][i],
                    ph.points,
                    refined.reason.as_str()
                );
            }
        }
        println!("{line}");
    }
}
