//! EPnP (Lepetit, Moreno-Noguer, Fua, IJCV 2009): the pose from `n >= 4` correspondences through
//! four virtual control points (three when the points are planar).
//!
//! Every 3D point is a barycentric combination of the control points, so its camera coordinates
//! are the same combination of the control points' camera coordinates. Each correspondence gives
//! two linear equations in those 12 unknowns (`M x = 0`, `M` is `2n x 12`); the solution is a
//! combination `sum_k beta_k v_k` of the eigenvectors of `M^T M` with the smallest eigenvalues.
//! The betas are fixed by the control points' known pairwise distances: for `N = 1..4`
//! eigenvectors by linearisation (N = 4 keeps the monomials with `beta_1`, as Lepetit's reference
//! code does), then refined by Gauss-Newton; the solution with the smallest reprojection error
//! wins. The pose is the rigid fit of the 3D points to their camera coordinates.
//!
//! With exactly four points (RANSAC's minimal samples) the null space is four-dimensional and
//! known in closed form, the betas are the points' depths, and the linearisation has 10 unknowns
//! for 6 equations: Gauss-Newton starts from P3P on three of the points instead.
//!
//! Under noise the answer depends on the control points (the null space is taken under a norm that
//! is not invariant to them), so their principal axes get a fixed sign; this reproduces OpenCV's
//! EPnP to rounding.

use nalgebra::{Matrix3, Rotation3, SMatrix, SymmetricEigen, Vector3};
use rayemb_geom::Pose;

use crate::correspondence::Correspondences;
use crate::error::PnpError;
use crate::p3p::p3p_distances;
#[cfg(test)]
use crate::problem::pose_gap;
use crate::problem::{Mode, Problem};
use rayemb_geom::Intrinsics;

/// Control-point pairs whose distances fix the betas: six for four points, three for three.
const PAIRS4: [(usize, usize); 6] = [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)];
const PAIRS3: [(usize, usize); 3] = [(0, 1), (0, 2), (1, 2)];
/// The quadratic monomials `beta_p beta_q` of the linearised distance equations, in Lepetit's
/// order; the first six involve only the first three betas.
const PRODUCTS: [(usize, usize); 10] = [(0, 0), (0, 1), (1, 1), (0, 2), (1, 2), (2, 2), (0, 3), (1, 3), (2, 3), (3, 3)];
/// Gauss-Newton steps on the betas, as in Lepetit's reference code.
const GN_STEPS: usize = 5;
/// Gauss-Newton steps on a minimal sample's betas (see [`solve_kernel`]).
const MINIMAL_GN_STEPS: usize = 2;
/// Reprojection penalty (px^2) of a point that lands behind the camera.
const BEHIND_PENALTY: f64 = 1e8;

/// Why an EPnP solve gave no pose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum EpnpFailure {
    /// The linear system or the distance equations had no usable solution.
    Degenerate,
    /// The only fits were reflections: the points would have to lie behind the camera. Carries the
    /// best such pose (a proper rotation putting every point behind the source).
    Mirrored(Pose),
}

fn pairs(mode: Mode) -> &'static [(usize, usize)] {
    match mode {
        Mode::NonPlanar => &PAIRS4,
        Mode::Planar => &PAIRS3,
    }
}

