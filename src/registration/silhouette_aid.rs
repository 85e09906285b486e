//! A non-saturating residual for contour rays that cross the model, for the coarse stage of a
//! registration from a poor start.
//!
//! Eq. (2) scores a ray that crosses the model by the depth of its deepest point, which for a
//! thin shell (a femoral component is 6–10 mm thick, a tibial tray 4.5 mm) never exceeds half
//! the thickness, however far inside the silhouette the ray lies. Far from the solution this
//! makes over-large silhouettes cheap and leaves false minima a few degrees of out-of-plane
//! rotation away. Here such a ray is scored instead by how far its contour point lies inside the
//! model's projected silhouette: the image distance to the nearest outside pixel, scaled to the
//! model's depth, plus the (near-zero) residual of the grazing ray through that pixel, whose
//! Jacobian it borrows (moving the silhouette boundary outwards deepens the point by as much).
//! Near the solution both scores agree, and the final fit always uses Eq. (2) alone.

use nalgebra::{Point2, Point3};

use crate::imaging::Fluoroscope;
use crate::model::TriMesh;
use crate::pose::Pose;

/// A coarse projected silhouette over its own bounding box (plus a one-pixel border of
/// outside pixels), for the aid only: the exact renderer in
/// [`crate::synthetic::silhouette`] also bins triangles for sub-pixel queries and scans the
/// whole image, which costs several times more than the aid gains per evaluation.
#[derive(Debug, Clone)]
pub struct CoarseSilhouette {
    /// Column of the crop's first pixel in the image.
    pub x0: usize,
    /// Row of the crop's first pixel.
    pub y0: usize,
    /// Crop width.
    pub width: usize,
    /// Crop height.
    pub height: usize,
    /// Row-major mask of the crop, 1 inside.
    pub mask: Vec<u8>,
}

impl CoarseSilhouette {
    /// Rasterises the front-facing triangles of a closed mesh at pixel centres (their union is
    /// the silhouette). `None` if a vertex is within 1 mm of the focal plane or behind it, or
    /// the silhouette does not lie inside the image with a one-pixel margin.
    pub fn render(mesh: &TriMesh, pose: &Pose, scope: &Fluoroscope) -> Option<Self> {
        let (w, h) = (scope.width_px as usize, scope.height_px as usize);
        let mut cam: Vec<Point3<f64>> = Vec::with_capacity(mesh.vertices.len());
        let mut px: Vec<Point2<f64>> = Vec::with_capacity(mesh.vertices.len());
        let (mut u0, mut u1, mut v0, mut v1) = (
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
        );
        for v in &mesh.vertices {
            let c = pose * v;
            // Also rejects NaN.
            if c.z.is_nan() || c.z >= -1.0 {
                return None;
            }
            let p = scope.project_to_pixel(&c)?;
            u0 = u0.min(p.x);
            u1 = u1.max(p.x);
            v0 = v0.min(p.y);
            v1 = v1.max(p.y);
            cam.push(c);
            px.push(p);
        }
        if !(u0 > 1.0 && v0 > 1.0 && u1 < w as f64 - 1.0 && v1 < h as f64 - 1.0) {
            return None;
        }
        let x0 = (u0.floor() as usize).saturating_sub(1);
        let y0 = (v0.floor() as usize).saturating_sub(1);
        let x1 = (u1.ceil() as usize + 2).min(w);
        let y1 = (v1.ceil() as usize + 2).min(h);
        let (cw, ch) = (x1 - x0, y1 - y0);
        let mut mask = vec![0u8; cw * ch];
        for t in &mesh.triangles {
            let [a, b, c] = [t[0] as usize, t[1] as usize, t[2] as usize];
            // Back faces are covered by front faces of a closed mesh.
            let n = (cam[b] - cam[a]).cross(&(cam[c] - cam[a]));
            if n.dot(&cam[a].coords) >= 0.0 {
                continue;
            }
            let (p0, p1, p2) = (px[a], px[b], px[c]);
            let area = (p1 - p0).perp(&(p2 - p0));
            if area.abs() < 1e-12 {
                continue;
            }
            let (q1, q2) = if area > 0.0 { (p1, p2) } else { (p2, p1) };
            let i0 = ((p0.x.min(q1.x).min(q2.x) - 0.5).ceil().max(0.0)) as usize;
            let i1 = ((p0.x.max(q1.x).max(q2.x) - 0.5).floor()) as isize;
            let j0 = ((p0.y.min(q1.y).min(q2.y) - 0.5).ceil().max(0.0)) as usize;
            let j1 = ((p0.y.max(q1.y).max(q2.y) - 0.5).floor()) as isize;
            if i1 < i0 as isize || j1 < j0 as isize {
                continue;
            }
            let e = |a: Point2<f64>, b: Point2<f64>, u: f64, v: f64| {
                (b.x - a.x) * (v - a.y) - (b.y - a.y) * (u - a.x)
            };
            for j in j0..=(j1 as usize).min(y1 - 1) {
                let vc = j as f64 + 0.5;
                for i in i0..=(i1 as usize).min(x1 - 1) {
                    let uc = i as f64 + 0.5;
                    if e(p0, q1, uc, vc) >= 0.0
                        && e(q1, q2, uc, vc) >= 0.0
                        && e(q2, p0, uc, vc) >= 0.0
                    {
                        mask[(j - y0) * cw + (i - x0)] = 1;
                    }
                }
            }
        }
        Some(Self {
            x0,
            y0,
            width: cw,
            height: ch,
            mask,
        })
    }

