//! DRR rendering speed: Siddon and trilinear at 128 x 128 and 256 x 256, on the example CT
//! (512 x 512 x 133, `data/cxr.nii.gz` from `scripts/fetch-example-ct`) and on the phantom.
//!
//! ```text
//! cargo bench --bench drr
//! ```
//! The example-CT groups are skipped (with a message) when the CT has not been fetched.

use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use rayemb::drr::{HuConversion, Phantom, Renderer, Siddon, Trilinear, Volume};
use rayemb::geom::{CArmPose, Camera, Detector};

fn views(volume: &Volume<f32>) -> Vec<(&'static str, CArmPose)> {
    let iso = volume.center();
    vec![("ap", CArmPose::ap(850.0, iso)), ("oblique", CArmPose::new(0.6, 0.3, 0.1, 850.0, iso))]
}

fn bench_volume(c: &mut Criterion, name: &str, volume: &Volume<f32>) {
    let mut group = c.benchmark_group(format!("drr/{name}"));
    group.sample_size(20);
    for size in [128usize, 256] {
        for (view_name, view) in views(volume) {
            let camera = match Detector::square(size, 300.0, 1020.0) {
                Ok(d) => Camera::new(d, view.world_to_camera()),
                Err(e) => panic!("detector: {e}"),
            };
            let id = format!("{view_name}/{size}");
            group.bench_with_input(BenchmarkId::new("siddon", &id), &camera, |b, cam| {
                b.iter(|| Siddon::default().render(volume, cam))
            });
            group.bench_with_input(BenchmarkId::new("trilinear_1mm", &id), &camera, |b, cam| {
                b.iter(|| Trilinear::default().render(volume, cam))
            });
            // Two volumes on one grid (the trainer's soft tissue and bone): two walks or one.
            let half = volume.map(|v| 0.5 * v);
            group.bench_with_input(BenchmarkId::new("siddon_two_renders", &id), &camera, |b, cam| {
                b.iter(|| (Siddon::default().render(volume, cam), Siddon::default().render(&half, cam)))
            });
            group.bench_with_input(BenchmarkId::new("siddon_render_pair", &id), &camera, |b, cam| {
                b.iter(|| Siddon::default().render_pair(volume, &half, cam))
            });
        }
    }
    group.finish();
}

fn drr(c: &mut Criterion) {
    let ct_path = rayemb_dev::example_ct_path("cxr.nii.gz");
    match Volume::from_nifti(&ct_path) {
        Ok(ct) => match HuConversion::diffdrr().apply(&ct) {
            Ok(density) => bench_volume(c, "example_ct_512x512x133", &density),
            Err(e) => eprintln!("skipping the example CT: {e}"),
        },
        Err(e) => eprintln!("skipping the example CT ({}): {e}; run scripts/fetch-example-ct", ct_path.display()),
    }
    match Phantom::builder().build().and_then(|p| p.attenuation()) {
        Ok(phantom) => bench_volume(c, "phantom_128x128x128", &phantom),
        Err(e) => eprintln!("phantom: {e}"),
    }
}

criterion_group!(benches, drr);
criterion_main!(benches);
