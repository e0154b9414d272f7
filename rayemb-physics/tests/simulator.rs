//! The simulator against what can be computed without it: the monochromatic DRR, a water
//! slab's transmission summed over the spectrum by hand, and the scatter and noise it was asked
//! for.
#![allow(clippy::unwrap_used, clippy::expect_used)] // helpers outside #[test] functions

use rayemb_drr::nalgebra::{Matrix4, Point3};
use rayemb_drr::{HuConversion, Phantom, Renderer, Siddon, Volume};
use rayemb_geom::{CArmPose, Camera, Detector};
use rayemb_physics::{
    Beam, Decomposition, DetectorPhysics, Display, Exposure, Grid, Material, MaterialCt, PhysicsConfig, Scatter, Shape,
    Spectrum, Tool, line_integrals, simulate,
};

fn phantom_ct(decomposition: Decomposition) -> (Volume<f32>, MaterialCt) {
    let hu = Phantom::builder().seed(2).dims([40, 40, 40]).build().unwrap().hu().clone();
    let ct = MaterialCt::new(&hu, decomposition).unwrap();
    (hu, ct)
}

/// A view whose 800 mm field shows the whole phantom and open field around it.
fn camera(size: usize, center: Point3<f64>) -> Camera {
    Camera::new(
        Detector::square(size, 800.0, 1020.0).unwrap(),
        CArmPose::new(0.4, -0.2, 0.1, 850.0, center).world_to_camera(),
    )
}

/// A quiet configuration: no scatter, noise, blur, heel or saturation, raw output.
fn quiet() -> PhysicsConfig {
    PhysicsConfig {
        scatter: None,
        exposure: Exposure { target_quanta: 1000.0, electronic_noise: 0.0, noise: false },
        detector: DetectorPhysics {
            blur_px: 0.0,
            saturation: None,
            heel: 0.0,
            vignetting: 0.0,
            ..DetectorPhysics::default()
        },
        display: Display::Raw,
        ..PhysicsConfig::default()
    }
}

#[test]
fn the_monochromatic_limit_is_the_physical_drr() {
    let (hu, ct) = phantom_ct(Decomposition::Water);
    let cam = camera(32, ct.center());
    for e in [40.0, 60.0, 100.0] {
        let li = line_integrals(&ct, &[], &cam, &Spectrum::monochromatic(e).unwrap(), 0.6).unwrap();
        let mu_water = Material::Water.linear_attenuation_mm(e).unwrap() as f32;
        let physical = HuConversion::Physical { mu_water, bone_threshold_hu: 1e9, bone_multiplier: 1.0 };
        let drr = Siddon::default().render(&physical.apply(&hu).unwrap(), &cam).unwrap();
        assert!(drr.max() > 1.0, "the view sees the phantom");
        for (a, b) in li.data().iter().zip(drr.data()) {
            assert!((a - b).abs() < 1e-4 * (1.0 + b), "{e} keV: {a} vs {b}");
        }
    }
    // With bone, monochromatic: the sum of each material's attenuation times its areal density.
    let (_, body) = phantom_ct(Decomposition::default());
    let li = line_integrals(&body, &[], &cam, &Spectrum::monochromatic(60.0).unwrap(), 0.6).unwrap();
    let channels = body.render(&cam).unwrap();
    for i in (0..32 * 32).step_by(37) {
        let expect: f64 = body
            .materials()
            .iter()
            .zip(&channels)
            .map(|(m, ch)| 0.1 * m.mass_attenuation(60.0).unwrap() * ch.data()[i] as f64)
            .sum();
        assert!((li.data()[i] as f64 - expect).abs() < 1e-4 * (1.0 + expect));
    }
}

