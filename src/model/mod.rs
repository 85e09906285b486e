//! Implant models: triangle meshes, their checks, STL files and the built-in parametric implants.
//!
//! Everything downstream (distance maps, silhouettes) assumes a closed, consistently and
//! outward-oriented mesh in millimetres; [`TriMesh::validate`] enforces that with an error that
//! says what is wrong instead of letting a bad model produce a silently wrong distance map.

pub mod parametric;
pub mod stl;

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use nalgebra::{Point3, Vector3};
use serde::{Deserialize, Serialize};

/// Indexed triangle mesh in model coordinates (mm). Triangles are counter-clockwise seen from
/// outside (right-hand normals point out of the solid).
#[derive(Debug, Clone, PartialEq)]
pub struct TriMesh {
    /// Vertex positions.
    pub vertices: Vec<Point3<f64>>,
    /// Vertex indices of each triangle.
    pub triangles: Vec<[u32; 3]>,
}

/// Length unit a model file is written in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum LengthUnit {
    /// Millimetres (the default, and what implant CAD exports normally use).
    #[default]
    Mm,
    /// Metres.
    M,
    /// Inches.
    In,
}

impl LengthUnit {
    /// Millimetres per unit.
    pub fn to_mm(self) -> f64 {
        match self {
            LengthUnit::Mm => 1.0,
            LengthUnit::M => 1000.0,
            LengthUnit::In => 25.4,
        }
    }
}

/// The two metal components of a total knee replacement that are tracked.
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    Hash,
    PartialOrd,
    Ord,
    Serialize,
    Deserialize,
    clap::ValueEnum,
)]
#[serde(rename_all = "lowercase")]
pub enum Component {
    /// The femoral component (CoCr).
    Femoral,
    /// The tibial tray (titanium; the polyethylene insert is radiolucent).
    Tibial,
}

impl Component {
    /// Both components, femoral first.
    pub const BOTH: [Component; 2] = [Component::Femoral, Component::Tibial];

    /// Lower-case name used in files, tables and JSON.
    pub fn name(self) -> &'static str {
        match self {
            Component::Femoral => "femoral",
            Component::Tibial => "tibial",
        }
    }

    /// The other component of the knee.
    pub fn partner(self) -> Component {
        match self {
            Component::Femoral => Component::Tibial,
            Component::Tibial => Component::Femoral,
        }
    }
}

/// Triangle winding of a model file.
///
/// STL requires counter-clockwise facets seen from outside, but some tools (JointTrack's
/// models among them) write them clockwise. Such a file is rejected as inside-out unless the
/// user says so; then the winding is reversed on loading.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Winding {
    /// Facets are outward (the STL convention).
    #[default]
    Outward,
    /// Facets wind inward: reverse them.
    Reverse,
}

/// Largest and smallest bounding-box extent (mm) accepted as a knee implant component.
pub const PLAUSIBLE_EXTENT_MM: (f64, f64) = (15.0, 250.0);

/// A mesh that cannot serve as an implant model.
#[derive(Debug, thiserror::Error)]
pub enum MeshError {
    /// The file could not be read.
    #[error("{path}: {source}")]
    Io {
        /// File path.
        path: PathBuf,
        /// Underlying error.
        source: std::io::Error,
    },
    /// The file is not valid STL.
    #[error("{path}: {message}")]
    Format {
        /// File path.
        path: PathBuf,
        /// What is wrong, with a line number for ASCII files.
        message: String,
    },
    /// The mesh data are unusable.
    #[error("{name}: {message}")]
    Invalid {
        /// File path or model name.
        name: String,
        /// What is wrong.
        message: String,
    },
}

/// Facts established by [`TriMesh::validate`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct MeshReport {
    /// Number of triangles.
    pub triangles: usize,
    /// Number of distinct vertices.
    pub vertices: usize,
    /// Enclosed volume (mm³), positive for outward orientation.
    pub volume_mm3: f64,
    /// Surface area (mm²).
    pub area_mm2: f64,
    /// Bounding-box extent (mm).
    pub extent_mm: [f64; 3],
}

impl TriMesh {
    /// An axis-aligned box of half-extents `half` (mm) centred on the origin, outward
    /// oriented: the simplest closed model, for phantoms and tests.
    pub fn cuboid(half: Vector3<f64>) -> TriMesh {
        let vertices: Vec<Point3<f64>> = (0..8)
            .map(|i| {
                Point3::new(
                    if i & 1 != 0 { half.x } else { -half.x },
                    if i & 2 != 0 { half.y } else { -half.y },
                    if i & 4 != 0 { half.z } else { -half.z },
                )
            })
            .collect();
        let quads = [
            [0, 2, 3, 1], // -z
            [4, 5, 7, 6], // +z
            [0, 1, 5, 4], // -y
            [2, 6, 7, 3], // +y
            [0, 4, 6, 2], // -x
            [1, 3, 7, 5], // +x
        ];
        let triangles = quads
            .iter()
            .flat_map(|q| [[q[0], q[1], q[2]], [q[0], q[2], q[3]]])
            .collect();
        TriMesh {
            vertices,
            triangles,
        }
    }

