//! Triangulation of the parametric models' flat faces: simple polygons by ear clipping, and
//! polygons with one hole by bridging the hole into the outer boundary first.
//!
//! Ear clipping adds no (Steiner) vertices, so a cap's triangles use exactly the boundary
//! vertices of the lofted surfaces around it — which is what keeps the meshes closed. It is
//! cubic in the worst case here (every step looks for the best-shaped ear), but the polygons have
//! at most a few hundred vertices.

/// A point in the plane of a face.
pub(super) type P2 = [f64; 2];

/// Twice the signed area of triangle `o, a, b` (positive when counter-clockwise).
fn orient(o: P2, a: P2, b: P2) -> f64 {
    (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])
}

/// Signed area of a closed polygon (positive when counter-clockwise).
pub(super) fn signed_area(poly: &[P2]) -> f64 {
    let n = poly.len();
    (0..n)
        .map(|i| {
            let (a, b) = (poly[i], poly[(i + 1) % n]);
            a[0] * b[1] - a[1] * b[0]
        })
        .sum::<f64>()
        / 2.0
}

/// Triangulates a simple polygon (either winding). Triangles index `poly` and have the polygon's
/// winding. `None` when ear clipping gets stuck, which means the polygon is not simple.
pub(super) fn triangulate_polygon(poly: &[P2]) -> Option<Vec<[usize; 3]>> {
    let ccw = signed_area(poly) > 0.0;
    let mut order: Vec<usize> = (0..poly.len()).collect();
    if !ccw {
        order.reverse();
    }
    let tris = clip_ears(poly, order)?;
    Some(if ccw { tris } else { flipped(tris) })
}

/// Triangulates the region inside `outer` and outside `hole` (the hole strictly inside, either
/// winding for both). Indices `0..outer.len()` refer to `outer`, the following ones to `hole`.
/// Triangles are counter-clockwise.
pub(super) fn triangulate_with_hole(outer: &[P2], hole: &[P2]) -> Option<Vec<[usize; 3]>> {
    let n_outer = outer.len();
    let pts: Vec<P2> = outer.iter().chain(hole).copied().collect();
    let mut o: Vec<usize> = (0..n_outer).collect();
    if signed_area(outer) < 0.0 {
        o.reverse();
    }
    // The hole is walked clockwise so that the bridged boundary keeps the region on its left.
    let mut h: Vec<usize> = (n_outer..pts.len()).collect();
    if signed_area(hole) > 0.0 {
        h.reverse();
    }
    // The shortest bridge that crosses no edge lies inside the region (leaving either boundary
    // the wrong way would force it to cross that boundary again).
    let mut pairs: Vec<(f64, usize, usize)> = Vec::with_capacity(o.len() * h.len());
    for (ii, &oi) in o.iter().enumerate() {
        for (jj, &hj) in h.iter().enumerate() {
            let d = [pts[oi][0] - pts[hj][0], pts[oi][1] - pts[hj][1]];
            pairs.push((d[0] * d[0] + d[1] * d[1], ii, jj));
        }
    }
    pairs.sort_by(|a, b| a.0.total_cmp(&b.0));
    let (_, ii, jj) = pairs
        .into_iter()
        .find(|&(_, ii, jj)| bridge_is_clear(&pts, &o, &h, o[ii], h[jj]))?;
    let mut merged = Vec::with_capacity(o.len() + h.len() + 2);
    merged.extend_from_slice(&o[..=ii]);
    merged.extend_from_slice(&h[jj..]);
    merged.extend_from_slice(&h[..=jj]);
    merged.extend_from_slice(&o[ii..]);
    clip_ears(&pts, merged)
}

fn flipped(tris: Vec<[usize; 3]>) -> Vec<[usize; 3]> {
    tris.into_iter().map(|[a, b, c]| [a, c, b]).collect()
}

