//! End-to-end registration through the public API: built-in implant models, exact synthetic
//! contours of lateral views (Sec. III-B1 of the paper), and the failure modes a caller must be
//! able to rely on (too few points, contours that fit no nearby pose, non-finite starts).
//!
//! The accuracy tests use the paper's 0.25 mm distance map: it costs ~1.5 s per component to
//! build (measured on 2 cores, test profile), and with it a registration from 3 mm / 3° off
//! takes ~0.1 s. With a 0.5 mm map the fit is as accurate, but the map's interpolation error
//! exceeds what the restart trigger expects of exact contours, so every fit restarts and
//! takes 2–3 s instead: the finer map is the cheaper one here.

use std::sync::OnceLock;
use std::sync::mpsc;
use std::time::Duration;

use nalgebra::{Point3, Quaternion, Translation3, Unit, Vector3};

use fluorotrack::contours::ContourPoint;
use fluorotrack::experiment::paper_sim::view_pose;
use fluorotrack::imaging::Fluoroscope;
use fluorotrack::model::{Component, TriMesh, parametric};
use fluorotrack::pose::{Pose, PoseError, apply_camera_increment};
use fluorotrack::registration::cost::{Hints, RayCost};
use fluorotrack::registration::distance_map::{DistanceMap, DistanceMapParams};
use fluorotrack::registration::{
    Method, Registration, RegistrationError, RegistrationParams, mirror_candidates,
    refine_registration, register, register_warm,
};
use fluorotrack::synthetic::silhouette::{ContourPrecision, Silhouette};

/// Focus-to-model distance of the paper's simulation (mm).
const DISTANCE_MM: f64 = 850.0;
/// Views of the lateral sweep that `view_pose` spreads the poses over.
const VIEWS: usize = 10;

/// A built-in component, its validated mesh and its 0.25 mm distance map, built once per test
/// binary (tests run in parallel and share it).
struct Fixture {
    mesh: TriMesh,
    map: DistanceMap,
}

fn fixture(component: Component) -> &'static Fixture {
    static FEMORAL: OnceLock<Fixture> = OnceLock::new();
    static TIBIAL: OnceLock<Fixture> = OnceLock::new();
    let cell = match component {
        Component::Femoral => &FEMORAL,
        Component::Tibial => &TIBIAL,
    };
    cell.get_or_init(|| {
        let mesh = match component {
            Component::Femoral => parametric::femoral_component(Default::default()),
            Component::Tibial => parametric::tibial_component(Default::default()),
        };
        mesh.validate(component.name())
            .expect("built-in model is valid");
        let params = DistanceMapParams {
            fine_spacing_mm: 0.25,
            ..Default::default()
        };
        let map = DistanceMap::build(&mesh, &params).expect("distance map builds");
        Fixture { mesh, map }
    })
}

fn scope() -> Fluoroscope {
    Fluoroscope::paper_simulation()
}

/// Exact (sub-pixel) contour points of `mesh` seen at `pose`.
fn exact_contours(mesh: &TriMesh, pose: &Pose) -> Vec<ContourPoint> {
    let s = scope();
    Silhouette::render(mesh, pose, &s)
        .expect("the view fits in the image")
        .contour_points(&s, ContourPrecision::Subpixel)
}

/// Registration settings for noise-free contours (as the paper-sim experiment sets them for
/// sub-pixel contours): the expected contour noise is zero.
fn exact_params() -> RegistrationParams {
    RegistrationParams {
        contour_noise_mm: 0.0,
        ..Default::default()
    }
}

/// `truth` displaced by `translation_mm` along `t_dir` and rotated by `rotation_deg` about
/// `r_dir` (camera axes, about the model centroid, as the optimisers parametrise it).
fn displaced(
    truth: &Pose,
    centroid_model: &Point3<f64>,
    t_dir: Vector3<f64>,
    translation_mm: f64,
    r_dir: Vector3<f64>,
    rotation_deg: f64,
) -> Pose {
    apply_camera_increment(
        truth,
        &(truth * centroid_model),
        &(r_dir.normalize() * rotation_deg.to_radians()),
        &(t_dir.normalize() * translation_mm),
    )
}

/// Asserts the accuracy the brief asks of a converged fit to exact contours.
fn assert_accurate(what: &str, reg: &Registration, truth: &Pose) {
    let e = PoseError::between(&reg.pose, truth);
    let (in_plane, rot_deg, depth) = (
        e.in_plane_mm(),
        e.angle_rad().to_degrees(),
        e.translation_mm.z.abs(),
    );
    assert!(
        in_plane < 0.1 && rot_deg < 0.2 && depth < 1.0,
        "{what}: in-plane {in_plane:.4} mm (< 0.1), rotation {rot_deg:.4}° (< 0.2), \
         depth {depth:.4} mm (< 1) — RMSD {:.4} mm after {} iterations",
        reg.rmsd_mm,
        reg.iterations
    );
}

/// Starts 3 mm / 3° off the truth in a few directions, so that one lucky direction cannot make
/// the test pass.
fn three_off_starts(truth: &Pose, centroid_model: &Point3<f64>) -> Vec<Pose> {
    [
        (Vector3::new(1.0, -1.0, 1.0), Vector3::new(1.0, -1.0, 1.0)),
        (Vector3::new(-1.0, 0.5, -1.0), Vector3::new(-0.3, 1.0, 0.6)),
    ]
    .iter()
    .map(|&(t, r)| displaced(truth, centroid_model, t, 3.0, r, 3.0))
    .collect()
}

