//! Knee kinematics between the femoral and the tibial component: the joint coordinate system
//! (JCS) of Grood & Suntay, "A joint coordinate system for the clinical description of
//! three-dimensional motions: application to the knee", *J Biomech Eng* 105:136–144, 1983
//! (recipe, signs and translations: `notes/algorithms.md` §7).
//!
//! The tracker measures each component's pose on its own (`camera_from_femoral`,
//! `camera_from_tibial`); clinicians read knee motion as flexion, varus/valgus and axial
//! rotation plus three translations. The JCS gives those six numbers without choosing a
//! rotation order: flexion is about an axis fixed in the femur, axial rotation about an axis
//! fixed in the tibia, and varus about the floating axis perpendicular to both.
//!
//! # Frames and axes
//!
//! Both component frames are right-handed with X medio-lateral, Y anterior, Z proximal (see
//! [`crate::model::parametric`]; a lab model built in other coordinates gets its anatomical
//! frame from the config, [`frames`]); X points laterally on a right knee and medially on a left
//! one, which is why the functions take a [`Side`]. With the femoral axes `I, J, K`, origin
//! `O_F`, and the tibial axes `i, j, k`, origin `O_T`, all in one common frame:
//!
//! * `e1 = I` (flexion axis, fixed in the femur), `e3 = k` (axial-rotation axis, fixed in the
//!   tibia), `e2 = (e3 × e1)/‖e3 × e1‖` (the floating varus axis; anterior near extension).
//!
//! # Sign conventions (the same anatomical meaning on both sides)
//!
//! * flexion `α = atan2(−e2·K, e2·J)`: + = flexion (the distal tibia swings posteriorly);
//! * varus `δ = ±asin(e1·e3)` (+ for a right knee, − for a left; evaluated as
//!   `atan2(e1·e3, ‖e3 × e1‖)` for precision): + = varus/adduction (the distal tibia moves
//!   medially), − = valgus;
//! * internal rotation `γ = ±atan2(e2·i, e2·j)` (+ right, − left): + = tibial internal rotation
//!   (the tibia's anterior side turns medially), − = external. This equals the notes'
//!   `±asin(e2·i)` whenever |γ| < 90° and stays unambiguous beyond;
//! * translations, from the exact non-orthogonal decomposition
//!   `H = O_T − O_F = q1 e1 + q2 e2 + q3 e3`:
//!   - lateral shift `= ±q1` (+ right, − left), positive when the tibia lies lateral of the
//!     femur;
//!   - anterior drawer `= q2`, positive when the tibia lies anterior of the femur;
//!   - distraction `= −q3`, positive when the tibial origin lies distal of the femoral one
//!     along the tibial axis (joint space opening). With the implant origins it is positive
//!     at contact in extension: the distal condylar half-thickness (4.5 mm for the built-in
//!     femur) plus the insert thickness.
//!
//! The relative rotation is then the Cardan sequence
//! `femoral_from_tibial.rotation = R_X(−α) · R_Y(s δ) · R_Z(s γ)` with `s = +1` for a right
//! knee and `−1` for a left one ([`femoral_from_tibial`] builds it; the tests check it against
//! poses built from the anatomical descriptions alone).

use nalgebra::{Isometry3, Rotation3, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use crate::pose::Pose;

pub mod filter;
pub mod frames;

pub use filter::{KinematicsFilter, KinematicsFilterParams};
pub use frames::{AnatomicalAxes, ImplantFrames, KneeJoint};

/// Which knee the components are in.
///
/// The implant frames use the same right-handed axes on both sides, so +X points laterally on
/// a right knee and medially on a left one; the side turns the JCS components into the same
/// anatomical directions for both (Grood & Suntay 1983; notes §7).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Side {
    /// Right knee: +X is lateral (the built-in parametric components are a right knee).
    #[default]
    Right,
    /// Left knee: +X is medial.
    Left,
}