    /// Whether image pixel `(col, row)` is inside.
    pub fn is_inside(&self, col: usize, row: usize) -> bool {
        col >= self.x0
            && row >= self.y0
            && col < self.x0 + self.width
            && row < self.y0 + self.height
            && self.mask[(row - self.y0) * self.width + (col - self.x0)] != 0
    }

    /// The nearest-outside-pixel transform of the crop.
    pub fn nearest_outside(&self) -> NearestOutside {
        let mut t = NearestOutside::new(&self.mask, self.width, 0, 0, self.width, self.height);
        t.x0 = self.x0;
        t.y0 = self.y0;
        t
    }
}

/// For every pixel of a crop, the index (in the crop) of the nearest pixel that is outside the
/// silhouette, by the exact Euclidean distance transform of Felzenszwalb & Huttenlocher with
/// feature tracking.
#[derive(Debug, Clone)]
pub struct NearestOutside {
    /// Crop origin (column, row) in the image.
    pub x0: usize,
    /// Crop origin row.
    pub y0: usize,
    /// Crop width.
    pub width: usize,
    /// Crop height.
    pub height: usize,
    nearest: Vec<u32>,
}

const FAR: f64 = 1e20;

/// 1-D lower envelope of parabolas `f[q] + (x − q)²`: squared distance and arg-min per `x`.
fn dt_1d(f: &[f64], d: &mut [f64], arg: &mut [u32], v: &mut [usize], z: &mut [f64]) {
    let n = f.len();
    if n == 0 {
        return;
    }
    let mut k = 0usize;
    v[0] = 0;
    z[0] = f64::NEG_INFINITY;
    z[1] = f64::INFINITY;
    let s_of = |q: usize, p: usize| {
        ((f[q] + (q * q) as f64) - (f[p] + (p * p) as f64)) / (2.0 * (q as f64 - p as f64))
    };
    for q in 1..n {
        let mut s = s_of(q, v[k]);
        // z[0] = −∞ stops the loop at k = 0.
        while s <= z[k] {
            k -= 1;
            s = s_of(q, v[k]);
        }
        k += 1;
        v[k] = q;
        z[k] = s;
        z[k + 1] = f64::INFINITY;
    }
    k = 0;
    for x in 0..n {
        while z[k + 1] < x as f64 {
            k += 1;
        }
        let p = v[k];
        d[x] = (x as f64 - p as f64).powi(2) + f[p];
        arg[x] = p as u32;
    }
}