    /// Builds an indexed mesh from a triangle soup, merging vertices with identical coordinates.
    ///
    /// STL stores every facet's corners separately; bitwise-equal welding (after folding -0.0
    /// into 0.0) recovers the shared topology exactly as the exporter wrote it.
    pub fn from_soup(soup: &[[Point3<f64>; 3]]) -> Self {
        let key = |p: &Point3<f64>| {
            let k = |x: f64| if x == 0.0 { 0u64 } else { x.to_bits() };
            [k(p.x), k(p.y), k(p.z)]
        };
        let mut index: HashMap<[u64; 3], u32> = HashMap::with_capacity(soup.len());
        let mut vertices = Vec::new();
        let mut triangles = Vec::with_capacity(soup.len());
        for tri in soup {
            let mut t = [0u32; 3];
            for (k, p) in tri.iter().enumerate() {
                t[k] = *index.entry(key(p)).or_insert_with(|| {
                    vertices.push(*p);
                    (vertices.len() - 1) as u32
                });
            }
            triangles.push(t);
        }
        Self {
            vertices,
            triangles,
        }
    }

    /// Corner positions of triangle `i`.
    #[inline]
    pub fn corners(&self, i: usize) -> [Point3<f64>; 3] {
        let t = self.triangles[i];
        [
            self.vertices[t[0] as usize],
            self.vertices[t[1] as usize],
            self.vertices[t[2] as usize],
        ]
    }

    /// Axis-aligned bounding box `(min, max)`.
    pub fn bounding_box(&self) -> (Point3<f64>, Point3<f64>) {
        let mut lo = Point3::new(f64::INFINITY, f64::INFINITY, f64::INFINITY);
        let mut hi = Point3::new(f64::NEG_INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY);
        for v in &self.vertices {
            lo = lo.inf(v);
            hi = hi.sup(v);
        }
        (lo, hi)
    }

    /// Signed enclosed volume (mm³) by the divergence theorem; positive when outward oriented.
    pub fn signed_volume(&self) -> f64 {
        (0..self.triangles.len())
            .map(|i| {
                let [a, b, c] = self.corners(i);
                a.coords.dot(&b.coords.cross(&c.coords)) / 6.0
            })
            .sum()
    }

    /// Centroid of the enclosed solid (the paper's centre of gravity G, Sec. II-D2).
    pub fn volume_centroid(&self) -> Point3<f64> {
        let mut vol = 0.0;
        let mut acc = Vector3::zeros();
        // Tetrahedra from a reference point near the mesh avoid cancellation far from the origin.
        let (lo, hi) = self.bounding_box();
        let o = nalgebra::center(&lo, &hi);
        for i in 0..self.triangles.len() {
            let [a, b, c] = self.corners(i);
            let (a, b, c) = (a - o, b - o, c - o);
            let v = a.dot(&b.cross(&c)) / 6.0;
            vol += v;
            acc += v * (a + b + c) / 4.0;
        }
        if vol.abs() < 1e-12 {
            return o;
        }
        o + acc / vol
    }

    /// Surface area (mm²).
    pub fn area(&self) -> f64 {
        (0..self.triangles.len())
            .map(|i| {
                let [a, b, c] = self.corners(i);
                0.5 * (b - a).cross(&(c - a)).norm()
            })
            .sum()
    }

    /// The mesh with every triangle's winding reversed (normals flipped).
    pub fn reversed(&self) -> Self {
        Self {
            vertices: self.vertices.clone(),
            triangles: self.triangles.iter().map(|t| [t[0], t[2], t[1]]).collect(),
        }
    }

    /// The mesh scaled about the origin.
    pub fn scaled(&self, factor: f64) -> Self {
        Self {
            vertices: self.vertices.iter().map(|p| p * factor).collect(),
            triangles: self.triangles.clone(),
        }
    }

    /// A 64-bit content fingerprint of the geometry (for distance-map cache keys).
    pub fn content_hash(&self) -> u64 {
        let mut h = xxhash_rust::xxh3::Xxh3::new();
        for v in &self.vertices {
            for c in [v.x, v.y, v.z] {
                h.update(&c.to_le_bytes());
            }
        }
        for t in &self.triangles {
            for i in t {
                h.update(&i.to_le_bytes());
            }
        }
        h.digest()
    }