/// Registers `component` at views of the lateral sweep from starts 3 mm / 3° off and checks
/// every fit.
fn recovers_lateral_views(component: Component, method: Method, views: &[usize]) {
    let fx = fixture(component);
    let params = exact_params();
    for &v in views {
        let truth = view_pose(component, v, VIEWS, DISTANCE_MM);
        let points = exact_contours(&fx.mesh, &truth);
        for (k, start) in three_off_starts(&truth, &fx.map.centroid_model())
            .iter()
            .enumerate()
        {
            let mut cost = RayCost::new(&fx.map, &scope(), &points).with_silhouette_aid(&fx.mesh);
            let what = format!(
                "{} view {v} start {k} ({})",
                component.name(),
                method.name()
            );
            match register(&mut cost, start, method, &params) {
                Ok(reg) => assert_accurate(&what, &reg, &truth),
                Err(e) => panic!("{what}: {e}"),
            }
        }
    }
}

#[test]
fn proposed_recovers_femoral_lateral_views_from_3mm_3deg_off() {
    recovers_lateral_views(Component::Femoral, Method::Proposed, &[3, 8]);
}

#[test]
fn proposed_recovers_tibial_lateral_views_from_3mm_3deg_off() {
    recovers_lateral_views(Component::Tibial, Method::Proposed, &[3, 8]);
}

#[test]
fn conventional_recovers_femoral_lateral_view_from_3mm_3deg_off() {
    recovers_lateral_views(Component::Femoral, Method::Conventional, &[3]);
}

#[test]
fn conventional_recovers_tibial_lateral_view_from_3mm_3deg_off() {
    recovers_lateral_views(Component::Tibial, Method::Conventional, &[3]);
}

#[test]
fn proposed_reports_depth_refinement_and_conventional_does_not() {
    // The proposed method is LM + depth refinement + LM; its result must carry the depth
    // outcome, and the conventional one must not (it is plain LM).
    let fx = fixture(Component::Tibial);
    let truth = view_pose(Component::Tibial, 3, VIEWS, DISTANCE_MM);
    let points = exact_contours(&fx.mesh, &truth);
    let start = three_off_starts(&truth, &fx.map.centroid_model())[0];
    let mut cost = RayCost::new(&fx.map, &scope(), &points).with_silhouette_aid(&fx.mesh);
    let proposed = register(&mut cost, &start, Method::Proposed, &exact_params()).unwrap();
    assert!(proposed.depth.is_some());
    assert!(proposed.converged);
    assert_eq!(proposed.evaluation.residuals.len(), points.len());
    let conventional = register(&mut cost, &start, Method::Conventional, &exact_params()).unwrap();
    assert!(conventional.depth.is_none());
    assert_eq!(conventional.pose, conventional.conventional_pose);
}

#[test]
fn warm_start_from_converged_hints_stays_put() {
    // Tracking restarts each frame from the previous pose and its ray minimisers; at a
    // converged fit that must be a fixed point, not a drift.
    for component in Component::BOTH {
        let fx = fixture(component);
        let truth = view_pose(component, 3, VIEWS, DISTANCE_MM);
        let points = exact_contours(&fx.mesh, &truth);
        let start = three_off_starts(&truth, &fx.map.centroid_model())[0];
        let mut cost = RayCost::new(&fx.map, &scope(), &points).with_silhouette_aid(&fx.mesh);
        for method in [Method::Conventional, Method::Proposed] {
            let first = register(&mut cost, &start, method, &exact_params()).unwrap();
            let again = register_warm(
                &mut cost,
                &first.pose,
                Hints::From(&first.evaluation.lambdas),
                method,
                &exact_params(),
            )
            .unwrap_or_else(|e| panic!("{} warm {}: {e}", component.name(), method.name()));
            let moved = PoseError::between(&again.pose, &first.pose);
            assert!(
                moved.translation_mm.norm() < 0.01 && moved.angle_rad().to_degrees() < 0.01,
                "{} {}: warm start moved {:.5} mm, {:.5}°",
                component.name(),
                method.name(),
                moved.translation_mm.norm(),
                moved.angle_rad().to_degrees()
            );
            assert!(again.rmsd_mm <= first.rmsd_mm + 1e-4);
            assert_accurate("warm", &again, &truth);
        }
    }
}

#[test]
fn fewer_than_six_contour_points_are_too_few() {
    let fx = fixture(Component::Femoral);
    let truth = view_pose(Component::Femoral, 3, VIEWS, DISTANCE_MM);
    let points = exact_contours(&fx.mesh, &truth);
    for n in [0, 1, 5] {
        for method in [Method::Conventional, Method::Proposed, Method::SimplexSa] {
            let mut cost = RayCost::new(&fx.map, &scope(), &points[..n]);
            // A lower min_points must not get below the 6 that 6 DOF need.
            let params = RegistrationParams {
                min_points: 3,
                ..exact_params()
            };
            match register(&mut cost, &truth, method, &params) {
                Err(RegistrationError::TooFewPoints { found, needed }) => {
                    assert_eq!((found, needed), (n, 6));
                }
                Err(e) => panic!("{n} points, {}: wrong error {e}", method.name()),
                Ok(r) => panic!(
                    "{n} points, {}: returned a pose {:?}",
                    method.name(),
                    r.pose
                ),
            }
        }
    }
    // Six points are enough to try (whether they fit is another matter).
    let mut cost = RayCost::new(&fx.map, &scope(), &points[..6]);
    assert!(!matches!(
        register(&mut cost, &truth, Method::Conventional, &exact_params()),
        Err(RegistrationError::TooFewPoints { .. })
    ));
}

