//! Registration speed with the shipped phantom weights and the paper's settings: one whole
//! `Registration::register` of a 256 x 256 X-ray (landmarks, PnP, refinement), and the stages
//! without refinement. Preparing the CT (templates, points, refinement volumes: about a minute
//! on 2 cores, once per CT) happens before the timing; `register_eval` reports it
//! (`prepare_ms`).
//!
//! `registration/register_views_pair` registers two views 90 degrees apart together
//! (`Registration::register_views`) beside `registration/register` of one of them, so that their
//! ratio is what a second view costs.
//!
//! `prepare/*` times a whole preparation (`PreparedCt::new`: templates rendered and embedded,
//! points, refinement volumes) of the phantom on a 4 x 4 template grid, with the templates
//! embedded with the weights' shift ensemble and without one
//! (`PrepareConfig::template_ensemble`), so that their ratio shows what the ensemble costs.
//!
//! ```text
//! cargo bench --bench registration
//! ```

use criterion::{Criterion, criterion_group, criterion_main};
use rayemb::drr::{HuConversion, Phantom, Renderer, Siddon};
use rayemb::embed::{ShiftEnsemble, Weights};
use rayemb::geom::{CArmPose, Camera, Detector, TemplateGrid};
use rayemb::prepared::PreparedCt;
use rayemb::{Registration, RegistrationConfig, View, Xray};

fn or_die<T, E: std::fmt::Display>(r: Result<T, E>, what: &str) -> T {
    r.unwrap_or_else(|e| panic!("{what}: {e}"))
}

fn registration(c: &mut Criterion) {
    let path = rayemb_dev::repo_root().join("weights/phantoms.safetensors");
    let weights = or_die(Weights::load(&path), "weights");
    let phantom = or_die(Phantom::builder().build(), "phantom");
    let density = or_die(HuConversion::diffdrr().with_bone_multiplier(2.0).apply(phantom.hu()), "density");
    let det = or_die(Detector::square(256, 300.0, 1020.0), "detector");
    let truth = CArmPose::new(0.4, -0.19, 0.07, 880.0, density.center()).world_to_camera();
    let xray = or_die(Siddon::default().render(&density, &Camera::new(det, truth)), "x-ray");
    let mut group = c.benchmark_group("registration");
    group.sample_size(10);
    for (name, config) in [
        ("register", RegistrationConfig::default()),
        ("register_without_refinement", RegistrationConfig::default().without_refinement()),
    ] {
        let reg =
            or_die(Registration::new(weights.clone(), phantom.hu(), &phantom.bone_mask(), &det, config), "prepare");
        group.bench_function(name, |b| b.iter(|| or_die(reg.register(&xray), "register")));
        if name == "register" {
            // The CT's centre at the isocentre; two shots of one C-arm, at RAO and LAO 45 degrees.
            let ct_to_rig = rayemb::geom::Pose::new(Default::default(), -density.center().coords);
            let views: Vec<View> = [(-0.78, 0.05), (0.78, -0.03)]
                .map(|(lao, cra)| {
                    let camera_from_rig = View::c_arm_camera(lao, cra, 880.0);
                    let camera = Camera::new(det, ct_to_rig.then(&camera_from_rig));
                    let x = or_die(Siddon::default().render(&density, &camera), "x-ray");
                    View::new(Xray::new(x), det, camera_from_rig)
                })
                .into();
            group.bench_function("register_views_pair", |b| {
                b.iter(|| or_die(reg.register_views(&views), "register_views"))
            });
        }
    }
    group.finish();
}

fn prepare(c: &mut Criterion) {
    let path = rayemb_dev::repo_root().join("weights/phantoms.safetensors");
    let weights = or_die(Weights::load(&path), "weights");
    let phantom = or_die(Phantom::builder().build(), "phantom");
    let det = or_die(Detector::square(256, 300.0, 1020.0), "detector");
    let bone = phantom.bone_mask();
    let grid = TemplateGrid::default().with_steps(4, 4);
    let mut group = c.benchmark_group("prepare");
    group.sample_size(10);
    for (name, ensemble) in
        [("template_ensemble_default", None), ("template_ensemble_none", Some(ShiftEnsemble::none()))]
    {
        let mut config = RegistrationConfig::default().with_templates(grid);
        config.prepare.template_ensemble = ensemble;
        group.bench_function(name, |b| {
            b.iter(|| or_die(PreparedCt::new(&weights, phantom.hu(), &bone, &det, &config), "prepare"))
        });
    }
    group.finish();
}

criterion_group!(benches, registration, prepare);
criterion_main!(benches);
