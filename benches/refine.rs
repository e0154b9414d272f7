//! Pose-refinement speed: one iteration (DRR with its pose Jacobian, multi-scale NCC with its
//! pixel gradient, the pose gradient) at each resolution of the default schedule and at full
//! resolution, one whole default refinement of an eval-dev view, and the search over poses
//! (`Refiner::search` over the template grid's 972 candidates) and the tile check's parts, on the example CT
//! (`data/cxr.nii.gz`, from `scripts/fetch-example-ct`; skipped with a message when missing).
//!
//! ```text
//! cargo bench --bench refine
//! ```

use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use rayemb::drr::nalgebra::Point3;
use rayemb::drr::{HuConversion, Volume};
use rayemb::drr::{Renderer, Siddon};
use rayemb::geom::{Camera, TemplateGrid};
use rayemb::image::Image;
use rayemb::refine::{
    MarchVolume, PoseSearch, RayMarcher, RefineConfig, Refiner, Similarity, SimilarityWorkspace, TileAlignment,
    pose_gradient, tile_alignment,
};
use rayemb_dev::eval_dev::{EvalDev, perturbed_pose};

fn binned(img: &Image, b: usize) -> Vec<f32> {
    let (h, w) = (img.height() / b, img.width() / b);
    let mut out = vec![0f32; h * w];
    for r in 0..h * b {
        for c in 0..w * b {
            out[(r / b) * w + c / b] += img.data()[r * img.width() + c] / (b * b) as f32;
        }
    }
    out
}

fn iteration(c: &mut Criterion, density: &Volume<f32>, camera: &Camera, xray: &Image) {
    let mut group = c.benchmark_group("refine/iteration");
    group.sample_size(10);
    // (image binning, volume factors, step mm): the default schedule's levels, then full size.
    for (b, f, step) in [(8usize, [8usize, 8, 4], 5.0), (4, [4, 4, 2], 2.5), (2, [2, 2, 1], 1.5), (1, [1, 1, 1], 1.0)] {
        let vol = match density
            .downsample(f)
            .map_err(|e| e.to_string())
            .and_then(|v| MarchVolume::new(&v).map_err(|e| e.to_string()))
        {
            Ok(v) => v,
            Err(e) => panic!("volume: {e}"),
        };
        let size = xray.height() / b;
        let cam = match camera.detector().rescaled(size, size) {
            Ok(d) => camera.with_detector(d),
            Err(e) => panic!("{e}"),
        };
        let y = binned(xray, b);
        let n = size * size;
        let (mut v, mut j, mut g) = (vec![0f32; n], vec![[0f32; 6]; n], vec![0.0; n]);
        let mut ws = SimilarityWorkspace::new(size, size);
        let sim = Similarity::default();
        let rm = match RayMarcher::default().with_step_mm(step) {
            Ok(r) => r,
            Err(e) => panic!("{e}"),
        };
        let pivot: Point3<f64> = cam.world_to_camera().apply(&density.center());
        let id = format!("{size}px_vol{}x{}x{}_step{step}", f[0], f[1], f[2]);
        group.bench_function(BenchmarkId::new("render_similarity_gradient", &id), |bench| {
            bench.iter(|| {
                let ok = rm.render_into(&vol, &cam, &pivot, None, &mut v, Some(&mut j)).is_ok()
                    && sim.evaluate_with(&mut ws, &v, &y, size, size, Some(&mut g)).is_ok();
                (ok, pose_gradient(&g, &j).ok())
            })
        });
        group.bench_function(BenchmarkId::new("render_only", &id), |bench| {
            bench.iter(|| rm.render_into(&vol, &cam, &pivot, None, &mut v, None).is_ok())
        });
        group.bench_function(BenchmarkId::new("similarity_gradient_only", &id), |bench| {
            bench.iter(|| sim.evaluate_with(&mut ws, &v, &y, size, size, Some(&mut g)).is_ok())
        });
    }
    group.finish();
}

