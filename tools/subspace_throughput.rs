//! Throughput of the correspondence search on the paper-sized workload.
//!
//! Builds a seeded synthetic workload (`rayemb::subspace::synthetic`: a smooth random 224 x 224
//! embedding map with D = 32, 3000 points whose template embeddings are noisy copies of the
//! embedding at a random true pixel, a pool of 12 candidate templates per point), then times, as
//! the median of `--reps` runs:
//! - `ms`: the exhaustive pass (`search`) of the 3000 round-0 subspaces (T = 4), peaks included;
//! - `tta_ms`: 10 rounds of test-time augmentation (`augment`) of the top 600: random template
//!   subsets, SVDs, one stacked exhaustive pass, best round per point;
//! - `c2f_ms`: coarse-to-fine (`downsample` + `coarse_to_fine`) over the same 3000 subspaces, and
//!   `c2f_within_1px`, the fraction of its peaks within 1 px (Euclidean, between argmax pixels)
//!   of the exhaustive ones;
//! - `naive_ms`: the paper's formulation (`naive_search`: 32 x 32 projector per point, `P e`,
//!   cosine) on the same subsets (`--naive-reps` runs, default 1);
//! - `gflops`: the useful FLOP rate of the exhaustive pass, `pixels * sum_i r_i * (2 D + 2) / ms`;
//! - `gemm_peak_gflops`: faer's f32 matmul rate on 1024 x 1024 x 1024 with `Par::rayon(0)`.
//!
//! The last line printed is one JSON object with these fields.
//!
//! `cargo run --release --example subspace_throughput [-- --reps 7]`
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::time::Instant;

use clap::Parser;
use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, Par};
use rayemb::subspace::naive::naive_search;
use rayemb::subspace::{
    CoarseToFineConfig, Correspondence, SearchConfig, SubspaceSet, SyntheticConfig, SyntheticWorkload, TtaConfig,
    augment, choose_subsets, coarse_to_fine, search, top_k,
};
use serde::Serialize;

#[derive(Parser)]
#[command(about = "Throughput of the RayEmb correspondence search on the paper-sized workload")]
struct Args {
    /// 3D points.
    #[arg(long, default_value_t = 3000)]
    points: usize,
    /// Image side in pixels.
    #[arg(long, default_value_t = 224)]
    size: usize,
    /// Points kept for test-time augmentation.
    #[arg(long, default_value_t = 600)]
    top_k: usize,
    /// Augmentation rounds.
    #[arg(long, default_value_t = 10)]
    rounds: usize,
    /// Timed repetitions of each fast measurement (the median is reported).
    #[arg(long, default_value_t = 5)]
    reps: usize,
    /// Timed repetitions of the naive baseline.
    #[arg(long, default_value_t = 1)]
    naive_reps: usize,
    /// Seed of the workload and of the template subsets.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Gaussian blur (pixels) that makes the random embedding field smooth.
    #[arg(long, default_value_t = 3.0)]
    smoothness: f64,
    /// Relative noise of the template embeddings.
    #[arg(long, default_value_t = 0.5)]
    template_noise: f64,
    /// Downsampling factor of the coarse-to-fine search.
    #[arg(long, default_value_t = 2)]
    c2f_factor: usize,
    /// Candidates refined per point by the coarse-to-fine search.
    #[arg(long, default_value_t = 4)]
    c2f_candidates: usize,
}

#[derive(Serialize)]
struct Report {
    points: usize,
    pixels: usize,
    ms: f64,
    tta_ms: f64,
    c2f_ms: f64,
    c2f_within_1px: f64,
    naive_ms: f64,
    gflops: f64,
    gemm_peak_gflops: f64,
}

/// Runs `f` once to warm up, then `reps` times; returns the median in ms, the samples and the
/// last result.
fn time<T>(reps: usize, mut f: impl FnMut() -> T) -> (f64, Vec<f64>, T) {
    let mut out = f();
    let mut samples = Vec::with_capacity(reps);
    for _ in 0..reps.max(1) {
        let t = Instant::now();
        out = f();
        samples.push(t.elapsed().as_secs_f64() * 1e3);
    }
    let mut sorted = samples.clone();
    sorted.sort_by(f64::total_cmp);
    (sorted[sorted.len() / 2], samples, out)
}

fn fmt(samples: &[f64]) -> String {
    samples.iter().map(|s| format!("{s:.1}")).collect::<Vec<_>>().join(", ")
}