    /// Checks that the mesh is a plausible implant model: finite coordinates, closed and
    /// consistently oriented (every directed edge is matched by its reverse), outward facing,
    /// and sized like a knee component in millimetres.
    pub fn validate(&self, name: &str) -> Result<MeshReport, MeshError> {
        let invalid = |message: String| MeshError::Invalid {
            name: name.to_string(),
            message,
        };
        if self.triangles.len() < 4 {
            return Err(invalid(format!(
                "{} triangles: a closed surface needs at least 4",
                self.triangles.len()
            )));
        }
        if let Some((i, v)) = self
            .vertices
            .iter()
            .enumerate()
            .find(|(_, v)| !(v.x.is_finite() && v.y.is_finite() && v.z.is_finite()))
        {
            return Err(invalid(format!(
                "vertex {i} has a non-finite coordinate ({v:?})"
            )));
        }
        for (i, t) in self.triangles.iter().enumerate() {
            if t.iter().any(|&k| k as usize >= self.vertices.len()) {
                return Err(invalid(format!("triangle {i} refers to a missing vertex")));
            }
        }
        // Directed edge a→b counts +1 on the unordered key, b→a counts −1; a closed, consistently
        // oriented surface balances every key to zero. Unmatched edges mean holes; an edge seen
        // twice in the same direction means flipped neighbours.
        let mut balance: HashMap<(u32, u32), (i32, u32)> =
            HashMap::with_capacity(self.triangles.len() * 3 / 2);
        for t in &self.triangles {
            for k in 0..3 {
                let (a, b) = (t[k], t[(k + 1) % 3]);
                if a == b {
                    continue;
                }
                let e = balance.entry((a.min(b), a.max(b))).or_insert((0, 0));
                e.0 += if a < b { 1 } else { -1 };
                e.1 += 1;
            }
        }
        let mut open = 0usize;
        let mut flipped = 0usize;
        for &(bal, count) in balance.values() {
            if bal != 0 {
                if count as i32 == bal.abs() && count == 1 {
                    open += 1;
                } else {
                    flipped += 1;
                }
            }
        }
        if open > 0 || flipped > 0 {
            return Err(invalid(format!(
                "the surface is not closed and consistently oriented: {open} boundary edge(s) (holes), \
                 {flipped} edge(s) shared by triangles of opposite orientation"
            )));
        }
        let volume_mm3 = self.signed_volume();
        if volume_mm3 < 0.0 {
            return Err(invalid(format!(
                "the mesh is inside-out (enclosed volume {volume_mm3:.1} mm³ is negative): its triangles wind clockwise seen from outside; if the file is otherwise right, pass --winding reverse"
            )));
        }
        let (lo, hi) = self.bounding_box();
        let ext = hi - lo;
        let max_ext = ext.max();
        let (min_ok, max_ok) = PLAUSIBLE_EXTENT_MM;
        if !(min_ok..=max_ok).contains(&max_ext) {
            let hint = if max_ext * 1000.0 >= min_ok && max_ext * 1000.0 <= max_ok {
                " — it looks like metres: pass --units m"
            } else if max_ext * 25.4 >= min_ok && max_ext * 25.4 <= max_ok {
                " — it looks like inches: pass --units in"
            } else {
                ""
            };
            return Err(invalid(format!(
                "implausible size for a knee implant in mm: largest extent {max_ext:.4} (expected {min_ok}–{max_ok} mm){hint}"
            )));
        }
        if volume_mm3 < 1e-3 * ext.x * ext.y * ext.z {
            return Err(invalid(format!(
                "enclosed volume {volume_mm3:.3} mm³ is implausibly small for its {:.1}×{:.1}×{:.1} mm box",
                ext.x, ext.y, ext.z
            )));
        }
        Ok(MeshReport {
            triangles: self.triangles.len(),
            vertices: self.vertices.len(),
            volume_mm3,
            area_mm2: self.area(),
            extent_mm: [ext.x, ext.y, ext.z],
        })
    }
}

/// Reads an STL model, converts it to millimetres, applies the stated winding and validates it.
pub fn load_implant(
    path: &Path,
    units: LengthUnit,
    winding: Winding,
) -> Result<(TriMesh, MeshReport), MeshError> {
    let mut mesh = stl::read_stl(path)?;
    if units != LengthUnit::Mm {
        mesh = mesh.scaled(units.to_mm());
    }
    if winding == Winding::Reverse {
        mesh = mesh.reversed();
    }
    let report = mesh.validate(&path.display().to_string())?;
    Ok((mesh, report))
}