/// EPnP on the correspondences `points` yields, as `(index, weight)` with `weight > 0`: the
/// allocation-free kernel behind [`epnp`], the minimal solver and the weighted refits.
///
/// `check_cheirality` rejects solutions that put any of the points behind the camera (for
/// minimal samples, where every point must be an inlier).
pub(crate) fn solve_kernel<I>(problem: &Problem, points: I, check_cheirality: bool) -> Result<Pose, EpnpFailure>
where
    I: Iterator<Item = (usize, f64)> + Clone,
{
    let mode = problem.frame.mode;
    let nc = mode.control_points();

    let mut wsum = 0.0;
    let mut abar = [0.0f64; 4];
    let mut count = 0;
    for (i, w) in points.clone() {
        wsum += w;
        count += 1;
        for (m, aj) in abar.iter_mut().zip(&problem.alphas[i]) {
            *m += w * aj;
        }
    }
    if !(wsum > 0.0) || count < 4 {
        return Err(EpnpFailure::Degenerate);
    }
    for m in abar.iter_mut() {
        *m /= wsum;
    }
    // Weighted covariance of the barycentric coordinates: the rigid fit needs only this.
    let mut acov = [[0.0f64; 4]; 4];
    for (i, w) in points.clone() {
        let a = &problem.alphas[i];
        for j in 0..nc {
            let dj = a[j] - abar[j];
            for k in 0..nc {
                acov[j][k] += w * dj * (a[k] - abar[k]);
            }
        }
    }
    // With exactly four points in general position M has rank 8 and its null space is known in
    // closed form: the betas are the points' depths. Otherwise it is the eigenvectors of M^T M.
    let four_points = mode == Mode::NonPlanar && count == 4;
    let nv = nc; // eigenvectors used: N up to 4 (3 when planar)
    let v = if four_points {
        four_point_null_space(problem, points.clone()).ok_or(EpnpFailure::Degenerate)?
    } else {
        let mtm = accumulate_mtm(problem, points.clone());
        null_space(&mtm, 3 * nc, nv).ok_or(EpnpFailure::Degenerate)?
    };

    let prs = pairs(mode);
    let cw = &problem.frame.cw;
    let mut rho = [0.0f64; 6];
    let mut l = [[0.0f64; 10]; 6];
    let mut dv0 = [0.0f64; 6];
    for (row, &(a, b)) in prs.iter().enumerate() {
        rho[row] = (0..3).map(|k| (cw[a][k] - cw[b][k]).powi(2)).sum();
        let mut dv = [[0.0f64; 3]; 4];
        for (k, dvk) in dv.iter_mut().enumerate().take(nv) {
            for (c, d) in dvk.iter_mut().enumerate() {
                *d = v[k][3 * a + c] - v[k][3 * b + c];
            }
        }
        for (col, &(p, q)) in PRODUCTS.iter().enumerate() {
            if p >= nv || q >= nv {
                continue;
            }
            let dot: f64 = (0..3).map(|c| dv[p][c] * dv[q][c]).sum();
            l[row][col] = if p == q { dot } else { 2.0 * dot };
        }
        dv0[row] = l[row][0].sqrt();
    }
    let rows = prs.len();

    let mut candidates = [[0.0f64; 4]; 4];
    let ncand = if four_points {
        // The betas are the four depths. The linearised distance equations are underdetermined
        // here (6 equations, 10 monomials), so Gauss-Newton starts from P3P on three of the points.
        p3p_betas(problem, points.clone(), &mut candidates)
    } else {
        linearised_betas(&l, &rho, rows, &dv0, mode, &mut candidates)
    };

    let mut best: Option<(f64, Pose)> = None;
    let mut mirrored: Option<(f64, Pose)> = None;
    // A minimal sample's hypothesis only has to be good enough to score; local optimisation refines
    // it. Two steps from the P3P start take most of the way.
    let gn_steps = if check_cheirality { MINIMAL_GN_STEPS } else { GN_STEPS };
    for beta in candidates.iter_mut().take(ncand) {
        gauss_newton(&l, &rho, rows, nv, beta, gn_steps);
        let mut ccs = [[0.0f64; 3]; 4];
        for (j, cc) in ccs.iter_mut().enumerate().take(nc) {
            for (c, x) in cc.iter_mut().enumerate() {
                *x = (0..nv).map(|k| beta[k] * v[k][3 * j + c]).sum();
            }
        }
        // The null space fixes the control points up to sign: put the points in front.
        let zbar: f64 = (0..nc).map(|j| abar[j] * ccs[j][2]).sum();
        if zbar < 0.0 {
            for cc in ccs.iter_mut() {
                for x in cc.iter_mut() {
                    *x = -*x;
                }
            }
        }
        let pose = match rigid_fit(&ccs, cw, &abar, &acov, nc, mode) {
            Ok(p) => p,
            Err(EpnpFailure::Mirrored(behind)) => {
                let err = reprojection_error(problem, &behind, points.clone(), check_cheirality, -1.0);
                let err = err.unwrap_or(f64::INFINITY);
                if err.is_finite() && mirrored.as_ref().is_none_or(|(e, _)| err < *e) {
                    mirrored = Some((err, behind));
                }
                continue;
            }
            Err(e) => return Err(e),
        };
        let Some(err) = reprojection_error(problem, &pose, points.clone(), check_cheirality, 1.0) else {
            continue;
        };
        if best.as_ref().is_none_or(|(e, _)| err < *e) {
            best = Some((err, pose));
        }
    }
    match best {
        Some((_, pose)) => Ok(pose),
        None => match mirrored {
            Some((_, behind)) => Err(EpnpFailure::Mirrored(behind)),
            None => Err(EpnpFailure::Degenerate),
        },
    }
}

/// `M^T M` (upper block triangle mirrored) of the weighted points, rows scaled to pixels.
fn accumulate_mtm<I>(problem: &Problem, points: I) -> [[f64; 12]; 12]
where
    I: Iterator<Item = (usize, f64)>,
{
    let nc = problem.frame.mode.control_points();
    let intr = &problem.intrinsics;
    // Rows scaled by fx and fy make the algebraic error a pixel error when fx != fy.
    let s = (intr.fy / intr.fx) * (intr.fy / intr.fx);
    let mut mtm = [[0.0f64; 12]; 12];
    for (i, w) in points {
        let a = &problem.alphas[i];
        let (x, y) = (problem.xn[i], problem.yn[i]);
        let b = [[w, 0.0, -w * x], [0.0, w * s, -w * s * y], [-w * x, -w * s * y, w * (x * x + s * y * y)]];
        for j in 0..nc {
            for k in j..nc {
                let ajk = a[j] * a[k];
                for (r, br) in b.iter().enumerate() {
                    let row = &mut mtm[3 * j + r];
                    for (c, bc) in br.iter().enumerate() {
                        row[3 * k + c] += ajk * bc;
                    }
                }
            }
        }
    }
    for r in 1..3 * nc {
        let (upper, lower) = mtm.split_at_mut(r);
        for (c, row) in upper.iter().enumerate() {
            lower[0][c] = row[r];
        }
    }
    mtm
}