/// Closed segment intersection (touching and collinear overlap count).
fn segments_touch(p1: P2, p2: P2, q1: P2, q2: P2, eps: f64) -> bool {
    let d1 = orient(q1, q2, p1);
    let d2 = orient(q1, q2, p2);
    let d3 = orient(p1, p2, q1);
    let d4 = orient(p1, p2, q2);
    if ((d1 > eps && d2 < -eps) || (d1 < -eps && d2 > eps))
        && ((d3 > eps && d4 < -eps) || (d3 < -eps && d4 > eps))
    {
        return true;
    }
    let on = |a: P2, b: P2, p: P2, d: f64| {
        d.abs() <= eps
            && p[0] >= a[0].min(b[0]) - 1e-12
            && p[0] <= a[0].max(b[0]) + 1e-12
            && p[1] >= a[1].min(b[1]) - 1e-12
            && p[1] <= a[1].max(b[1]) + 1e-12
    };
    on(q1, q2, p1, d1) || on(q1, q2, p2, d2) || on(p1, p2, q1, d3) || on(p1, p2, q2, d4)
}

fn bridge_is_clear(pts: &[P2], o: &[usize], h: &[usize], a: usize, b: usize) -> bool {
    let eps = area_eps(pts);
    for ring in [o, h] {
        let n = ring.len();
        for k in 0..n {
            let (p, q) = (ring[k], ring[(k + 1) % n]);
            if p == a || q == a || p == b || q == b {
                continue;
            }
            if segments_touch(pts[a], pts[b], pts[p], pts[q], eps) {
                return false;
            }
        }
    }
    true
}

