//! The real-data silhouette check on the JTML `Kneel_1` frames (`jtml-kneel1`).
//!
//! The data set's label masks are the implant models' silhouettes rendered at the reference
//! poses, so rendering the models ourselves with [`Silhouette`] must reproduce them. Agreement
//! validates the whole camera model at once: pose convention (`JT_EULER_312`), projection signs,
//! principal point, the downward row axis and the pixel-centre convention — each of those, if
//! wrong, shifts or mirrors the silhouette by at least half a pixel.

use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::Serialize;

use crate::imaging::Fluoroscope;
use crate::imaging::jointtrack::{JointTrackError, read_calibration, read_euler312};
use crate::model::{MeshError, TriMesh};
use crate::synthetic::silhouette::{Silhouette, SilhouetteError};

/// The frames of the data set, in the row order of the pose files.
pub const FRAMES: [&str; 3] = ["AT_K1_V1_0160", "AT_K1_V1_0170", "AT_K1_V1_0180"];

/// The components: label-file suffix, model file, pose file.
const COMPONENTS: [(&str, &str, &str); 2] = [
    ("femoral", "KR_right_7_fem.stl", "fem.jts"),
    ("tibial", "KR_right_6_tib.stl", "tib.jts"),
];

/// Why the check could not run.
#[derive(Debug, thiserror::Error)]
pub enum JtmlError {
    /// A calibration or pose file is missing or malformed.
    #[error(transparent)]
    JointTrack(#[from] JointTrackError),
    /// An implant model is missing or unusable.
    #[error(transparent)]
    Mesh(#[from] MeshError),
    /// An image could not be read.
    #[error("{path}: {source}")]
    Image {
        /// File path.
        path: PathBuf,
        /// Underlying error.
        source: image::ImageError,
    },
    /// A label mask's size differs from the frames'.
    #[error(
        "{path}: label mask is {width_px}×{height_px} px, but the frames are {frame_width_px}×{frame_height_px} px"
    )]
    LabelSize {
        /// File path.
        path: PathBuf,
        /// Mask width (px).
        width_px: u32,
        /// Mask height (px).
        height_px: u32,
        /// Frame width (px).
        frame_width_px: u32,
        /// Frame height (px).
        frame_height_px: u32,
    },
    /// A label mask has no foreground pixel.
    #[error("{path}: label mask is empty (no pixel above 127)")]
    EmptyLabel {
        /// File path.
        path: PathBuf,
    },
    /// A pose file has fewer rows than there are frames.
    #[error("{path}: {rows} pose row(s), but {frames} frames need one each")]
    PoseCount {
        /// File path.
        path: PathBuf,
        /// Rows found.
        rows: usize,
        /// Frames expected.
        frames: usize,
    },
    /// A model could not be rendered at its reference pose.
    #[error("frame {frame}, {component} component: {source}")]
    Render {
        /// Frame name.
        frame: String,
        /// Component name.
        component: String,
        /// What went wrong.
        source: SilhouetteError,
    },
}

/// Agreement of one rendered silhouette with its label mask.
#[derive(Debug, Clone, Serialize)]
pub struct ComponentCheck {
    /// Frame name (file stem).
    pub frame: String,
    /// `femoral` or `tibial`.
    pub component: String,
    /// Rendered silhouette area (px).
    pub rendered_area_px: usize,
    /// Label mask area (px).
    pub label_area_px: usize,
    /// Intersection over union of the two masks.
    pub iou: f64,
    /// Pixels inside exactly one of the two masks.
    pub differing_px: usize,
    /// Rendered centroid minus label centroid `[du, dv]` (px, rows down).
    pub centroid_offset_px: [f64; 2],
    /// Length of the centroid offset (px).
    pub centroid_offset_norm_px: f64,
    /// Fraction of the label's boundary pixels (inside, with a 4-neighbour outside) within
    /// 1 px (Euclidean, between pixel centres) of a boundary pixel of the rendered silhouette.
    pub boundary_within_1px_fraction: f64,
    /// The same within 2 px.
    pub boundary_within_2px_fraction: f64,
    /// Number of label boundary pixels.
    pub label_boundary_px: usize,
    /// Time to render the silhouette and extract its subpixel contour (ms).
    pub render_and_contour_ms: f64,
    /// Number of subpixel contour points.
    pub contour_points: usize,
}