/// The null space of `M` for exactly four non-coplanar points: the camera coordinates of point
/// `k` are `d_k (xn_k, yn_k, 1)`, so with `A` the points' barycentric coordinates the control
/// points are `C = A^-1 P` and the `k`-th basis vector (depth `d_k = 1`) is column `k` of `A^-1`
/// times that bearing.
fn four_point_null_space<I>(problem: &Problem, points: I) -> Option<[[f64; 12]; 4]>
where
    I: Iterator<Item = (usize, f64)>,
{
    let mut a = nalgebra::Matrix4::zeros();
    let mut bearings = [[0.0f64; 3]; 4];
    for (row, (i, _)) in points.take(4).enumerate() {
        for j in 0..4 {
            a[(row, j)] = problem.alphas[i][j];
        }
        bearings[row] = [problem.xn[i], problem.yn[i], 1.0];
    }
    let inv = a.try_inverse()?;
    let mut v = [[0.0f64; 12]; 4];
    for (k, vk) in v.iter_mut().enumerate() {
        for j in 0..4 {
            for c in 0..3 {
                vk[3 * j + c] = inv[(j, k)] * bearings[k][c];
            }
        }
    }
    v.iter().flatten().all(|x| x.is_finite()).then_some(v)
}

/// Starting betas for exactly four points: the four depths under the P3P pose of the first three
/// that best predicts the fourth.
fn p3p_betas<I>(problem: &Problem, points: I, candidates: &mut [[f64; 4]; 4]) -> usize
where
    I: Iterator<Item = (usize, f64)>,
{
    let mut world = [Vector3::zeros(); 4];
    let mut bearings = [Vector3::zeros(); 4];
    let mut seen = [(0.0, 0.0); 4];
    for (k, (i, _)) in points.take(4).enumerate() {
        world[k] = Vector3::new(problem.x[i], problem.y[i], problem.z[i]);
        bearings[k] = Vector3::new(problem.xn[i], problem.yn[i], 1.0).normalize();
        seen[k] = (problem.xn[i], problem.yn[i]);
    }
    // The fourth point in the frame of the first three; a rotation keeps cross products, so the
    // same coefficients place it in the camera frame without a rigid fit.
    let (e1, e2) = (world[1] - world[0], world[2] - world[0]);
    let basis = Matrix3::from_columns(&[e1, e2, e1.cross(&e2)]);
    let Some(coef) = basis.try_inverse().map(|b| b * (world[3] - world[0])) else {
        return 0;
    };
    let three = [world[0], world[1], world[2]];
    let mut distances = [[0.0f64; 3]; 4];
    let n = p3p_distances(&three, &[bearings[0], bearings[1], bearings[2]], &mut distances);
    let mut best = f64::INFINITY;
    for s in distances.iter().take(n) {
        let c = [bearings[0] * s[0], bearings[1] * s[1], bearings[2] * s[2]];
        let (f1, f2) = (c[1] - c[0], c[2] - c[0]);
        let c3 = c[0] + f1 * coef.x + f2 * coef.y + f1.cross(&f2) * coef.z;
        if !(c3.z > 0.0) {
            continue;
        }
        let err = (c3.x / c3.z - seen[3].0).powi(2) + (c3.y / c3.z - seen[3].1).powi(2);
        if err < best {
            best = err;
            // The basis vectors carry bearings with unit z, so the betas are depths.
            candidates[0] = [c[0].z, c[1].z, c[2].z, c3.z];
        }
    }
    usize::from(best.is_finite())
}

/// `(beta1, beta2)` from a least-squares fit whose first three unknowns are
/// `[b11, b12, b22]` (`b_ij = beta_i beta_j`): magnitudes from the squares (sign-consistent with
/// `b11`), the sign of `beta1` from `b12`.
fn first_two_betas(bb: &[f64]) -> [f64; 4] {
    let mut beta = [0.0; 4];
    if bb[0] < 0.0 {
        beta[0] = (-bb[0]).sqrt();
        beta[1] = if bb[2] < 0.0 { (-bb[2]).sqrt() } else { 0.0 };
    } else {
        beta[0] = bb[0].sqrt();
        beta[1] = if bb[2] > 0.0 { bb[2].sqrt() } else { 0.0 };
    }
    if bb[1] < 0.0 {
        beta[0] = -beta[0];
    }
    beta
}