#[test]
fn contours_of_the_other_component_do_not_converge() {
    // No pose of the femoral component explains a tibial tray's outline: the result must be
    // NotConverged with a reason, even when started at the very pose the contours came from.
    let femoral = fixture(Component::Femoral);
    let tibial = fixture(Component::Tibial);
    let pose = view_pose(Component::Tibial, 3, VIEWS, DISTANCE_MM);
    let points = exact_contours(&tibial.mesh, &pose);
    let mut cost = RayCost::new(&femoral.map, &scope(), &points).with_silhouette_aid(&femoral.mesh);
    let params = exact_params();
    match register(&mut cost, &pose, Method::Proposed, &params) {
        Err(RegistrationError::NotConverged {
            reason,
            registration,
        }) => {
            assert!(!reason.is_empty());
            assert!(
                reason.contains("RMSD") || reason.contains("iteration limit"),
                "{reason}"
            );
            // The diagnostic state is kept, and it is indeed a poor fit.
            assert!(registration.rmsd_mm > params.max_rmsd_mm, "{reason}");
        }
        Err(e) => panic!("wrong error: {e}"),
        Ok(r) => panic!(
            "femoral model fitted tibial contours silently: RMSD {:.3} mm at {:?}",
            r.rmsd_mm, r.pose
        ),
    }
}

#[test]
fn start_40mm_30deg_off_never_gives_a_silently_wrong_pose() {
    // Contours of a pose 40 mm (in-plane) and 30° away from the start. The registration may
    // find it (the silhouette-aided coarse stage and the restarts often do) or give up, but an
    // `Ok` must be the contours' pose, never some other one.
    for component in Component::BOTH {
        let fx = fixture(component);
        let start = view_pose(component, 3, VIEWS, DISTANCE_MM);
        let contour_pose = displaced(
            &start,
            &fx.map.centroid_model(),
            Vector3::new(1.0, 1.0, 0.0),
            40.0,
            Vector3::new(1.0, 1.0, 1.0),
            30.0,
        );
        let points = exact_contours(&fx.mesh, &contour_pose);
        let mut cost = RayCost::new(&fx.map, &scope(), &points).with_silhouette_aid(&fx.mesh);
        match register(&mut cost, &start, Method::Proposed, &exact_params()) {
            Ok(reg) => assert_accurate(
                &format!("{} from 40 mm / 30° off", component.name()),
                &reg,
                &contour_pose,
            ),
            Err(RegistrationError::NotConverged { reason, .. }) => assert!(!reason.is_empty()),
            Err(e) => panic!("{}: wrong error {e}", component.name()),
        }
    }
}

/// Runs `f` on its own thread and fails the test if it has not finished in `secs` seconds, so
/// that a hang shows up as a failure instead of a stuck test run.
fn within<T: Send + 'static>(secs: u64, what: &str, f: impl FnOnce() -> T + Send + 'static) -> T {
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        let _ = tx.send(std::panic::catch_unwind(std::panic::AssertUnwindSafe(f)));
    });
    match rx.recv_timeout(Duration::from_secs(secs)) {
        Ok(Ok(v)) => v,
        Ok(Err(_)) => panic!("{what}: panicked"),
        Err(_) => panic!("{what}: did not finish within {secs} s (hang)"),
    }
}

/// Start poses that are not finite rigid motions: NaN or infinite numbers, a non-unit
/// quaternion.
fn non_finite_starts(truth: &Pose) -> Vec<(&'static str, Pose)> {
    let mut nan_t = *truth;
    nan_t.translation = Translation3::new(f64::NAN, 0.0, -DISTANCE_MM);
    let mut inf_t = *truth;
    inf_t.translation = Translation3::new(0.0, 0.0, f64::NEG_INFINITY);
    let mut nan_r = *truth;
    nan_r.rotation = Unit::new_unchecked(Quaternion::new(f64::NAN, 0.0, 0.0, 0.0));
    // Finite, but not a rotation: a quaternion of norm 2 scales the model.
    let mut scaled_r = *truth;
    scaled_r.rotation = Unit::new_unchecked(Quaternion::new(2.0, 0.0, 0.0, 0.0));
    vec![
        ("NaN translation", nan_t),
        ("infinite depth", inf_t),
        ("NaN rotation", nan_r),
        ("non-unit quaternion", scaled_r),
    ]
}