#[test]
fn a_water_slab_transmits_what_the_spectrum_integral_says_and_the_beam_hardens() {
    // 200 mm of water (1 mm voxels, 0 HU) between source and a one-pixel detector on the axis.
    let affine = Matrix4::new_translation(&rayemb_drr::nalgebra::Vector3::new(-20.0, -20.0, -100.0));
    let slab = Volume::filled([41, 41, 200], 0.0f32, affine).unwrap();
    let ct = MaterialCt::new(&slab, Decomposition::Water).unwrap();
    // Looking down world z: the camera's z axis is world z.
    let view = rayemb_geom::RigidTransform::new(
        rayemb_drr::nalgebra::Rotation3::identity(),
        rayemb_drr::nalgebra::Vector3::new(0.5, 0.5, 600.0),
    );
    let cam = Camera::new(Detector::square(1, 1.0, 1200.0).unwrap(), view);
    let beam = Beam::default();
    let spectrum = beam.spectrum().unwrap();
    let transmission = (-line_integrals(&ct, &[], &cam, &spectrum, 0.6).unwrap().data()[0] as f64).exp();
    // By hand: sum over the bins of energy x photons x CsI absorption x exp(-mu_water 20 cm).
    let (mut behind, mut open) = (0.0, 0.0);
    for (e, n) in spectrum.energies().iter().zip(spectrum.photons()) {
        let eta = 1.0 - (-Material::CesiumIodide.mass_attenuation(*e).unwrap() * 4.51 * 0.06).exp();
        let w = e * n * eta;
        open += w;
        behind += w * (-Material::Water.mass_attenuation(*e).unwrap() * 1.0 * 20.0).exp();
    }
    let by_hand = behind / open;
    assert!((transmission - by_hand).abs() < 1e-4 * by_hand, "{transmission} vs {by_hand}");
    // 80 kV through 20 cm of water: about 2 % (an effective 0.19-0.2 /cm).
    assert!((0.01..0.04).contains(&transmission), "{transmission}");
    // Beam hardening: the effective attenuation per cm falls with depth, more for a beam with
    // less filtration.
    let mu_eff = |s: &Spectrum, t_cm: f64| -> f64 {
        let (mut b, mut o) = (0.0, 0.0);
        for (e, n) in s.energies().iter().zip(s.photons()) {
            let w = e * n;
            o += w;
            b += w * (-Material::Water.mass_attenuation(*e).unwrap() * t_cm).exp();
        }
        -(b / o).ln() / t_cm
    };
    let soft = Spectrum::tungsten(80.0).unwrap();
    let hardening = |s: &Spectrum| mu_eff(s, 2.0) / mu_eff(s, 20.0);
    assert!(hardening(&spectrum) > 1.03 && hardening(&soft) > hardening(&spectrum) + 0.05);
}

fn body_pixels(ct: &MaterialCt, cam: &Camera, beam: &Beam) -> Vec<bool> {
    let li = line_integrals(ct, &[], cam, &beam.spectrum().unwrap(), 0.6).unwrap();
    li.data().iter().map(|v| *v > 0.05).collect()
}

#[test]
fn scatter_has_the_ratio_asked_behind_the_body_and_none_without_one() {
    let (_, ct) = phantom_ct(Decomposition::default());
    let cam = camera(48, ct.center());
    let body = body_pixels(&ct, &cam, &Beam::default());
    assert!(body.iter().any(|b| *b) && body.iter().any(|b| !*b), "body and open field in view");
    for (spr, grid) in
        [(0.5, None), (2.0, None), (2.0, Some(Grid { primary_transmission: 0.7, scatter_transmission: 0.1 }))]
    {
        let config = PhysicsConfig {
            scatter: Some(Scatter { scatter_to_primary: spr, kernel_sigma_mm: 150.0, grid }),
            ..quiet()
        };
        let x = simulate(&ct, &cam, &config, 1).unwrap();
        let (s, p) = body
            .iter()
            .enumerate()
            .filter(|(_, b)| **b)
            .fold((0.0, 0.0), |(s, p), (i, _)| (s + x.scatter.data()[i] as f64, p + x.primary.data()[i] as f64));
        let asked = spr * grid.map_or(1.0, |g| g.scatter_transmission / g.primary_transmission);
        assert!((s / p - asked).abs() < 1e-3 * asked, "{spr}, {grid:?}: {}", s / p);
        assert!((x.record.scatter_to_primary_measured - asked).abs() < 1e-3 * asked);
        // The scatter is smooth: its largest pixel-to-pixel step is far below the primary's.
        let step = |im: &rayemb_image::Image| {
            im.data().windows(2).map(|w| (w[1] - w[0]).abs()).fold(0.0f32, f32::max) / im.max()
        };
        assert!(step(&x.scatter) < 0.25 * step(&x.primary));
    }
    // An empty field (air only) scatters nothing.
    let air = Volume::filled([10, 10, 10], -1000.0f32, Matrix4::identity()).unwrap();
    let air = MaterialCt::new(&air, Decomposition::default()).unwrap();
    let config = PhysicsConfig { scatter: Some(Scatter::default()), ..quiet() };
    let x = simulate(&air, &camera(16, air.center()), &config, 1).unwrap();
    assert!(x.scatter.max() < 1e-3 * x.primary.max(), "{}", x.scatter.max());
}