/// Lepetit's starting betas for N = 1..4 eigenvectors (N = 1..3 when planar), from the linearised
/// distance equations; returns how many were written to `candidates`.
fn linearised_betas(
    l: &[[f64; 10]; 6],
    rho: &[f64; 6],
    rows: usize,
    dv0: &[f64; 6],
    mode: Mode,
    candidates: &mut [[f64; 4]; 4],
) -> usize {
    let mut ncand = 0;
    // N = 1: one eigenvector, the scale in closed form.
    let (num, den) = (0..rows).fold((0.0, 0.0), |(n, d), r| (n + rho[r].sqrt() * dv0[r], d + dv0[r] * dv0[r]));
    if den > 0.0 {
        candidates[ncand] = [num / den, 0.0, 0.0, 0.0];
        ncand += 1;
    }
    // N = 2: [b11, b12, b22].
    if let Some(bb) = least_squares::<3>(l, rho, rows, [0, 1, 2]) {
        let beta = first_two_betas(&bb);
        candidates[ncand] = beta;
        ncand += 1;
    }
    match mode {
        Mode::NonPlanar => {
            // N = 3: [b11, b12, b22, b13, b23].
            if let Some(bb) = least_squares::<5>(l, rho, rows, [0, 1, 2, 3, 4]) {
                let mut beta = first_two_betas(&bb);
                if beta[0] != 0.0 {
                    beta[2] = bb[3] / beta[0];
                    candidates[ncand] = beta;
                    ncand += 1;
                }
            }
            // N = 4: the ten-monomial system is underdetermined; as in Lepetit's reference code
            // keep the monomials with beta_1, [b11, b12, b13, b14], and let Gauss-Newton finish.
            if let Some(beta) = least_squares::<4>(l, rho, rows, [0, 1, 3, 6]).and_then(betas_from_first_row::<4>) {
                candidates[ncand] = beta;
                ncand += 1;
            }
        }
        Mode::Planar => {
            // N = 3 with three distances: [b11, b12, b13], exactly determined.
            if let Some(b3) = least_squares::<3>(l, rho, rows, [0, 1, 3]).and_then(betas_from_first_row::<3>) {
                candidates[ncand] = [b3[0], b3[1], b3[2], 0.0];
                ncand += 1;
            }
        }
    }

    ncand
}

/// The `nv` eigenvectors of the symmetric `dim x dim` matrix with the smallest eigenvalues,
/// smallest first.
fn null_space(mtm: &[[f64; 12]; 12], dim: usize, nv: usize) -> Option<[[f64; 12]; 4]> {
    let mut out = [[0.0f64; 12]; 4];
    if dim == 12 {
        let m = SMatrix::<f64, 12, 12>::from_fn(|r, c| mtm[r][c]);
        let eig = SymmetricEigen::new(m);
        let order = smallest(eig.eigenvalues.as_slice(), nv)?;
        for (k, &i) in order.iter().enumerate().take(nv) {
            for (r, o) in out[k].iter_mut().enumerate() {
                *o = eig.eigenvectors[(r, i)];
            }
        }
    } else {
        let m = SMatrix::<f64, 9, 9>::from_fn(|r, c| mtm[r][c]);
        let eig = SymmetricEigen::new(m);
        let order = smallest(eig.eigenvalues.as_slice(), nv)?;
        for (k, &i) in order.iter().enumerate().take(nv) {
            for (r, o) in out[k].iter_mut().enumerate().take(9) {
                *o = eig.eigenvectors[(r, i)];
            }
        }
    }
    Some(out)
}

/// Indices of the `k <= 4` smallest values, smallest first; `None` when any is not finite.
fn smallest(values: &[f64], k: usize) -> Option<[usize; 4]> {
    if values.iter().any(|v| !v.is_finite()) {
        return None;
    }
    let mut idx = [0usize; 12];
    for (i, x) in idx.iter_mut().enumerate().take(values.len()) {
        *x = i;
    }
    let idx = &mut idx[..values.len()];
    idx.sort_unstable_by(|&a, &b| values[a].total_cmp(&values[b]));
    let mut out = [0usize; 4];
    out[..k].copy_from_slice(&idx[..k]);
    Some(out)
}

/// Least squares on the columns `cols` of the linearised distance equations.
fn least_squares<const K: usize>(
    l: &[[f64; 10]; 6],
    rho: &[f64; 6],
    rows: usize,
    cols: [usize; K],
) -> Option<[f64; K]> {
    let mut ata = [[0.0f64; 5]; 5];
    let mut atb = [0.0f64; 5];
    for r in 0..rows {
        for (a, &ca) in cols.iter().enumerate() {
            atb[a] += l[r][ca] * rho[r];
            for (b, &cb) in cols.iter().enumerate() {
                ata[a][b] += l[r][ca] * l[r][cb];
            }
        }
    }
    if !cholesky_solve(&mut ata, &mut atb, K) {
        return None;
    }
    let mut out = [0.0; K];
    out.copy_from_slice(&atb[..K]);
    Some(out)
}

/// Betas from the monomials `[b11, b12, .., b1K]`: `beta_1 = sqrt(|b11|)`, `beta_k = b1k / beta_1`.
fn betas_from_first_row<const K: usize>(bb: [f64; K]) -> Option<[f64; 4]> {
    let mut beta = [0.0; 4];
    let sign = if bb[0] < 0.0 { -1.0 } else { 1.0 };
    let b1 = (sign * bb[0]).sqrt();
    if !(b1 > 0.0) {
        return None;
    }
    beta[0] = b1;
    for k in 1..K {
        beta[k] = sign * bb[k] / b1;
    }
    Some(beta)
}