#[test]
fn invalid_start_pose_is_an_error_not_a_panic_or_hang() {
    let truth = view_pose(Component::Femoral, 3, VIEWS, DISTANCE_MM);
    for (what, start) in non_finite_starts(&truth) {
        for method in [Method::Conventional, Method::Proposed, Method::SimplexSa] {
            let label = format!("{what}, {}", method.name());
            let result = within(60, &label, move || {
                let fx = fixture(Component::Femoral);
                let points = exact_contours(&fx.mesh, &truth);
                let mut cost =
                    RayCost::new(&fx.map, &scope(), &points).with_silhouette_aid(&fx.mesh);
                register(&mut cost, &start, method, &exact_params()).map(|r| r.pose)
            });
            match result {
                Err(RegistrationError::InvalidStart { reason }) => {
                    assert!(reason.contains("start pose"), "{label}: {reason}");
                }
                Err(e) => panic!("{label}: expected InvalidStart, got {e}"),
                Ok(pose) => panic!("{label}: returned a pose {pose:?}"),
            }
        }
    }
}

#[test]
fn mirror_candidates_of_an_invalid_pose_are_empty_not_a_hang() {
    let truth = view_pose(Component::Tibial, 3, VIEWS, DISTANCE_MM);
    // A finite pose has its three mirror poses.
    assert_eq!(
        mirror_candidates(&truth, &Point3::new(0.0, 0.0, -10.0)).len(),
        3
    );
    for (what, pose) in non_finite_starts(&truth) {
        let n = within(20, what, move || {
            mirror_candidates(&pose, &Point3::new(0.0, 0.0, -10.0)).len()
        });
        assert_eq!(n, 0, "{what}");
    }
}

/// Depth refinement on its own (Sec. II-D2): a pose 15 mm too deep along the focus→centroid
/// line, the other five DOF exact. The published ±4.5 mm window cannot reach the minimum and
/// stops at its edge; the bracketed window moves and widens until it has it.
#[test]
fn bracketed_depth_refinement_reaches_a_minimum_outside_the_published_window() {
    use fluorotrack::depth::{DepthParams, DepthStrategy, refine_depth};
    use fluorotrack::registration::lm::LmParams;
    let fx = fixture(Component::Femoral);
    let truth = view_pose(Component::Femoral, 3, VIEWS, DISTANCE_MM);
    let points = exact_contours(&fx.mesh, &truth);
    let mut cost = RayCost::new(&fx.map, &scope(), &points);
    let u = (truth * fx.map.centroid_model()).coords.normalize();
    let off = Pose::from_parts((truth.translation.vector + u * 15.0).into(), truth.rotation);
    let lambdas = cost.evaluate(&off, Hints::Global, false).lambdas;
    let depth_error = |p: &Pose| (p.translation.vector - truth.translation.vector).dot(&u);

    let published = DepthParams {
        strategy: DepthStrategy::Published,
        ..Default::default()
    };
    let out = refine_depth(&mut cost, &off, &lambdas, &published, &LmParams::default());
    assert_eq!(out.windows.len(), 1);
    assert!(
        !out.windows[0].bracketed,
        "the published window should not bracket a 15 mm error"
    );
    assert!(
        depth_error(&out.pose) > 10.0,
        "published moved {:.2} mm",
        out.offset_mm
    );

    let bracketed = DepthParams {
        strategy: DepthStrategy::Bracketed,
        ..Default::default()
    };
    let out = refine_depth(&mut cost, &off, &lambdas, &bracketed, &LmParams::default());
    assert!(out.windows.len() > 1 && out.windows.last().is_some_and(|w| w.bracketed));
    assert!(
        depth_error(&out.pose).abs() < 1.0,
        "bracketed left {:.2} mm",
        depth_error(&out.pose)
    );
}

/// Robust weights (Huber, then Tukey): with a tenth of the contour points replaced by
/// spurious edges 3–8 mm off the silhouette, plain least squares is pulled off, the robust fit
/// is not.
#[test]
fn robust_weights_ignore_spurious_edges_that_pull_least_squares_off() {
    use fluorotrack::registration::lm::Robust;
    let fx = fixture(Component::Tibial);
    let truth = view_pose(Component::Tibial, 5, VIEWS, DISTANCE_MM);
    let s = scope();
    let mut points = exact_contours(&fx.mesh, &truth);
    // Every 10th point moved outwards along its normal by 12–30 px (3.6–9 mm on the detector).
    for (k, p) in points.iter_mut().enumerate().filter(|(k, _)| k % 10 == 0) {
        let shift = 12.0 + (k % 7) as f64 * 3.0;
        *p = ContourPoint::from_pixel(&s, p.pixel + p.normal_px * shift, p.normal_px, 1.0);
    }
    let start = apply_camera_increment(
        &truth,
        &(truth * fx.map.centroid_model()),
        &Vector3::new(0.02, -0.02, 0.02),
        &Vector3::new(1.0, -1.0, 1.0),
    );
    let run = |robust: Robust| {
        let mut params = exact_params();
        params.lm.robust = robust;
        params.max_rmsd_mm = 5.0;
        let mut cost = RayCost::new(&fx.map, &s, &points).with_silhouette_aid(&fx.mesh);
        let r = match register(&mut cost, &start, Method::Proposed, &params) {
            Ok(r) => r,
            Err(RegistrationError::NotConverged { registration, .. }) => *registration,
            Err(e) => panic!("{e}"),
        };
        PoseError::between(&r.pose, &truth)
    };
    let plain = run(Robust::None);
    let robust = run(Robust::HuberThenTukey);
    assert!(
        robust.in_plane_mm() < 0.05,
        "robust in-plane {:.3} mm",
        robust.in_plane_mm()
    );
    assert!(
        robust.angle_rad().to_degrees() < 0.2,
        "robust {:.3}°",
        robust.angle_rad().to_degrees()
    );
    assert!(
        plain.in_plane_mm() > 3.0 * robust.in_plane_mm() + 0.02
            || plain.translation_mm.z.abs() > robust.translation_mm.z.abs() + 0.5,
        "spurious edges should bias plain least squares (plain {:?}, robust {:?})",
        plain.as_mm_deg(),
        robust.as_mm_deg()
    );
}

