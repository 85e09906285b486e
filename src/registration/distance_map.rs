//! The precomputed 3-D signed distance map of an implant model (Sec. II-D1).
//!
//! The paper reads ray-to-surface distances from a 0.25 mm distance map. We keep that
//! resolution where it matters and a coarse far field elsewhere (the two-level form of
//! Lavallée's octree spline, notes §2):
//!
//! * **fine**: 0.25 mm nodes over the model's box plus the band, exact point–triangle distances
//!   within `band_mm` of the surface, clamped to ±`band_mm` beyond it, stored as `i16` at
//!   1/4096 mm (half the memory of `f32`, 0.00024 mm quantum);
//! * **coarse**: 1 mm nodes over the box plus a wide margin, exact near the surface and carried
//!   outwards by nearest-point propagation (Danielsson-style vector sweeps), `f32`, with the
//!   minimum of every 8³-cell brick for pruned ray searches;
//! * the sign of both comes from scanline parity along x (negative inside).
//!
//! Maps are cached on disk keyed by mesh content and parameters, and memory-mapped on reuse.

use std::fs::File;
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use memmap2::Mmap;
use nalgebra::{Point3, Vector3};
use serde::{Deserialize, Serialize};

use super::geometry::closest_point_on_triangle;
use crate::model::TriMesh;

/// Fine-grid values are stored as `i16` multiples of this quantum (mm).
pub const FINE_QUANTUM_MM: f32 = 1.0 / 4096.0;
/// Cells per brick edge of the coarse pruning pyramid.
pub const BRICK_CELLS: usize = 8;

/// How a distance map is built.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DistanceMapParams {
    /// Fine node spacing (mm). The paper uses 0.25 mm.
    pub fine_spacing_mm: f64,
    /// Half-width of the exact band around the surface held at fine resolution (mm).
    pub band_mm: f64,
    /// Coarse node spacing (mm).
    pub coarse_spacing_mm: f64,
    /// How far the coarse field extends beyond the model's bounding box (mm).
    pub coarse_margin_mm: f64,
}

impl Default for DistanceMapParams {
    fn default() -> Self {
        Self {
            fine_spacing_mm: 0.25,
            band_mm: 1.5,
            coarse_spacing_mm: 1.0,
            coarse_margin_mm: 40.0,
        }
    }
}

/// A distance map that cannot be built or loaded.
#[derive(Debug, thiserror::Error)]
pub enum DistanceMapError {
    /// Parameters out of range.
    #[error("distance map parameters: {0}")]
    Params(String),
    /// The grid would be too large to hold.
    #[error(
        "distance map of {nodes} fine nodes is too large (limit {limit}); use a coarser fine_spacing_mm"
    )]
    TooLarge {
        /// Requested node count.
        nodes: usize,
        /// Maximum allowed.
        limit: usize,
    },
    /// Cache file I/O failed.
    #[error("distance map cache {path}: {source}")]
    Io {
        /// Cache path.
        path: PathBuf,
        /// Underlying error.
        source: std::io::Error,
    },
    /// A cache file exists but is not a valid map for this mesh.
    #[error("distance map cache {path}: {message}")]
    BadCache {
        /// Cache path.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
}

/// A regular grid of nodes: node `(i, j, k)` sits at `origin + spacing·(i, j, k)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GridGeometry {
    /// Position of node (0, 0, 0), model coordinates (mm).
    pub origin_mm: [f64; 3],
    /// Node spacing (mm).
    pub spacing_mm: f64,
    /// Node counts along x, y, z.
    pub dims: [usize; 3],
}

impl GridGeometry {
    fn covering(lo: Point3<f64>, hi: Point3<f64>, spacing_mm: f64) -> Self {
        let dims = [0, 1, 2].map(|a| ((hi[a] - lo[a]) / spacing_mm).ceil().max(1.0) as usize + 1);
        Self {
            origin_mm: [lo.x, lo.y, lo.z],
            spacing_mm,
            dims,
        }
    }

    /// Number of nodes.
    pub fn len(&self) -> usize {
        self.dims[0] * self.dims[1] * self.dims[2]
    }

    /// Whether the grid has no nodes.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    #[inline]
    fn index(&self, i: usize, j: usize, k: usize) -> usize {
        i + self.dims[0] * (j + self.dims[1] * k)
    }

    #[inline]
    fn node(&self, i: usize, j: usize, k: usize) -> Point3<f64> {
        let h = self.spacing_mm;
        Point3::new(
            self.origin_mm[0] + h * i as f64,
            self.origin_mm[1] + h * j as f64,
            self.origin_mm[2] + h * k as f64,
        )
    }

    /// Upper corner of the node box.
    pub fn max_corner(&self) -> Point3<f64> {
        let h = self.spacing_mm;
        Point3::new(
            self.origin_mm[0] + h * (self.dims[0] - 1) as f64,
            self.origin_mm[1] + h * (self.dims[1] - 1) as f64,
            self.origin_mm[2] + h * (self.dims[2] - 1) as f64,
        )
    }

    /// Node index ranges (inclusive, per axis) of the triangle's bounding box grown by `r`,
    /// `None` if that box misses the grid.
    fn nodes_near_triangle(
        &self,
        a: &Point3<f64>,
        b: &Point3<f64>,
        c: &Point3<f64>,
        r: f64,
    ) -> Option<[(usize, usize); 3]> {
        let lo = a.inf(b).inf(c) - Vector3::repeat(r);
        let hi = a.sup(b).sup(c) + Vector3::repeat(r);
        Some([
            self.node_range(0, lo.x, hi.x)?,
            self.node_range(1, lo.y, hi.y)?,
            self.node_range(2, lo.z, hi.z)?,
        ])
    }

    /// Node index range `[lo, hi]` (inclusive, clamped) whose positions along `axis` lie in
    /// `[a, b]`.
    fn node_range(&self, axis: usize, a: f64, b: f64) -> Option<(usize, usize)> {
        let h = self.spacing_mm;
        let o = self.origin_mm[axis];
        let lo = ((a - o) / h).ceil().max(0.0);
        let hi = ((b - o) / h).floor().min((self.dims[axis] - 1) as f64);
        if lo > hi {
            None
        } else {
            Some((lo as usize, hi as usize))
        }
    }
}