#[test]
fn noise_has_the_variance_of_the_dose_asked() {
    // An open field, long source distance: nearly flat; the central 32 x 32 pixels.
    let air = Volume::filled([4, 4, 4], -1000.0f32, Matrix4::identity()).unwrap();
    let air = MaterialCt::new(&air, Decomposition::default()).unwrap();
    let cam =
        Camera::new(Detector::square(96, 60.0, 1800.0).unwrap(), CArmPose::ap(1200.0, air.center()).world_to_camera());
    for (quanta, sigma_e) in [(400.0, 0.0), (5000.0, 0.0), (1000.0, 15.0)] {
        let config = PhysicsConfig {
            exposure: Exposure { target_quanta: quanta, electronic_noise: sigma_e, noise: true },
            ..quiet()
        };
        let x = simulate(&air, &cam, &config, 5).unwrap();
        let to_signal = x.record.full_scale / 65535.0;
        let px: Vec<f64> = (32..64)
            .flat_map(|r| (32..64).map(move |c| r * 96 + c))
            .map(|i| x.image.data()[i] as f64 * to_signal)
            .collect();
        let mean = px.iter().sum::<f64>() / px.len() as f64;
        let var = px.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (px.len() - 1) as f64;
        // Energy-integrating: variance = mean x (mean squared energy / mean energy) in units of
        // the mean detected energy, plus the electronic variance.
        let spectrum = Beam::default().spectrum().unwrap();
        let (mut q, mut qe, mut qe2) = (0.0, 0.0, 0.0);
        for (e, n) in spectrum.energies().iter().zip(spectrum.photons()) {
            let eta = 1.0 - (-Material::CesiumIodide.linear_attenuation_mm(*e).unwrap() * 0.6).exp();
            q += n * eta;
            qe += n * eta * e;
            qe2 += n * eta * e * e;
        }
        let ebar = qe / q;
        let expect = mean * qe2 / qe / ebar + sigma_e * sigma_e;
        assert!((mean - quanta).abs() < 0.02 * quanta, "{quanta}: mean {mean}");
        // 1024 pixels: the sample variance is within about 4.4 % (1 sigma) of its expectation.
        assert!((var / expect - 1.0).abs() < 0.15, "{quanta}, {sigma_e}: variance {var}, expected {expect}");
    }
}

#[test]
fn the_same_seed_gives_the_same_image_on_any_thread_count() {
    let (_, ct) = phantom_ct(Decomposition::default());
    let cam = camera(40, ct.center());
    let config = PhysicsConfig {
        tools: vec![
            Tool::new(Material::Steel, Shape::Cylinder { a: [-60.0, 0.0, 0.0], b: [60.0, 10.0, 5.0], radius: 1.0 })
                .unwrap(),
        ],
        ..PhysicsConfig::default()
    };
    let run = |threads: usize, seed: u64| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
            .install(|| simulate(&ct, &cam, &config, seed).unwrap().image)
    };
    let one = run(1, 9);
    assert_eq!(one, run(3, 9));
    assert_ne!(one, run(1, 10));
}

#[test]
fn saturation_flattens_the_open_field_and_bits_bound_the_values() {
    let (_, ct) = phantom_ct(Decomposition::default());
    let cam = camera(48, ct.center());
    let mut config = quiet();
    config.detector.saturation = Some(2.0);
    config.detector.bits = 12;
    let x = simulate(&ct, &cam, &config, 3).unwrap();
    assert!(x.image.max() == 4095.0 && x.image.data().iter().all(|v| v.fract() == 0.0));
    assert!(x.record.saturated_fraction > 0.05, "{}", x.record.saturated_fraction);
    // Out-of-range parameters are refused by name.
    let mut bad = quiet();
    bad.detector.bits = 20;
    assert!(simulate(&ct, &cam, &bad, 3).unwrap_err().to_string().contains("bits"));
    let mut bad = quiet();
    bad.beam.kvp = 200.0;
    assert!(simulate(&ct, &cam, &bad, 3).unwrap_err().to_string().contains("kVp"));
}