/// The result of [`check_silhouettes`].
#[derive(Debug, Clone, Serialize)]
pub struct JtmlSilhouetteReport {
    /// Data directory checked.
    pub data_dir: PathBuf,
    /// The fluoroscope used (calibration file plus frame size).
    pub fluoroscope: Fluoroscope,
    /// Triangle counts of the femoral and tibial models.
    pub model_triangles: [usize; 2],
    /// Whether each model's file winds its triangles inward and was reversed on loading.
    pub winding_reversed: [bool; 2],
    /// One entry per frame and component, frames in [`FRAMES`] order, femoral first.
    pub checks: Vec<ComponentCheck>,
}

impl JtmlSilhouetteReport {
    /// Smallest IoU over all checks (1.0 when there are none).
    pub fn min_iou(&self) -> f64 {
        self.checks.iter().map(|c| c.iou).fold(1.0, f64::min)
    }
}

/// Renders both implant models at their reference poses in every frame of a `jtml-kneel1`
/// directory and compares each silhouette with its label mask.
pub fn check_silhouettes(data_dir: &Path) -> Result<JtmlSilhouetteReport, JtmlError> {
    // JointTrack calibrations carry no image size: take it from the first frame.
    let frame_path = data_dir.join(format!("{}.tif", FRAMES[0]));
    let (w, h) = image::image_dimensions(&frame_path).map_err(|source| JtmlError::Image {
        path: frame_path.clone(),
        source,
    })?;
    let scope = read_calibration(&data_dir.join("calibration.txt"), (w, h))?;

    let mut checks = Vec::new();
    let mut model_triangles = [0usize; 2];
    let mut winding_reversed = [false; 2];
    for (c, (component, stl, jts)) in COMPONENTS.iter().enumerate() {
        let (mesh, flipped) = load_model(&data_dir.join(stl))?;
        model_triangles[c] = mesh.triangles.len();
        winding_reversed[c] = flipped;
        let pose_path = data_dir.join(jts);
        let poses = read_euler312(&pose_path)?;
        if poses.len() < FRAMES.len() {
            return Err(JtmlError::PoseCount {
                path: pose_path,
                rows: poses.len(),
                frames: FRAMES.len(),
            });
        }
        for (frame, pose) in FRAMES.iter().zip(&poses) {
            let label_path = data_dir
                .join("labels")
                .join(format!("{frame}_{component}.tif"));
            let label = read_label(&label_path, w, h)?;

            let start = Instant::now();
            let sil =
                Silhouette::render(&mesh, pose, &scope).map_err(|source| JtmlError::Render {
                    frame: frame.to_string(),
                    component: component.to_string(),
                    source,
                })?;
            let contour = sil.contour_points(
                &scope,
                crate::synthetic::silhouette::ContourPrecision::Subpixel,
            );
            let elapsed_ms = start.elapsed().as_secs_f64() * 1e3;

            let check = compare(&sil.full_mask(), &label, w as usize, h as usize);
            tracing::info!(
                frame,
                component,
                iou = check.iou,
                centroid_offset_px = check.centroid_offset_norm_px,
                "silhouette check"
            );
            checks.push(ComponentCheck {
                frame: frame.to_string(),
                component: component.to_string(),
                render_and_contour_ms: elapsed_ms,
                contour_points: contour.len(),
                ..check
            });
        }
    }
    // Frame-major order reads better in tables.
    checks.sort_by_key(|c| {
        (
            FRAMES.iter().position(|f| *f == c.frame),
            c.component != "femoral",
        )
    });
    Ok(JtmlSilhouetteReport {
        data_dir: data_dir.to_path_buf(),
        fluoroscope: scope,
        model_triangles,
        winding_reversed,
        checks,
    })
}