/// Gauss-Newton on the betas: minimises the squared mismatch of the control points' distances.
fn gauss_newton(l: &[[f64; 10]; 6], rho: &[f64; 6], rows: usize, nv: usize, beta: &mut [f64; 4], steps: usize) {
    if nv == 4 {
        gauss_newton_n::<4>(l, rho, rows, beta, steps);
    } else {
        gauss_newton_n::<3>(l, rho, rows, beta, steps);
    }
}

/// [`gauss_newton`] for `NV` betas, in fixed-size arithmetic.
fn gauss_newton_n<const NV: usize>(l: &[[f64; 10]; 6], rho: &[f64; 6], rows: usize, beta: &mut [f64; 4], steps: usize) {
    for _ in 0..steps {
        let b = *beta;
        // The monomials and their derivatives in Lepetit's order.
        let m = [
            b[0] * b[0],
            b[0] * b[1],
            b[1] * b[1],
            b[0] * b[2],
            b[1] * b[2],
            b[2] * b[2],
            b[0] * b[3],
            b[1] * b[3],
            b[2] * b[3],
            b[3] * b[3],
        ];
        let dm = [
            [2.0 * b[0], b[1], 0.0, b[2], 0.0, 0.0, b[3], 0.0, 0.0, 0.0],
            [0.0, b[0], 2.0 * b[1], 0.0, b[2], 0.0, 0.0, b[3], 0.0, 0.0],
            [0.0, 0.0, 0.0, b[0], b[1], 2.0 * b[2], 0.0, 0.0, b[3], 0.0],
            [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, b[0], b[1], b[2], 2.0 * b[3]],
        ];
        let mut jtj = SMatrix::<f64, NV, NV>::zeros();
        let mut jtr = SMatrix::<f64, NV, 1>::zeros();
        let mut cost = 0.0;
        for (lr, rh) in l.iter().zip(rho).take(rows) {
            let value: f64 = lr.iter().zip(&m).map(|(a, b)| a * b).sum();
            let res = rh - value;
            cost += res * res;
            let mut jac = SMatrix::<f64, NV, 1>::zeros();
            for a in 0..NV {
                jac[a] = lr.iter().zip(&dm[a]).map(|(x, y)| x * y).sum();
            }
            jtj += jac * jac.transpose();
            jtr += jac * res;
        }
        if cost == 0.0 {
            return;
        }
        let Some(chol) = jtj.cholesky() else {
            return;
        };
        let step = chol.solve(&jtr);
        if !step.iter().all(|x| x.is_finite()) {
            return;
        }
        let mut largest_step = 0.0f64;
        for a in 0..NV {
            beta[a] += step[a];
            largest_step = largest_step.max(step[a].abs());
        }
        if largest_step <= 1e-9 * beta.iter().fold(0.0f64, |m, b| m.max(b.abs())) {
            return;
        }
    }
}

/// Solves `a x = b` in place for a symmetric positive definite `n x n` block (`n <= 5`);
/// `false` when it is not numerically positive definite.
fn cholesky_solve(a: &mut [[f64; 5]; 5], b: &mut [f64; 5], n: usize) -> bool {
    let scale = (0..n).map(|i| a[i][i].abs()).fold(0.0, f64::max);
    if !(scale > 0.0) || !scale.is_finite() {
        return false;
    }
    for j in 0..n {
        let d = a[j][j] - a[j][..j].iter().map(|x| x * x).sum::<f64>();
        if !(d > 1e-14 * scale) {
            return false;
        }
        let d = d.sqrt();
        a[j][j] = d;
        for i in j + 1..n {
            let s = a[i][j] - a[i][..j].iter().zip(&a[j][..j]).map(|(x, y)| x * y).sum::<f64>();
            a[i][j] = s / d;
        }
    }
    for i in 0..n {
        let mut s = b[i];
        for k in 0..i {
            s -= a[i][k] * b[k];
        }
        b[i] = s / a[i][i];
    }
    for i in (0..n).rev() {
        let mut s = b[i];
        for k in i + 1..n {
            s -= a[k][i] * b[k];
        }
        b[i] = s / a[i][i];
    }
    true
}

