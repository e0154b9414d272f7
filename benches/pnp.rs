//! rayemb-pnp benchmarks on the reference PnP problems (`tests/fixtures/pnp`): EPnP, the
//! Levenberg-Marquardt polish, and the robust solver at high, medium and low inlier ratios.
//!
//! ```text
//! cargo bench --bench pnp
//! ```

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use rayemb::pnp::{Correspondences, Intrinsics, PnpConfig, PnpSolver, Sampling, epnp, refine_pose};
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

criterion_group!(benches, bench);
criterion_main!(benches);