/// Robust weights under heavy clutter: a third of the contour moved 3–6 px outwards (a second,
/// larger outline, as bone or cement edges beside the metal give), the rest jittered by
/// ±0.4 px. The staged schedule's coarse stage scores every point at full weight in the
/// silhouette's terms, and the clutter led it, and the fit after it, to a wrong minimum
/// (view 6: the tray turned over, 157° off; view 8: 5.8 mm in depth and 7.6° off), each
/// accepted as a pose. LM on Eq. (1) with the robust weights from the same start finds the
/// truth, and the registration now keeps it.
#[test]
fn robust_fits_under_heavy_clutter_are_not_led_off_by_the_coarse_stage() {
    use fluorotrack::registration::lm::Robust;
    let fx = fixture(Component::Tibial);
    let s = scope();
    for view in [6, 8] {
        let truth = view_pose(Component::Tibial, view, VIEWS, DISTANCE_MM);
        let mut points = exact_contours(&fx.mesh, &truth);
        let mut rng = fluorotrack::rng::Rng::seed_from_u64(12345 + view as u64);
        for (k, p) in points.iter_mut().enumerate() {
            let u = rng.uniform_range(-0.5, 0.5);
            let shift = if k % 3 == 0 { 4.5 + 3.0 * u } else { 0.8 * u };
            *p = ContourPoint::from_pixel(&s, p.pixel + p.normal_px * shift, p.normal_px, 1.0);
        }
        let start = apply_camera_increment(
            &truth,
            &(truth * fx.map.centroid_model()),
            &Vector3::new(0.03, -0.03, 0.02),
            &Vector3::new(2.0, -2.0, 3.0),
        );
        let mut params = RegistrationParams::default();
        params.lm.robust = Robust::HuberThenTukey;
        let mut cost = RayCost::new(&fx.map, &s, &points).with_silhouette_aid(&fx.mesh);
        let reg = register(&mut cost, &start, Method::Proposed, &params)
            .unwrap_or_else(|e| panic!("view {view}: {e}"));
        let e = PoseError::between(&reg.pose, &truth);
        assert!(
            e.in_plane_mm() < 0.1
                && e.angle_rad().to_degrees() < 0.3
                && e.translation_mm.z.abs() < 1.0,
            "view {view}: {:?} (mm, deg), inlier RMSD {:.3} mm, inliers {:.2}",
            e.as_mm_deg(),
            reg.inlier_rmsd_mm,
            reg.inlier_fraction
        );
    }
}

/// Tibial views 0 and 7 (mirror poses 5.3° and 7.2° from the truth), each with its truth, its
/// exact contours, and the LM fit from the nearest mirror pose, which settles in its own
/// minimum ~5 mm off in depth.
fn tibial_mirror_minima() -> Vec<(
    Pose,
    Vec<ContourPoint>,
    fluorotrack::registration::lm::LmOutcome,
)> {
    use fluorotrack::registration::lm::{LmParams, solve};
    let fx = fixture(Component::Tibial);
    let c = fx.map.centroid_model();
    [0, 7]
        .into_iter()
        .map(|view| {
            let truth = view_pose(Component::Tibial, view, VIEWS, DISTANCE_MM);
            let points = exact_contours(&fx.mesh, &truth);
            let mut cost = RayCost::new(&fx.map, &scope(), &points);
            let mirror = mirror_candidates(&truth, &c)
                .into_iter()
                .min_by(|a, b| {
                    a.rotation
                        .angle_to(&truth.rotation)
                        .total_cmp(&b.rotation.angle_to(&truth.rotation))
                })
                .expect("a pose has mirror poses");
            let fit = solve(&mut cost, &mirror, Hints::Global, &LmParams::default());
            let settled = PoseError::between(&fit.pose, &truth);
            assert!(
                fit.converged() && settled.translation_mm.z.abs() > 3.0,
                "view {view}: the fit from the mirror should settle in its own minimum: {:?}",
                settled.as_mm_deg()
            );
            (truth, points, fit)
        })
        .collect()
}

/// Depth refinement of a tibial fit with the given settings.
fn refine_tibial(
    points: &[ContourPoint],
    fit: &fluorotrack::registration::lm::LmOutcome,
    params: &fluorotrack::depth::DepthParams,
) -> fluorotrack::depth::DepthOutcome {
    use fluorotrack::depth::refine_depth;
    use fluorotrack::registration::lm::LmParams;
    let fx = fixture(Component::Tibial);
    let mut cost = RayCost::new(&fx.map, &scope(), points);
    let lambdas = &fit.evaluation.lambdas;
    refine_depth(&mut cost, &fit.pose, lambdas, params, &LmParams::default())
}