/// The data set's models (femoral, tibial; inward-wound files reversed) and reference poses
/// (one per frame of [`FRAMES`]).
pub struct JtmlData {
    /// Femoral and tibial meshes.
    pub meshes: [TriMesh; 2],
    /// Femoral and tibial reference poses, one per frame.
    pub poses: [Vec<crate::pose::Pose>; 2],
}

/// Loads the models and reference poses of a `jtml-kneel1` directory.
pub fn load(data_dir: &Path) -> Result<JtmlData, JtmlError> {
    let one = |(_, stl, jts): (&str, &str, &str)| -> Result<(TriMesh, Vec<crate::pose::Pose>), JtmlError> {
        let mesh = load_model(&data_dir.join(stl))?.0;
        let pose_path = data_dir.join(jts);
        let poses = read_euler312(&pose_path)?;
        if poses.len() < FRAMES.len() {
            return Err(JtmlError::PoseCount {
                path: pose_path,
                rows: poses.len(),
                frames: FRAMES.len(),
            });
        }
        Ok((mesh, poses))
    };
    let (femoral, femoral_poses) = one(COMPONENTS[0])?;
    let (tibial, tibial_poses) = one(COMPONENTS[1])?;
    Ok(JtmlData {
        meshes: [femoral, tibial],
        poses: [femoral_poses, tibial_poses],
    })
}

/// The boundary pixels of a label mask (inside, with a 4-neighbour outside), as pixel centres.
pub fn read_label_boundary(
    path: &Path,
    w: u32,
    h: u32,
) -> Result<Vec<nalgebra::Point2<f64>>, JtmlError> {
    let mask = read_label(path, w, h)?;
    Ok(boundary(&mask, w as usize, h as usize)
        .pixels
        .iter()
        .map(|&(i, j)| nalgebra::Point2::new(i as f64 + 0.5, j as f64 + 0.5))
        .collect())
}

/// Reads an STL model in mm and validates it, reversing the winding first if the file's
/// triangles wind clockwise seen from outside (negative enclosed volume).
///
/// `KR_right_7_fem.stl` is such a file: it is closed and consistently oriented, only inward.
/// The silhouette does not depend on orientation, but distance maps and `validate` do, so the
/// model is fixed here rather than rejected; the report records it.
fn load_model(path: &Path) -> Result<(TriMesh, bool), MeshError> {
    let mesh = crate::model::stl::read_stl(path)?;
    let flipped = mesh.signed_volume() < 0.0;
    let mesh = if flipped { mesh.reversed() } else { mesh };
    mesh.validate(&path.display().to_string())?;
    Ok((mesh, flipped))
}

/// Reads a 0/255 label mask as one byte per pixel, 1 inside.
fn read_label(path: &Path, w: u32, h: u32) -> Result<Vec<u8>, JtmlError> {
    let img = image::open(path)
        .map_err(|source| JtmlError::Image {
            path: path.to_path_buf(),
            source,
        })?
        .to_luma8();
    if img.dimensions() != (w, h) {
        return Err(JtmlError::LabelSize {
            path: path.to_path_buf(),
            width_px: img.width(),
            height_px: img.height(),
            frame_width_px: w,
            frame_height_px: h,
        });
    }
    let mask: Vec<u8> = img.as_raw().iter().map(|&v| u8::from(v > 127)).collect();
    if !mask.contains(&1) {
        return Err(JtmlError::EmptyLabel {
            path: path.to_path_buf(),
        });
    }
    Ok(mask)
}