/// Read-only array that is either owned or a view into a memory-mapped cache file.
#[derive(Debug)]
enum Store<T: bytemuck::Pod> {
    Owned(Vec<T>),
    Mapped {
        map: Arc<Mmap>,
        offset: usize,
        len: usize,
    },
}

impl<T: bytemuck::Pod> Store<T> {
    #[inline]
    fn as_slice(&self) -> &[T] {
        match self {
            Store::Owned(v) => v,
            Store::Mapped { map, offset, len } => {
                let bytes = &map[*offset..*offset + *len * std::mem::size_of::<T>()];
                // Alignment and length were checked when the file was opened.
                bytemuck::cast_slice(bytes)
            }
        }
    }
}

/// Signed distance map of one implant model.
#[derive(Debug)]
pub struct DistanceMap {
    params: DistanceMapParams,
    mesh_hash: u64,
    centroid_model: Point3<f64>,
    bbox_model: (Point3<f64>, Point3<f64>),
    fine_geometry: GridGeometry,
    fine: Store<i16>,
    coarse_geometry: GridGeometry,
    coarse: Store<f32>,
    brick_dims: [usize; 3],
    brick_min: Store<f32>,
}

/// Borrowed arrays of a [`DistanceMap`] for inner loops.
#[derive(Clone, Copy)]
pub struct MapView<'a> {
    /// Fine grid geometry.
    pub fine_geometry: GridGeometry,
    /// Fine values (`i16` × [`FINE_QUANTUM_MM`]).
    pub fine: &'a [i16],
    /// Raw value of the clamp `±band` in the fine grid.
    pub fine_band_raw: i16,
    /// Coarse grid geometry.
    pub coarse_geometry: GridGeometry,
    /// Coarse values (mm).
    pub coarse: &'a [f32],
    /// Brick counts of the coarse pyramid.
    pub brick_dims: [usize; 3],
    /// Minimum coarse node value of each brick (mm).
    pub brick_min: &'a [f32],
}

/// Where a map came from when it was requested.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum CacheOutcome {
    /// Built now; no cache directory was given.
    Built,
    /// Built now and written to the cache.
    BuiltAndCached,
    /// Memory-mapped from the cache.
    Loaded,
}

const MAGIC: &[u8; 8] = b"FTSDF\0\0\x03";
const HEADER_BYTES: usize = 4096;
/// Offset of the checksum in the header (after magic, key and mesh hash).
const DIGEST_AT: usize = 24;

/// Checksum of a cache file: the header (with its checksum field zeroed) and the payload,
/// so that a damaged parameter or grid geometry is caught as surely as damaged distances.
fn file_digest(header: &[u8], fine: &[u8], coarse: &[u8], bricks: &[u8]) -> u64 {
    let mut h = xxhash_rust::xxh3::Xxh3::new();
    h.update(&header[..DIGEST_AT]);
    h.update(&[0u8; 8]);
    h.update(&header[DIGEST_AT + 8..]);
    h.update(fine);
    h.update(coarse);
    h.update(bricks);
    h.digest()
}

impl DistanceMap {
    /// The parameters the map was built with.
    pub fn params(&self) -> &DistanceMapParams {
        &self.params
    }

    /// Volume centroid of the model (model coordinates) — the paper's G.
    pub fn centroid_model(&self) -> Point3<f64> {
        self.centroid_model
    }

    /// Bounding box of the model.
    pub fn bbox_model(&self) -> (Point3<f64>, Point3<f64>) {
        self.bbox_model
    }

    /// Fingerprint of the mesh this map was built from.
    pub fn mesh_hash(&self) -> u64 {
        self.mesh_hash
    }

    /// Fine grid geometry.
    pub fn fine_geometry(&self) -> &GridGeometry {
        &self.fine_geometry
    }

    /// Coarse grid geometry.
    pub fn coarse_geometry(&self) -> &GridGeometry {
        &self.coarse_geometry
    }

    /// Bytes held by the grids.
    pub fn memory_bytes(&self) -> usize {
        self.fine_geometry.len() * 2
            + self.coarse_geometry.len() * 4
            + self.brick_min.as_slice().len() * 4
    }