fn refine(c: &mut Criterion) {
    let ct_path = rayemb_dev::example_ct_path("cxr.nii.gz");
    let density = match Volume::from_nifti(&ct_path)
        .map_err(|e| e.to_string())
        .and_then(|ct| HuConversion::diffdrr().with_bone_multiplier(2.0).apply(&ct).map_err(|e| e.to_string()))
    {
        Ok(d) => d,
        Err(e) => {
            eprintln!("skipping ({}): {e}; run scripts/fetch-example-ct", ct_path.display());
            return;
        }
    };
    let case = match EvalDev::open(rayemb_dev::repo_root().join("tests/fixtures/eval-dev")).and_then(|s| s.load(0)) {
        Ok(c) => c,
        Err(e) => panic!("eval-dev fixture: {e}"),
    };
    iteration(c, &density, &case.camera, &case.image);
    let refiner = match Refiner::new(&density, RefineConfig::default()) {
        Ok(r) => r,
        Err(e) => panic!("{e}"),
    };
    let start = case.camera.with_pose(perturbed_pose(
        case.camera.world_to_camera(),
        &density.center(),
        5f64.to_radians(),
        15.0,
        0,
    ));
    let mut group = c.benchmark_group("refine/view");
    group.sample_size(10);
    group.bench_function("default_256px_case000", |b| b.iter(|| refiner.refine(&case.image, &start).ok()));
    // The registration's default refinement (a third level at 128 px, gradient NCC, the check
    // similarity and its sharpness at the end).
    let precise = match Refiner::new(&density, RefineConfig::precise()) {
        Ok(r) => r,
        Err(e) => panic!("{e}"),
    };
    group.bench_function("precise_256px_case000", |b| b.iter(|| precise.refine(&case.image, &start).ok()));
    // The same with 6 Newton steps at the finest level in place of 15 Adam steps.
    let newton = match Refiner::new(&density, RefineConfig::newton_finish()) {
        Ok(r) => r,
        Err(e) => panic!("{e}"),
    };
    group.bench_function("newton_finish_256px_case000", |b| b.iter(|| newton.refine(&case.image, &start).ok()));
    group.finish();

    // The search over poses of `RegistrationConfig::search_starts`' default: the paper's 18 x 18
    // template grid, each view rolled by -7, 0 and 7 degrees (972 candidates), at 32 px.
    let candidates = match rayemb::SearchStarts::default().candidates(&TemplateGrid::default(), density.center()) {
        Ok(c) => c,
        Err(e) => panic!("{e}"),
    };
    let mut group = c.benchmark_group("refine/search");
    group.sample_size(10);
    group.bench_function("972_candidates_32px_case000", |b| {
        b.iter(|| precise.search(&case.image, None, case.camera.detector(), &candidates, &PoseSearch::default()).ok())
    });
    group.finish();

    // The tile check of `RegistrationConfig::alignment_check` at the true pose: its DRR at the
    // 256 px working resolution (Siddon, as the registration renders it; here of the density,
    // where the registration renders the templates' block-averaged attenuation), the mask of
    // the pixels the refinement compares, and the tile matching.
    let tiles = TileAlignment::default();
    let drr = match Siddon::default().render(&density, &case.camera) {
        Ok(d) => d,
        Err(e) => panic!("{e}"),
    };
    let mut group = c.benchmark_group("refine/tile_check");
    group.sample_size(10);
    group.bench_function("drr_256px_case000", |b| b.iter(|| Siddon::default().render(&density, &case.camera).ok()));
    group.bench_function("mask_256px_case000", |b| b.iter(|| precise.comparison_mask(&case.camera, None).ok()));
    group.bench_function("tiles_256px_case000", |b| b.iter(|| tile_alignment(&drr, &case.image, None, &tiles).ok()));
    group.finish();
}

criterion_group!(benches, refine);
criterion_main!(benches);
