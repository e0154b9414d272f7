//! One `Registration` shared by 8 threads registering 200 X-rays, as navigation software keeps
//! one per CT and calls it from several threads: every pose bit-identical to the one a single
//! thread finds, no panic, and memory flat (the resident set after 100 and 160 registrations,
//! all threads busy, within 64 MiB of the one after the first 40). Slow, so ignored; CI runs it with `--ignored`:
//!
//! ```text
//! cargo test --release --test soak -- --ignored --nocapture
//! ```

use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Instant;

use rayemb::drr::{HuConversion, Phantom, Renderer, Siddon};
use rayemb::embed::Weights;
use rayemb::geom::{CArmPose, Camera, Detector, Pose, TemplateGrid};
use rayemb::{Registration, RegistrationConfig, Xray};

const THREADS: usize = 8;
const REGISTRATIONS: usize = 200;
/// Distinct X-rays, each registered `REGISTRATIONS / VIEWS` times.
const VIEWS: usize = 20;

#[test]
#[ignore = "a soak of 200 registrations on 8 threads (about a minute in release); CI runs it with --ignored"]
fn one_registration_shared_by_eight_threads_gives_the_single_threaded_poses() {
    let phantom = Phantom::builder().build().unwrap_or_else(|e| panic!("{e}"));
    let path = rayemb_dev::repo_root().join("weights/phantoms.safetensors");
    let weights = Weights::load(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let detector = Detector::square(128, 300.0, 1020.0).unwrap_or_else(|e| panic!("{e}"));
    let config =
        RegistrationConfig::default().with_templates(TemplateGrid::default().with_steps(4, 4)).with_points(400);
    let reg = Registration::new(weights, phantom.hu(), &phantom.bone_mask(), &detector, config)
        .unwrap_or_else(|e| panic!("{e}"));
    let density =
        HuConversion::diffdrr().with_bone_multiplier(2.0).apply(phantom.hu()).unwrap_or_else(|e| panic!("{e}"));
    let xrays: Vec<Xray> = (0..VIEWS)
        .map(|v| {
            let t = v as f64 / VIEWS as f64;
            let pose = CArmPose::new(0.6 * t - 0.3, 0.2 - 0.3 * t, 0.05, 860.0 + 20.0 * t, density.center());
            let image = Siddon::default().render(&density, &Camera::new(detector, pose.world_to_camera()));
            Xray::new(image.unwrap_or_else(|e| panic!("{e}")))
        })
        .collect();

    let t = Instant::now();
    let alone: Vec<Pose> =
        xrays.iter().map(|x| reg.register_xray(x).unwrap_or_else(|e| panic!("{e}")).pose()).collect();
    let single_s = t.elapsed().as_secs_f64();

    let next = AtomicUsize::new(0);
    let found: Mutex<Vec<(usize, Pose)>> = Mutex::new(Vec::with_capacity(REGISTRATIONS));
    // The resident set after 40, 100 and 160 registrations.
    let resident = Mutex::new(Vec::new());
    let t = Instant::now();
    std::thread::scope(|s| {
        for _ in 0..THREADS {
            s.spawn(|| {
                loop {
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    if i >= REGISTRATIONS {
                        break;
                    }
                    let pose = reg.register_xray(&xrays[i % VIEWS]).unwrap_or_else(|e| panic!("{e}")).pose();
                    let mut f = found.lock().unwrap_or_else(|e| e.into_inner());
                    f.push((i, pose));
                    if [40, 100, 160].contains(&f.len()) {
                        resident.lock().unwrap_or_else(|e| e.into_inner()).push(rayemb_dev::resident_bytes());
                    }
                }
            });
        }
    });
    let threaded_s = t.elapsed().as_secs_f64();
    let found = found.into_inner().unwrap_or_else(|e| e.into_inner());
    assert_eq!(found.len(), REGISTRATIONS);
    let differ = found.iter().filter(|(i, pose)| *pose != alone[i % VIEWS]).count();
    let resident: Vec<u64> =
        resident.into_inner().unwrap_or_else(|e| e.into_inner()).into_iter().flatten().map(|b| b >> 20).collect();
    eprintln!(
        "{VIEWS} views alone in {single_s:.1} s; {REGISTRATIONS} on {THREADS} threads in {threaded_s:.1} s; \
         {differ} poses differ; resident after 40, 100 and 160 registrations: {resident:?} MiB"
    );
    assert_eq!(differ, 0, "poses on threads differ from the single-threaded ones");
    if let [first, later @ ..] = resident.as_slice() {
        assert!(later.iter().all(|m| *m < first + 64), "memory grew: {resident:?} MiB");
    }
}