#[cfg(test)]
pub(crate) mod test_meshes {
    use super::*;

    /// An axis-aligned box, outward oriented ([`TriMesh::cuboid`]).
    pub fn cuboid(half: Vector3<f64>) -> TriMesh {
        TriMesh::cuboid(half)
    }

    /// A UV sphere, outward oriented.
    pub fn uv_sphere(radius: f64, stacks: usize, slices: usize) -> TriMesh {
        let mut vertices = vec![Point3::new(0.0, 0.0, radius)];
        for i in 1..stacks {
            let th = std::f64::consts::PI * i as f64 / stacks as f64;
            for j in 0..slices {
                let ph = std::f64::consts::TAU * j as f64 / slices as f64;
                vertices.push(Point3::new(
                    radius * th.sin() * ph.cos(),
                    radius * th.sin() * ph.sin(),
                    radius * th.cos(),
                ));
            }
        }
        vertices.push(Point3::new(0.0, 0.0, -radius));
        let south = (vertices.len() - 1) as u32;
        let ring = |i: usize, j: usize| (1 + (i - 1) * slices + (j % slices)) as u32;
        let mut triangles = Vec::new();
        for j in 0..slices {
            triangles.push([0, ring(1, j), ring(1, j + 1)]);
        }
        for i in 1..stacks - 1 {
            for j in 0..slices {
                triangles.push([ring(i, j), ring(i + 1, j), ring(i + 1, j + 1)]);
                triangles.push([ring(i, j), ring(i + 1, j + 1), ring(i, j + 1)]);
            }
        }
        for j in 0..slices {
            triangles.push([south, ring(stacks - 1, j + 1), ring(stacks - 1, j)]);
        }
        TriMesh {
            vertices,
            triangles,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::test_meshes::*;
    use super::*;

    #[test]
    fn box_and_sphere_validate() {
        let b = cuboid(Vector3::new(20.0, 15.0, 10.0));
        let r = b.validate("box").unwrap();
        assert!((r.volume_mm3 - 40.0 * 30.0 * 20.0).abs() < 1e-6);
        let s = uv_sphere(25.0, 24, 48);
        let r = s.validate("sphere").unwrap();
        let exact = 4.0 / 3.0 * std::f64::consts::PI * 25f64.powi(3);
        assert!((r.volume_mm3 - exact).abs() / exact < 0.02);
        assert!(s.volume_centroid().coords.norm() < 1e-9);
    }

    #[test]
    fn open_flipped_inside_out_and_wrong_units_are_rejected() {
        let mut m = cuboid(Vector3::new(20.0, 15.0, 10.0));
        m.triangles.pop();
        let e = m.validate("open.stl").unwrap_err().to_string();
        assert!(e.contains("open.stl") && e.contains("boundary edge"), "{e}");

        let mut m = cuboid(Vector3::new(20.0, 15.0, 10.0));
        m.triangles[0].swap(1, 2);
        let e = m.validate("flip.stl").unwrap_err().to_string();
        assert!(e.contains("opposite orientation"), "{e}");

        let mut m = cuboid(Vector3::new(20.0, 15.0, 10.0));
        for t in &mut m.triangles {
            t.swap(1, 2);
        }
        let e = m.validate("inv.stl").unwrap_err().to_string();
        assert!(
            e.contains("inside-out") && e.contains("--winding reverse"),
            "{e}"
        );
        assert!(m.reversed().validate("inv.stl").is_ok());

        let m = cuboid(Vector3::new(0.02, 0.015, 0.01));
        let e = m.validate("metres.stl").unwrap_err().to_string();
        assert!(e.contains("--units m"), "{e}");
        let m = cuboid(Vector3::new(1.0, 0.8, 0.5));
        let e = m.validate("inches.stl").unwrap_err().to_string();
        assert!(e.contains("--units in"), "{e}");

        let mut m = cuboid(Vector3::new(20.0, 15.0, 10.0));
        m.vertices[3].y = f64::NAN;
        let e = m.validate("nan.stl").unwrap_err().to_string();
        assert!(e.contains("non-finite"), "{e}");
    }

    #[test]
    fn welding_recovers_topology() {
        let b = cuboid(Vector3::new(20.0, 15.0, 10.0));
        let soup: Vec<[Point3<f64>; 3]> = (0..b.triangles.len()).map(|i| b.corners(i)).collect();
        let w = TriMesh::from_soup(&soup);
        assert_eq!(w.vertices.len(), 8);
        assert!(w.validate("welded").is_ok());
    }
}
