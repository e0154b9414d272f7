//! rayemb-pnp benchmarks on the reference PnP problems (`tests/fixtures/pnp`): EPnP, the
//! Levenberg-Marquardt polish, and the robust solver at high, medium and low inlier ratios.
//!
//! ```text
//! cargo bench --bench pnp
//! ```

use std::hint::black_box;
use std::path::{Path, PathBuf};

use criterion::{Criterion, criterion_group, criterion_main};
use nalgebra::{Matrix3, Point2, Point3};
use rayemb::pnp::{Correspondences, Intrinsics, PnpConfig, PnpSolver, Sampling, epnp, refine_pose};

type Error = Box<dyn std::error::Error>;

struct Case {
    all: Correspondences,
    inliers: Correspondences,
    intrinsics: Intrinsics,
}

fn npy(path: &Path) -> Result<Vec<f64>, Error> {
    let bytes = std::fs::read(path)?;
    Ok(npyz::NpyFile::new(&bytes[..])?.into_vec()?)
}

fn load(name: &str) -> Result<Case, Error> {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/pnp").join(name);
    let json: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(dir.join("case.json"))?)?;
    let k = Matrix3::from_fn(|r, c| json["K"][r][c].as_f64().unwrap_or(f64::NAN));
    let points: Vec<_> =
        npy(&dir.join("points3d.npy"))?.chunks_exact(3).map(|c| Point3::new(c[0], c[1], c[2])).collect();
    let pixels: Vec<_> = npy(&dir.join("points2d.npy"))?.chunks_exact(2).map(|c| Point2::new(c[0], c[1])).collect();
    let bytes = std::fs::read(dir.join("inlier_truth.npy"))?;
    let mask: Vec<bool> = npyz::NpyFile::new(&bytes[..])?.into_vec()?;
    let keep: Vec<usize> = (0..points.len()).filter(|i| mask[*i]).collect();
    let inliers = Correspondences::new(
        &keep.iter().map(|i| points[*i]).collect::<Vec<_>>(),
        &keep.iter().map(|i| pixels[*i]).collect::<Vec<_>>(),
    )?;
    // Scores for PROSAC: the true inliers first, as a good similarity would rank them.
    let scores: Vec<f64> =
        mask.iter().enumerate().map(|(i, m)| f64::from(u8::from(*m)) + 1e-4 * (i % 7) as f64).collect();
    Ok(Case {
        all: Correspondences::new(&points, &pixels)?.with_scores(&scores)?,
        inliers,
        intrinsics: Intrinsics::from_matrix(&k)?,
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