/// The near mirror pose of a tibial tray seen a few degrees off edge-on (`mirror_candidates`)
/// is a second minimum of the conventional fit, tilted the other way with its depth ~5 mm off
/// to make up the perspective. From a fit that settled there, the depth curve alone stays; with
/// the mirror restart (`DepthParams::mirror_max_deg`) the refinement returns to the true pose.
#[test]
fn mirror_restart_leaves_the_tibial_trays_mirror_minimum() {
    use fluorotrack::depth::{DepthParams, MirrorChoice};
    for (view, (truth, points, fit)) in tibial_mirror_minima().iter().enumerate() {
        let refine = |mirror_max_deg| {
            let params = DepthParams {
                mirror_max_deg,
                ..Default::default()
            };
            refine_tibial(points, fit, &params)
        };
        let plain = refine(None);
        let e = PoseError::between(&plain.pose, truth);
        assert!(
            plain.mirrored.is_none() && e.translation_mm.z.abs() > 3.0,
            "view {view}: the curve alone left the mirror minimum: {:?}",
            e.as_mm_deg()
        );
        let restarted = refine(Some(8.0));
        let e = PoseError::between(&restarted.pose, truth);
        assert!(
            restarted.mirrored == Some(MirrorChoice::Image)
                && e.translation_mm.z.abs() < 0.5
                && e.in_plane_mm() < 0.05
                && e.angle_rad().to_degrees() < 0.1,
            "view {view}: with the mirror restart: mirrored {:?}, error {:?}",
            restarted.mirrored,
            e.as_mm_deg()
        );
    }
}

/// Where the image cannot choose (here: a margin so wide that no fit counts as better), a
/// `MirrorPrior` does, after the refinement: a result the prior finds implausible is replaced
/// by the other minimum when the prior prefers that by the gain, and not when it prefers the
/// result, gains too little, or cannot say.
#[test]
fn a_mirror_prior_chooses_where_the_image_cannot() {
    use fluorotrack::depth::{DepthParams, MirrorChoice, MirrorPrior};
    let params = RegistrationParams {
        depth: DepthParams {
            mirror_max_deg: Some(8.0),
            mirror_margin: 1.0,
            ..Default::default()
        },
        ..exact_params()
    };
    let fx = fixture(Component::Tibial);
    for (view, (truth, points, fit)) in tibial_mirror_minima().iter().enumerate() {
        let depth_from = |z: f64| move |p: &Pose| Some(p.translation.vector.z - z);
        let near_truth = depth_from(truth.translation.vector.z);
        let near_start = depth_from(fit.pose.translation.vector.z);
        let unknown = |_: &Pose| None;
        let run = |deviation_mm: &dyn Fn(&Pose) -> Option<f64>, min_gain_mm| {
            let prior = MirrorPrior {
                deviation_mm,
                min_gain_mm,
            };
            let mut cost = RayCost::new(&fx.map, &scope(), points);
            let lambdas = &fit.evaluation.lambdas;
            refine_registration(&mut cost, &fit.pose, lambdas, 0, 0, &params, Some(&prior))
                .expect("refinement accepted")
        };
        let mirrored = |r: &Registration| r.depth.as_ref()?.mirrored;
        let chosen = run(&near_truth, 1.5);
        let e = PoseError::between(&chosen.pose, truth);
        assert!(
            mirrored(&chosen) == Some(MirrorChoice::Prior)
                && e.translation_mm.z.abs() < 0.5
                && e.angle_rad().to_degrees() < 0.1,
            "view {view}: the prior should take the other minimum: {:?}, error {:?}",
            mirrored(&chosen),
            e.as_mm_deg()
        );
        for (what, out) in [
            ("prefers the start", run(&near_start, 1.5)),
            ("gains too little", run(&near_truth, 50.0)),
            ("cannot say", run(&unknown, 1.5)),
        ] {
            let e = PoseError::between(&out.pose, truth);
            assert!(
                mirrored(&out).is_none() && e.translation_mm.z.abs() > 3.0,
                "view {view}: a prior that {what} should leave the start: {:?}, error {:?}",
                mirrored(&out),
                e.as_mm_deg()
            );
        }
    }
}