/// The rigid transform taking the points (object frame) to their camera coordinates, both
/// barycentric combinations of the control points (`cw` object, `ccs` camera) with weighted mean
/// `abar` and covariance `acov`: Kabsch's SVD on `sum_jk acov_jk ccs_j cw_k^T`.
fn rigid_fit(
    ccs: &[[f64; 3]; 4],
    cw: &[[f64; 3]; 4],
    abar: &[f64; 4],
    acov: &[[f64; 4]; 4],
    nc: usize,
    mode: Mode,
) -> Result<Pose, EpnpFailure> {
    let mut h = Matrix3::zeros();
    let mut cbar = Vector3::zeros();
    let mut wbar = Vector3::zeros();
    for j in 0..nc {
        let cj = Vector3::from(ccs[j]);
        cbar += cj * abar[j];
        wbar += Vector3::from(cw[j]) * abar[j];
        for k in 0..nc {
            h += cj * Vector3::from(cw[k]).transpose() * acov[j][k];
        }
    }
    let hn = h.norm();
    let det_h = h.determinant();
    if mode == Mode::NonPlanar && hn.is_finite() && det_h.abs() > 1e-9 * hn * hn * hn {
        // Well conditioned: the best orthogonal fit is the polar factor, found without an SVD.
        if let Some(q) = polar_rotation(&h) {
            let t = cbar - q * wbar;
            if t.iter().all(|x| x.is_finite()) {
                return if det_h > 0.0 {
                    Ok(Pose::new(Rotation3::from_matrix_unchecked(q), t))
                } else {
                    Err(mirrored(q, t))
                };
            }
        }
    }
    let svd = h.svd(true, true);
    let (Some(u), Some(vt)) = (svd.u, svd.v_t) else {
        return Err(EpnpFailure::Degenerate);
    };
    let sv = svd.singular_values;
    let smax = sv.max();
    if !(smax > 0.0) || !smax.is_finite() {
        return Err(EpnpFailure::Degenerate);
    }
    let det = (u * vt).determinant();
    let imin = sv.imin();
    if det < 0.0 && mode == Mode::NonPlanar && sv[imin] > 1e-6 * smax {
        let q = u * vt;
        return Err(mirrored(q, cbar - q * wbar));
    }
    let mut d = Matrix3::identity();
    if det < 0.0 {
        d[(imin, imin)] = -1.0;
    }
    let r = u * d * vt;
    let t = cbar - r * wbar;
    if !(r.iter().all(|x| x.is_finite()) && t.iter().all(|x| x.is_finite())) {
        return Err(EpnpFailure::Degenerate);
    }
    // U D V^T of an SVD is orthonormal to rounding: no need to re-orthonormalise.
    Ok(Pose::new(Rotation3::from_matrix_unchecked(r), t))
}

/// The best orthogonal fit `x -> q x + t` is a reflection (`det q = -1`), so a rigid motion cannot
/// bring the points in front; `x -> -(q x + t)` is the proper pose that puts them all behind the
/// source, where they project to the same pixels.
fn mirrored(q: Matrix3<f64>, t: Vector3<f64>) -> EpnpFailure {
    EpnpFailure::Mirrored(Pose::new(Rotation3::from_matrix_unchecked(-q), -t))
}

/// The orthogonal polar factor of a non-singular `h` by Newton's iteration with Frobenius scaling
/// (Higham 1986), quadratically convergent; `None` if it does not converge.
fn polar_rotation(h: &Matrix3<f64>) -> Option<Matrix3<f64>> {
    let mut x = *h;
    for _ in 0..40 {
        let xi = x.try_inverse()?;
        let g = (xi.norm() / x.norm()).sqrt();
        let next = (x * g + xi.transpose() / g) * 0.5;
        let change = (next - x).norm();
        x = next;
        if change < 1e-12 {
            return x.iter().all(|v| v.is_finite()).then_some(x);
        }
    }
    None
}

/// Weighted sum of reprojection distances (px), by which Lepetit's reference code ranks the
/// solutions; `None` when `strict` and a point is on the wrong side of the camera (`side` 1: in
/// front, -1: behind, for poses from [`EpnpFailure::Mirrored`]).
fn reprojection_error<I>(problem: &Problem, pose: &Pose, points: I, strict: bool, side: f64) -> Option<f64>
where
    I: Iterator<Item = (usize, f64)>,
{
    let r = pose.rotation().matrix();
    let t = pose.translation();
    let intr = &problem.intrinsics;
    let mut err = 0.0;
    for (i, w) in points {
        let (x, y, z) = (problem.x[i], problem.y[i], problem.z[i]);
        let pz = r[(2, 0)] * x + r[(2, 1)] * y + r[(2, 2)] * z + t.z;
        if !(side * pz > 0.0) {
            if strict {
                return None;
            }
            err += w * BEHIND_PENALTY;
            continue;
        }
        let px = r[(0, 0)] * x + r[(0, 1)] * y + r[(0, 2)] * z + t.x;
        let py = r[(1, 0)] * x + r[(1, 1)] * y + r[(1, 2)] * z + t.y;
        let du = intr.fx * px / pz + intr.cx - problem.u[i];
        let dv = intr.fy * py / pz + intr.cy - problem.v[i];
        err += w * (du * du + dv * dv).sqrt();
    }
    Some(err)
}