    /// Borrowed arrays for inner loops.
    pub fn view(&self) -> MapView<'_> {
        MapView {
            fine_geometry: self.fine_geometry,
            fine: self.fine.as_slice(),
            fine_band_raw: (self.params.band_mm as f32 / FINE_QUANTUM_MM).round() as i16,
            coarse_geometry: self.coarse_geometry,
            coarse: self.coarse.as_slice(),
            brick_dims: self.brick_dims,
            brick_min: self.brick_min.as_slice(),
        }
    }

    /// Signed distance (mm) at a model point: fine field inside the band, coarse elsewhere.
    pub fn value(&self, p: &Point3<f64>) -> f64 {
        self.value_and_gradient(p).0
    }

    /// Signed distance and its gradient (trilinear interpolation, analytic derivative).
    pub fn value_and_gradient(&self, p: &Point3<f64>) -> (f64, Vector3<f64>) {
        self.view().value_and_gradient(p)
    }

    /// Builds the map for a validated, outward-oriented, closed mesh.
    pub fn build(mesh: &TriMesh, params: &DistanceMapParams) -> Result<Self, DistanceMapError> {
        check_params(params)?;
        let (lo, hi) = mesh.bounding_box();
        let pad = params.band_mm + 2.0 * params.fine_spacing_mm;
        let fine_geometry = GridGeometry::covering(
            lo - Vector3::repeat(pad),
            hi + Vector3::repeat(pad),
            params.fine_spacing_mm,
        );
        const MAX_NODES: usize = 400_000_000;
        if fine_geometry.len() > MAX_NODES {
            return Err(DistanceMapError::TooLarge {
                nodes: fine_geometry.len(),
                limit: MAX_NODES,
            });
        }
        let m = params.coarse_margin_mm.max(pad);
        let coarse_geometry = GridGeometry::covering(
            lo - Vector3::repeat(m),
            hi + Vector3::repeat(m),
            params.coarse_spacing_mm,
        );
        let started = std::time::Instant::now();
        let fine = build_fine(mesh, &fine_geometry, params.band_mm);
        let t_fine = started.elapsed();
        let coarse = build_coarse(mesh, &coarse_geometry);
        let (brick_dims, brick_min) = brick_minima(&coarse_geometry, &coarse);
        tracing::debug!(
            fine_nodes = fine_geometry.len(),
            coarse_nodes = coarse_geometry.len(),
            fine_ms = t_fine.as_secs_f64() * 1e3,
            total_ms = started.elapsed().as_secs_f64() * 1e3,
            "built distance map"
        );
        Ok(Self {
            params: *params,
            mesh_hash: mesh.content_hash(),
            centroid_model: mesh.volume_centroid(),
            bbox_model: (lo, hi),
            fine_geometry,
            fine: Store::Owned(fine),
            coarse_geometry,
            coarse: Store::Owned(coarse),
            brick_dims,
            brick_min: Store::Owned(brick_min),
        })
    }

    /// The cache key of a mesh and parameter set.
    pub fn cache_key(mesh: &TriMesh, params: &DistanceMapParams) -> u64 {
        let mut h = xxhash_rust::xxh3::Xxh3::new();
        h.update(MAGIC);
        h.update(&mesh.content_hash().to_le_bytes());
        for v in [
            params.fine_spacing_mm,
            params.band_mm,
            params.coarse_spacing_mm,
            params.coarse_margin_mm,
        ] {
            h.update(&v.to_le_bytes());
        }
        h.digest()
    }

    /// Loads the map from `cache_dir` if a valid one is there, otherwise builds it and writes
    /// it there (when a directory is given). A damaged cache file is rebuilt, not trusted.
    pub fn load_or_build(
        mesh: &TriMesh,
        params: &DistanceMapParams,
        cache_dir: Option<&Path>,
    ) -> Result<(Self, CacheOutcome), DistanceMapError> {
        let Some(dir) = cache_dir else {
            return Ok((Self::build(mesh, params)?, CacheOutcome::Built));
        };
        let key = Self::cache_key(mesh, params);
        let path = dir.join(format!("sdf-{key:016x}.ftsdf"));
        if path.exists() {
            match Self::open(&path, key) {
                Ok(map) => return Ok((map, CacheOutcome::Loaded)),
                Err(e) => tracing::warn!("ignoring distance map cache: {e}; rebuilding"),
            }
        }
        let map = Self::build(mesh, params)?;
        // A cache that cannot be written costs the next start a rebuild, not this run.
        let saved = std::fs::create_dir_all(dir)
            .map_err(|source| DistanceMapError::Io {
                path: dir.to_path_buf(),
                source,
            })
            .and_then(|()| map.save(&path, key));
        match saved {
            Ok(()) => Ok((map, CacheOutcome::BuiltAndCached)),
            Err(e) => {
                tracing::warn!("distance map not cached: {e}");
                Ok((map, CacheOutcome::Built))
            }
        }
    }

    /// Writes the map to `path` (atomically, through a temporary file).
    pub fn save(&self, path: &Path, key: u64) -> Result<(), DistanceMapError> {
        let io = |source| DistanceMapError::Io {
            path: path.to_path_buf(),
            source,
        };
        let fine: &[u8] = bytemuck::cast_slice(self.fine.as_slice());
        let coarse: &[u8] = bytemuck::cast_slice(self.coarse.as_slice());
        let bricks: &[u8] = bytemuck::cast_slice(self.brick_min.as_slice());
        let align = |x: usize| x.div_ceil(64) * 64;
        let fine_off = HEADER_BYTES;
        let coarse_off = align(fine_off + fine.len());
        let brick_off = align(coarse_off + coarse.len());
        let total = brick_off + bricks.len();

        let mut header = Vec::with_capacity(HEADER_BYTES);
        header.extend_from_slice(MAGIC);
        let put_u64 = |h: &mut Vec<u8>, v: u64| h.extend_from_slice(&v.to_le_bytes());
        put_u64(&mut header, key);
        put_u64(&mut header, self.mesh_hash);
        put_u64(&mut header, 0); // digest, filled in below
        for v in [
            self.params.fine_spacing_mm,
            self.params.band_mm,
            self.params.coarse_spacing_mm,
            self.params.coarse_margin_mm,
            self.centroid_model.x,
            self.centroid_model.y,
            self.centroid_model.z,
            self.bbox_model.0.x,
            self.bbox_model.0.y,
            self.bbox_model.0.z,
            self.bbox_model.1.x,
            self.bbox_model.1.y,
            self.bbox_model.1.z,
        ] {
            header.extend_from_slice(&v.to_le_bytes());
        }
        for g in [&self.fine_geometry, &self.coarse_geometry] {
            for v in g.origin_mm {
                header.extend_from_slice(&v.to_le_bytes());
            }
            header.extend_from_slice(&g.spacing_mm.to_le_bytes());
            for d in g.dims {
                put_u64(&mut header, d as u64);
            }
        }
        for d in self.brick_dims {
            put_u64(&mut header, d as u64);
        }
        for o in [fine_off, coarse_off, brick_off, total] {
            put_u64(&mut header, o as u64);
        }
        header.resize(HEADER_BYTES, 0);
        let digest = file_digest(&header, fine, coarse, bricks);
        header[DIGEST_AT..DIGEST_AT + 8].copy_from_slice(&digest.to_le_bytes());

        let tmp = path.with_extension(format!("tmp{}", std::process::id()));
        let write = || -> std::io::Result<()> {
            let mut f = std::io::BufWriter::new(File::create(&tmp)?);
            let mut pos = 0usize;
            for (off, bytes) in [
                (0usize, &header[..]),
                (fine_off, fine),
                (coarse_off, coarse),
                (brick_off, bricks),
            ] {
                f.write_all(&vec![0u8; off - pos])?;
                f.write_all(bytes)?;
                pos = off + bytes.len();
            }
            f.into_inner().map_err(|e| e.into_error())?.sync_all()?;
            std::fs::rename(&tmp, path)
        };
        write().map_err(|e| {
            // Leave no partial file behind.
            let _ = std::fs::remove_file(&tmp);
            io(e)
        })
    }

    /// Memory-maps a cache file and checks that it is complete and belongs to `key`.
    pub fn open(path: &Path, key: u64) -> Result<Self, DistanceMapError> {
        let bad = |message: String| DistanceMapError::BadCache {
            path: path.to_path_buf(),
            message,
        };
        let file = File::open(path).map_err(|source| DistanceMapError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        // SAFETY: cache files are written once through a temporary name and renamed into place
        // and never modified afterwards; the checksum below rejects a file damaged or truncated
        // before it was opened. Truncating it *while* mapped (by another program) would fault.
        let map = unsafe { Mmap::map(&file) }.map_err(|source| DistanceMapError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        if map.len() < HEADER_BYTES || &map[..8] != MAGIC {
            return Err(bad(
                "not a fluorotrack distance map (bad magic or too short)".into(),
            ));
        }
        let mut cur = 8usize;
        let mut u64_at = || {
            let v = u64::from_le_bytes(map[cur..cur + 8].try_into().unwrap_or([0; 8]));
            cur += 8;
            v
        };
        let file_key = u64_at();
        let mesh_hash = u64_at();
        let payload_digest = u64_at();
        let mut f = [0f64; 13];
        for v in &mut f {
            *v = f64::from_bits(u64_at());
        }
        let mut geoms = [GridGeometry {
            origin_mm: [0.0; 3],
            spacing_mm: 0.0,
            dims: [0; 3],
        }; 2];
        for g in &mut geoms {
            for o in &mut g.origin_mm {
                *o = f64::from_bits(u64_at());
            }
            g.spacing_mm = f64::from_bits(u64_at());
            for d in &mut g.dims {
                *d = u64_at() as usize;
            }
        }
        let brick_dims = [u64_at() as usize, u64_at() as usize, u64_at() as usize];
        let offs = [
            u64_at() as usize,
            u64_at() as usize,
            u64_at() as usize,
            u64_at() as usize,
        ];
        if file_key != key {
            return Err(bad(format!(
                "key {file_key:016x} does not match {key:016x}"
            )));
        }
        let [fine_off, coarse_off, brick_off, total] = offs;
        let layout_error = || {
            bad(format!(
                "layout does not match the file ({} bytes): truncated, damaged or from another version",
                map.len()
            ))
        };
        // Every size comes from the file: checked arithmetic, so a damaged header is an error
        // and never an overflow.
        let count = |d: &[usize]| d.iter().try_fold(1usize, |acc, &x| acc.checked_mul(x));
        let (Some(fine_len), Some(coarse_len), Some(brick_len)) = (
            count(&geoms[0].dims),
            count(&geoms[1].dims),
            count(&brick_dims),
        ) else {
            return Err(layout_error());
        };
        let end = |off: usize, len: usize, size: usize| {
            len.checked_mul(size).and_then(|b| off.checked_add(b))
        };
        let (Some(fine_end), Some(coarse_end), Some(brick_end)) = (
            end(fine_off, fine_len, 2),
            end(coarse_off, coarse_len, 4),
            end(brick_off, brick_len, 4),
        ) else {
            return Err(layout_error());
        };
        let consistent = total == map.len()
            && fine_off >= HEADER_BYTES
            && fine_end <= coarse_off
            && coarse_end <= brick_off
            && brick_end == total
            && fine_off % 64 == 0
            && coarse_off % 64 == 0
            && brick_off % 64 == 0
            && geoms
                .iter()
                .all(|g| g.spacing_mm > 0.0 && g.dims.iter().all(|&d| d >= 2));
        if !consistent {
            return Err(layout_error());
        }
        let digest = file_digest(
            &map[..HEADER_BYTES],
            &map[fine_off..fine_end],
            &map[coarse_off..coarse_end],
            &map[brick_off..brick_end],
        );
        if digest != payload_digest {
            return Err(bad("checksum mismatch: the file is damaged".into()));
        }
        let map = Arc::new(map);
        Ok(Self {
            params: DistanceMapParams {
                fine_spacing_mm: f[0],
                band_mm: f[1],
                coarse_spacing_mm: f[2],
                coarse_margin_mm: f[3],
            },
            mesh_hash,
            centroid_model: Point3::new(f[4], f[5], f[6]),
            bbox_model: (
                Point3::new(f[7], f[8], f[9]),
                Point3::new(f[10], f[11], f[12]),
            ),
            fine_geometry: geoms[0],
            fine: Store::Mapped {
                map: map.clone(),
                offset: fine_off,
                len: fine_len,
            },
            coarse_geometry: geoms[1],
            coarse: Store::Mapped {
                map: map.clone(),
                offset: coarse_off,
                len: coarse_len,
            },
            brick_dims,
            brick_min: Store::Mapped {
                map,
                offset: brick_off,
                len: brick_len,
            },
        })
    }
}

fn check_params(p: &DistanceMapParams) -> Result<(), DistanceMapError> {
    let ok = |c: bool, m: &str| {
        if c {
            Ok(())
        } else {
            Err(DistanceMapError::Params(m.into()))
        }
    };
    ok(
        p.fine_spacing_mm.is_finite() && p.fine_spacing_mm >= 0.02 && p.fine_spacing_mm <= 5.0,
        "fine_spacing_mm must lie in [0.02, 5] mm",
    )?;
    ok(
        p.band_mm.is_finite() && p.band_mm >= 2.0 * p.fine_spacing_mm && p.band_mm <= 7.5,
        "band_mm must lie between two fine cells and 7.5 mm",
    )?;
    ok(
        p.coarse_spacing_mm.is_finite()
            && p.coarse_spacing_mm >= p.fine_spacing_mm
            && p.coarse_spacing_mm <= 10.0,
        "coarse_spacing_mm must lie between fine_spacing_mm and 10 mm",
    )?;
    ok(
        p.coarse_margin_mm.is_finite() && p.coarse_margin_mm >= 0.0 && p.coarse_margin_mm <= 500.0,
        "coarse_margin_mm must lie in [0, 500] mm",
    )
}

/// Exact unsigned distances within `band` of the surface, clamped beyond, signed by parity.
fn build_fine(mesh: &TriMesh, g: &GridGeometry, band: f64) -> Vec<i16> {
    let mut d2 = vec![(band * band) as f32; g.len()];
    let h = g.spacing_mm;
    for t in 0..mesh.triangles.len() {
        let [a, b, c] = mesh.corners(t);
        let n = super::geometry::triangle_normal(&a, &b, &c);
        let Some([(i0, i1), (j0, j1), (k0, k1)]) = g.nodes_near_triangle(&a, &b, &c, band) else {
            continue;
        };
        let plane_d0 = n.dot(&(g.node(0, 0, 0) - a));
        for k in k0..=k1 {
            for j in j0..=j1 {
                // Along a row the plane distance is linear in i: only nodes within the slab
                // |n·(p − a)| < band can be within `band` of the triangle.
                let base = plane_d0 + n.y * h * j as f64 + n.z * h * k as f64;
                let (mut ia, mut ib) = (i0, i1);
                if n.x.abs() > 1e-12 {
                    let r0 = (-band - base) / (n.x * h);
                    let r1 = (band - base) / (n.x * h);
                    let (r0, r1) = if r0 < r1 { (r0, r1) } else { (r1, r0) };
                    ia = ia.max(r0.floor().max(0.0) as usize);
                    ib = ib.min(r1.ceil().max(0.0) as usize);
                } else if base.abs() >= band {
                    continue;
                }
                if ia > ib {
                    continue;
                }
                let row = g.index(0, j, k);
                for i in ia..=ib {
                    let p = g.node(i, j, k);
                    let q = closest_point_on_triangle(&p, &a, &b, &c);
                    let dd = (p - q).norm_squared() as f32;
                    let slot = &mut d2[row + i];
                    if dd < *slot {
                        *slot = dd;
                    }
                }
            }
        }
    }
    let inside = parity_inside(mesh, g);
    let band_raw = (band as f32 / FINE_QUANTUM_MM).round();
    d2.iter()
        .zip(&inside)
        .map(|(&dd, &ins)| {
            let v = (dd.sqrt() / FINE_QUANTUM_MM).round().min(band_raw);
            (if ins { -v } else { v }) as i16
        })
        .collect()
}

/// Inside/outside of every node by the parity of crossings along +x scanlines.
///
/// Scanlines are offset off the lattice (by 3.7e-4 and 4.8e-4 cells) because model vertices
/// often lie exactly on lattice planes, and each triangle's scanline range is widened by one so
/// that float rounding at range ends cannot drop a crossing (notes §2, pitfalls).
fn parity_inside(mesh: &TriMesh, g: &GridGeometry) -> Vec<bool> {
    let [nx, ny, nz] = g.dims;
    let h = g.spacing_mm;
    let oy = g.origin_mm[1] + 3.7e-4 * h;
    let oz = g.origin_mm[2] + 4.8e-4 * h;
    let mut crossings: Vec<(u32, f64)> = Vec::new();
    for t in 0..mesh.triangles.len() {
        let [a, b, c] = mesh.corners(t);
        let ymin = a.y.min(b.y).min(c.y);
        let ymax = a.y.max(b.y).max(c.y);
        let zmin = a.z.min(b.z).min(c.z);
        let zmax = a.z.max(b.z).max(c.z);
        let j0 = (((ymin - oy) / h).floor() as i64 - 1).max(0);
        let j1 = (((ymax - oy) / h).ceil() as i64 + 1).min(ny as i64 - 1);
        let k0 = (((zmin - oz) / h).floor() as i64 - 1).max(0);
        let k1 = (((zmax - oz) / h).ceil() as i64 + 1).min(nz as i64 - 1);
        // Edge functions in the yz plane.
        let area = (b.y - a.y) * (c.z - a.z) - (b.z - a.z) * (c.y - a.y);
        if area == 0.0 {
            continue;
        }
        for k in k0..=k1 {
            let z = oz + h * k as f64;
            for j in j0..=j1 {
                let y = oy + h * j as f64;
                let w0 = (b.y - y) * (c.z - z) - (b.z - z) * (c.y - y);
                let w1 = (c.y - y) * (a.z - z) - (c.z - z) * (a.y - y);
                let w2 = (a.y - y) * (b.z - z) - (a.z - z) * (b.y - y);
                let inside = if area > 0.0 {
                    w0 >= 0.0 && w1 >= 0.0 && w2 >= 0.0
                } else {
                    w0 <= 0.0 && w1 <= 0.0 && w2 <= 0.0
                };
                if inside {
                    let x = (w0 * a.x + w1 * b.x + w2 * c.x) / area;
                    crossings.push(((j as usize + ny * k as usize) as u32, x));
                }
            }
        }
    }
    crossings.sort_by(|p, q| p.0.cmp(&q.0).then(p.1.total_cmp(&q.1)));
    let mut inside = vec![false; g.len()];
    let mut odd_lines = 0usize;
    let mut s = 0;
    while s < crossings.len() {
        let line = crossings[s].0;
        let mut e = s;
        while e < crossings.len() && crossings[e].0 == line {
            e += 1;
        }
        let xs = &crossings[s..e];
        if xs.len() % 2 == 1 {
            odd_lines += 1;
        }
        let row = line as usize * nx;
        for pair in xs.chunks_exact(2) {
            if let Some((i0, i1)) = g.node_range(0, pair[0].1, pair[1].1) {
                for v in &mut inside[row + i0..=row + i1] {
                    *v = true;
                }
            }
        }
        s = e;
    }
    if odd_lines > 0 {
        tracing::warn!(
            odd_lines,
            "distance map sign: scanlines with an odd number of crossings (mesh not watertight?)"
        );
    }
    inside
}

/// Coarse signed field: exact near the surface, then nearest-point propagation outwards.
fn build_coarse(mesh: &TriMesh, g: &GridGeometry) -> Vec<f32> {
    let n = g.len();
    let h = g.spacing_mm;
    let mut nearest: Vec<[f32; 3]> = vec![[f32::NAN; 3]; n];
    let mut d2 = vec![f32::INFINITY; n];
    let r = 1.5 * h;
    for t in 0..mesh.triangles.len() {
        let [a, b, c] = mesh.corners(t);
        let Some([(i0, i1), (j0, j1), (k0, k1)]) = g.nodes_near_triangle(&a, &b, &c, r) else {
            continue;
        };
        for k in k0..=k1 {
            for j in j0..=j1 {
                for i in i0..=i1 {
                    let p = g.node(i, j, k);
                    let q = closest_point_on_triangle(&p, &a, &b, &c);
                    let dd = (p - q).norm_squared() as f32;
                    let idx = g.index(i, j, k);
                    if dd < d2[idx] {
                        d2[idx] = dd;
                        nearest[idx] = [q.x as f32, q.y as f32, q.z as f32];
                    }
                }
            }
        }
    }
    // Eight raster orderings, each taking candidates from the three upwind axis neighbours.
    let [nx, ny, nz] = g.dims;
    for octant in 0..8u32 {
        let flip = [octant & 1 != 0, octant & 2 != 0, octant & 4 != 0];
        let step = flip.map(|f| if f { 1isize } else { -1isize });
        for kk in 0..nz {
            let k = if flip[2] { nz - 1 - kk } else { kk };
            for jj in 0..ny {
                let j = if flip[1] { ny - 1 - jj } else { jj };
                for ii in 0..nx {
                    let i = if flip[0] { nx - 1 - ii } else { ii };
                    let idx = g.index(i, j, k);
                    let p = g.node(i, j, k);
                    let mut best = d2[idx];
                    let mut best_q = nearest[idx];
                    let upwind = [
                        (i as isize + step[0], j as isize, k as isize),
                        (i as isize, j as isize + step[1], k as isize),
                        (i as isize, j as isize, k as isize + step[2]),
                    ];
                    for (ui, uj, uk) in upwind {
                        if ui < 0
                            || uj < 0
                            || uk < 0
                            || ui >= nx as isize
                            || uj >= ny as isize
                            || uk >= nz as isize
                        {
                            continue;
                        }
                        let q = nearest[g.index(ui as usize, uj as usize, uk as usize)];
                        if q[0].is_nan() {
                            continue;
                        }
                        let dd = ((p.x - q[0] as f64).powi(2)
                            + (p.y - q[1] as f64).powi(2)
                            + (p.z - q[2] as f64).powi(2)) as f32;
                        if dd < best {
                            best = dd;
                            best_q = q;
                        }
                    }
                    d2[idx] = best;
                    nearest[idx] = best_q;
                }
            }
        }
    }
    let inside = parity_inside(mesh, g);
    d2.iter()
        .zip(&inside)
        .map(|(&dd, &ins)| {
            let v = dd.sqrt();
            if ins { -v } else { v }
        })
        .collect()
}

fn brick_minima(g: &GridGeometry, values: &[f32]) -> ([usize; 3], Vec<f32>) {
    let cells = g.dims.map(|d| d - 1);
    let bd = cells.map(|c| c.div_ceil(BRICK_CELLS).max(1));
    let mut out = vec![f32::INFINITY; bd[0] * bd[1] * bd[2]];
    for k in 0..g.dims[2] {
        let (bk0, bk1) = brick_range(k, bd[2]);
        for j in 0..g.dims[1] {
            let (bj0, bj1) = brick_range(j, bd[1]);
            for i in 0..g.dims[0] {
                let (bi0, bi1) = brick_range(i, bd[0]);
                let v = values[g.index(i, j, k)];
                for zk in bk0..=bk1 {
                    for yj in bj0..=bj1 {
                        for xi in bi0..=bi1 {
                            let b = &mut out[xi + bd[0] * (yj + bd[1] * zk)];
                            if v < *b {
                                *b = v;
                            }
                        }
                    }
                }
            }
        }
    }
    (bd, out)
}

/// Bricks whose corner set contains `node`: a node on a brick boundary belongs to both.
#[inline]
fn brick_range(node: usize, count: usize) -> (usize, usize) {
    let b = node / BRICK_CELLS;
    let hi = b.min(count - 1);
    let lo = if node.is_multiple_of(BRICK_CELLS) && b > 0 {
        b - 1
    } else {
        hi
    };
    (lo.min(hi), hi)
}

/// The eight corner values of a cell and the local coordinates of a point in it.
#[derive(Debug, Clone, Copy)]
pub struct Cell {
    /// Corner values `c[x + 2y + 4z]` (mm).
    pub c: [f32; 8],
    /// Node index of the lower corner.
    pub ijk: [usize; 3],
}

impl Cell {
    /// Trilinear value and gradient (per unit of local coordinate) at local `f ∈ [0,1]³`.
    #[inline]
    pub fn value_and_local_gradient(&self, f: [f64; 3]) -> (f64, [f64; 3]) {
        let c = self.c.map(f64::from);
        let [x, y, z] = f;
        let c00 = c[0] + (c[1] - c[0]) * x;
        let c10 = c[2] + (c[3] - c[2]) * x;
        let c01 = c[4] + (c[5] - c[4]) * x;
        let c11 = c[6] + (c[7] - c[6]) * x;
        let c0 = c00 + (c10 - c00) * y;
        let c1 = c01 + (c11 - c01) * y;
        let v = c0 + (c1 - c0) * z;
        let dx0 = (c[1] - c[0]) + ((c[3] - c[2]) - (c[1] - c[0])) * y;
        let dx1 = (c[5] - c[4]) + ((c[7] - c[6]) - (c[5] - c[4])) * y;
        let gx = dx0 + (dx1 - dx0) * z;
        let gy = (c10 - c00) + ((c11 - c01) - (c10 - c00)) * z;
        let gz = c1 - c0;
        (v, [gx, gy, gz])
    }

    /// Smallest corner value: a lower bound of the trilinear interpolant over the cell.
    #[inline]
    pub fn min_corner(&self) -> f32 {
        self.c.iter().copied().fold(f32::INFINITY, f32::min)
    }
}

impl MapView<'_> {
    /// Fine cell with lower node `(i, j, k)`, `None` if any corner is clamped (outside the band).
    #[inline]
    pub fn fine_cell(&self, ijk: [usize; 3]) -> Option<Cell> {
        let g = &self.fine_geometry;
        let [i, j, k] = ijk;
        if i + 1 >= g.dims[0] || j + 1 >= g.dims[1] || k + 1 >= g.dims[2] {
            return None;
        }
        let sx = 1;
        let sy = g.dims[0];
        let sz = g.dims[0] * g.dims[1];
        let b = g.index(i, j, k);
        let raw = [
            self.fine[b],
            self.fine[b + sx],
            self.fine[b + sy],
            self.fine[b + sx + sy],
            self.fine[b + sz],
            self.fine[b + sx + sz],
            self.fine[b + sy + sz],
            self.fine[b + sx + sy + sz],
        ];
        let band = self.fine_band_raw;
        if raw.iter().any(|&r| r >= band || r <= -band) {
            return None;
        }
        Some(Cell {
            c: raw.map(|r| r as f32 * FINE_QUANTUM_MM),
            ijk,
        })
    }

    /// Coarse cell with lower node `(i, j, k)` (must be in range).
    #[inline]
    pub fn coarse_cell(&self, ijk: [usize; 3]) -> Cell {
        let g = &self.coarse_geometry;
        let [i, j, k] = ijk;
        let sx = 1;
        let sy = g.dims[0];
        let sz = g.dims[0] * g.dims[1];
        let b = g.index(i, j, k);
        let v = self.coarse;
        Cell {
            c: [
                v[b],
                v[b + sx],
                v[b + sy],
                v[b + sx + sy],
                v[b + sz],
                v[b + sx + sz],
                v[b + sy + sz],
                v[b + sx + sy + sz],
            ],
            ijk,
        }
    }

    /// Signed distance and gradient at a point: the fine field where its cell lies wholly in
    /// the band, the coarse field elsewhere, and beyond the coarse box the coarse value at the
    /// nearest box point plus the distance to it (an upper bound that keeps growing outwards).
    pub fn value_and_gradient(&self, p: &Point3<f64>) -> (f64, Vector3<f64>) {
        // The clamping below would map NaN to a box corner and report a plausible distance.
        if !(p.x.is_finite() && p.y.is_finite() && p.z.is_finite()) {
            return (f64::INFINITY, Vector3::zeros());
        }
        if let Some((ijk, f)) = locate(&self.fine_geometry, p)
            && let Some(cell) = self.fine_cell(ijk)
        {
            let (v, g) = cell.value_and_local_gradient(f);
            let s = 1.0 / self.fine_geometry.spacing_mm;
            return (v, Vector3::new(g[0] * s, g[1] * s, g[2] * s));
        }
        let g = &self.coarse_geometry;
        let lo = Point3::from(g.origin_mm);
        let hi = g.max_corner();
        let q = p.sup(&lo).inf(&hi);
        let outside = p - q;
        let (ijk, f) = locate(g, &q).unwrap_or(([0, 0, 0], [0.0; 3]));
        let (v, lg) = self.coarse_cell(ijk).value_and_local_gradient(f);
        let s = 1.0 / g.spacing_mm;
        let grad = Vector3::new(lg[0] * s, lg[1] * s, lg[2] * s);
        let out = outside.norm();
        if out > 0.0 {
            (v + out, outside / out)
        } else {
            (v, grad)
        }
    }
}