impl NearestOutside {
    /// Builds the transform over `[x0, x1) × [y0, y1)` of a `width`-wide row-major mask
    /// (non-zero = inside). Pixels of the crop's border ring should be outside.
    pub fn new(mask: &[u8], mask_width: usize, x0: usize, y0: usize, x1: usize, y1: usize) -> Self {
        let w = x1.saturating_sub(x0);
        let h = y1.saturating_sub(y0);
        let m = w.max(h) + 1;
        let mut f = vec![0.0; m];
        let mut d = vec![0.0; m];
        let mut arg = vec![0u32; m];
        let mut v = vec![0usize; m];
        let mut z = vec![0.0; m + 1];
        // Pass 1, columns: squared vertical distance to the nearest outside pixel and its row.
        let mut col_d = vec![FAR; w * h];
        let mut col_row = vec![0u32; w * h];
        for x in 0..w {
            for y in 0..h {
                let inside = mask[(y0 + y) * mask_width + x0 + x] != 0;
                f[y] = if inside { FAR } else { 0.0 };
            }
            dt_1d(&f[..h], &mut d[..h], &mut arg[..h], &mut v, &mut z);
            for y in 0..h {
                col_d[y * w + x] = d[y];
                col_row[y * w + x] = arg[y];
            }
        }
        // Pass 2, rows.
        let mut nearest = vec![0u32; w * h];
        for y in 0..h {
            f[..w].copy_from_slice(&col_d[y * w..(y + 1) * w]);
            dt_1d(&f[..w], &mut d[..w], &mut arg[..w], &mut v, &mut z);
            for x in 0..w {
                let xs = arg[x] as usize;
                let ys = col_row[y * w + xs] as usize;
                nearest[y * w + x] = (ys * w + xs) as u32;
            }
        }
        Self {
            x0,
            y0,
            width: w,
            height: h,
            nearest,
        }
    }

    /// Image (column, row) of the nearest outside pixel to image pixel `(col, row)`, if the
    /// pixel lies in the crop.
    pub fn nearest(&self, col: usize, row: usize) -> Option<(usize, usize)> {
        if col < self.x0
            || row < self.y0
            || col >= self.x0 + self.width
            || row >= self.y0 + self.height
        {
            return None;
        }
        let idx = self.nearest[(row - self.y0) * self.width + (col - self.x0)] as usize;
        Some((self.x0 + idx % self.width, self.y0 + idx / self.width))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_outside_matches_brute_force() {
        let (w, h) = (40usize, 30usize);
        let mut mask = vec![0u8; w * h];
        // An L-shaped blob with a hole.
        for y in 3..26 {
            for x in 4..35 {
                let in_l = x < 15 || y > 18;
                let hole = (7..10).contains(&x) && (8..12).contains(&y);
                if in_l && !hole {
                    mask[y * w + x] = 1;
                }
            }
        }
        let t = NearestOutside::new(&mask, w, 0, 0, w, h);
        for y in 0..h {
            for x in 0..w {
                let (nx, ny) = t.nearest(x, y).unwrap();
                assert_eq!(mask[ny * w + nx], 0, "nearest of ({x},{y}) is inside");
                let got = ((nx as f64 - x as f64).powi(2) + (ny as f64 - y as f64).powi(2)).sqrt();
                let mut best = f64::INFINITY;
                for yy in 0..h {
                    for xx in 0..w {
                        if mask[yy * w + xx] == 0 {
                            best = best.min(
                                ((xx as f64 - x as f64).powi(2) + (yy as f64 - y as f64).powi(2))
                                    .sqrt(),
                            );
                        }
                    }
                }
                assert!((got - best).abs() < 1e-9, "({x},{y}): {got} vs {best}");
            }
        }
    }
}