#[test]
fn a_kwire_shows_as_a_dark_line_in_the_raw_image() {
    let (_, ct) = phantom_ct(Decomposition::default());
    // Pixels (1.2 mm at the detector) about the wire's magnified diameter, 2.9 mm.
    let cam = Camera::new(
        Detector::square(256, 300.0, 1020.0).unwrap(),
        CArmPose::new(0.4, -0.2, 0.1, 850.0, ct.center()).world_to_camera(),
    );
    let c = ct.center();
    let wire = Tool::new(
        Material::Steel,
        Shape::Cylinder { a: [c.x - 80.0, c.y, c.z], b: [c.x + 80.0, c.y, c.z], radius: 1.2 },
    )
    .unwrap();
    let plain = line_integrals(&ct, &[], &cam, &Beam::default().spectrum().unwrap(), 0.6).unwrap();
    let with = line_integrals(&ct, &[wire], &cam, &Beam::default().spectrum().unwrap(), 0.6).unwrap();
    let diff: Vec<f32> = with.data().iter().zip(plain.data()).map(|(a, b)| a - b).collect();
    // A 2.4 mm steel wire adds about 1-2.5 of optical depth where it crosses, nothing elsewhere.
    let max = diff.iter().copied().fold(0.0f32, f32::max);
    assert!((0.8..3.5).contains(&max), "{max}");
    let touched = diff.iter().filter(|d| **d > 0.1).count();
    assert!(touched > 120 && touched < 256 * 6, "{touched}");
}

/// Field-of-view detection (`rayemb_image::detect_fov`) on simulated X-rays with a known circle
/// and known blades: found within 2 px, on raw and processed displays; nothing on a plain view.
#[test]
fn the_field_of_view_is_found_within_two_pixels() {
    use rayemb_image::{IntensityModel, detect_fov};
    use rayemb_physics::{Collimator, FieldShape};
    let (_, ct) = phantom_ct(Decomposition::default());
    let cam = Camera::new(
        Detector::square(256, 300.0, 1020.0).unwrap(),
        CArmPose::new(0.3, 0.1, 0.0, 850.0, ct.center()).world_to_camera(),
    );
    for (k, display) in [Display::Raw, Display::default()].into_iter().enumerate() {
        let config = PhysicsConfig {
            field: FieldShape::Circle { radius_fraction: 0.93 },
            collimator: Some(Collimator { blades: [0.12, 0.0, 0.0, 0.15], leakage: 0.02 }),
            display,
            ..PhysicsConfig::default()
        };
        let x = simulate(&ct, &cam, &config, 4 + k as u64).unwrap();
        let model = if k == 0 { IntensityModel::Raw { air_level: None } } else { IntensityModel::LineIntegral };
        let li = model.to_line_integrals(&x.image, None).unwrap();
        let (found, mask) = detect_fov(&x.image, &li).unwrap();
        let (truth, got) = (x.record.field_circle.unwrap(), found.circle.expect("a circle"));
        let off = ((truth.u - got.u).powi(2) + (truth.v - got.v).powi(2)).sqrt();
        assert!(off < 2.0 && (truth.radius - got.radius).abs() < 2.0, "{display:?}: {truth:?} vs {got:?}");
        let rect = x.record.field_rect;
        let mask = found.to_fov(mask).weights(256, 256).unwrap();
        if k == 0 {
            // Raw: the blades as straight edges.
            for (t, g) in rect.iter().zip(&found.blades) {
                assert!((*t as i64 - *g as i64).abs() <= 2, "blades {rect:?} vs {:?}", found.blades);
            }
        }
        // Either way, behind the blades (2 px in from their edges) is masked out, and the
        // field's centre is not.
        let (top, right) = (rect[0], rect[3]);
        for c in 20..236 {
            assert_eq!(mask.get(top - 3, c) + mask.get(top / 2, c), 0.0, "{display:?}: column {c}");
        }
        for r in 40..216 {
            assert_eq!(mask.get(r, right + 2), 0.0, "{display:?}: row {r}");
        }
        assert_eq!(mask.get(140, 110), 1.0);
    }
    // A flat panel without blades: nothing found.
    let config = PhysicsConfig {
        detector: DetectorPhysics { saturation: None, ..DetectorPhysics::default() },
        ..PhysicsConfig::default()
    };
    let x = simulate(&ct, &cam, &config, 8).unwrap();
    let li = IntensityModel::LineIntegral.to_line_integrals(&x.image, None).unwrap();
    let (found, _) = detect_fov(&x.image, &li).unwrap();
    assert_eq!((found.circle, found.blades), (None, [0, 256, 0, 256]), "{found:?}");
}