/// The prior's second look (`prior_choice`) handed the first pass's near-mirror fits
/// (`DepthOutcome::mirror_fits`) takes the same fit as one that makes them again, with fewer
/// evaluations.
#[test]
fn the_second_look_with_the_first_pass_fits_matches_one_without() {
    use fluorotrack::depth::{DepthParams, MirrorChoice, MirrorPrior, prior_choice, refine_depth};
    let params = DepthParams {
        mirror_max_deg: Some(8.0),
        mirror_margin: 1.0,
        ..Default::default()
    };
    let lm = exact_params().lm;
    let fx = fixture(Component::Tibial);
    for (view, (truth, points, fit)) in tibial_mirror_minima().iter().enumerate() {
        let z = truth.translation.vector.z;
        let deviation_mm = move |p: &Pose| Some(p.translation.vector.z - z);
        let prior = MirrorPrior {
            deviation_mm: &deviation_mm,
            min_gain_mm: 1.5,
        };
        let lambdas = &fit.evaluation.lambdas;
        let mut cost = RayCost::new(&fx.map, &scope(), points);
        let first = refine_depth(&mut cost, &fit.pose, lambdas, &params, &lm);
        let kept = first.mirror_fits.as_ref();
        assert!(
            kept.is_some(),
            "view {view}: the first pass kept no mirror fits"
        );
        let reused = prior_choice(&mut cost, &fit.pose, lambdas, &params, &lm, &prior, kept);
        let mut fresh_cost = RayCost::new(&fx.map, &scope(), points);
        let made = prior_choice(
            &mut fresh_cost,
            &fit.pose,
            lambdas,
            &params,
            &lm,
            &prior,
            None,
        );
        let (Some(a), Some(b)) = (&reused.better, &made.better) else {
            panic!(
                "view {view}: both looks should take a fit: reused {}, made {}",
                reused.better.is_some(),
                made.better.is_some()
            );
        };
        // Bit for bit: a ray without a minimum holds NaN.
        let bits =
            |l: &[[f64; 2]]| -> Vec<[u64; 2]> { l.iter().map(|m| m.map(f64::to_bits)).collect() };
        let same_minimisers = bits(&a.1) == bits(&b.1);
        assert!(
            a.0 == b.0
                && same_minimisers
                && a.2 == MirrorChoice::Prior
                && b.2 == MirrorChoice::Prior,
            "view {view}: the two looks took different fits (same pose {}, same minimisers {}): {:?} vs {:?}",
            a.0 == b.0,
            same_minimisers,
            PoseError::between(&a.0, truth).as_mm_deg(),
            PoseError::between(&b.0, truth).as_mm_deg()
        );
        assert!(
            reused.evaluations < made.evaluations,
            "view {view}: reusing the fits saved nothing: {} vs {} evaluations",
            reused.evaluations,
            made.evaluations
        );
    }
}

/// The near mirror fits made ahead (`near_mirror_fits_of`, which the prior's second look and
/// the first refinement share when they run side by side) give the refinement
/// (`refine_depth_with_fits`) that `refine_depth` makes on its own, to the bit, with the same
/// evaluations counted.
#[test]
fn a_refinement_with_its_mirror_fits_made_ahead_matches_one_that_makes_them() {
    use fluorotrack::depth::{
        DepthParams, near_mirror_fits_of, refine_depth, refine_depth_with_fits,
    };
    let params = DepthParams {
        mirror_max_deg: Some(8.0),
        ..Default::default()
    };
    let lm = exact_params().lm;
    let fx = fixture(Component::Tibial);
    for (view, (_, points, fit)) in tibial_mirror_minima().iter().enumerate() {
        let lambdas = &fit.evaluation.lambdas;
        let mut cost = RayCost::new(&fx.map, &scope(), points);
        let plain = refine_depth(&mut cost, &fit.pose, lambdas, &params, &lm);
        let mut cost = RayCost::new(&fx.map, &scope(), points);
        let fits = near_mirror_fits_of(&mut cost, &fit.pose, lambdas, &params, &lm)
            .expect("the mirror restart is on");
        let ahead = refine_depth_with_fits(&mut cost, &fit.pose, lambdas, &params, &lm, Some(fits));
        let bits = |p: &Pose| -> Vec<u64> {
            let t = p.translation.vector;
            let q = p.rotation.coords;
            [t.x, t.y, t.z, q.x, q.y, q.z, q.w]
                .map(f64::to_bits)
                .to_vec()
        };
        assert!(
            bits(&plain.pose) == bits(&ahead.pose)
                && plain.offset_mm.to_bits() == ahead.offset_mm.to_bits()
                && plain.mirrored == ahead.mirrored
                && plain.evaluations == ahead.evaluations,
            "view {view}: offsets {} / {} mm, mirrored {:?} / {:?}, evaluations {} / {}",
            plain.offset_mm,
            ahead.offset_mm,
            plain.mirrored,
            ahead.mirrored,
            plain.evaluations,
            ahead.evaluations
        );
        assert!(
            plain.mirrored.is_some(),
            "view {view}: the test should exercise a mirror fit"
        );
    }
    // With the mirror restart off there is nothing to make ahead.
    let (_, points, fit) = &tibial_mirror_minima()[0];
    let mut cost = RayCost::new(&fx.map, &scope(), points);
    let off = DepthParams {
        mirror_max_deg: None,
        ..Default::default()
    };
    assert!(
        near_mirror_fits_of(&mut cost, &fit.pose, &fit.evaluation.lambdas, &off, &lm).is_none()
    );
}

