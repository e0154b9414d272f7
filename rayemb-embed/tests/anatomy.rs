//! Anatomy augmentation and training across scenes: variants are deterministic per seed, the
//! bone mask follows the deformed CT, manifests load their scenes, and training on a phantom and a
//! downsampled CT with varied anatomy lowers the loss.
#![allow(clippy::unwrap_used, clippy::expect_used)] // helpers outside #[test] functions

use rayemb_drr::nalgebra::{Matrix4, Point3};
use rayemb_drr::{Mask, Phantom, Volume, nifti_bytes};
use rayemb_embed::{
    AnatomyAugmentation, BoneContrast, EncoderConfig, SceneManifest, TrainConfig, Trainer, TrainingScene,
};
use rayemb_geom::{CArmPose, Camera, Detector, TemplateGrid};

fn phantom_scene(seed: u64) -> TrainingScene {
    let p = Phantom::builder().seed(seed).dims([40, 40, 40]).build().unwrap();
    TrainingScene::new(&p.attenuation().unwrap(), &p.bone_mask(), 2000, 1).unwrap()
}

#[test]
fn variants_are_deterministic_per_seed() {
    let scene = phantom_scene(2);
    let a = AnatomyAugmentation::default();
    let (v1, t1) = scene.augmented(&a, 300, 11).unwrap();
    let (v2, t2) = scene.augmented(&a, 300, 11).unwrap();
    let (v3, _) = scene.augmented(&a, 300, 12).unwrap();
    assert_eq!(v1.bone_points(), v2.bone_points());
    assert_eq!(t1, t2);
    assert_eq!(v1.bone_mask().data(), v2.bone_mask().data());
    assert_ne!(v1.bone_points(), v3.bone_points());
    let cam = Camera::new(
        Detector::square(32, 300.0, 1020.0).unwrap(),
        CArmPose::new(0.2, 0.1, 0.0, 850.0, v1.isocenter()).world_to_camera(),
    );
    assert_eq!(v1.render(&cam, 1.5).unwrap().data(), v2.render(&cam, 1.5).unwrap().data());
}

/// A block of soft tissue with one dense bone cube at `marker` (world mm), 1 mm voxels.
fn marker_scene(marker: Point3<f64>) -> TrainingScene {
    let n = 96;
    let affine = Matrix4::new_translation(&rayemb_drr::nalgebra::Vector3::new(-47.5, -47.5, -47.5));
    let mut mu = vec![0f32; n * n * n];
    let mut bone = vec![false; n * n * n];
    for k in 0..n {
        for j in 0..n {
            for i in 0..n {
                let p = Point3::new(i as f64 - 47.5, j as f64 - 47.5, k as f64 - 47.5);
                let o = i + n * (j + n * k);
                if (10..86).contains(&i) && (10..86).contains(&j) && (10..86).contains(&k) {
                    mu[o] = 0.02;
                }
                if (p - marker).abs().max() <= 3.0 {
                    mu[o] = 0.06;
                    bone[o] = true;
                }
            }
        }
    }
    let mu = Volume::new([n, n, n], mu, affine).unwrap();
    let bone = Mask::new([n, n, n], bone, affine).unwrap();
    TrainingScene::new(&mu, &bone, 100, 0).unwrap()
}

#[test]
fn the_bone_mask_follows_the_deformed_ct() {
    let marker = Point3::new(22.0, -15.0, 12.0);
    let scene = marker_scene(marker);
    let mut a = AnatomyAugmentation::default();
    a.scale = [0.85, 1.15];
    a.deformation_mm = [5.0, 5.0];
    a.truncate_probability = 0.0;
    a.remove_outside_body = 0.0;
    a.spacing_mm = [1.25, 1.25];
    let mut moved = 0.0f64;
    for seed in 0..3 {
        let (v, map) = scene.augmented(&a, 200, seed).unwrap();
        let target = map.to_variant(&marker);
        moved = moved.max((target - marker).norm());
        // The variant's bone (mask) and its dense voxels (attenuation) sit where the map puts the marker.
        let centroid = v.bone_points().iter().fold(Point3::origin(), |c, p| c + p.coords / 200.0);
        assert!((centroid - target).norm() < 1.5, "seed {seed}: mask centroid {centroid} vs mapped marker {target}");
        let cam = Camera::new(
            Detector::square(128, 150.0, 1020.0).unwrap(),
            CArmPose::new(0.3, -0.2, 0.1, 850.0, v.isocenter()).world_to_camera(),
        );
        // The bone channel's DRR alone: (soft + 2 bone) - (soft + bone).
        let (one, two) = (v.render(&cam, 1.0).unwrap(), v.render(&cam, 2.0).unwrap());
        let (mut su, mut sv, mut sw) = (0.0, 0.0, 0.0);
        for r in 0..128 {
            for c in 0..128 {
                let b = f64::from(two.data()[r * 128 + c] - one.data()[r * 128 + c]);
                su += b * (c as f64 + 0.5);
                sv += b * (r as f64 + 0.5);
                sw += b;
            }
        }
        let shown = (su / sw, sv / sw);
        let uv = cam.project(&target).unwrap();
        let err = ((shown.0 - uv.x).powi(2) + (shown.1 - uv.y).powi(2)).sqrt();
        assert!(err < 1.0, "seed {seed}: the DRR shows the bone at {shown:?}, the map projects it to {uv}: {err} px");
    }
    assert!(moved > 2.0, "the variants must move the marker for this test to mean anything ({moved} mm)");
}