/// Region and boundary agreement of two same-size 0/1 masks (`rendered` vs `label`).
fn compare(rendered: &[u8], label: &[u8], w: usize, h: usize) -> ComponentCheck {
    let (mut inter, mut union, mut area_r, mut area_l) = (0usize, 0usize, 0usize, 0usize);
    let (mut sum_r, mut sum_l) = ([0.0f64; 2], [0.0f64; 2]);
    for j in 0..h {
        for i in 0..w {
            let (r, l) = (rendered[j * w + i] != 0, label[j * w + i] != 0);
            let centre = [i as f64 + 0.5, j as f64 + 0.5];
            if r {
                area_r += 1;
                sum_r[0] += centre[0];
                sum_r[1] += centre[1];
            }
            if l {
                area_l += 1;
                sum_l[0] += centre[0];
                sum_l[1] += centre[1];
            }
            inter += usize::from(r && l);
            union += usize::from(r || l);
        }
    }
    let centroid = |s: [f64; 2], n: usize| [s[0] / n.max(1) as f64, s[1] / n.max(1) as f64];
    let (cr, cl) = (centroid(sum_r, area_r), centroid(sum_l, area_l));
    let offset = [cr[0] - cl[0], cr[1] - cl[1]];

    let boundary_r = boundary(rendered, w, h);
    let boundary_l = boundary(label, w, h);
    let near = |max_px: i64| {
        let r2 = max_px * max_px;
        let hits = boundary_l
            .iter()
            .filter(|&&(i, j)| {
                (-max_px..=max_px).any(|dj| {
                    (-max_px..=max_px).any(|di| {
                        let (x, y) = (i as i64 + di, j as i64 + dj);
                        di * di + dj * dj <= r2
                            && x >= 0
                            && y >= 0
                            && (x as usize) < w
                            && (y as usize) < h
                            && boundary_r.contains(x as usize, y as usize)
                    })
                })
            })
            .count();
        hits as f64 / boundary_l.len().max(1) as f64
    };
    ComponentCheck {
        frame: String::new(),
        component: String::new(),
        rendered_area_px: area_r,
        label_area_px: area_l,
        iou: inter as f64 / union.max(1) as f64,
        differing_px: union - inter,
        centroid_offset_px: offset,
        centroid_offset_norm_px: offset[0].hypot(offset[1]),
        boundary_within_1px_fraction: near(1),
        boundary_within_2px_fraction: near(2),
        label_boundary_px: boundary_l.len(),
        render_and_contour_ms: 0.0,
        contour_points: 0,
    }
}

/// Inside pixels with a 4-neighbour outside (or on the image border), as a list and a bitmap.
struct Boundary {
    pixels: Vec<(usize, usize)>,
    bitmap: Vec<bool>,
    w: usize,
}

impl Boundary {
    fn iter(&self) -> std::slice::Iter<'_, (usize, usize)> {
        self.pixels.iter()
    }
    fn len(&self) -> usize {
        self.pixels.len()
    }
    fn contains(&self, i: usize, j: usize) -> bool {
        self.bitmap[j * self.w + i]
    }
}

