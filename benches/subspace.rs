//! Criterion benchmarks of the correspondence search on the paper-sized workload: 3000 points,
//! T = 4, D = 32, 224 x 224 pixels (the seeded smooth synthetic workload of
//! `rayemb::subspace::synthetic`), the top 600 for 10 TTA rounds.
//!
//! `cargo bench --bench subspace` (add `-- exhaustive` to run one group). The example
//! `subspace_throughput` prints the same numbers as one JSON line.
#![allow(clippy::unwrap_used, clippy::expect_used, missing_docs)]

use std::hint::black_box;

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, Par};
use rayemb::subspace::naive::naive_search;
use rayemb::subspace::{
    CoarseToFineConfig, Correspondence, SearchConfig, SearchScratch, SubspaceSet, SyntheticConfig, SyntheticWorkload,
    TemplateSubsets, TtaConfig, augment, choose_subsets, coarse_to_fine_into, search, search_into, top_k,
};

struct Workload {
    w: SyntheticWorkload,
    subsets: TemplateSubsets,
    set: SubspaceSet,
    seeds: Vec<Correspondence>,
    tta: TtaConfig,
}

fn workload() -> Workload {
    let w = SyntheticWorkload::generate(&SyntheticConfig::default()).unwrap();
    let tta = TtaConfig::default();
    let all: Vec<usize> = (0..w.bank.points()).collect();
    let (subsets, _) = choose_subsets(&w.bank, &all, 0, 0, false, &tta).unwrap();
    let set = SubspaceSet::from_bank(&w.bank, &subsets).unwrap();
    let peaks = search(&w.map, &set, &SearchConfig::default()).unwrap();
    let seeds = top_k(&peaks, tta.top_k)
        .into_iter()
        .map(|point| Correspondence { point, round: 0, peak: peaks[point].unwrap() })
        .collect();
    Workload { w, subsets, set, seeds, tta }
}

fn benches(c: &mut Criterion) {
    let wl = workload();
    let (map, set) = (&wl.w.map, &wl.set);
    let mut group = c.benchmark_group("subspace");
    group.sample_size(10);

    let config = SearchConfig::default();
    let mut scratch = SearchScratch::new();
    scratch.reserve(map, set, &config).unwrap();
    let mut out = vec![None; set.len()];
    // Useful FLOPs: pixels * sum_i r_i * (2 D + 2).
    group.throughput(Throughput::Elements(set.useful_flops(map.pixels()) as u64));
    group.bench_function("exhaustive_3000_points_flops", |b| {
        b.iter(|| search_into(map, set, &config, &mut scratch, &mut out).unwrap())
    });

    group.throughput(Throughput::Elements(wl.seeds.len() as u64 * wl.tta.rounds as u64));
    group.bench_function("tta_600_points_x10_rounds", |b| {
        b.iter(|| augment(map, &wl.w.bank, black_box(&wl.seeds), &wl.tta).unwrap())
    });

    let c2f = CoarseToFineConfig::default();
    let coarse = map.downsample(c2f.factor).unwrap();
    let mut c2f_scratch = SearchScratch::new();
    c2f_scratch.reserve(&coarse, set, &c2f.coarse).unwrap();
    group.throughput(Throughput::Elements(set.len() as u64));
    group.bench_function("coarse_to_fine_3000_points", |b| {
        b.iter(|| {
            let coarse = map.downsample(c2f.factor).unwrap();
            coarse_to_fine_into(map, &coarse, set, &c2f, &mut c2f_scratch, &mut out).unwrap()
        })
    });

    group.bench_function("subspaces_3000_points_svd", |b| {
        b.iter(|| SubspaceSet::from_bank(&wl.w.bank, black_box(&wl.subsets)).unwrap())
    });

    // The paper's formulation is ~10x slower: benchmark a tenth of the points.
    let tenth = TemplateSubsets::from_lists(
        &wl.w.bank,
        &(0..300).map(|i| (i, wl.subsets.get(i).1.to_vec())).collect::<Vec<_>>(),
    )
    .unwrap();
    group.throughput(Throughput::Elements(300));
    group.bench_function("naive_300_points", |b| b.iter(|| naive_search(map, &wl.w.bank, black_box(&tenth)).unwrap()));

    let n = 1024;
    let a = Mat::<f32>::from_fn(n, n, |i, j| ((i * 7 + j * 3) % 11) as f32 * 0.1);
    let bm = Mat::<f32>::from_fn(n, n, |i, j| ((i * 5 + j * 2) % 13) as f32 * 0.1);
    let mut cm = Mat::<f32>::zeros(n, n);
    group.throughput(Throughput::Elements(2 * (n * n * n) as u64));
    group.bench_function("faer_matmul_1024_flops", |b| {
        b.iter(|| matmul(cm.as_mut(), Accum::Replace, a.as_ref(), bm.as_ref(), 1.0f32, Par::rayon(0)))
    });
    group.finish();
}

criterion_group!(subspace, benches);
criterion_main!(subspace);
