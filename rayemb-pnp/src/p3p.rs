//! P3P by Grunert's elimination (Haralick et al., IJCV 1994): up to four poses from three
//! bearings and their 3D points. EPnP's four-point case starts its Gauss-Newton from these: with
//! four points its linearised distance equations are underdetermined.

use nalgebra::Vector3;

/// Up to four solutions of P3P as the three points' distances from the camera centre along their
/// bearings; returns how many were written.
///
/// `world` are the points (object frame), `bearings` unit vectors towards them (camera frame).
/// With `a, b, c` the distances `|P2 P3|, |P1 P3|, |P1 P2|` and `s2 = u s1`, `s3 = v s1`, the law of
/// cosines gives two conics in `(u, v)`; their difference is linear in `u`, and substituting
/// `u(v)` leaves a quartic in `v`.
pub(crate) fn p3p_distances(world: &[Vector3<f64>; 3], bearings: &[Vector3<f64>; 3], out: &mut [[f64; 3]; 4]) -> usize {
    let a2 = (world[1] - world[2]).norm_squared();
    let b2 = (world[0] - world[2]).norm_squared();
    let c2 = (world[0] - world[1]).norm_squared();
    if !(a2 > 0.0 && b2 > 0.0 && c2 > 0.0) {
        return 0;
    }
    let cos_alpha = bearings[1].dot(&bearings[2]);
    let cos_beta = bearings[0].dot(&bearings[2]);
    let cos_gamma = bearings[0].dot(&bearings[1]);
    let amc = a2 - c2;
    // u(v) = N(v) / D(v).
    let n = [amc + b2, -2.0 * amc * cos_beta, amc - b2];
    let d = [2.0 * b2 * cos_gamma, -2.0 * b2 * cos_alpha];
    // b^2 (D^2 + N^2 - 2 cos(gamma) N D) - c^2 (1 - 2 cos(beta) v + v^2) D^2 = 0.
    let dd: [f64; 5] = mul(&d, &d);
    let nn: [f64; 5] = mul(&n, &n);
    let nd: [f64; 5] = mul(&n, &d);
    let qdd: [f64; 5] = mul(&[1.0, -2.0 * cos_beta, 1.0], &dd);
    let mut poly = [0.0f64; 5];
    for (k, p) in poly.iter_mut().enumerate() {
        *p = b2 * (dd[k] + nn[k] - 2.0 * cos_gamma * nd[k]) - c2 * qdd[k];
    }
    let mut roots = [0.0f64; 4];
    let nroots = solve_quartic(&poly, &mut roots);
    let mut count = 0;
    for &v in roots.iter().take(nroots) {
        let den = d[0] + d[1] * v;
        if !(v > 0.0) || den.abs() < 1e-12 * (d[0].abs() + d[1].abs()) {
            continue;
        }
        let u = (n[0] + n[1] * v + n[2] * v * v) / den;
        let s1_sq = b2 / (1.0 + v * v - 2.0 * v * cos_beta);
        if !(u > 0.0 && s1_sq > 0.0 && s1_sq.is_finite()) {
            continue;
        }
        let s1 = s1_sq.sqrt();
        out[count] = [s1, u * s1, v * s1];
        count += 1;
    }
    count
}

/// Product of two polynomials (coefficients lowest degree first), truncated or zero-padded to
/// `C` coefficients.
fn mul<const A: usize, const B: usize, const C: usize>(a: &[f64; A], b: &[f64; B]) -> [f64; C] {
    let mut out = [0.0; C];
    for (i, x) in a.iter().enumerate() {
        for (j, y) in b.iter().enumerate() {
            if i + j < C {
                out[i + j] += x * y;
            }
        }
    }
    out
}

/// Real roots of `c0 + c1 x + c2 x^2 + c3 x^3 + c4 x^4` by Ferrari's method, each polished by
/// Newton's method on the original polynomial; returns how many were written.
pub(crate) fn solve_quartic(c: &[f64; 5], roots: &mut [f64; 4]) -> usize {
    let scale = c.iter().fold(0.0f64, |m, x| m.max(x.abs()));
    if !(scale > 0.0) || !scale.is_finite() || c[4].abs() < 1e-14 * scale {
        return 0;
    }
    let (a, b, cc, d) = (c[3] / c[4], c[2] / c[4], c[1] / c[4], c[0] / c[4]);
    // x = y - a/4: y^4 + p y^2 + q y + r.
    let a2 = a * a;
    let p = b - 3.0 * a2 / 8.0;
    let q = cc - a * b / 2.0 + a2 * a / 8.0;
    let r = d - a * cc / 4.0 + a2 * b / 16.0 - 3.0 * a2 * a2 / 256.0;
    let mut ys = [0.0f64; 4];
    let mut ny = 0;
    let tiny = 1e-14 * (1.0 + p.abs() + r.abs());
    if q.abs() < tiny {
        // Biquadratic: z = y^2.
        let disc = p * p - 4.0 * r;
        if disc >= 0.0 {
            let s = disc.sqrt();
            for z in [(-p + s) / 2.0, (-p - s) / 2.0] {
                if z >= 0.0 {
                    ys[ny] = z.sqrt();
                    ys[ny + 1] = -z.sqrt();
                    ny += 2;
                }
            }
        }
    } else {
        // Resolvent cubic m^3 + p m^2 + (p^2/4 - r) m - q^2/8 = 0 has a positive root.
        let m = largest_cubic_root(p, p * p / 4.0 - r, -q * q / 8.0);
        if !(m > 0.0) {
            return 0;
        }
        let s = (2.0 * m).sqrt();
        let k = q / (2.0 * s);
        push_quadratic(-s, p / 2.0 + m + k, &mut ys, &mut ny);
        push_quadratic(s, p / 2.0 + m - k, &mut ys, &mut ny);
    }
    let eval = |x: f64| (((c[4] * x + c[3]) * x + c[2]) * x + c[1]) * x + c[0];
    let deriv = |x: f64| ((4.0 * c[4] * x + 3.0 * c[3]) * x + 2.0 * c[2]) * x + c[1];
    let mut n = 0;
    for &y in ys.iter().take(ny) {
        let mut x = y - a / 4.0;
        for _ in 0..3 {
            let dp = deriv(x);
            if dp == 0.0 {
                break;
            }
            let step = eval(x) / dp;
            if !step.is_finite() {
                break;
            }
            x -= step;
        }
        if x.is_finite() {
            roots[n] = x;
            n += 1;
        }
    }
    n
}

