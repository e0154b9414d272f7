//! rayemb-pnp benchmarks on the reference PnP problems (`tests/fixtures/pnp`): EPnP, the
//! Levenberg-Marquardt polish, and the robust solver at high, medium and low inlier ratios; and
//! the rig solve on a synthetic biplane pair (two cameras 90 degrees apart, 40 % outliers).
//!
//! ```text
//! cargo bench --bench pnp
//! ```

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use rayemb::pnp::nalgebra::{Matrix3, Point2, Point3, Vector3};
use rayemb::pnp::{Correspondences, Intrinsics, PnpConfig, PnpSolver, Pose, RigView, Sampling, epnp, refine_pose};
use rayemb_dev::pnp_reference::{fixtures_dir, load_case};

type Error = rayemb_dev::DevError;

struct Case {
    all: Correspondences,
    inliers: Correspondences,
    intrinsics: Intrinsics,
}

fn load(name: &str) -> Result<Case, Error> {
    let case = load_case(&fixtures_dir().join(name))?;
    // Scores for PROSAC: the true inliers first, as a good similarity would rank them.
    let scores: Vec<f64> =
        case.inliers.iter().enumerate().map(|(i, m)| f64::from(u8::from(*m)) + 1e-4 * (i % 7) as f64).collect();
    Ok(Case {
        all: case.correspondences()?.with_scores(&scores)?,
        inliers: case.true_inliers()?,
        intrinsics: case.intrinsics,
    })
}

fn bench(c: &mut Criterion) {
    let cases: Vec<(&str, Case)> =
        match ["case00", "case07", "case04"].iter().map(|n| load(n).map(|c| (*n, c))).collect() {
            Ok(cases) => cases,
            Err(e) => {
                eprintln!("pnp bench: cannot read the fixtures: {e}");
                return;
            }
        };
    let (_, first) = &cases[0];
    c.bench_function("epnp/545_true_inliers", |b| b.iter(|| epnp(black_box(&first.inliers), &first.intrinsics)));
    let four = match Correspondences::new(&first.inliers.points()[..4], &first.inliers.pixels()[..4]) {
        Ok(f) => f,
        Err(e) => {
            eprintln!("pnp bench: {e}");
            return;
        }
    };
    c.bench_function("epnp/4_points", |b| b.iter(|| epnp(black_box(&four), &first.intrinsics)));
    if let Ok(start) = epnp(&first.inliers, &first.intrinsics) {
        c.bench_function("lm/545_true_inliers", |b| {
            b.iter(|| refine_pose(black_box(&first.inliers), &first.intrinsics, &start, None, 20))
        });
    }
    let Ok(uniform) = PnpSolver::new(PnpConfig::default()) else { return };
    let Ok(prosac) = PnpSolver::new(PnpConfig::default().with_sampling(Sampling::Prosac)) else { return };
    // Inlier ratios 0.9, 0.5 and 0.25 (1 px noise for the last two).
    for (name, case) in &cases {
        c.bench_function(&format!("solve/{name}"), |b| {
            b.iter(|| uniform.solve(black_box(&case.all), &case.intrinsics))
        });
    }
    let (name, low) = &cases[2];
    c.bench_function(&format!("solve_prosac/{name}"), |b| {
        b.iter(|| prosac.solve(black_box(&low.all), &low.intrinsics))
    });
}

/// Two views of 300 correspondences each, 40 % of them wrong, 0.5 px of (deterministic) noise on
/// the rest: camera 0 is the rig frame, camera 1 looks at the object from the side.
fn rig_scene() -> Result<(Intrinsics, Vec<(Correspondences, Pose)>), Error> {
    let intr = Intrinsics::new(870.4, 870.4, 128.0, 128.0)?;
    let r = Matrix3::new(0.0, 0.0, 1.0, 0.0, 1.0, 0.0, -1.0, 0.0, 0.0);
    let side = Pose::from_matrix3(&r, -(r * Vector3::new(850.0, 0.0, 850.0)))?;
    let truth = Pose::from_axis_angle(Vector3::new(0.2, -0.3, 0.1), Vector3::new(4.0, -6.0, 850.0));
    let mut views = Vec::new();
    for (k, camera) in [Pose::identity(), side].into_iter().enumerate() {
        let (mut points, mut pixels) = (Vec::new(), Vec::new());
        for i in 0..300 {
            let t = (i + 1000 * k) as f64;
            let p = Point3::new(60.0 * (0.61 * t).sin(), 60.0 * (0.29 * t).cos(), 60.0 * (1.7 * t).sin());
            let Some(uv) = intr.project(&truth.then(&camera).apply(&p)) else { continue };
            let uv = if i % 5 < 2 {
                Point2::new((53.0 * t) % 256.0, (29.0 * t) % 256.0) // a wrong match
            } else {
                Point2::new(uv.x + 0.5 * (7.3 * t).sin(), uv.y + 0.5 * (3.1 * t).cos())
            };
            points.push(p);
            pixels.push(uv);
        }
        views.push((Correspondences::new(&points, &pixels)?, camera));
    }
    Ok((intr, views))
}

fn bench_rig(c: &mut Criterion) {
    let (intr, views) = match rig_scene() {
        Ok(scene) => scene,
        Err(e) => {
            eprintln!("pnp bench: {e}");
            return;
        }
    };
    let rig: Vec<RigView<'_>> = views
        .iter()
        .map(|(correspondences, camera)| RigView { correspondences, intrinsics: intr, camera_from_rig: *camera })
        .collect();
    let Ok(solver) = PnpSolver::new(PnpConfig::default()) else { return };
    c.bench_function("solve_rig/2_views_300_points", |b| b.iter(|| solver.solve_rig(black_box(&rig))));
    c.bench_function("solve/1_of_those_views", |b| b.iter(|| solver.solve(black_box(&views[0].0), &intr)));
}

criterion_group!(benches, bench, bench_rig);
criterion_main!(benches);
