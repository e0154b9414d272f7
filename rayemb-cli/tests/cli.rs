//! The `rayemb` command end to end: a DICOM X-ray of the phantom registered to its CT (JSON on
//! stdout, the pose near the truth), and every bad input a typed message with exit code 3.

// Test helpers outside #[test] functions panic on a broken fixture, as the tests do.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use npyz::WriterBuilder;

use rayemb::drr::{HuConversion, Phantom, Renderer, Siddon, nifti_bytes};
use rayemb::geom::{CArmPose, Camera, Detector, Pose, mtre};
use rayemb::image::{DicomXrayOptions, Image, IntensityRelationship};

fn rayemb(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_rayemb")).args(args).output().expect("the rayemb binary runs")
}

fn weights() -> String {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../weights/phantoms.safetensors").display().to_string()
}

/// The phantom's CT and binary bone mask as NIfTI files, and a raw-intensity DICOM X-ray of it
/// at a known view (512 px, 0.5859375 mm pixels, 1020 mm source-to-detector in the tags).
struct Scene {
    dir: tempfile::TempDir,
    truth: Pose,
    check: Vec<rayemb::geom::nalgebra::Point3<f64>>,
}

impl Scene {
    fn new() -> Scene {
        let dir = tempfile::tempdir().unwrap();
        let phantom = Phantom::builder().build().unwrap();
        std::fs::write(dir.path().join("ct.nii"), nifti_bytes(phantom.hu())).unwrap();
        let mask = phantom.bone_mask().map(|b| if b { 1.0f32 } else { 0.0 });
        std::fs::write(dir.path().join("bone.nii"), nifti_bytes(&mask)).unwrap();
        let density = HuConversion::diffdrr().with_bone_multiplier(2.0).apply(phantom.hu()).unwrap();
        let det = Detector::square(512, 300.0, 1020.0).unwrap();
        let truth = CArmPose::new(0.25, -0.12, 0.03, 860.0, density.center()).world_to_camera();
        let lines = Siddon::default().render(&density, &Camera::new(det, truth)).unwrap();
        let scale = 4.0 / lines.max();
        let raw = Image::new(512, 512, lines.data().iter().map(|x| 40000.0 * (-x * scale).exp()).collect()).unwrap();
        let options = DicomXrayOptions::default()
            .with_pixel_spacing_mm([300.0 / 512.0, 300.0 / 512.0])
            .with_source_to_detector_mm(1020.0)
            .with_intensity_relationship(IntensityRelationship::Lin, 1);
        raw.save_dicom(dir.path().join("xray.dcm"), &options).unwrap();
        let check = rayemb::landmarks::sample_points(&phantom.bone_mask(), 100, 3).unwrap();
        Scene { dir, truth, check }
    }

    fn path(&self, name: &str) -> String {
        self.dir.path().join(name).display().to_string()
    }
}

fn pose_of(json: &serde_json::Value, key: &str) -> Pose {
    let rows: [[f64; 4]; 4] = serde_json::from_value(json[key].clone()).unwrap_or_else(|e| panic!("{key}: {e}"));
    Pose::from_rows(&rows).unwrap()
}

#[test]
fn a_dicom_xray_registers_from_the_command_line() {
    let s = Scene::new();
    let config = coarse_config(&s);
    let out = rayemb(&[
        "register",
        "--ct",
        &s.path("ct.nii"),
        "--mask",
        &s.path("bone.nii"),
        "--weights",
        &weights(),
        "--xray",
        &s.path("xray.dcm"),
        "--config",
        &config,
        "--overlay",
        &s.path("overlay.png"),
    ]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains("raw"), "the intensity model comes from the tags: {stderr}");
    let json: serde_json::Value = serde_json::from_slice(&out.stdout).expect("one JSON object on stdout");
    let (found, pnp) = (pose_of(&json, "world_to_camera"), pose_of(&json, "pnp_world_to_camera"));
    let err = mtre(&s.check, &s.truth, &found).unwrap();
    let err_pnp = mtre(&s.check, &s.truth, &pnp).unwrap();
    eprintln!("CLI: mTRE {err:.2} mm (PnP {err_pnp:.2} mm), {json}");
    assert!(err < 1.0, "mTRE {err:.2} mm");
    assert_eq!(json["intensity"], "raw");
    assert!(json["agreement"].as_f64().unwrap() > 0.5);
    // A good pose: its similarity peaks sharply there, and nothing warns.
    assert!(json["check_drop"].as_f64().unwrap() > 0.03, "{}", json["check_drop"]);
    let (aligned, tiles) =
        (json["alignment"]["aligned"].as_u64().unwrap(), json["alignment"]["tiles"].as_u64().unwrap());
    assert!(tiles >= 4 && 2 * aligned >= tiles, "{}", json["alignment"]);
    assert_eq!(json["warnings"].as_array().map(Vec::len), Some(0), "{}", json["warnings"]);
    assert!(json["timings_ms"]["total"].as_f64().unwrap() > 0.0);
    let overlay = image::open(s.path("overlay.png")).unwrap();
    assert_eq!((overlay.width(), overlay.height()), (512, 512), "at the X-ray's resolution");
    // The bone outline (green) and the landmarks (red inliers) are drawn on the grey X-ray.
    let rgb = overlay.to_rgb8();
    let count = |c: [u8; 3]| rgb.pixels().filter(|p| p.0 == c).count();
    assert!(count([40, 220, 60]) > 500, "a bone outline");
    assert!(count([230, 40, 40]) > 100, "inlier landmarks");
}