/// Area tolerance relative to the polygon's size, so the tests behave the same in mm or m.
fn area_eps(pts: &[P2]) -> f64 {
    let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    for p in pts {
        for k in 0..2 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    let d = (hi[0] - lo[0]).max(hi[1] - lo[1]).max(1e-300);
    1e-12 * d * d
}

/// Shape quality of a triangle: 1 for equilateral, → 0 for slivers.
fn quality(a: P2, b: P2, c: P2) -> f64 {
    let l2 = |p: P2, q: P2| (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2);
    let s = l2(a, b) + l2(b, c) + l2(c, a);
    if s <= 0.0 {
        0.0
    } else {
        2.0 * 3f64.sqrt() * orient(a, b, c) / s
    }
}

/// Ear clipping of a counter-clockwise, weakly simple boundary given as indices into `pts`
/// (an index may appear twice, as the two ends of a hole bridge).
fn clip_ears(pts: &[P2], mut v: Vec<usize>) -> Option<Vec<[usize; 3]>> {
    let eps = area_eps(pts);
    let mut tris = Vec::with_capacity(v.len().saturating_sub(2));
    // Strict mode refuses ears that touch another vertex; the relaxed fallback only refuses
    // vertices strictly inside, for polygons whose collinear runs leave no strict ear.
    let mut strict = true;
    while v.len() > 3 {
        let n = v.len();
        let mut best: Option<(f64, usize)> = None;
        for i in 0..n {
            let (a, b, c) = (v[(i + n - 1) % n], v[i], v[(i + 1) % n]);
            if orient(pts[a], pts[b], pts[c]) <= eps || !is_ear(pts, &v, i, strict, eps) {
                continue;
            }
            let q = quality(pts[a], pts[b], pts[c]);
            if best.is_none_or(|(bq, _)| q > bq) {
                best = Some((q, i));
            }
        }
        match best {
            Some((_, i)) => {
                tris.push([v[(i + n - 1) % n], v[i], v[(i + 1) % n]]);
                v.remove(i);
                strict = true;
            }
            None if strict => strict = false,
            None => return None,
        }
    }
    if v.len() == 3 {
        if orient(pts[v[0]], pts[v[1]], pts[v[2]]) <= eps {
            return None;
        }
        tris.push([v[0], v[1], v[2]]);
    }
    Some(tris)
}

fn is_ear(pts: &[P2], v: &[usize], i: usize, strict: bool, eps: f64) -> bool {
    let n = v.len();
    let (ia, ib, ic) = (v[(i + n - 1) % n], v[i], v[(i + 1) % n]);
    let (a, b, c) = (pts[ia], pts[ib], pts[ic]);
    for &k in v {
        if k == ia || k == ib || k == ic {
            continue;
        }
        let p = pts[k];
        if p == a || p == b || p == c {
            continue;
        }
        let (d1, d2, d3) = (orient(a, b, p), orient(b, c, p), orient(c, a, p));
        let inside = if strict {
            d1 >= -eps && d2 >= -eps && d3 >= -eps
        } else {
            d1 > eps && d2 > eps && d3 > eps
        };
        if inside {
            return false;
        }
    }
    // With bridge duplicates a vertex test alone can miss an edge running through the ear.
    for k in 0..n {
        let (p, q) = (v[k], v[(k + 1) % n]);
        if p == ia || q == ia || p == ic || q == ic || pts[p] == a || pts[q] == a {
            continue;
        }
        if pts[p] == c || pts[q] == c {
            continue;
        }
        let (d1, d2) = (orient(pts[p], pts[q], a), orient(pts[p], pts[q], c));
        let (d3, d4) = (orient(a, c, pts[p]), orient(a, c, pts[q]));
        if d1 * d2 < -eps * eps && d3 * d4 < -eps * eps {
            return false;
        }
    }
    true
}

#[cfg(test)]
mod tests {
    use super::*;

    fn area_of(pts: &[P2], tris: &[[usize; 3]]) -> f64 {
        tris.iter()
            .map(|t| orient(pts[t[0]], pts[t[1]], pts[t[2]]) / 2.0)
            .sum()
    }

    #[test]
    fn c_shape_is_covered_exactly_with_its_winding() {
        // A "C" with collinear runs, both windings.
        let mut c: Vec<P2> = vec![
            [0.0, 0.0],
            [5.0, 0.0],
            [10.0, 0.0],
            [10.0, 2.0],
            [2.0, 2.0],
            [2.0, 8.0],
            [10.0, 8.0],
            [10.0, 10.0],
            [0.0, 10.0],
            [0.0, 5.0],
        ];
        let want = signed_area(&c);
        let t = triangulate_polygon(&c).expect("simple polygon");
        assert_eq!(t.len(), c.len() - 2);
        assert!((area_of(&c, &t) - want).abs() < 1e-9);
        assert!(t.iter().all(|t| orient(c[t[0]], c[t[1]], c[t[2]]) > 0.0));
        c.reverse();
        let t = triangulate_polygon(&c).expect("simple polygon");
        assert!((area_of(&c, &t) + want).abs() < 1e-9);
        assert!(t.iter().all(|t| orient(c[t[0]], c[t[1]], c[t[2]]) < 0.0));
    }

    #[test]
    fn square_with_round_hole_covers_the_annulus() {
        let outer: Vec<P2> = vec![
            [-5.0, -5.0],
            [0.0, -5.0],
            [5.0, -5.0],
            [5.0, 5.0],
            [-5.0, 5.0],
        ];
        let hole: Vec<P2> = (0..16)
            .map(|k| {
                let a = std::f64::consts::TAU * k as f64 / 16.0;
                [3.0 * a.cos() + 0.5, 3.0 * a.sin()]
            })
            .collect();
        let t = triangulate_with_hole(&outer, &hole).expect("valid annulus");
        let pts: Vec<P2> = outer.iter().chain(&hole).copied().collect();
        assert_eq!(t.len(), outer.len() + hole.len());
        let want = signed_area(&outer) - signed_area(&hole).abs();
        assert!((area_of(&pts, &t) - want).abs() < 1e-9);
        assert!(
            t.iter()
                .all(|t| orient(pts[t[0]], pts[t[1]], pts[t[2]]) > 0.0)
        );
    }

    #[test]
    fn self_intersecting_polygon_is_refused() {
        let bow: Vec<P2> = vec![[0.0, 0.0], [2.0, 2.0], [2.0, 0.0], [0.0, 2.0]];
        assert!(triangulate_polygon(&bow).is_none());
    }
}