fn main() {
    let args = Args::parse();
    let t = Instant::now();
    let config = SyntheticConfig::default()
        .with_size(args.size, args.size)
        .with_points(args.points)
        .with_smoothness(args.smoothness)
        .with_template_noise(args.template_noise)
        .with_seed(args.seed);
    let w = SyntheticWorkload::generate(&config).expect("workload");
    let pixels = w.map.pixels();
    println!(
        "workload: {} points, {} x {} x D = {}, smoothness {} px, template noise {}, pool of {} templates, made in {:.0} ms; rayon threads: {}",
        args.points,
        args.size,
        args.size,
        config.dim,
        config.smoothness,
        config.template_noise,
        config.templates,
        t.elapsed().as_secs_f64() * 1e3,
        rayon::current_num_threads()
    );

    // faer's large f32 matmul, measured in the same run.
    let n = 1024;
    let a = Mat::<f32>::from_fn(n, n, |i, j| ((i * 7 + j * 3) % 11) as f32 * 0.1);
    let b = Mat::<f32>::from_fn(n, n, |i, j| ((i * 5 + j * 2) % 13) as f32 * 0.1);
    let mut c = Mat::<f32>::zeros(n, n);
    let (gemm_ms, gemm_samples, ()) =
        time(4 * args.reps, || matmul(c.as_mut(), Accum::Replace, a.as_ref(), b.as_ref(), 1.0f32, Par::rayon(0)));
    let gemm_peak_gflops = 2.0 * (n * n * n) as f64 / (gemm_ms * 1e-3) / 1e9;
    println!("faer matmul {n}^3 f32: median {gemm_ms:.2} ms = {gemm_peak_gflops:.0} GFLOPS ({})", fmt(&gemm_samples));

    // Round 0: T = 4 random visible templates per point.
    let tta = TtaConfig::default().with_top_k(args.top_k).with_rounds(args.rounds).with_seed(args.seed);
    let all: Vec<usize> = (0..args.points).collect();
    let (subsets, _) = choose_subsets(&w.bank, &all, 0, 0, false, &tta).expect("subsets");
    let (svd_ms, _, set) = time(args.reps, || SubspaceSet::from_bank(&w.bank, &subsets).expect("subspaces"));
    println!("round-0 subspaces (faer thin SVD, {} points): median {svd_ms:.1} ms", set.len());

    let search_config = SearchConfig::default();
    let (ms, samples, peaks) = time(args.reps, || search(&w.map, &set, &search_config).expect("search"));
    let flops = set.useful_flops(pixels);
    let gflops = flops / (ms * 1e-3) / 1e9;
    println!(
        "exhaustive: median {ms:.1} ms ({}), {:.1} GFLOP useful -> {gflops:.0} GFLOPS = {:.0}% of faer's matmul",
        fmt(&samples),
        flops / 1e9,
        100.0 * gflops / gemm_peak_gflops
    );
    let near = peaks
        .iter()
        .zip(&w.truth)
        .filter(|(p, t)| p.is_some_and(|p| p.row.abs_diff(t.0) <= 2 && p.col.abs_diff(t.1) <= 2))
        .count();
    println!("exhaustive peaks within 2 px (per axis) of the planted pixel: {near} / {}", args.points);

    // Test-time augmentation of the top k.
    let seeds: Vec<Correspondence> = top_k(&peaks, args.top_k)
        .into_iter()
        .map(|point| Correspondence { point, round: 0, peak: peaks[point].expect("valid") })
        .collect();
    let (tta_ms, samples, best) = time(args.reps, || augment(&w.map, &w.bank, &seeds, &tta).expect("tta"));
    let improved = best.iter().filter(|c| c.round > 0).count();
    println!(
        "tta: {} points x {} rounds: median {tta_ms:.1} ms ({}); a later round won for {improved} points",
        seeds.len(),
        args.rounds,
        fmt(&samples)
    );
    println!("exhaustive + tta: {:.1} ms", ms + tta_ms);

    // Coarse-to-fine over the same subspaces.
    let c2f = CoarseToFineConfig::default().with_factor(args.c2f_factor).with_candidates(args.c2f_candidates);
    let (c2f_ms, samples, fast) = time(args.reps, || {
        let coarse = w.map.downsample(c2f.factor).expect("downsample");
        coarse_to_fine(&w.map, &coarse, &set, &c2f).expect("c2f")
    });
    let (mut within, mut valid, mut same) = (0usize, 0usize, 0usize);
    for (f, e) in fast.iter().zip(&peaks) {
        if let (Some(f), Some(e)) = (f, e) {
            valid += 1;
            let (dr, dc) = (f.row as f64 - e.row as f64, f.col as f64 - e.col as f64);
            within += usize::from(dr * dr + dc * dc <= 1.0);
            same += usize::from((f.row, f.col) == (e.row, e.col));
        }
    }
    let c2f_within_1px = within as f64 / valid.max(1) as f64;
    println!(
        "coarse-to-fine (factor {}, {} candidates): median {c2f_ms:.1} ms ({}); same pixel {same} / {valid}, within 1 px {within} / {valid}",
        c2f.factor,
        c2f.candidates,
        fmt(&samples)
    );

    // The paper's formulation on the same subsets.
    let (naive_ms, samples, naive) = time(args.naive_reps, || naive_search(&w.map, &w.bank, &subsets).expect("naive"));
    let agree = naive
        .iter()
        .zip(&peaks)
        .filter(|(n, p)| match (n, p) {
            (Some((flat, _)), Some(p)) => *flat == p.row * w.map.width() + p.col,
            (None, None) => true,
            _ => false,
        })
        .count();
    println!(
        "naive (P = F F^+, P e, cosine): median {naive_ms:.0} ms ({}); same argmax as the fast search for {agree} / {}; speed-up {:.1}x",
        fmt(&samples),
        args.points,
        naive_ms / ms
    );

    let report = Report {
        points: args.points,
        pixels,
        ms: round(ms),
        tta_ms: round(tta_ms),
        c2f_ms: round(c2f_ms),
        c2f_within_1px: (c2f_within_1px * 1e4).round() / 1e4,
        naive_ms: round(naive_ms),
        gflops: round(gflops),
        gemm_peak_gflops: round(gemm_peak_gflops),
    };
    println!("{}", serde_json::to_string(&report).expect("json"));
}

fn round(x: f64) -> f64 {
    (x * 10.0).round() / 10.0
}