/// Cell (lower node index) containing `p` and the local coordinates in it, `None` outside.
#[inline]
pub fn locate(g: &GridGeometry, p: &Point3<f64>) -> Option<([usize; 3], [f64; 3])> {
    let inv = 1.0 / g.spacing_mm;
    let mut ijk = [0usize; 3];
    let mut f = [0.0f64; 3];
    for a in 0..3 {
        let u = (p[a] - g.origin_mm[a]) * inv;
        let cells = (g.dims[a] - 1) as f64;
        if !(u >= 0.0 && u <= cells) {
            return None;
        }
        let c = u.floor().min(cells - 1.0);
        ijk[a] = c as usize;
        f[a] = u - c;
    }
    Some((ijk, f))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::test_meshes::{cuboid, uv_sphere};
    use crate::rng::Rng;

    fn sphere_map() -> (TriMesh, DistanceMap) {
        let mesh = uv_sphere(20.0, 90, 180);
        let map = DistanceMap::build(&mesh, &DistanceMapParams::default()).unwrap();
        (mesh, map)
    }

    /// Exact distance to the polyhedral sphere by brute force (sign from the analytic sphere,
    /// which agrees away from the faceting layer).
    fn brute(mesh: &TriMesh, p: &Point3<f64>) -> f64 {
        let mut best = f64::INFINITY;
        for t in 0..mesh.triangles.len() {
            let [a, b, c] = mesh.corners(t);
            best = best.min((p - closest_point_on_triangle(p, &a, &b, &c)).norm());
        }
        best
    }

    #[test]
    fn fine_band_is_exact_and_signs_are_right() {
        let (mesh, map) = sphere_map();
        let view = map.view();
        let g = view.fine_geometry;
        let mut r = Rng::seed_from_u64(11);
        let mut checked = 0;
        for _ in 0..400 {
            let i = (r.uniform() * (g.dims[0] - 1) as f64) as usize;
            let j = (r.uniform() * (g.dims[1] - 1) as f64) as usize;
            let k = (r.uniform() * (g.dims[2] - 1) as f64) as usize;
            let p = g.node(i, j, k);
            let stored = view.fine[g.index(i, j, k)] as f64 * FINE_QUANTUM_MM as f64;
            let radial = p.coords.norm() - 20.0;
            if radial.abs() > 0.2 {
                assert_eq!(stored < 0.0, radial < 0.0, "sign at {p:?}: {stored}");
            }
            if radial.abs() < 1.4 {
                let exact = brute(&mesh, &p) * radial.signum();
                assert!(
                    (stored - exact).abs() < 2e-3,
                    "{p:?}: stored {stored} exact {exact}"
                );
                checked += 1;
            } else {
                assert!((stored.abs() - 1.5).abs() < 1e-3 || stored.abs() < 1.5);
            }
        }
        // Near-surface samples by construction.
        for _ in 0..300 {
            let dir = Vector3::new(r.normal(), r.normal(), r.normal()).normalize();
            let p = Point3::from(dir * (20.0 + r.uniform_range(-1.2, 1.2)));
            let (v, grad) = map.value_and_gradient(&p);
            let exact = brute(&mesh, &p) * (p.coords.norm() - 20.0).signum();
            assert!((v - exact).abs() < 0.01, "{p:?}: {v} vs {exact}");
            assert!((grad.norm() - 1.0).abs() < 0.05, "|grad| = {}", grad.norm());
            assert!(grad.dot(&dir) > 0.95);
            checked += 1;
        }
        assert!(checked > 300);
    }

    #[test]
    fn every_node_sign_matches_the_solid() {
        // A box has flat faces on lattice-aligned planes, the hard case for parity.
        let mesh = cuboid(Vector3::new(20.0, 12.5, 7.25));
        let map = DistanceMap::build(&mesh, &DistanceMapParams::default()).unwrap();
        let view = map.view();
        let g = view.fine_geometry;
        let mut wrong = 0;
        for k in 0..g.dims[2] {
            for j in 0..g.dims[1] {
                for i in 0..g.dims[0] {
                    let p = g.node(i, j, k);
                    let inside = p.x.abs() < 20.0 && p.y.abs() < 12.5 && p.z.abs() < 7.25;
                    let on = (p.x.abs() - 20.0).abs() < 1e-9
                        || (p.y.abs() - 12.5).abs() < 1e-9
                        || (p.z.abs() - 7.25).abs() < 1e-9;
                    let v = view.fine[g.index(i, j, k)];
                    if !on && (v < 0) != inside {
                        wrong += 1;
                    }
                }
            }
        }
        assert_eq!(wrong, 0);
        // Coarse far field: distance to the box from outside, negative deep inside.
        let far = map.value(&Point3::new(35.0, 0.0, 0.0));
        assert!((far - 15.0).abs() < 0.05, "{far}");
        let corner = map.value(&Point3::new(30.0, 22.5, 17.25));
        assert!((corner - (3.0f64 * 100.0).sqrt()).abs() < 0.1, "{corner}");
        // Deep inside, off the medial surface (where interpolation of the ridge is inexact).
        let deep = map.value(&Point3::new(1.0, -2.0, -3.0));
        assert!((deep + 4.25).abs() < 0.05, "{deep}");
        // Beyond the coarse box the value keeps growing.
        assert!(map.value(&Point3::new(500.0, 0.0, 0.0)) > 400.0);
    }

    #[test]
    fn cache_round_trip_and_corruption_is_detected() {
        let mesh = uv_sphere(18.0, 30, 60);
        let params = DistanceMapParams {
            fine_spacing_mm: 0.5,
            band_mm: 1.5,
            coarse_spacing_mm: 1.0,
            coarse_margin_mm: 10.0,
        };
        let dir = tempfile::tempdir().unwrap();
        let (a, o1) = DistanceMap::load_or_build(&mesh, &params, Some(dir.path())).unwrap();
        assert_eq!(o1, CacheOutcome::BuiltAndCached);
        let (b, o2) = DistanceMap::load_or_build(&mesh, &params, Some(dir.path())).unwrap();
        assert_eq!(o2, CacheOutcome::Loaded);
        assert_eq!(a.view().fine, b.view().fine);
        assert_eq!(a.view().coarse, b.view().coarse);
        assert_eq!(a.centroid_model(), b.centroid_model());
        let p = Point3::new(3.0, 17.0, -4.0);
        assert_eq!(a.value(&p), b.value(&p));
        // Damage the payload: the map must be rebuilt, not trusted.
        let key = DistanceMap::cache_key(&mesh, &params);
        let path = dir.path().join(format!("sdf-{key:016x}.ftsdf"));
        drop(b);
        let mut bytes = std::fs::read(&path).unwrap();
        let n = bytes.len();
        bytes[n - 10] ^= 0xff;
        std::fs::write(&path, &bytes).unwrap();
        assert!(DistanceMap::open(&path, key).is_err());
        let (_, o3) = DistanceMap::load_or_build(&mesh, &params, Some(dir.path())).unwrap();
        assert_eq!(o3, CacheOutcome::BuiltAndCached);
        std::fs::write(&path, &bytes[..5000]).unwrap();
        assert!(DistanceMap::open(&path, key).is_err());
        // A damaged header (a parameter, a grid size) is caught as surely as the payload.
        bytes[n - 10] ^= 0xff; // undo the payload damage
        for (at, flip) in [(40usize, 0x01u8), (175, 0x40)] {
            let mut b = bytes.clone();
            b[at] ^= flip;
            std::fs::write(&path, &b).unwrap();
            assert!(DistanceMap::open(&path, key).is_err(), "byte {at}");
        }
        std::fs::write(&path, &bytes).unwrap();
        assert!(DistanceMap::open(&path, key).is_ok());
    }

    #[test]
    fn bad_params_are_rejected() {
        let mesh = uv_sphere(18.0, 10, 20);
        let p = DistanceMapParams {
            fine_spacing_mm: 0.0,
            ..Default::default()
        };
        assert!(DistanceMap::build(&mesh, &p).is_err());
        let p = DistanceMapParams {
            band_mm: f64::NAN,
            ..Default::default()
        };
        assert!(DistanceMap::build(&mesh, &p).is_err());
    }
}
