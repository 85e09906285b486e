//! Two-pass chamfer distance transform (steps 1 and √2 pixels), generic over the cell: the
//! contour detector's band mask uses plain distances, the re-centring search 8 normal sectors
//! per cell in fixed point.

/// Runs the forward and backward sweeps over a row-major `w × h` grid in place. `relax(v, n,
/// diagonal)` lowers cell `v` to neighbour `n`'s distance plus one step (√2 when `diagonal`).
/// Cells start at 0 on the features and at the cap elsewhere.
pub fn chamfer<C: Copy>(cells: &mut [C], w: usize, h: usize, relax: impl Fn(&mut C, &C, bool)) {
    debug_assert_eq!(cells.len(), w * h);
    for j in 0..h {
        for i in 0..w {
            let mut v = cells[j * w + i];
            if j > 0 {
                relax(&mut v, &cells[(j - 1) * w + i], false);
                if i > 0 {
                    relax(&mut v, &cells[(j - 1) * w + i - 1], true);
                }
                if i + 1 < w {
                    relax(&mut v, &cells[(j - 1) * w + i + 1], true);
                }
            }
            if i > 0 {
                relax(&mut v, &cells[j * w + i - 1], false);
            }
            cells[j * w + i] = v;
        }
    }
    for j in (0..h).rev() {
        for i in (0..w).rev() {
            let mut v = cells[j * w + i];
            if j + 1 < h {
                relax(&mut v, &cells[(j + 1) * w + i], false);
                if i + 1 < w {
                    relax(&mut v, &cells[(j + 1) * w + i + 1], true);
                }
                if i > 0 {
                    relax(&mut v, &cells[(j + 1) * w + i - 1], true);
                }
            }
            if i + 1 < w {
                relax(&mut v, &cells[j * w + i + 1], false);
            }
            cells[j * w + i] = v;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn distances_from_one_feature_are_chamfer_distances() {
        let (w, h) = (9, 7);
        let mut d = vec![100.0f32; w * h];
        d[3 * w + 4] = 0.0;
        chamfer(&mut d, w, h, |v, n, diagonal| {
            *v = v.min(
                n + if diagonal {
                    std::f32::consts::SQRT_2
                } else {
                    1.0
                },
            );
        });
        assert_eq!(d[3 * w + 8], 4.0);
        assert!((d[w + 2] - 2.0 * std::f32::consts::SQRT_2).abs() < 1e-6);
        assert!((d[6 * w] - (3.0 * std::f32::consts::SQRT_2 + 1.0)).abs() < 1e-5);
    }
}