impl Side {
    /// `+1` when the implant frames' +X axis points laterally (right knee), `−1` when it points
    /// medially (left knee): the factor that gives varus, internal rotation and lateral shift
    /// the same anatomical sign on both sides.
    pub fn lateral_sign(self) -> f64 {
        match self {
            Side::Right => 1.0,
            Side::Left => -1.0,
        }
    }
}

/// Grood–Suntay joint angles and translations of the tibia relative to the femur.
///
/// Radians and millimetres; [`KneeKinematics::as_deg_mm`] converts for output. Signs are
/// anatomical and side-independent (module doc; notes §7).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct KneeKinematics {
    /// Rotation about the femoral flexion axis `e1`; + = flexion. In (−π, π].
    pub flexion_rad: f64,
    /// Rotation about the floating axis `e2`; + = varus (adduction: the distal tibia moves
    /// medially), − = valgus. In [−π/2, π/2].
    pub varus_rad: f64,
    /// Rotation about the tibial axis `e3`; + = tibial internal rotation, − = external.
    /// In (−π, π].
    pub internal_rotation_rad: f64,
    /// Translation `q1` along `e1` (femoral X), sign-corrected for the side; + = the tibial
    /// origin lies lateral of the femoral origin.
    pub lateral_shift_mm: f64,
    /// Translation `q2` along the floating axis `e2`; + = the tibia lies anterior of the femur
    /// (anterior drawer), − = posterior.
    pub anterior_drawer_mm: f64,
    /// `−q3`, the translation along the tibial axis `e3` reversed; + = the tibial origin lies
    /// distal of the femoral origin (joint distraction), − = compression.
    pub distraction_mm: f64,
}

impl KneeKinematics {
    /// Column names of [`KneeKinematics::as_deg_mm`], in order.
    pub const COLUMNS: [&'static str; 6] = [
        "flexion_deg",
        "varus_deg",
        "internal_rotation_deg",
        "lateral_shift_mm",
        "anterior_drawer_mm",
        "distraction_mm",
    ];

    /// CSV header line (no newline) matching [`KneeKinematics::as_deg_mm`].
    pub const CSV_HEADER: &'static str = "flexion_deg,varus_deg,internal_rotation_deg,\
                                          lateral_shift_mm,anterior_drawer_mm,distraction_mm";

    /// The six components in internal units, in [`KneeKinematics::COLUMNS`] order (radians
    /// for the angles, mm).
    pub fn as_rad_mm(&self) -> [f64; 6] {
        [
            self.flexion_rad,
            self.varus_rad,
            self.internal_rotation_rad,
            self.lateral_shift_mm,
            self.anterior_drawer_mm,
            self.distraction_mm,
        ]
    }

    /// The inverse of [`KneeKinematics::as_rad_mm`].
    pub fn from_rad_mm(v: [f64; 6]) -> Self {
        Self {
            flexion_rad: v[0],
            varus_rad: v[1],
            internal_rotation_rad: v[2],
            lateral_shift_mm: v[3],
            anterior_drawer_mm: v[4],
            distraction_mm: v[5],
        }
    }

    /// The six components for output edges (degrees appear only there):
    /// `[flexion_deg, varus_deg, internal_rotation_deg, lateral_shift_mm, anterior_drawer_mm,
    /// distraction_mm]`.
    pub fn as_deg_mm(&self) -> [f64; 6] {
        let mut v = self.as_rad_mm();
        for angle in &mut v[..3] {
            *angle = angle.to_degrees();
        }
        v
    }
}

/// One row of [`kinematics_csv`]: a frame, its image file, and its kinematics per frame and
/// filtered (either `None` where the frame has none).
#[derive(Debug, Clone, PartialEq)]
pub struct KinematicsRow {
    /// Frame index.
    pub frame: u64,
    /// The frame's file name (empty for a stream without files).
    pub file: String,
    /// Per-frame kinematics (`/kinematics`).
    pub measured: Option<KneeKinematics>,
    /// Filtered kinematics (`/kinematics/filtered`).
    pub filtered: Option<KneeKinematics>,
}