/// Appends the real roots of `y^2 + b1 y + c0`; a slightly negative discriminant from rounding is
/// a double root.
fn push_quadratic(b1: f64, c0: f64, ys: &mut [f64; 4], ny: &mut usize) {
    let disc = b1 * b1 - 4.0 * c0;
    if disc < -1e-12 * (b1 * b1 + c0.abs()) || *ny + 2 > ys.len() {
        return;
    }
    let s = disc.max(0.0).sqrt();
    ys[*ny] = (-b1 + s) / 2.0;
    ys[*ny + 1] = (-b1 - s) / 2.0;
    *ny += 2;
}

/// The largest real root of `x^3 + a x^2 + b x + c`, by Cardano or the trigonometric form, then
/// Newton-polished.
fn largest_cubic_root(a: f64, b: f64, c: f64) -> f64 {
    // x = t - a/3: t^3 + p t + q.
    let p = b - a * a / 3.0;
    let q = 2.0 * a * a * a / 27.0 - a * b / 3.0 + c;
    let disc = q * q / 4.0 + p * p * p / 27.0;
    let t = if disc > 0.0 {
        let s = disc.sqrt();
        (-q / 2.0 + s).cbrt() + (-q / 2.0 - s).cbrt()
    } else if p < 0.0 {
        let rad = (-p / 3.0).sqrt();
        let phi = (3.0 * q / (2.0 * p) * (-3.0 / p).sqrt()).clamp(-1.0, 1.0).acos();
        2.0 * rad * (phi / 3.0).cos()
    } else {
        0.0
    };
    let mut x = t - a / 3.0;
    for _ in 0..2 {
        let f = ((x + a) * x + b) * x + c;
        let df = (3.0 * x + 2.0 * a) * x + b;
        if df == 0.0 {
            break;
        }
        let step = f / df;
        if !step.is_finite() {
            break;
        }
        x -= step;
    }
    x
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quartic_roots() {
        // (x - 1)(x + 2)(x - 3)(x - 0.5) = x^4 - 2.5x^3 - 4x^2 + 8.5x - 3.
        let mut r = [0.0; 4];
        let n = solve_quartic(&[-3.0, 8.5, -4.0, -2.5, 1.0], &mut r);
        let mut got: Vec<f64> = r[..n].to_vec();
        got.sort_by(f64::total_cmp);
        let want = [-2.0, 0.5, 1.0, 3.0];
        assert_eq!(n, 4);
        for (g, w) in got.iter().zip(want) {
            assert!((g - w).abs() < 1e-10, "{got:?}");
        }
        // x^4 + 1 has no real roots; (x^2 - 2)^2 a double pair.
        assert_eq!(solve_quartic(&[1.0, 0.0, 0.0, 0.0, 1.0], &mut r), 0);
        let n = solve_quartic(&[4.0, 0.0, -4.0, 0.0, 1.0], &mut r);
        assert!(n >= 2 && r[..n].iter().all(|x| (x.abs() - 2f64.sqrt()).abs() < 1e-6), "{:?}", &r[..n]);
    }

    #[test]
    fn recovers_the_true_distances() {
        let world = [Vector3::new(10.0, -20.0, 5.0), Vector3::new(-60.0, 30.0, 40.0), Vector3::new(50.0, 45.0, -30.0)];
        let r = nalgebra::Rotation3::new(Vector3::new(0.3, -0.5, 0.2));
        let t = Vector3::new(5.0, -8.0, 850.0);
        let cam: Vec<Vector3<f64>> = world.iter().map(|p| r * p + t).collect();
        let bearings = [cam[0].normalize(), cam[1].normalize(), cam[2].normalize()];
        let mut out = [[0.0; 3]; 4];
        let n = p3p_distances(&world, &bearings, &mut out);
        let truth = [cam[0].norm(), cam[1].norm(), cam[2].norm()];
        let best = out[..n]
            .iter()
            .map(|s| (0..3).map(|k| (s[k] - truth[k]).abs()).fold(0.0, f64::max))
            .fold(f64::INFINITY, f64::min);
        assert!(best < 1e-6, "{n} solutions {:?} vs {truth:?}", &out[..n]);
    }
}
