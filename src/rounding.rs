//! `floor` and `ceil` for the per-row and per-point arithmetic of the rasterisers and tracers.
//! A baseline x86-64 build has no rounding instruction (SSE4.1 `roundsd`), so `f64::floor`
//! is a call into libm; in the predicted silhouette's rasteriser those calls were a fifth of
//! its time. These give the same values for every finite input below 2⁶³ in magnitude, which
//! pixel coordinates are (a test checks them against `f64::floor` / `f64::ceil`).

/// `x.floor()` for finite `|x| < 2⁶³` (NaN gives 0).
#[inline]
pub fn floor(x: f64) -> f64 {
    let t = x as i64 as f64;
    if t > x { t - 1.0 } else { t }
}

/// `x.ceil()` for finite `|x| < 2⁶³` (NaN gives 0).
#[inline]
pub fn ceil(x: f64) -> f64 {
    let t = x as i64 as f64;
    if t < x { t + 1.0 } else { t }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn they_agree_with_the_standard_library() {
        let mut rng = crate::rng::Rng::seed_from_u64(3);
        let special = [
            0.0,
            -0.0,
            0.5,
            -0.5,
            1.0,
            -1.0,
            2.0_f64.powi(52) + 0.5,
            -(2.0_f64.powi(52) + 1.0),
            2.0_f64.powi(62),
            f64::EPSILON,
            -f64::MIN_POSITIVE,
            1_023.999_999_999_9,
        ];
        let random = (0..100_000).map(|k| {
            let scale = 10f64.powi(k % 12 - 3);
            (rng.uniform() - 0.5) * scale
        });
        for x in special.into_iter().chain(random) {
            // `==` so that −0 and 0 count as one value: each is cast to an index or compared.
            assert!(
                floor(x) == x.floor(),
                "floor({x:e}) = {} not {}",
                floor(x),
                x.floor()
            );
            assert!(
                ceil(x) == x.ceil(),
                "ceil({x:e}) = {} not {}",
                ceil(x),
                x.ceil()
            );
        }
    }
}