/// EPnP on every correspondence, equally weighted: the closed-form pose (object / CT world frame to
/// camera) with no robustness to outliers. Planar and non-planar point sets, `n >= 4`.
///
/// ```
/// use rayemb_pnp::{epnp, Correspondences, Intrinsics};
/// use rayemb_geom::RigidTransform;
/// use rayemb_pnp::nalgebra::{Point3, Vector3};
///
/// let intr = Intrinsics::new(761.6, 761.6, 112.0, 112.0)?;
/// let truth = RigidTransform::from_axis_angle(Vector3::new(0.1, -0.3, 0.05), Vector3::new(5.0, -3.0, 850.0));
/// let points: Vec<_> = (0..20)
///     .map(|i| { let t = i as f64; Point3::new(90.0 * t.sin(), 60.0 * (1.3 * t).cos(), 4.0 * t - 40.0) })
///     .collect();
/// let pixels: Vec<_> = points.iter().map(|p| intr.project(&truth.apply(p)).unwrap()).collect();
/// let pose = epnp(&Correspondences::new(&points, &pixels)?, &intr)?;
/// // Rotation gap as |R - R_true| (an acos of the trace loses precision near 0).
/// let rot = (pose.rotation().matrix() - truth.rotation().matrix()).norm();
/// let trans = (pose.translation() - truth.translation()).norm();
/// assert!(rot < 1e-7 && trans < 1e-6);
/// # Ok::<(), rayemb_pnp::PnpError>(())
/// ```
pub fn epnp(correspondences: &Correspondences, intrinsics: &Intrinsics) -> Result<Pose, PnpError> {
    let problem = Problem::new(correspondences, intrinsics, 4)?;
    solve_problem(&problem, (0..problem.len()).map(|i| (i, 1.0)))
}

/// EPnP with a non-negative weight per correspondence (a zero weight leaves it out); at least four
/// must be positive.
///
/// ```
/// use rayemb_pnp::{epnp_weighted, Correspondences, Intrinsics, PnpError};
/// use rayemb_pnp::nalgebra::{Point2, Point3};
/// let pts: Vec<_> = (0..6).map(|i| Point3::new(i as f64, (i * i) as f64, (i % 3) as f64)).collect();
/// let c = Correspondences::new(&pts, &[Point2::origin(); 6])?;
/// let intr = Intrinsics::new(800.0, 800.0, 0.0, 0.0)?;
/// let err = epnp_weighted(&c, &intr, &[1.0, 1.0, 1.0, 0.0, 0.0, 0.0]).unwrap_err();
/// assert!(matches!(err, PnpError::TooFewCorrespondences { got: 3, required: 4 }));
/// # Ok::<(), PnpError>(())
/// ```
pub fn epnp_weighted(
    correspondences: &Correspondences,
    intrinsics: &Intrinsics,
    weights: &[f64],
) -> Result<Pose, PnpError> {
    if weights.len() != correspondences.len() {
        return Err(PnpError::MismatchedLengths {
            left_name: "correspondences",
            left_len: correspondences.len(),
            right_name: "weights",
            right_len: weights.len(),
        });
    }
    if let Some((index, value)) = weights.iter().enumerate().find(|(_, w)| !w.is_finite() || **w < 0.0) {
        return Err(PnpError::NonFinite { what: "weight (finite, >= 0)", index, value: *value });
    }
    let positive = weights.iter().filter(|w| **w > 0.0).count();
    if positive < 4 {
        return Err(PnpError::TooFewCorrespondences { got: positive, required: 4 });
    }
    let problem = Problem::new(correspondences, intrinsics, 4)?;
    solve_problem(&problem, weights.iter().copied().enumerate().filter(|(_, w)| *w > 0.0))
}