/// The kinematics of a tracked sequence as CSV for a spreadsheet: `frame,file`, the six
/// per-frame columns ([`KneeKinematics::CSV_HEADER`], degrees and mm), then the same six
/// prefixed `filtered_`. A frame without kinematics keeps its row with empty cells, so row
/// `k` is always frame `k`'s. A file name with a comma, quote or line break is quoted
/// (RFC 4180).
pub fn kinematics_csv(rows: &[KinematicsRow]) -> String {
    let filtered: Vec<String> = KneeKinematics::COLUMNS
        .iter()
        .map(|c| format!("filtered_{c}"))
        .collect();
    let mut s = format!(
        "frame,file,{},{}\n",
        KneeKinematics::CSV_HEADER,
        filtered.join(",")
    );
    let cells = |k: &Option<KneeKinematics>| -> Vec<String> {
        match k {
            Some(k) => k.as_deg_mm().iter().map(|v| format!("{v:.6}")).collect(),
            None => vec![String::new(); 6],
        }
    };
    for r in rows {
        let file = crate::files::csv_field(&r.file);
        s.push_str(&format!(
            "{},{},{},{}\n",
            r.frame,
            file,
            cells(&r.measured).join(","),
            cells(&r.filtered).join(",")
        ));
    }
    s
}

/// Below this `‖e3 × e1‖` the floating axis is undefined (varus ±90°, not an anatomical pose).
const GIMBAL_EPS: f64 = 1e-12;

/// Grood–Suntay kinematics of the tibia relative to the femur from both components' poses in
/// one common frame (normally the camera).
///
/// Implements notes §7 literally in the common frame: `e1 = I`, `e3 = k`,
/// `e2 = unit(e3 × e1)`, the angles of the module doc and the exact non-orthogonal
/// decomposition of `H = O_T − O_F` (solving `[[1, c], [c, 1]]·[q1; q3] = [H·e1; H·e3]`,
/// `c = e1·e3`; `q2 = H·e2`), so no rotation order has to be chosen (Grood & Suntay 1983).
/// The result does not depend on the common frame.
///
/// At varus ±90° (`e3 ∥ e1`, never anatomical) flexion and axial rotation are not separable
/// and `e1, e2, e3` span only a plane: `e2` is then taken as the tibial `j`, which puts the
/// whole rotation about that common axis into flexion (internal rotation 0), and the
/// translations become `q1 = H·e1`, `q2 = H·e2`, `q3 = 0` (the part of `H` along `e1 × e2` is
/// lost). Non-finite poses give non-finite results rather than a panic.
pub fn knee_kinematics(
    camera_from_femoral: &Pose,
    camera_from_tibial: &Pose,
    side: Side,
) -> KneeKinematics {
    let s = side.lateral_sign();
    let rf = camera_from_femoral.rotation.to_rotation_matrix();
    let rt = camera_from_tibial.rotation.to_rotation_matrix();
    let (fi, fj, fk) = columns(&rf);
    let (ti, tj, tk) = columns(&rt);

    let e1 = fi;
    let e3 = tk;
    let cross = e3.cross(&e1);
    let norm = cross.norm();
    let degenerate = norm.is_finite() && norm < GIMBAL_EPS;
    let e2 = if degenerate { tj } else { cross / norm };

    // c = e1·e3 = sin(varus) and ‖e3 × e1‖ = cos(varus). Varus is atan2 of the two (= asin c)
    // and 1 − c² is ‖e3 × e1‖²: both keep their precision near ±90°, where asin and 1 − c·c
    // would lose half the digits.
    let c = e1.dot(&e3);
    let flexion_rad = (-e2.dot(&fk)).atan2(e2.dot(&fj));
    let varus_rad = s * c.atan2(norm);
    let internal_rotation_rad = s * e2.dot(&ti).atan2(e2.dot(&tj));

    let h = camera_from_tibial.translation.vector - camera_from_femoral.translation.vector;
    let (h1, h2, h3) = (h.dot(&e1), h.dot(&e2), h.dot(&e3));
    let det = norm * norm;
    let (q1, q3) = if degenerate {
        (h1, 0.0)
    } else {
        ((h1 - c * h3) / det, (h3 - c * h1) / det)
    };

    KneeKinematics {
        flexion_rad,
        varus_rad,
        internal_rotation_rad,
        lateral_shift_mm: s * q1,
        anterior_drawer_mm: h2,
        distraction_mm: -q3,
    }
}

