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