#[test]
fn a_manifest_loads_its_scenes_with_their_weights() {
    let dir = tempfile::tempdir().unwrap();
    let p = Phantom::builder().seed(4).dims([32, 32, 32]).build().unwrap();
    std::fs::write(dir.path().join("ct.nii"), nifti_bytes(p.hu())).unwrap();
    std::fs::write(dir.path().join("bone.nii"), nifti_bytes(&p.bone_mask().map(|b| f32::from(u8::from(b))))).unwrap();
    let manifest = r#"{"scenes": [
        {"ct": "ct.nii", "mask": "bone.nii", "downsample": [2, 2, 2], "weight": 3},
        {"ct": "ct.nii", "mask": "hu:300", "contrast": "labels"},
        {"phantom_seed": 1, "weight": 0.5}
    ]}"#;
    std::fs::write(dir.path().join("m.json"), manifest).unwrap();
    let m = SceneManifest::load(dir.path().join("m.json")).unwrap();
    let scenes = m.scenes(dir.path(), 50, 0).unwrap();
    assert_eq!(scenes.iter().map(|(_, s)| s.weight()).collect::<Vec<_>>(), vec![3.0, 1.0, 0.5]);
    assert_eq!(scenes[0].1.bone_mask().dims(), [16, 16, 16]);
    assert_eq!(scenes[0].1.bone_mask().count(), p.bone_mask().downsample_majority([2, 2, 2]).unwrap().count());
    // Mistakes are named.
    std::fs::write(dir.path().join("bad.json"), r#"{"scenes": [{"ct": "ct.nii", "masks": "bone.nii"}]}"#).unwrap();
    let err = SceneManifest::load(dir.path().join("bad.json")).unwrap_err().to_string();
    assert!(err.contains("masks"), "{err}");
    std::fs::write(dir.path().join("gone.json"), r#"{"scenes": [{"ct": "gone.nii"}]}"#).unwrap();
    let err = SceneManifest::load(dir.path().join("gone.json")).unwrap().scenes(dir.path(), 5, 0).unwrap_err();
    assert!(err.to_string().contains("gone.nii"), "{err}");
}

fn example_ct_scene() -> TrainingScene {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../data/cxr.nii.gz");
    let hu = Volume::from_nifti(&path)
        .unwrap_or_else(|e| panic!("{e}: this test needs the example CT (scripts/fetch-example-ct)"))
        .downsample([8, 8, 4])
        .unwrap();
    let bone = hu.map(|v| v >= 250.0);
    TrainingScene::from_ct(&hu, &bone, BoneContrast::Hu, 2000, 3).unwrap()
}

#[test]
fn training_across_a_phantom_and_a_ct_with_varied_anatomy_lowers_the_loss() {
    let mut c = TrainConfig::default().with_steps(40).with_seed(5).with_optimiser(3e-3, 0.05);
    c.image_size = 32;
    c.queries_per_step = 2;
    c.points_per_query = 12;
    c.validate_every = 0;
    c.validation_views = 4;
    c.checkpoint_every = 0;
    c.grid = TemplateGrid::default().with_steps(4, 3);
    let mut anatomy = AnatomyAugmentation::default();
    anatomy.every = 4;
    anatomy.spacing_mm = [4.0, 6.0];
    c.anatomy = Some(anatomy);
    let encoder = EncoderConfig::default().with_input_size(32).with_widths([4, 8, 8, 8], 8).with_embedding_dim(8);
    let mut t = Trainer::new(encoder, c, [phantom_scene(2), example_ct_scene()]).unwrap();
    let before = t.validation_loss().unwrap();
    let log = t.run(None, |_| {}).unwrap();
    let after = t.validation_loss().unwrap();
    assert_eq!(log.len(), 40);
    assert!(after < 0.9 * before, "validation InfoNCE {before} -> {after}");
    let record = t.weights("test").training;
    assert_eq!(record["template_spacing_mm"], serde_json::json!(5.0));
}