fn boundary(mask: &[u8], w: usize, h: usize) -> Boundary {
    let inside = |i: usize, j: usize| mask[j * w + i] != 0;
    let mut pixels = Vec::new();
    let mut bitmap = vec![false; w * h];
    for j in 0..h {
        for i in 0..w {
            if !inside(i, j) {
                continue;
            }
            let edge = i == 0
                || j == 0
                || i + 1 == w
                || j + 1 == h
                || !inside(i - 1, j)
                || !inside(i + 1, j)
                || !inside(i, j - 1)
                || !inside(i, j + 1);
            if edge {
                pixels.push((i, j));
                bitmap[j * w + i] = true;
            }
        }
    }
    Boundary { pixels, bitmap, w }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn compare_counts_shifts_and_boundaries() {
        // A 10×10 square and the same square shifted right by one pixel.
        let (w, h) = (32, 32);
        let square = |x0: usize| {
            let mut m = vec![0u8; w * h];
            for j in 10..20 {
                for i in x0..x0 + 10 {
                    m[j * w + i] = 1;
                }
            }
            m
        };
        let same = compare(&square(10), &square(10), w, h);
        assert_eq!(same.iou, 1.0);
        assert_eq!(same.boundary_within_1px_fraction, 1.0);
        assert_eq!(same.label_boundary_px, 36);
        let shifted = compare(&square(11), &square(10), w, h);
        assert!((shifted.iou - 90.0 / 110.0).abs() < 1e-12);
        assert!(
            (shifted.centroid_offset_px[0] - 1.0).abs() < 1e-12
                && shifted.centroid_offset_px[1] == 0.0
        );
        assert_eq!(shifted.boundary_within_1px_fraction, 1.0);
        let far = compare(&square(14), &square(10), w, h);
        assert!(far.boundary_within_1px_fraction < 0.7);
        assert!(far.boundary_within_2px_fraction < far.boundary_within_1px_fraction + 0.3);
    }

    #[test]
    fn missing_directory_names_the_file() {
        let e = check_silhouettes(Path::new("/nonexistent/jtml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("/nonexistent/jtml/AT_K1_V1_0160.tif"), "{e}");
    }

    /// Runs the check on the real data when present:
    /// `cargo test --lib -- --ignored jtml --nocapture`.
    #[test]
    #[ignore]
    fn jtml_real_data_silhouettes() {
        let dir = Path::new("/work/shared/data/jtml-kneel1");
        if !dir.exists() {
            eprintln!("{} not found, skipping", dir.display());
            return;
        }
        let report = check_silhouettes(dir).unwrap();
        println!("{}", serde_json::to_string_pretty(&report).unwrap());
        for c in &report.checks {
            println!(
                "{} {:8}: IoU {:.5}, differing {:4} px, centroid offset ({:+.4}, {:+.4}) px, boundary within 1 px {:.4} / 2 px {:.4}, render+contour {:.1} ms",
                c.frame,
                c.component,
                c.iou,
                c.differing_px,
                c.centroid_offset_px[0],
                c.centroid_offset_px[1],
                c.boundary_within_1px_fraction,
                c.boundary_within_2px_fraction,
                c.render_and_contour_ms
            );
        }
        assert!(report.min_iou() > 0.999, "min IoU {}", report.min_iou());
        assert!(
            report
                .checks
                .iter()
                .all(|c| c.centroid_offset_norm_px < 0.05)
        );

        // How discriminating is the check? Frame 0160 under deliberately wrong conventions.
        let scope = report.fluoroscope;
        let half_px_mm = 0.5 * scope.pixel_pitch_mm;
        for (c, (component, stl, jts)) in COMPONENTS.iter().enumerate() {
            let (mesh, _) = load_model(&dir.join(stl)).unwrap();
            let pose = read_euler312(&dir.join(jts)).unwrap()[0];
            let label = read_label(
                &dir.join("labels")
                    .join(format!("{}_{component}.tif", FRAMES[0])),
                1024,
                1024,
            )
            .unwrap();
            let iou = |scope: &Fluoroscope, pose: &crate::pose::Pose, flip_rows: bool| {
                let sil = Silhouette::render(&mesh, pose, scope).unwrap();
                let mut m = sil.full_mask();
                if flip_rows {
                    m = (0..1024)
                        .rev()
                        .flat_map(|j| m[j * 1024..(j + 1) * 1024].to_vec())
                        .collect();
                }
                compare(&m, &label, 1024, 1024).iou
            };
            let shifted_u = Fluoroscope {
                principal_offset_x_mm: half_px_mm,
                ..scope
            };
            let shifted_v = Fluoroscope {
                principal_offset_y_mm: half_px_mm,
                ..scope
            };
            let mut deeper = pose;
            deeper.translation.vector.z -= 1.0;
            let mut pd = scope;
            pd.principal_distance_mm += 5.0;
            println!(
                "{} {component}: IoU with u + 0.5 px {:.4}, v + 0.5 px {:.4}, rows flipped {:.4}, z − 1 mm {:.4}, PD + 5 mm {:.4} (model {c})",
                FRAMES[0],
                iou(&shifted_u, &pose, false),
                iou(&shifted_v, &pose, false),
                iou(&scope, &pose, true),
                iou(&scope, &deeper, false),
                iou(&pd, &pose, false),
            );
        }
    }
}