/// [`knee_kinematics`] from the relative pose alone (`femoral_from_tibial =
/// camera_from_femoral⁻¹ · camera_from_tibial`), e.g. for a pose stored relative to the femur.
pub fn knee_kinematics_from_relative(femoral_from_tibial: &Pose, side: Side) -> KneeKinematics {
    knee_kinematics(&Pose::identity(), femoral_from_tibial, side)
}

/// The exact inverse of [`knee_kinematics`]: the relative pose `femoral_from_tibial` (so that
/// `camera_from_tibial = camera_from_femoral * femoral_from_tibial`) that has the given
/// kinematics.
///
/// Needed to pose the tibia from prescribed joint motion (synthetic sequences, priors). The
/// rotation is the Cardan sequence `R_X(−α) · R_Y(s δ) · R_Z(s γ)`, `s` = [`Side::lateral_sign`]
/// — about the femoral flexion axis, then the floating axis, then the tibial axis, as the JCS
/// prescribes (Grood & Suntay 1983; notes §7) — and the translation is `q1 e1 + q2 e2 + q3 e3`
/// in femoral coordinates (`e1 = X`, `e2 = R_X(−α)·Y`, `e3` the tibial Z). Round trips exactly
/// for varus in (−π/2, π/2) and flexion and rotation in (−π, π].
pub fn femoral_from_tibial(k: &KneeKinematics, side: Side) -> Pose {
    let s = side.lateral_sign();
    let flex = Rotation3::from_axis_angle(&Vector3::x_axis(), -k.flexion_rad);
    let rot = flex
        * Rotation3::from_axis_angle(&Vector3::y_axis(), s * k.varus_rad)
        * Rotation3::from_axis_angle(&Vector3::z_axis(), s * k.internal_rotation_rad);

    let e1 = Vector3::x();
    let e2 = flex * Vector3::y();
    let e3 = rot * Vector3::z();
    let t = e1 * (s * k.lateral_shift_mm) + e2 * k.anterior_drawer_mm - e3 * k.distraction_mm;

    Isometry3::from_parts(
        Translation3::from(t),
        UnitQuaternion::from_rotation_matrix(&rot),
    )
}

/// `tibial_from_femoral`, the inverse of [`femoral_from_tibial`] (for callers that hold the
/// tibia fixed and place the femur).
pub fn tibial_from_femoral(k: &KneeKinematics, side: Side) -> Pose {
    femoral_from_tibial(k, side).inverse()
}