/// The mirror check of a single-frame registration: a mirror-symmetric plate turned 3° out of
/// the image plane, far from the focus (3.4 m), has a mirror pose 7° away whose silhouette
/// differs only by the little perspective left (RMSD 0.047 mm on exact contours), and it is
/// reported; the built-in tray's mirror minimum (view 0 of the sweep at 850 mm: 0.15 mm,
/// against 0.007 at the truth) and the femoral component's (0.43 mm) are clearly worse and
/// are not.
#[test]
fn a_mirror_pose_is_reported_only_where_it_fits_about_as_well() {
    use fluorotrack::registration::mirror_ambiguity;
    let params = RegistrationParams::default();
    // A 60 × 10 × 40 mm plate.
    let plate = TriMesh::cuboid(Vector3::new(30.0, 5.0, 20.0));
    plate.validate("plate").expect("the plate is closed");
    let plate_map = DistanceMap::build(
        &plate,
        &DistanceMapParams {
            fine_spacing_mm: 0.25,
            ..Default::default()
        },
    )
    .expect("plate map");
    let turned = Pose::from_parts(
        Translation3::new(10.0, -5.0, -4.0 * DISTANCE_MM),
        nalgebra::UnitQuaternion::from_euler_angles(0.05, 0.03, 0.1),
    );
    let cases: [(&str, &TriMesh, &DistanceMap, Pose, bool); 3] = [
        ("plate", &plate, &plate_map, turned, true),
        (
            "tibial view 0",
            &fixture(Component::Tibial).mesh,
            &fixture(Component::Tibial).map,
            view_pose(Component::Tibial, 0, VIEWS, DISTANCE_MM),
            false,
        ),
        (
            "femoral view 0",
            &fixture(Component::Femoral).mesh,
            &fixture(Component::Femoral).map,
            view_pose(Component::Femoral, 0, VIEWS, DISTANCE_MM),
            false,
        ),
    ];
    for (what, mesh, map, truth, expect) in cases {
        let points = exact_contours(mesh, &truth);
        let mut cost = RayCost::new(map, &scope(), &points);
        let reg = register(&mut cost, &truth, Method::Proposed, &params)
            .unwrap_or_else(|e| panic!("{what}: {e}"));
        let found = mirror_ambiguity(&mut cost, &reg, &params);
        match (&found, expect) {
            (Some(m), true) => assert!(
                m.angle_deg > 1.0 && m.rmsd_mm <= 1.1 * params.contour_noise_mm.max(reg.rmsd_mm),
                "{what}: {m:?}"
            ),
            (None, false) => {}
            _ => panic!("{what}: a mirror expected: {expect}, found {found:?}"),
        }
    }
}

/// A tracked tray seen edge-on at standing, whose conventional fit left some rays' minimisers
/// in the wrong one of two close minima, is not replaced by its mirror pose 4 mm away.
///
/// `tests/data/standing_tray_rays.json` holds what the tibial depth stage received for frame
/// 532 of `configs/chair_rise_ml_motion.toml` (the session's fluoroscope, the conventional
/// pose and its iterations, each ray's image point and minimisers), and the frame's true
/// pose. The start's RMSD, with those minimisers, is 0.185 mm; its mirror fits at 0.167 mm,
/// more than the margin better; the start's own minimum, with its rays searched afresh, is
/// 0.164 mm. Before the start got that re-fit the depth stage took the mirror, 4.2 mm off.
#[test]
fn a_standing_tray_with_stale_ray_minimisers_keeps_its_own_minimum() {
    use fluorotrack::registration::lm::Robust;
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/data/standing_tray_rays.json"
    );
    let text = std::fs::read_to_string(path).expect("the fixture is in the repository");
    let v: serde_json::Value = serde_json::from_str(&text).expect("the fixture is JSON");
    let scope: Fluoroscope = serde_json::from_value(v["scope"].clone()).expect("a fluoroscope");
    let numbers = |x: &serde_json::Value| -> Vec<f64> {
        x.as_array()
            .expect("an array")
            .iter()
            .map(|n| n.as_f64().unwrap_or(f64::NAN))
            .collect()
    };
    let pose_of = |t: &serde_json::Value, q: &serde_json::Value| {
        let (t, q) = (numbers(t), numbers(q));
        Pose::from_parts(
            Translation3::new(t[0], t[1], t[2]),
            nalgebra::UnitQuaternion::from_quaternion(Quaternion::new(q[3], q[0], q[1], q[2])),
        )
    };
    let start = pose_of(&v["pose_translation_mm"], &v["pose_rotation_ijkw"]);
    let truth = pose_of(&v["truth"]["translation_mm"], &v["truth"]["rotation_ijkw"]);
    let rays: Vec<Vec<f64>> = v["rays"]
        .as_array()
        .expect("rays")
        .iter()
        .map(numbers)
        .collect();
    let points: Vec<ContourPoint> = rays
        .iter()
        .map(|r| ContourPoint {
            pixel: nalgebra::Point2::new(r[0], r[1]),
            image_mm: nalgebra::Point2::new(r[2], r[3]),
            normal_px: nalgebra::Vector2::zeros(),
            strength: 1.0,
        })
        .collect();
    let lambdas: Vec<[f64; 2]> = rays.iter().map(|r| [r[4], r[5]]).collect();
    let iterations = v["iterations"].as_u64().expect("iterations") as usize;
    // The tracker's map and depth-stage settings (`[tracking]` defaults).
    let mesh = parametric::tibial_component(Default::default());
    let map = DistanceMap::build(&mesh, &DistanceMapParams::default()).expect("map");
    let mut params = RegistrationParams::tracking();
    params.lm.max_iterations = 60;
    params.lm.robust = Robust::HuberThenTukey;
    params.depth.mirror_max_deg = Some(6.0);
    let mut cost = RayCost::new(&map, &scope, &points);
    let r = refine_registration(&mut cost, &start, &lambdas, iterations, 0, &params, None)
        .expect("the refinement is accepted");
    let e = PoseError::between(&r.pose, &truth);
    let mirrored = r.depth.as_ref().and_then(|d| d.mirrored);
    assert!(
        mirrored.is_none() && e.translation_mm.z.abs() < 1.0,
        "mirrored {mirrored:?}, error against the truth {:?} (mm, deg)",
        e.as_mm_deg()
    );
}
