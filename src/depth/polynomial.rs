//! Least-squares polynomial fitting (Eq. 4) and Durand–Kerner root finding (the paper's ref. 19).

use nalgebra::{DMatrix, DVector};
use num_complex::Complex64;

/// Least-squares fit of `f(x) = a0 + a1 x + … + an xⁿ` to samples `(x, y)`; coefficients in
/// ascending order. `None` when there are fewer samples than coefficients or the fit is
/// singular. Callers should scale `x` to about [-1, 1] for conditioning.
pub fn fit(xs: &[f64], ys: &[f64], order: usize) -> Option<Vec<f64>> {
    let n = xs.len();
    if n != ys.len() || n < order + 1 || !xs.iter().chain(ys).all(|v| v.is_finite()) {
        return None;
    }
    let v = DMatrix::from_fn(n, order + 1, |i, j| xs[i].powi(j as i32));
    let y = DVector::from_column_slice(ys);
    // Bounded iterations: nalgebra's unbounded SVD never returns on degenerate input.
    let svd = v.try_svd(true, true, 1e-14, 1000)?;
    let sol = svd.solve(&y, 1e-12).ok()?;
    let c: Vec<f64> = sol.iter().copied().collect();
    c.iter().all(|x| x.is_finite()).then_some(c)
}

/// Value of a polynomial (ascending coefficients) at `x`.
pub fn eval(c: &[f64], x: f64) -> f64 {
    c.iter().rev().fold(0.0, |acc, &a| acc * x + a)
}

/// Coefficients of the derivative.
pub fn derivative(c: &[f64]) -> Vec<f64> {
    c.iter()
        .enumerate()
        .skip(1)
        .map(|(k, &a)| k as f64 * a)
        .collect()
}

/// All complex roots of a polynomial (ascending coefficients) by the Durand–Kerner
/// (Weierstrass) simultaneous iteration. Leading zero coefficients are dropped first.
///
/// Starting points `r·(0.4 + 0.9i)^k` on a circle of the Cauchy-bound radius; iterate until
/// the largest update is below `1e-14·r` (quadratic convergence for simple roots).
pub fn durand_kerner(c: &[f64]) -> Vec<Complex64> {
    let scale = c.iter().fold(0.0f64, |m, x| m.max(x.abs()));
    let mut deg = c.len();
    while deg > 0 && c[deg - 1].abs() <= 1e-14 * scale.max(1e-300) {
        deg -= 1;
    }
    if deg <= 1 {
        return Vec::new();
    }
    let n = deg - 1;
    let lead = c[n];
    let monic: Vec<f64> = c[..=n].iter().map(|a| a / lead).collect();
    let radius = 1.0 + monic[..n].iter().fold(0.0f64, |m, a| m.max(a.abs()));
    // Distinct, non-symmetric starting points r·(0.4 + 0.9i)^k (notes §5).
    let seed = Complex64::new(0.4, 0.9);
    let mut z: Vec<Complex64> = (0..n).map(|k| seed.powu(k as u32) * radius).collect();
    let p = |x: Complex64| {
        monic
            .iter()
            .rev()
            .fold(Complex64::new(0.0, 0.0), |acc, &a| acc * x + a)
    };
    for _ in 0..500 {
        let mut max_step = 0.0f64;
        for k in 0..n {
            let mut denom = Complex64::new(1.0, 0.0);
            for j in 0..n {
                if j != k {
                    denom *= z[k] - z[j];
                }
            }
            if denom.norm() < 1e-300 {
                denom = Complex64::new(1e-300, 0.0);
            }
            let step = p(z[k]) / denom;
            z[k] -= step;
            max_step = max_step.max(step.norm());
        }
        if max_step < 1e-14 * radius {
            break;
        }
    }
    z
}

/// Real roots (|Im| below `tol` relative to the root's size) of a polynomial, ascending.
pub fn real_roots(c: &[f64], tol: f64) -> Vec<f64> {
    let mut r: Vec<f64> = durand_kerner(c)
        .into_iter()
        .filter(|z| z.im.abs() <= tol * (1.0 + z.re.abs()))
        .map(|z| z.re)
        .collect();
    r.sort_by(f64::total_cmp);
    r
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn durand_kerner_finds_cubic_roots_and_agrees_with_cardano() {
        // (x - 0.3)(x + 0.7)(x - 2) = x³ - 1.6x² - 1.01x + 0.42
        let c = [0.42, -1.01, -1.6, 1.0];
        let r = real_roots(&c, 1e-8);
        assert_eq!(r.len(), 3);
        for (a, b) in r.iter().zip([-0.7, 0.3, 2.0]) {
            assert!((a - b).abs() < 1e-10, "{a} vs {b}");
        }
        // Complex pair: x³ + x = x(x² + 1) has one real root.
        let r = real_roots(&[0.0, 1.0, 0.0, 1.0], 1e-8);
        assert_eq!(r.len(), 1);
        assert!(r[0].abs() < 1e-12);
        // Cardano on a depressed cubic t³ + pt + q with one real root.
        let (p, q) = (3.0f64, -2.0f64);
        let d = (q * q / 4.0 + p * p * p / 27.0).sqrt();
        let cardano = (-q / 2.0 + d).cbrt() + (-q / 2.0 - d).cbrt();
        let r = real_roots(&[q, p, 0.0, 1.0], 1e-8);
        assert_eq!(r.len(), 1);
        assert!((r[0] - cardano).abs() < 1e-10);
    }

    #[test]
    fn quartic_fit_recovers_coefficients() {
        let truth = [0.2, -0.1, 0.5, 0.03, 0.01];
        let xs: Vec<f64> = (0..10).map(|i| -1.0 + 2.0 * i as f64 / 9.0).collect();
        let ys: Vec<f64> = xs.iter().map(|&x| eval(&truth, x)).collect();
        let c = fit(&xs, &ys, 4).unwrap();
        for (a, b) in c.iter().zip(truth) {
            assert!((a - b).abs() < 1e-10);
        }
        assert_eq!(derivative(&c).len(), 4);
        assert!(fit(&xs[..3], &ys[..3], 4).is_none());
        // Degenerate input returns None instead of an unbounded SVD.
        let nan_x: Vec<f64> = xs.iter().map(|_| f64::NAN).collect();
        assert!(fit(&nan_x, &ys, 4).is_none());
    }
}