fn columns(r: &Rotation3<f64>) -> (Vector3<f64>, Vector3<f64>, Vector3<f64>) {
    let m = r.matrix();
    (
        m.column(0).into_owned(),
        m.column(1).into_owned(),
        m.column(2).into_owned(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;
    use nalgebra::{Matrix3, Point3};

    #[test]
    fn the_kinematics_csv_keeps_a_row_per_frame_in_degrees_and_quotes_odd_file_names() {
        let k = KneeKinematics {
            flexion_rad: 0.5,
            lateral_shift_mm: 1.25,
            ..Default::default()
        };
        let rows = [
            KinematicsRow {
                frame: 0,
                file: "a.tif".into(),
                measured: Some(k),
                filtered: Some(KneeKinematics {
                    lateral_shift_mm: 1.0,
                    ..k
                }),
            },
            KinematicsRow {
                frame: 1,
                file: "b,\"c\".tif".into(),
                measured: None,
                filtered: None,
            },
        ];
        let csv = kinematics_csv(&rows);
        let lines: Vec<&str> = csv.lines().collect();
        assert_eq!(lines.len(), 3);
        let header: Vec<&str> = lines[0].split(',').collect();
        assert_eq!(header.len(), 14);
        assert_eq!(header[5], "lateral_shift_mm");
        assert_eq!(header[11], "filtered_lateral_shift_mm");
        let row: Vec<&str> = lines[1].split(',').collect();
        assert_eq!(row.len(), 14);
        assert_eq!(row[2].parse::<f64>().ok(), Some(28.647890));
        assert_eq!((row[5], row[11]), ("1.250000", "1.000000"));
        assert_eq!(lines[2], "1,\"b,\"\"c\"\".tif\",,,,,,,,,,,,");
    }

    const SIDES: [Side; 2] = [Side::Right, Side::Left];

    /// An arbitrary, non-trivial camera_from_femoral so that no test relies on identity frames.
    fn camera_from_femoral() -> Pose {
        Isometry3::from_parts(
            Translation3::new(12.0, -30.0, 850.0),
            UnitQuaternion::from_scaled_axis(Vector3::new(0.4, -1.1, 0.7)),
        )
    }

    fn random_pose(rng: &mut Rng) -> Pose {
        let w = Vector3::new(rng.normal(), rng.normal(), rng.normal()) * 1.5;
        let t = Vector3::new(
            rng.uniform_range(-200.0, 200.0),
            rng.uniform_range(-200.0, 200.0),
            rng.uniform_range(500.0, 1200.0),
        );
        Isometry3::from_parts(Translation3::from(t), UnitQuaternion::from_scaled_axis(w))
    }

    /// Femoral_from_tibial from tibial axes given in femoral coordinates and an origin.
    fn relative_from_axes(
        i: Vector3<f64>,
        j: Vector3<f64>,
        k: Vector3<f64>,
        o: Vector3<f64>,
    ) -> Pose {
        let m = Matrix3::from_columns(&[i, j, k]);
        assert!((m.transpose() * m - Matrix3::identity()).norm() < 1e-12);
        assert!((m.determinant() - 1.0).abs() < 1e-12);
        let r = Rotation3::from_matrix_unchecked(m);
        Isometry3::from_parts(
            Translation3::from(o),
            UnitQuaternion::from_rotation_matrix(&r),
        )
    }

    fn kin_from_relative_in_camera(rel: &Pose, side: Side) -> KneeKinematics {
        let cf = camera_from_femoral();
        knee_kinematics(&cf, &(cf * rel), side)
    }

    /// Angles in radians, lengths in mm: one tolerance for both.
    fn as_rad_mm(k: &KneeKinematics) -> [f64; 6] {
        [
            k.flexion_rad,
            k.varus_rad,
            k.internal_rotation_rad,
            k.lateral_shift_mm,
            k.anterior_drawer_mm,
            k.distraction_mm,
        ]
    }

    fn assert_kin_eq(a: &KneeKinematics, b: &KneeKinematics, tol: f64) {
        let rows = as_rad_mm(a).into_iter().zip(as_rad_mm(b));
        for (name, (x, y)) in KneeKinematics::COLUMNS.iter().zip(rows) {
            assert!((x - y).abs() < tol, "{name}: {x} vs {y} ({a:?} vs {b:?})");
        }
    }

    fn assert_pose_eq(a: &Pose, b: &Pose, tol: f64) {
        let dr = (a.rotation.to_rotation_matrix().matrix()
            - b.rotation.to_rotation_matrix().matrix())
        .norm();
        let dt = (a.translation.vector - b.translation.vector).norm();
        assert!(
            dr < tol && dt < tol,
            "rotation diff {dr}, translation diff {dt}"
        );
    }

    /// Pure flexion built from the anatomy: the tibia turns about the femoral X axis so that
    /// its distal end swings posteriorly (−Y). Same construction for both sides.
    fn geometric_flexion(alpha: f64) -> Pose {
        let k = Vector3::new(0.0, alpha.sin(), alpha.cos());
        let i = Vector3::x();
        relative_from_axes(i, k.cross(&i), k, Vector3::zeros())
    }

    /// Pure varus: the distal tibia (−k) moves medially (−X on a right knee, +X on a left).
    fn geometric_varus(delta: f64, side: Side) -> Pose {
        let medial_x = -side.lateral_sign();
        let k = Vector3::new(-medial_x * delta.sin(), 0.0, delta.cos());
        let j = Vector3::y();
        relative_from_axes(j.cross(&k), j, k, Vector3::zeros())
    }

    /// Pure internal rotation: the tibia's anterior axis j turns medially.
    fn geometric_internal_rotation(gamma: f64, side: Side) -> Pose {
        let medial_x = -side.lateral_sign();
        let j = Vector3::new(medial_x * gamma.sin(), gamma.cos(), 0.0);
        let k = Vector3::z();
        relative_from_axes(j.cross(&k), j, k, Vector3::zeros())
    }

    #[test]
    fn pure_flexion_reads_as_flexion_only_both_sides() {
        for side in SIDES {
            for deg in [15.0_f64, 60.0, 90.0, 120.0, -5.0] {
                let a = deg.to_radians();
                let rel = geometric_flexion(a);
                // The construction really is flexion: a point on the distal tibial shaft lies
                // posterior of the femoral origin.
                if deg > 0.0 {
                    assert!((rel * Point3::new(0.0, 0.0, -100.0)).y < 0.0);
                }
                let k = kin_from_relative_in_camera(&rel, side);
                let want = KneeKinematics {
                    flexion_rad: a,
                    ..Default::default()
                };
                assert_kin_eq(&k, &want, 1e-12);
            }
        }
    }

    #[test]
    fn pure_varus_reads_as_varus_only_both_sides() {
        for side in SIDES {
            for deg in [5.0_f64, -8.0, 20.0] {
                let d = deg.to_radians();
                let rel = geometric_varus(d, side);
                let k = kin_from_relative_in_camera(&rel, side);
                let want = KneeKinematics {
                    varus_rad: d,
                    ..Default::default()
                };
                assert_kin_eq(&k, &want, 1e-12);
            }
        }
        // Right knee, varus: the distal tibia is at −X (medial), so e1·e3 > 0.
        let k = kin_from_relative_in_camera(&geometric_varus(0.1, Side::Right), Side::Right);
        assert!(k.varus_rad > 0.0);
        assert!((geometric_varus(0.1, Side::Right) * Point3::new(0.0, 0.0, -100.0)).x < 0.0);
    }

    #[test]
    fn pure_internal_rotation_reads_as_rotation_only_both_sides() {
        for side in SIDES {
            for deg in [10.0_f64, -25.0, 30.0, 120.0] {
                let g = deg.to_radians();
                let rel = geometric_internal_rotation(g, side);
                let k = kin_from_relative_in_camera(&rel, side);
                let want = KneeKinematics {
                    internal_rotation_rad: g,
                    ..Default::default()
                };
                assert_kin_eq(&k, &want, 1e-12);
            }
        }
    }

    #[test]
    fn inverse_of_pure_motions_matches_the_anatomical_constructions() {
        for side in SIDES {
            let a = 70_f64.to_radians();
            let flex = KneeKinematics {
                flexion_rad: a,
                ..Default::default()
            };
            assert_pose_eq(
                &femoral_from_tibial(&flex, side),
                &geometric_flexion(a),
                1e-12,
            );
            let d = 12_f64.to_radians();
            let var = KneeKinematics {
                varus_rad: d,
                ..Default::default()
            };
            assert_pose_eq(
                &femoral_from_tibial(&var, side),
                &geometric_varus(d, side),
                1e-12,
            );
            let g = 25_f64.to_radians();
            let rot = KneeKinematics {
                internal_rotation_rad: g,
                ..Default::default()
            };
            assert_pose_eq(
                &femoral_from_tibial(&rot, side),
                &geometric_internal_rotation(g, side),
                1e-12,
            );
        }
    }

    #[test]
    fn inverse_then_forward_round_trips_over_random_grid() {
        let mut rng = Rng::seed_from_u64(0x6b6e_6565);
        for side in SIDES {
            for _ in 0..300 {
                let want = KneeKinematics {
                    flexion_rad: rng.uniform_range(0.0, 120.0).to_radians(),
                    varus_rad: rng.uniform_range(-20.0, 20.0).to_radians(),
                    internal_rotation_rad: rng.uniform_range(-30.0, 30.0).to_radians(),
                    lateral_shift_mm: rng.uniform_range(-10.0, 10.0),
                    anterior_drawer_mm: rng.uniform_range(-15.0, 15.0),
                    distraction_mm: rng.uniform_range(-5.0, 25.0),
                };
                let cf = random_pose(&mut rng);
                let ct = cf * femoral_from_tibial(&want, side);
                assert_kin_eq(&knee_kinematics(&cf, &ct, side), &want, 1e-9);
                let tf = tibial_from_femoral(&want, side);
                assert_kin_eq(&knee_kinematics(&(ct * tf), &ct, side), &want, 1e-9);
            }
        }
    }

    #[test]
    fn forward_then_inverse_reproduces_the_relative_pose() {
        let mut rng = Rng::seed_from_u64(17);
        for side in SIDES {
            for _ in 0..200 {
                let cf = random_pose(&mut rng);
                let ct = random_pose(&mut rng);
                let k = knee_kinematics(&cf, &ct, side);
                let rel = cf.inverse() * ct;
                assert_pose_eq(&femoral_from_tibial(&k, side), &rel, 1e-9);
                assert_kin_eq(&knee_kinematics_from_relative(&rel, side), &k, 1e-9);
            }
        }
    }

    #[test]
    fn common_rigid_motion_of_both_poses_changes_nothing() {
        let mut rng = Rng::seed_from_u64(99);
        for side in SIDES {
            for _ in 0..50 {
                let cf = random_pose(&mut rng);
                let ct = random_pose(&mut rng);
                let g = random_pose(&mut rng);
                let k = knee_kinematics(&cf, &ct, side);
                assert_kin_eq(&knee_kinematics(&(g * cf), &(g * ct), side), &k, 1e-9);
            }
        }
    }

    #[test]
    fn anterior_drawer_at_60_degrees_flexion_is_q2_only() {
        for side in SIDES {
            let a = 60_f64.to_radians();
            let base = geometric_flexion(a);
            // Move the tibia 7 mm along its own anterior axis (which is e2 in pure flexion).
            let j = base.rotation * Vector3::y();
            let rel = Isometry3::from_parts(Translation3::from(7.0 * j), base.rotation);
            let k = kin_from_relative_in_camera(&rel, side);
            let want = KneeKinematics {
                flexion_rad: a,
                anterior_drawer_mm: 7.0,
                ..Default::default()
            };
            assert_kin_eq(&k, &want, 1e-12);
        }
    }

    #[test]
    fn translations_are_the_exact_oblique_components_not_projections() {
        // With 10° varus e1 and e3 are not perpendicular: H = 5 e1 + 3 e2 − 20 e3 must read
        // back as exactly (5, 3, 20); plain projections would give H·e1 = 5 − 20 sin 10°.
        for side in SIDES {
            let base = geometric_varus(10_f64.to_radians(), side);
            let e1 = Vector3::x();
            let e3 = base.rotation * Vector3::z();
            let e2 = e3.cross(&e1).normalize();
            let q1 = 5.0 * side.lateral_sign();
            let h = q1 * e1 + 3.0 * e2 - 20.0 * e3;
            let rel = Isometry3::from_parts(Translation3::from(h), base.rotation);
            let k = kin_from_relative_in_camera(&rel, side);
            assert!((k.lateral_shift_mm - 5.0).abs() < 1e-12, "{k:?}");
            assert!((k.anterior_drawer_mm - 3.0).abs() < 1e-12, "{k:?}");
            assert!((k.distraction_mm - 20.0).abs() < 1e-12, "{k:?}");
            assert!((h.dot(&e1) - q1).abs() > 1.0);
        }
    }

    #[test]
    fn mirrored_left_knee_reads_like_the_right_knee() {
        // Mirroring a right knee across its sagittal plane (x → −x in both component frames)
        // gives the anatomically identical left knee: all six numbers must agree.
        let m = Matrix3::from_diagonal(&Vector3::new(-1.0, 1.0, 1.0));
        let mut rng = Rng::seed_from_u64(5);
        for _ in 0..50 {
            let rel = random_pose(&mut rng);
            let r = m * rel.rotation.to_rotation_matrix().matrix() * m;
            let mirrored = Isometry3::from_parts(
                Translation3::from(m * rel.translation.vector),
                UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r)),
            );
            let right = knee_kinematics_from_relative(&rel, Side::Right);
            let left = knee_kinematics_from_relative(&mirrored, Side::Left);
            assert_kin_eq(&left, &right, 1e-9);
            assert!(right.varus_rad.abs() > 1e-3 && right.lateral_shift_mm.abs() > 1e-3);
        }
    }

    #[test]
    fn gimbal_lock_gives_finite_values_that_invert() {
        // Varus 90°: rotation folds into flexion; a shift along e1 (= ±e3) is still exact.
        let want = KneeKinematics {
            flexion_rad: 0.5,
            varus_rad: std::f64::consts::FRAC_PI_2,
            internal_rotation_rad: 0.3,
            lateral_shift_mm: 3.0,
            anterior_drawer_mm: 0.0,
            distraction_mm: 0.0,
        };
        for side in SIDES {
            let rel = femoral_from_tibial(&want, side);
            let k = knee_kinematics_from_relative(&rel, side);
            assert!(k.as_deg_mm().iter().all(|v| v.is_finite()), "{k:?}");
            assert!(k.internal_rotation_rad.abs() < 1e-12, "{k:?}");
            assert_pose_eq(&femoral_from_tibial(&k, side), &rel, 1e-9);
        }
    }

    #[test]
    fn output_row_is_degrees_and_mm_in_header_order() {
        let k = KneeKinematics {
            flexion_rad: std::f64::consts::FRAC_PI_2,
            varus_rad: -std::f64::consts::FRAC_PI_6,
            internal_rotation_rad: std::f64::consts::FRAC_PI_4,
            lateral_shift_mm: 1.5,
            anterior_drawer_mm: -2.5,
            distraction_mm: 18.0,
        };
        let row = k.as_deg_mm();
        let want = [90.0, -30.0, 45.0, 1.5, -2.5, 18.0];
        for (a, b) in row.iter().zip(want) {
            assert!((a - b).abs() < 1e-12);
        }
        assert_eq!(
            KneeKinematics::CSV_HEADER,
            KneeKinematics::COLUMNS.join(",")
        );
    }

    #[test]
    fn side_parses_lowercase() {
        let s: Side = serde_json::from_str("\"left\"").expect("lowercase side");
        assert_eq!(s, Side::Left);
        assert_eq!(
            serde_json::to_string(&Side::Right).expect("serialise"),
            "\"right\""
        );
    }
}