fn solve_problem<I>(problem: &Problem, points: I) -> Result<Pose, PnpError>
where
    I: Iterator<Item = (usize, f64)> + Clone,
{
    match solve_kernel(problem, points.clone(), false) {
        Ok(pose) => Ok(pose),
        Err(EpnpFailure::Mirrored(_)) => {
            let n = points.count();
            Err(PnpError::BehindCamera { behind: n, in_front: 0 })
        }
        Err(EpnpFailure::Degenerate) => Err(PnpError::Degenerate { solver: "EPnP" }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Point2, Point3};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    pub(super) fn scene(planar: bool, n: usize, seed: u64) -> (Vec<Point3<f64>>, Pose, Intrinsics) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let pts = (0..n)
            .map(|_| {
                let z = if planar { 0.0 } else { rng.random_range(-100.0..100.0) };
                Point3::new(rng.random_range(-140.0..140.0), rng.random_range(-110.0..110.0), z)
            })
            .collect();
        let pose = Pose::from_axis_angle(
            Vector3::new(rng.random_range(-0.4..0.4), rng.random_range(-0.8..0.8), rng.random_range(-0.2..0.2)),
            Vector3::new(rng.random_range(-30.0..30.0), rng.random_range(-30.0..30.0), rng.random_range(780.0..920.0)),
        );
        (pts, pose, Intrinsics { fx: 761.6, fy: 761.6, cx: 112.0, cy: 112.0 })
    }

    pub(super) fn project(pts: &[Point3<f64>], pose: &Pose, intr: &Intrinsics) -> Vec<Point2<f64>> {
        pts.iter().map(|p| intr.project(&pose.apply(p)).unwrap_or_else(Point2::origin)).collect()
    }

    #[test]
    fn exact_on_noise_free_data() -> Result<(), PnpError> {
        for seed in 0..20 {
            for planar in [false, true] {
                for n in [4, 5, 6, 10, 100] {
                    let (pts, truth, intr) = scene(planar, n, seed);
                    let c = Correspondences::new(&pts, &project(&pts, &truth, &intr))?;
                    let pose = epnp(&c, &intr)?;
                    let (rot, trans) = pose_gap(&pose, &truth);
                    assert!(rot < 1e-9 && trans < 1e-4, "seed {seed} planar {planar} n {n}: {rot} rad {trans} mm");
                }
            }
        }
        Ok(())
    }

    #[test]
    fn non_square_pixels_and_flipped_columns() -> Result<(), PnpError> {
        let (pts, truth, _) = scene(false, 30, 7);
        let intr = Intrinsics::new(-700.0, 820.0, 100.0, 90.0)?;
        let c = Correspondences::new(&pts, &project(&pts, &truth, &intr))?;
        let (rot, trans) = pose_gap(&epnp(&c, &intr)?, &truth);
        assert!(rot < 1e-9 && trans < 1e-5, "{rot} {trans}");
        Ok(())
    }

    #[test]
    fn zero_weights_leave_points_out() -> Result<(), PnpError> {
        let (pts, truth, intr) = scene(false, 40, 3);
        let mut px = project(&pts, &truth, &intr);
        let mut w = vec![1.0; 40];
        for i in 0..10 {
            px[i] = Point2::new(5.0 * i as f64, 200.0 - 3.0 * i as f64);
            w[i] = 0.0;
        }
        let c = Correspondences::new(&pts, &px)?;
        let (rot, trans) = pose_gap(&epnp_weighted(&c, &intr, &w)?, &truth);
        assert!(rot < 1e-9 && trans < 1e-5);
        let (rot, _) = pose_gap(&epnp(&c, &intr)?, &truth);
        assert!(rot > 1e-3, "outliers must spoil the unweighted fit");
        Ok(())
    }

    #[test]
    fn points_behind_the_camera_are_reported() -> Result<(), PnpError> {
        // Object frame = camera frame and every point at z < 0: the pixels are those of the mirror
        // image in front, which no rotation produces.
        let (pts, _, intr) = scene(false, 30, 11);
        let behind: Vec<_> = pts.iter().map(|p| Point3::new(p.x, p.y, p.z - 900.0)).collect();
        let px: Vec<_> =
            behind.iter().map(|p| Point2::new(intr.fx * p.x / p.z + intr.cx, intr.fy * p.y / p.z + intr.cy)).collect();
        let err = epnp(&Correspondences::new(&behind, &px)?, &intr).unwrap_err();
        assert!(matches!(err, PnpError::BehindCamera { .. }), "{err:?}");
        Ok(())
    }

    proptest::proptest! {
        #[test]
        fn exact_for_any_pose_and_points(
            seed in 0u64..1_000_000,
            n in 4usize..40,
            planar in proptest::bool::ANY,
            rx in -1.0..1.0f64, ry in -1.0..1.0f64, rz in -3.0..3.0f64,
            depth in 300.0..2000.0f64,
        ) {
            let (pts, _, intr) = scene(planar, n, seed);
            // The non-planar solver's claim holds for point sets that are not nearly coplanar:
            // four random points with a scatter eigenvalue ratio of 3e-5 (seed 544844, in
            // proptest-regressions/) lose about 1e-4 rad to the conditioning of the system.
            let centroid = pts.iter().map(|p| p.coords).sum::<Vector3<f64>>() / n as f64;
            let scatter = nalgebra::Matrix3::from_fn(|i, j| {
                pts.iter().map(|p| (p.coords - centroid)[i] * (p.coords - centroid)[j]).sum::<f64>()
            });
            let eig = scatter.symmetric_eigen().eigenvalues;
            proptest::prop_assume!(planar || eig.min() > 1e-3 * eig.max());
            let truth = Pose::from_axis_angle(Vector3::new(rx, ry, rz), Vector3::new(10.0, -20.0, depth));
            let c = Correspondences::new(&pts, &project(&pts, &truth, &intr))?;
            let pose = epnp(&c, &intr)?;
            let (rot, trans) = pose_gap(&pose, &truth);
            proptest::prop_assert!(rot < 1e-6 && trans < 1e-3, "n {} planar {}: {} rad {} mm", n, planar, rot, trans);
        }
    }

    #[test]
    fn cholesky_refuses_singular_systems() {
        let mut a = [[0.0; 5]; 5];
        a[0][0] = 1.0;
        a[1][1] = 0.0;
        let mut b = [1.0; 5];
        assert!(!cholesky_solve(&mut a, &mut b, 2));
        let mut a = [[4.0, 2.0, 0.0, 0.0, 0.0], [2.0, 3.0, 0.0, 0.0, 0.0], [0.0; 5], [0.0; 5], [0.0; 5]];
        let mut b = [2.0, 5.0, 0.0, 0.0, 0.0];
        assert!(cholesky_solve(&mut a, &mut b, 2));
        assert!((4.0 * b[0] + 2.0 * b[1] - 2.0).abs() < 1e-12 && (2.0 * b[0] + 3.0 * b[1] - 5.0).abs() < 1e-12);
    }
}