fn fails_with_input_error(args: &[&str], says: &str) {
    let out = rayemb(args);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(3), "{args:?}: {stderr}");
    assert!(stderr.contains(says), "{args:?}: expected '{says}' in: {stderr}");
    assert!(out.stdout.is_empty(), "nothing on stdout on failure");
}

#[test]
fn bad_inputs_are_named_with_exit_code_3() {
    let s = Scene::new();
    let (ct, bone, xray, w) = (s.path("ct.nii"), s.path("bone.nii"), s.path("xray.dcm"), weights());
    let base = |x: &str| -> Vec<String> {
        ["register", "--ct", &ct, "--mask", &bone, "--weights", &w, "--xray", x].iter().map(|a| a.to_string()).collect()
    };
    let run = |args: Vec<String>, says: &str| {
        let refs: Vec<&str> = args.iter().map(String::as_str).collect();
        fails_with_input_error(&refs, says)
    };
    // A missing file; a truncated DICOM; a DICOM without pixel data is covered in rayemb-image.
    run(base(&s.path("missing.dcm")), "missing.dcm");
    let bytes = std::fs::read(&xray).unwrap();
    std::fs::write(s.path("cut.dcm"), &bytes[..bytes.len() / 2]).unwrap();
    run(base(&s.path("cut.dcm")), "cut.dcm");
    // An X-ray with NaN pixels.
    let nan = PathBuf::from(s.path("nan.npy"));
    let mut data = vec![1.0f32; 64 * 64];
    data[100] = f32::NAN;
    let mut bytes = Vec::new();
    let mut writer = npyz::WriteOptions::new().default_dtype().shape(&[64, 64]).writer(&mut bytes).begin_nd().unwrap();
    writer.extend(data).unwrap();
    writer.finish().unwrap();
    std::fs::write(&nan, bytes).unwrap();
    let mut args = base(&s.path("nan.npy"));
    args.extend(["--sdd", "1020", "--pixel-spacing", "1"].map(String::from));
    run(args, "non-finite");
    // A PNG without geometry.
    Image::new(64, 64, vec![1.0; 64 * 64]).unwrap().save_png(s.path("plain.png"), &Default::default()).unwrap();
    run(base(&s.path("plain.png")), "--sdd");
    // Other weights that are not weights.
    let mut args = base(&xray);
    args[6] = ct.clone();
    run(args, "weights");
    // A mask on another grid.
    let small = Phantom::builder().dims([32, 32, 32]).build().unwrap();
    std::fs::write(s.path("other.nii"), nifti_bytes(&small.bone_mask().map(|b| if b { 1.0f32 } else { 0.0 }))).unwrap();
    let mut args = base(&xray);
    args[4] = s.path("other.nii");
    run(args, "dimensions");
    // A --config file that is not JSON, and one whose field has the wrong type.
    std::fs::write(s.path("bad.json"), "{points: 12").unwrap();
    let mut args = base(&xray);
    args.extend(["--config".to_string(), s.path("bad.json")]);
    run(args, "--config");
    std::fs::write(s.path("typed.json"), r#"{"points": "many"}"#).unwrap();
    let mut args = base(&xray);
    args.extend(["--config".to_string(), s.path("typed.json")]);
    run(args, "invalid type");
    // A config asking for more templates than rayemb prepares: refused before any is rendered.
    std::fs::write(s.path("huge.json"), r#"{"templates": {"lao_rao": [-0.7, 0.7], "cra_cau": [-0.3, 0.3], "lao_rao_steps": 100000, "cra_cau_steps": 100000, "source_to_isocenter": 850}}"#)
        .unwrap();
    let mut args = base(&xray);
    args.extend(["--config".to_string(), s.path("huge.json")]);
    run(args, "MAX_TEMPLATES");
    // An unknown intensity model.
    let mut args = base(&xray);
    args.extend(["--intensity", "log"].map(String::from));
    run(args, "intensity model");
    // Bad arguments are clap's exit code 2, and so is a comma list of the wrong length.
    assert_eq!(rayemb(&["register", "--ct"]).status.code(), Some(2));
    for flags in [["--principal-point", "1,2,3"], ["--fov-circle", "1,2"], ["--pixel-spacing", "1,2,3"]] {
        let mut args = base(&xray);
        args.extend(flags.map(String::from));
        let refs: Vec<&str> = args.iter().map(String::as_str).collect();
        let out = rayemb(&refs);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(out.status.code() == Some(2) && stderr.contains("comma-separated"), "{flags:?}: {stderr}");
    }
    // The comma lists as the README writes them (a negative first value included) are taken.
    let png = s.path("view.png");
    let out = rayemb(&["render", "--ct", &ct, "--view", "-10,5,0,850", "--size", "32", "--out", &png]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert_eq!(image::image_dimensions(&png).unwrap(), (32, 32));
}

/// The coarse settings of these tests (a 6 x 6 template grid, 1000 points: quick; the rest are
/// the defaults), as a config file.
fn coarse_config(s: &Scene) -> String {
    let config = s.path("config.json");
    std::fs::write(&config, r#"{"templates": {"lao_rao": [-0.7853981633974483, 0.7853981633974483], "cra_cau": [-0.39269908169872414, 0.39269908169872414], "lao_rao_steps": 6, "cra_cau_steps": 6, "source_to_isocenter": 850.0}, "points": 1000}"#).unwrap();
    config
}

#[test]
fn a_prepared_ct_registers_from_the_command_line_and_refuses_what_it_was_not_made_for() {
    let s = Scene::new();
    let (ct, bone, xray, w, config) =
        (s.path("ct.nii"), s.path("bone.nii"), s.path("xray.dcm"), weights(), coarse_config(&s));
    let prepared = s.path("ct.prepared.safetensors");
    let out = rayemb(&[
        "prepare",
        "--ct",
        &ct,
        "--mask",
        &bone,
        "--weights",
        &w,
        "--xray",
        &xray,
        "--config",
        &config,
        "--out",
        &prepared,
    ]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let info: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(info["points"], 1000);
    assert_eq!(info["templates"], 36);

    // (That it gives the pose `Registration::new` gives, bit for bit, is rayemb's unit test.)
    let from_file = rayemb(&["register", "--prepared", &prepared, "--weights", &w, "--xray", &xray]);
    assert!(from_file.status.success(), "{}", String::from_utf8_lossy(&from_file.stderr));
    let b: serde_json::Value = serde_json::from_slice(&from_file.stdout).unwrap();
    let err = mtre(&s.check, &s.truth, &pose_of(&b, "world_to_camera")).unwrap();
    assert!(err < 1.0, "mTRE {err:.2} mm");
    eprintln!(
        "prepare + register: prepare {} ms, register --prepared {} ms in all",
        info["ms"], b["timings_ms"]["total"]
    );
    // With the CT and mask given too, they are checked and pass.
    let checked =
        rayemb(&["register", "--prepared", &prepared, "--ct", &ct, "--mask", &bone, "--weights", &w, "--xray", &xray]);
    assert!(checked.status.success(), "{}", String::from_utf8_lossy(&checked.stderr));
    // A pose on a sharp similarity peak is never searched for again: `--no-search` changes
    // nothing here (the search itself is rayemb's test).
    let unsearched = rayemb(&["register", "--prepared", &prepared, "--weights", &w, "--xray", &xray, "--no-search"]);
    assert!(unsearched.status.success(), "{}", String::from_utf8_lossy(&unsearched.stderr));
    let c: serde_json::Value = serde_json::from_slice(&unsearched.stdout).unwrap();
    assert_eq!(c["world_to_camera"], b["world_to_camera"]);
    assert!(b["hypothesis"].as_u64().is_some_and(|h| h < 2), "{}", b["hypothesis"]);
    // Newton steps at the finest level refine on the same prepared volumes, to about the same
    // pose by other steps.
    let newton = rayemb(&["register", "--prepared", &prepared, "--weights", &w, "--xray", &xray, "--newton-finish"]);
    assert!(newton.status.success(), "{}", String::from_utf8_lossy(&newton.stderr));
    let n: serde_json::Value = serde_json::from_slice(&newton.stdout).unwrap();
    let apart = (0..3)
        .map(|r| n["world_to_camera"][r][3].as_f64().unwrap() - b["world_to_camera"][r][3].as_f64().unwrap())
        .map(|d| d * d)
        .sum::<f64>()
        .sqrt();
    assert!(n["world_to_camera"] != b["world_to_camera"] && apart < 2.0, "{apart} mm apart");

    // Other weights (the embedded default), another CT, another mask, another seed, another
    // detector, a file that is not a prepared CT: each refused, named.
    fails_with_input_error(&["register", "--prepared", &prepared, "--xray", &xray], "other weights");
    let other = Phantom::builder().seed(7).build().unwrap();
    std::fs::write(s.path("other-ct.nii"), nifti_bytes(other.hu())).unwrap();
    fails_with_input_error(
        &["register", "--prepared", &prepared, "--ct", &s.path("other-ct.nii"), "--weights", &w, "--xray", &xray],
        "other CT",
    );
    let mut mask = Phantom::builder().build().unwrap().bone_mask().map(|b| if b { 1.0f32 } else { 0.0 });
    mask.data_mut()[0] = 1.0 - mask.data()[0];
    std::fs::write(s.path("other-bone.nii"), nifti_bytes(&mask)).unwrap();
    fails_with_input_error(
        &[
            "register",
            "--prepared",
            &prepared,
            "--ct",
            &ct,
            "--mask",
            &s.path("other-bone.nii"),
            "--weights",
            &w,
            "--xray",
            &xray,
        ],
        "other bone mask",
    );
    fails_with_input_error(
        &["register", "--prepared", &prepared, "--weights", &w, "--xray", &xray, "--seed", "5"],
        "other config",
    );
    fails_with_input_error(
        &["register", "--prepared", &prepared, "--weights", &w, "--xray", &xray, "--sdd", "900"],
        "other detector",
    );
    // A prepared CT holds the volumes of the refinement it was prepared with: not the full CT
    // that --full-resolution's fourth level integrates.
    fails_with_input_error(
        &["register", "--prepared", &prepared, "--weights", &w, "--xray", &xray, "--full-resolution"],
        "refinement volumes",
    );
    fails_with_input_error(&["register", "--prepared", &w, "--weights", &w, "--xray", &xray], "not a prepared CT");
    let bytes = std::fs::read(&prepared).unwrap();
    std::fs::write(s.path("cut.safetensors"), &bytes[..bytes.len() / 2]).unwrap();
    fails_with_input_error(
        &["register", "--prepared", &s.path("cut.safetensors"), "--weights", &w, "--xray", &xray],
        "cut.safetensors",
    );
    // (A prepare that cannot write leaves nothing behind: rayemb's unit test.)
}

/// Writes a benchmark of the phantom in the eval-dev format: `landmarks.json` and two
/// `caseNNN/` views (128 px line integrals at known poses, `image.npy` + `case.json`).
fn write_benchmark(s: &Scene) -> String {
    let dir = s.dir.path().join("bench");
    std::fs::create_dir_all(&dir).unwrap();
    let phantom = Phantom::builder().build().unwrap();
    let points = rayemb::landmarks::sample_points(&phantom.bone_mask(), 8, 11).unwrap();
    let landmarks: Vec<serde_json::Value> = points
        .iter()
        .enumerate()
        .map(|(i, p)| serde_json::json!({"name": format!("p{i}"), "world_mm": [p.x, p.y, p.z]}))
        .collect();
    std::fs::write(dir.join("landmarks.json"), serde_json::json!({"landmarks": landmarks}).to_string()).unwrap();
    let density = HuConversion::diffdrr().with_bone_multiplier(2.0).apply(phantom.hu()).unwrap();
    let det = Detector::square(128, 300.0, 1020.0).unwrap();
    for (i, (lao, cra)) in [(0.3, -0.1), (-0.2, 0.15)].into_iter().enumerate() {
        let truth = CArmPose::new(lao, cra, 0.0, 860.0, density.center()).world_to_camera();
        let camera = Camera::new(det, truth);
        let image = Siddon::default().render(&density, &camera).unwrap();
        let case = dir.join(format!("case{i:03}"));
        std::fs::create_dir_all(&case).unwrap();
        let mut bytes = Vec::new();
        let mut w = npyz::WriteOptions::new().default_dtype().shape(&[128, 128]).writer(&mut bytes).begin_nd().unwrap();
        w.extend(image.data().iter().copied()).unwrap();
        w.finish().unwrap();
        std::fs::write(case.join("image.npy"), bytes).unwrap();
        let k = det.intrinsics();
        let m = truth.to_matrix4();
        let px: Vec<[f64; 2]> =
            points.iter().map(|p| camera.project(p).map_or([f64::NAN; 2], |uv| [uv.x, uv.y])).collect();
        let json = serde_json::json!({
            "height": 128, "width": 128, "sdd_mm": 1020.0, "pixel_spacing_mm": det.pixel_spacing(),
            "K": [[k[(0, 0)], k[(0, 1)], k[(0, 2)]], [k[(1, 0)], k[(1, 1)], k[(1, 2)]], [k[(2, 0)], k[(2, 1)], k[(2, 2)]]],
            "world_to_camera": (0..4).map(|r| (0..4).map(|c| m[(r, c)]).collect::<Vec<_>>()).collect::<Vec<_>>(),
            "landmarks_px": px,
            "render": {"renderer": "rayemb siddon", "bone_attenuation_multiplier": 2.0, "blur_sigma_px": 0.0,
                       "gamma": 1.0, "noise_std": 0.0, "partial_view": false, "seconds_cpu_2threads": 0.0},
        });
        std::fs::write(case.join("case.json"), json.to_string()).unwrap();
    }
    dir.display().to_string()
}

#[test]
fn a_benchmark_is_evaluated_by_every_method_with_the_papers_tables() {
    let s = Scene::new();
    let (bench, config, tables) = (write_benchmark(&s), coarse_config(&s), s.path("tables.md"));
    let figures = s.path("figures");
    // A Fixed Landmark network for the benchmark's landmarks, two steps on the phantom: too
    // short to find them, so its views count as gross failures, but its methods are scored.
    let fixed = s.path("fixed.safetensors");
    let landmarks = format!("{bench}/landmarks.json");
    let out =
        rayemb(&["train", "--fixed-landmarks", &landmarks, "--steps", "2", "--validate-every", "0", "--out", &fixed]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let (ct, bone, w) = (s.path("ct.nii"), s.path("bone.nii"), weights());
    // The benchmark, its CT and mask, the phantom weights and the coarse config, then `extra`.
    let evaluate = |extra: &[&str]| {
        let mut args = vec!["evaluate", &bench, &ct, &bone, "--weights", &w, "--config", &config];
        args.extend_from_slice(extra);
        rayemb(&args)
    };
    let out = evaluate(&["--fixed-weights", &fixed, "--tables", &tables, "--figures", &figures]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    let lines: Vec<serde_json::Value> =
        String::from_utf8_lossy(&out.stdout).lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(lines.len(), 3, "one line per view and the summary");
    assert_eq!((lines[0]["case"].as_str(), lines[1]["case"].as_str()), (Some("case000"), Some("case001")));
    let summary = &lines[2];
    eprintln!("evaluate: {summary}");
    assert_eq!(summary["cases"], 2);
    for method in ["rayemb", "rayemb_refined", "refine_only_ap"] {
        for key in ["mtre_p25", "mtre_p50", "mtre_p95", "mpd_p50", "gfr10", "gfr5", "ms_per_image"] {
            assert!(summary["methods"][method][key].is_number(), "{method}.{key} in {summary}");
        }
    }
    // Each stage's share of the registrations' time, for comparing machines.
    let shares: Vec<f64> = ["input", "landmarks", "pnp", "refine", "check"]
        .iter()
        .map(|s| summary["stages"][s]["share"].as_f64().unwrap_or(-1.0))
        .collect();
    assert!(shares.iter().all(|s| (0.0..=1.0).contains(s)), "{summary}");
    assert!((shares.iter().sum::<f64>() - 1.0).abs() < 1e-9, "{summary}");
    assert!(summary["stages"]["refine"]["median_ms"].as_f64().is_some_and(|ms| ms > 0.0), "{summary}");
    for method in ["fixed_landmark", "fixed_landmark_refined"] {
        let gfr = summary["methods"][method]["gfr10"].as_f64().unwrap_or(-1.0);
        assert!((0.0..=1.0).contains(&gfr), "{method} in {summary}");
    }
    assert!(lines[0]["fixed_landmark"].is_object());
    // Ray-embedding weights are not a Fixed Landmark network.
    fails_with_input_error(
        &["evaluate", &bench, &s.path("ct.nii"), &s.path("bone.nii"), "--fixed-weights", &weights()],
        "fixed landmark",
    );
    // The views are noise-free DRRs of the CT itself: the refined poses are sub-millimetre,
    // and the per-view lines agree with the summary.
    let at = |p: &str| summary["methods"]["rayemb_refined"][p].as_f64().unwrap();
    assert!(at("mtre_p95") < 1.0, "{summary}");
    let views: Vec<f64> = lines[..2].iter().map(|l| l["rayemb_refined"]["mtre_mm"].as_f64().unwrap()).collect();
    let (lo, hi) = (views[0].min(views[1]), views[0].max(views[1]));
    assert!(lo > 0.0 && lo <= at("mtre_p25") && at("mtre_p25") <= at("mtre_p95") && at("mtre_p95") <= hi, "{views:?}");
    // Both views are good, and nothing warns of them: the confidence summary counts them so.
    let misaligned = &summary["confidence"]["Misaligned"];
    assert_eq!((misaligned["good"].as_u64(), misaligned["good_flagged"].as_u64()), (Some(2), Some(0)), "{summary}");
    assert_eq!(summary["confidence"]["any"]["failures"].as_u64(), Some(0), "{summary}");
    assert!(lines[..2].iter().all(|l| l["rayemb_refined"]["warnings"].as_array().is_some_and(Vec::is_empty)));
    let md = std::fs::read_to_string(&tables).unwrap();
    assert!(md.contains("| rayemb_refined |") && md.contains("mPD 50th"), "{md}");
    assert!(stderr.contains("Table 1"), "the tables also go to stderr");
    // The figures: each a PNG with something drawn on it, an overlay per view.
    let colours = |name: &str| {
        let img = image::open(format!("{figures}/{name}")).unwrap_or_else(|e| panic!("{name}: {e}")).to_rgb8();
        let mut seen: Vec<[u8; 3]> = img.pixels().map(|p| p.0).collect();
        seen.sort_unstable();
        seen.dedup();
        (img.dimensions(), seen.len())
    };
    for name in ["mtre_boxplot.png", "similarity_vs_error.png", "heatmaps.png"] {
        let (size, n) = colours(name);
        assert!(n > 20, "{name} ({size:?}) has {n} colours");
    }
    let ((w, h), n) = colours("heatmaps.png");
    assert!(w > 4 * 256 && h > 256 && n > 200, "heatmaps: {w} x {h}, {n} colours (one X-ray and four maps)");
    for case in ["case000", "case001"] {
        assert_eq!(colours(&format!("overlays/{case}.png")).0, (128, 128), "{case}'s overlay at its X-ray's size");
    }
    // Without --fixed-weights the embedded network is the example CT's: not this benchmark's
    // landmarks, so its methods are left out, saying why.
    let out = evaluate(&["--cases", "1", "--no-baseline"]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    let last: serde_json::Value =
        serde_json::from_str(String::from_utf8_lossy(&out.stdout).lines().last().unwrap()).unwrap();
    assert!(last["methods"]["rayemb_refined"].is_object() && last["methods"]["fixed_landmark"].is_null(), "{last}");
    assert!(stderr.contains("not this benchmark's"), "{stderr}");
    // A directory that is not a benchmark: exit 3, named.
    fails_with_input_error(&["evaluate", &s.path(""), &s.path("ct.nii"), &s.path("bone.nii")], "landmarks.json");
}

#[test]
fn training_writes_weights_and_a_log_and_resumes_where_it_stopped() {
    let dir = tempfile::tempdir().unwrap();
    let out_path = dir.path().join("w.safetensors").display().to_string();
    let train = |steps: &str, resume: bool| {
        let mut args =
            vec!["train", "--out", &out_path, "--steps", steps, "--validate-every", "0", "--checkpoint-every", "2"];
        if resume {
            args.push("--resume");
        }
        let out = rayemb(&args);
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        serde_json::from_slice::<serde_json::Value>(&out.stdout).unwrap()
    };
    assert_eq!(train("2", false)["steps"], 2);
    let log = dir.path().join("w.metrics.jsonl");
    assert_eq!(std::fs::read_to_string(&log).unwrap().lines().count(), 2);
    assert_eq!(train("3", true)["steps"], 3);
    let steps: Vec<u64> = std::fs::read_to_string(&log)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["step"].as_u64().unwrap())
        .collect();
    assert_eq!(steps, [1, 2, 3], "each step logged once");
    // The weights load, and a manifest that does not exist is an input error.
    rayemb::embed::Weights::load(&out_path).unwrap();
    fails_with_input_error(&["train", "--out", &out_path, "--manifest", "missing.json"], "missing.json");
    // Shares outside [0, 1] are refused before any training.
    fails_with_input_error(&["train", "--out", &out_path, "--physics", "1.5"], "--physics");
    fails_with_input_error(
        &["train", "--out", &out_path, "--physics", "0.5", "--body-extension", "1.5"],
        "--body-extension",
    );
}

/// `rayemb train --local-contrast`: from scratch and from weights without the channel, the
/// weights written have it; fine-tuning from weights that have it keeps them as they are.
#[test]
fn training_with_local_contrast_writes_an_encoder_that_reads_it() {
    let dir = tempfile::tempdir().unwrap();
    let path = |name: &str| dir.path().join(name).display().to_string();
    let (plain, fresh, tuned) = (path("plain.safetensors"), path("fresh.safetensors"), path("tuned.safetensors"));
    let train = |out: &str, extra: &[&str]| {
        let mut args = vec!["train", "--out", out, "--steps", "1", "--validate-every", "0"];
        args.extend_from_slice(extra);
        let run = rayemb(&args);
        assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
        rayemb::embed::Weights::load(out).unwrap().encoder.config().local_contrast
    };
    assert_eq!(train(&plain, &[]), None);
    assert_eq!(train(&fresh, &["--local-contrast"]), Some(rayemb::embed::LocalContrast::default()));
    assert_eq!(train(&tuned, &["--init", &plain, "--local-contrast"]), Some(rayemb::embed::LocalContrast::default()));
    assert!(train(&path("again.safetensors"), &["--init", &tuned, "--local-contrast"]).is_some());
}

/// `rayemb train --outside-fov`: the fill is kept in the weights written, from scratch and with
/// --init; without the flag a fresh encoder has `Lowest` and a fine-tune keeps its start's.
#[test]
fn training_with_outside_fov_writes_it_into_the_weights() {
    use rayemb::image::OutsideFov;
    let dir = tempfile::tempdir().unwrap();
    let path = |name: &str| dir.path().join(name).display().to_string();
    let train = |out: &str, extra: &[&str]| {
        let mut args = vec!["train", "--out", out, "--steps", "1", "--validate-every", "0"];
        args.extend_from_slice(extra);
        let run = rayemb(&args);
        assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
        rayemb::embed::Weights::load(out).unwrap().encoder.config().outside_fov
    };
    let (plain, near) = (path("plain.safetensors"), path("near.safetensors"));
    assert_eq!(train(&plain, &[]), OutsideFov::Lowest);
    assert_eq!(train(&near, &["--outside-fov", "nearest"]), OutsideFov::Nearest);
    assert_eq!(train(&path("a.safetensors"), &["--init", &plain, "--outside-fov", "nearest"]), OutsideFov::Nearest);
    assert_eq!(train(&path("b.safetensors"), &["--init", &near]), OutsideFov::Nearest);
    assert_eq!(train(&path("c.safetensors"), &["--init", &near, "--outside-fov", "lowest"]), OutsideFov::Lowest);
    // A value clap does not know: a usage error (exit code 2) that names it.
    let bad = rayemb(&["train", "--out", &path("d.safetensors"), "--outside-fov", "mirror"]);
    assert!(bad.status.code() == Some(2) && String::from_utf8_lossy(&bad.stderr).contains("mirror"));
    assert!(!dir.path().join("d.safetensors").exists());
}

/// `rayemb render --physics`: a 16-bit PNG of the stored values and the record, the same file
/// for the same seed, another for another; a bad physics setting is an input error.
#[test]
fn render_with_physics_writes_a_sixteen_bit_xray_and_its_record() {
    let s = Scene::new();
    let ct = s.path("ct.nii");
    let (png, record) = (s.path("physics.png"), s.path("physics.json"));
    let run = |seed: &str, out: &str| {
        rayemb(&[
            "render",
            "--ct",
            &ct,
            "--size",
            "48",
            "--randomize",
            seed,
            "--body-extension",
            "60",
            "--out",
            out,
            "--record",
            &record,
        ])
    };
    let out = run("3", &png);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let json: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(json["physics"]["kvp"].as_f64().is_some_and(|k| (60.0..=120.0).contains(&k)), "{json}");
    let img = image::open(&png).unwrap();
    assert_eq!((img.width(), img.height(), img.color()), (48, 48, image::ColorType::L16));
    let rec: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&record).unwrap()).unwrap();
    assert!(rec["mean_energy_kev"].as_f64().unwrap() > 30.0 && rec["config"]["beam"]["kvp"] == json["physics"]["kvp"]);
    let (again, other) = (s.path("again.png"), s.path("other.png"));
    assert!(run("3", &again).status.success() && run("4", &other).status.success());
    let bytes = |p: &str| image::open(p).unwrap().into_luma16().into_raw();
    assert_eq!(bytes(&png), bytes(&again));
    assert_ne!(bytes(&png), bytes(&other));
    fails_with_input_error(&["render", "--ct", &ct, "--physics", "--kvp", "200", "--out", &png], "kVp");
    let bad = s.path("bad-physics.json");
    std::fs::write(&bad, r#"{"beam": {"kvp": "eighty"}}"#).unwrap();
    fails_with_input_error(&["render", "--ct", &ct, "--physics-config", &bad, "--out", &png], "--physics-config");
    std::fs::write(&bad, r#"{"detector": {"scintillator_mm": 0.6, "blur_px": 0, "saturation": 0.5, "bits": 12, "heel": 0, "vignetting": 0}}"#).unwrap();
    fails_with_input_error(&["render", "--ct", &ct, "--physics-config", &bad, "--out", &png], "saturation");
}

/// `rayemb plot`: views grouped by their case prefix, each group's median printed, the figure
/// written; a file without the key is refused with exit code 3.
#[test]
fn plot_draws_one_box_per_group_and_prints_the_medians() {
    let dir = tempfile::tempdir().unwrap();
    let lines = dir.path().join("runs.jsonl");
    let rows = [("a-case000", 1.0), ("a-case001", 3.0), ("a-case002", 2.0), ("b-case000", 40.0), ("b-case001", 20.0)];
    let mut text: String =
        rows.iter().map(|(c, m)| format!("{{\"case\": \"{c}\", \"mtre_mm\": {m}}}\n")).collect::<Vec<_>>().concat();
    text.push_str("{\"cases\": 5, \"median_mtre_mm\": 3.0}\n");
    std::fs::write(&lines, text).unwrap();
    let out = dir.path().join("plot.png");
    let lines_s = lines.to_str().unwrap();
    let run = rayemb(&["plot", lines_s, "--group-by", "case", "--out", out.to_str().unwrap()]);
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
    let v: serde_json::Value = serde_json::from_slice(&run.stdout).unwrap();
    let groups = v["groups"].as_array().unwrap();
    assert_eq!(groups.len(), 2);
    assert_eq!(
        (groups[0]["group"].as_str(), groups[0]["views"].as_u64(), groups[0]["median"].as_f64()),
        (Some("a"), Some(3), Some(2.0))
    );
    assert_eq!((groups[1]["group"].as_str(), groups[1]["median"].as_f64()), (Some("b"), Some(30.0)));
    assert!(image::open(&out).unwrap().width() > 300);
    let bad = rayemb(&["plot", lines_s, "--key", "nothing", "--out", out.to_str().unwrap()]);
    assert_eq!(bad.status.code(), Some(3));
    assert!(String::from_utf8_lossy(&bad.stderr).contains("nothing"));
}

/// `rayemb finetune`: the recipe from the default encoder on one CT, ended by the minutes; the
/// weights record where they started and the recipe's settings.
#[test]
fn finetune_starts_from_the_default_encoder_and_records_the_recipe() {
    let s = Scene::new();
    let out = s.path("tuned.safetensors");
    let run = rayemb(&[
        "finetune",
        "--ct",
        &s.path("ct.nii"),
        "--mask",
        &s.path("bone.nii"),
        "--downsample",
        "1,1,1",
        "--minutes",
        "0.05",
        "--out",
        &out,
    ]);
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
    let tuned = rayemb::embed::Weights::load(&out).unwrap();
    let record = &tuned.training;
    assert_eq!(record["init"]["path"], "<default patient-wide weights>", "{record}");
    assert_eq!(record["contrast"], "hu", "{record}");
    // The recipe, and `rayemb train`'s defaults for the rest.
    let c = &record["config"];
    assert_eq!((c["learning_rate"].as_f64(), c["points_per_query"].as_u64()), (Some(3e-4), Some(80)), "{c}");
    assert_eq!((c["final_lr_fraction"].as_f64(), c["decay_over_time_budget"].as_bool()), (Some(0.05), Some(true)));
    assert_eq!((c["temperature"].as_f64(), c["queries_per_step"].as_u64()), (Some(1e-4), Some(6)), "{c}");
    let default = rayemb::embed::Weights::default_patient_wide().unwrap();
    assert_eq!(tuned.encoder.config(), default.encoder.config());
    // A finetune without --ct is an input error (exit 2 or 3), not a panic.
    let bad = rayemb(&["finetune", "--out", &s.path("x.safetensors")]);
    assert!(matches!(bad.status.code(), Some(2 | 3)), "{:?}", bad.status);
}

/// Two DICOM shots of the phantom 90 degrees apart, their C-arm angles and isocentre distance in
/// the tags; the CT's centre 9 mm off the isocentre. Returns the CT world -> C-arm frame truth.
fn write_view_pair(s: &Scene) -> Pose {
    use rayemb::geom::nalgebra::Vector3;
    let phantom = Phantom::builder().build().unwrap();
    let density = HuConversion::diffdrr().with_bone_multiplier(2.0).apply(phantom.hu()).unwrap();
    let det = Detector::square(256, 300.0, 1020.0).unwrap();
    let ct_to_rig = Pose::new(Default::default(), Vector3::new(5.0, -4.0, 6.0) - density.center().coords);
    for (name, lao, cra) in [("a.dcm", -44.0f64, 3.0f64), ("b.dcm", 45.0, -1.0)] {
        let camera_from_rig = rayemb::View::c_arm_camera(lao.to_radians(), cra.to_radians(), 860.0);
        let lines = Siddon::default().render(&density, &Camera::new(det, ct_to_rig.then(&camera_from_rig))).unwrap();
        let options = DicomXrayOptions::default()
            .with_pixel_spacing_mm([300.0 / 256.0, 300.0 / 256.0])
            .with_source_to_detector_mm(1020.0)
            .with_source_to_patient_mm(860.0)
            .with_positioner_angles_deg(lao, cra)
            .with_intensity_relationship(IntensityRelationship::Log, -1)
            // Line integrals kept through 16-bit storage.
            .with_rescale(f64::from(lines.max()) / 60000.0, 0.0);
        lines.save_dicom(s.path(name), &options).unwrap();
    }
    ct_to_rig
}

#[test]
fn two_views_register_together_from_their_dicom_angles_or_a_calibration() {
    let s = Scene::new();
    let truth = write_view_pair(&s);
    let (ct, bone, w, config) = (s.path("ct.nii"), s.path("bone.nii"), weights(), coarse_config(&s));
    let (a, b) = (s.path("a.dcm"), s.path("b.dcm"));
    let base =
        ["register", "--ct", &ct, "--mask", &bone, "--weights", &w, "--config", &config, "--xray", &a, "--xray", &b];
    let out = rayemb(&base);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    let json: serde_json::Value = serde_json::from_slice(&out.stdout).expect("one JSON object on stdout");
    let found = pose_of(&json, "ct_to_rig");
    let err = mtre(&s.check, &truth, &found).unwrap();
    eprintln!("two views from the tags: mTRE {err:.3} mm, {json}");
    assert!(err < 0.5, "mTRE {err:.3} mm");
    let views = json["views"].as_array().unwrap();
    assert_eq!(views.len(), 2);
    // Each view's pose is the rig pose through its camera, as single-view registration prints it.
    for v in views {
        let camera_from_rig = pose_of(v, "camera_from_rig");
        let expected = found.then(&camera_from_rig);
        assert!(pose_of(v, "world_to_camera").distance(&expected).1 < 1e-6);
        assert_eq!(v["warnings"].as_array().map(Vec::len), Some(0), "{}", v["warnings"]);
    }

    // The same cameras as a calibration file (rig frame: the C-arm's), angles not read.
    let cameras: Vec<serde_json::Value> = views
        .iter()
        .map(|v| {
            let k = Detector::square(256, 300.0, 1020.0).unwrap().intrinsics();
            let k: Vec<Vec<f64>> = (0..3).map(|r| (0..3).map(|c| k[(r, c)]).collect()).collect();
            serde_json::json!({"K": k, "camera_from_rig": v["camera_from_rig"], "height": 256, "width": 256})
        })
        .collect();
    let calibration = s.path("cams.json");
    std::fs::write(&calibration, serde_json::json!({"views": cameras}).to_string()).unwrap();
    let mut args = base.to_vec();
    args.extend(["--calibration", &calibration]);
    let out = rayemb(&args);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let calibrated: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let err_calibrated = mtre(&s.check, &truth, &pose_of(&calibrated, "ct_to_rig")).unwrap();
    assert!(err_calibrated < 0.5, "mTRE {err_calibrated:.3} mm with --calibration");

    // What cannot place the views is an input error.
    let mut args = base.to_vec();
    args.extend(["--view-angles", "10,0"]);
    fails_with_input_error(&args, "--view-angles given 1 times for 2");
    std::fs::write(&calibration, serde_json::json!({"views": [cameras[0]]}).to_string()).unwrap();
    let mut args = base.to_vec();
    args.extend(["--calibration", &calibration]);
    fails_with_input_error(&args, "1 views for 2 --xray files");
    // Malformed files, a skewed K and a camera_from_rig that is not rigid are named.
    let bad_calibration = |json: serde_json::Value, says: &str| {
        std::fs::write(&calibration, json.to_string()).unwrap();
        let mut args = base.to_vec();
        args.extend(["--calibration", &calibration]);
        fails_with_input_error(&args, says);
    };
    bad_calibration(serde_json::json!({"views": [1, 2]}), "--calibration");
    let mut skewed = cameras.clone();
    skewed[1]["K"][0][1] = 3.0.into();
    bad_calibration(serde_json::json!({"views": skewed}), "--calibration view 1: K");
    let mut stretched = cameras.clone();
    stretched[0]["camera_from_rig"][0][0] = 2.0.into();
    bad_calibration(serde_json::json!({"views": stretched}), "--calibration view 0: camera_from_rig");
    // A PNG has no angles.
    Image::new(256, 256, vec![1.0; 256 * 256]).unwrap().save_png(s.path("plain.png"), &Default::default()).unwrap();
    let plain = s.path("plain.png");
    let args = [
        "register",
        "--ct",
        &ct,
        "--mask",
        &bone,
        "--weights",
        &w,
        "--xray",
        &a,
        "--xray",
        &plain,
        "--sdd",
        "1020",
        "--pixel-spacing",
        "1.17",
    ];
    fails_with_input_error(&args, "no C-arm angles");
    let mut args = base.to_vec();
    args.extend(["--overlay", "x.png"]);
    fails_with_input_error(&args, "--overlay takes a single --xray");
}

#[test]
fn a_prepare_killed_while_it_writes_leaves_the_old_file_whole() {
    let s = Scene::new();
    let (ct, bone, xray, w, config) =
        (s.path("ct.nii"), s.path("bone.nii"), s.path("xray.dcm"), weights(), coarse_config(&s));
    let out = s.path("ct.prepared.safetensors");
    let args = |seed: u64| -> Vec<String> {
        let a = ["prepare", "--ct", &ct, "--mask", &bone, "--weights", &w, "--xray", &xray, "--config", &config];
        let mut a: Vec<String> = a.iter().map(|v| v.to_string()).collect();
        a.extend(["--seed".into(), seed.to_string(), "--out".into(), out.clone()]);
        a
    };
    let t = std::time::Instant::now();
    let first = Command::new(env!("CARGO_BIN_EXE_rayemb")).args(args(0)).output().unwrap();
    let whole_run = t.elapsed();
    assert!(first.status.success(), "{}", String::from_utf8_lossy(&first.stderr));
    // Later runs killed at times spread over the end of a run, where the file is written: the
    // file is the old one or a new one, whole, whenever the kill lands.
    let mut replaced = 0;
    let mut previous = std::fs::read(&out).unwrap();
    for k in 0..9u32 {
        let mut child = Command::new(env!("CARGO_BIN_EXE_rayemb"))
            .args(args(u64::from(k) + 1))
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap();
        std::thread::sleep(whole_run.mul_f64(0.82 + 0.025 * f64::from(k)));
        let _ = child.kill();
        let _ = child.wait();
        let prepared = rayemb::prepared::PreparedCt::load(&out);
        assert!(prepared.is_ok(), "after a kill at step {k}: {:?}", prepared.err());
        let now = std::fs::read(&out).unwrap();
        replaced += usize::from(now != previous);
        previous = now;
    }
    eprintln!("{replaced} of 9 killed runs had replaced the file whole; a run takes {whole_run:?}");
    // What a killed write leaves beside the file is its temporary, under a hidden name.
    for entry in std::fs::read_dir(s.dir.path()).unwrap() {
        let name = entry.unwrap().file_name().to_string_lossy().into_owned();
        if name.contains("prepared") {
            assert!(name == "ct.prepared.safetensors" || name.starts_with(".ct.prepared.safetensors.tmp"), "{name}");
        }
    }
}
