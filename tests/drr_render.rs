//! Properties of the renderers on the phantom: subsets, channels, agreement between Siddon and
//! trilinear, extent, determinism and bad input.

use rayemb::drr::nalgebra::{Point3, Vector3};
use rayemb::drr::{DrrError, Phantom, RayExtent, Renderer, Siddon, Trilinear, Volume};
use rayemb::geom::{CArmPose, Camera, Detector};

fn phantom() -> Phantom {
    Phantom::builder().seed(4).dims([64, 64, 64]).build().unwrap_or_else(|e| panic!("{e}"))
}

fn camera(volume: &Volume<f32>, size: usize, lao: f64) -> Camera {
    let d = Detector::square(size, 300.0, 1020.0).unwrap_or_else(|e| panic!("{e}"));
    Camera::new(d, CArmPose::new(lao, 0.2, 0.05, 850.0, volume.center()).world_to_camera())
}

#[test]
fn pixel_subsets_equal_the_full_render() {
    let mu = phantom().attenuation().unwrap_or_else(|e| panic!("{e}"));
    let cam = camera(&mu, 48, 0.4);
    for r in [&Siddon::default() as &dyn Renderer, &Trilinear::default()] {
        let full = r.render(&mu, &cam).unwrap_or_else(|e| panic!("{e}"));
        let pixels: Vec<usize> = (0..full.data().len()).step_by(7).rev().collect();
        let some = r.render_pixels(&mu, &cam, &pixels).unwrap_or_else(|e| panic!("{e}"));
        for (p, v) in pixels.iter().zip(&some) {
            assert_eq!(*v, full.data()[*p]);
        }
    }
    assert!(matches!(
        Siddon::default().render_pixels(&mu, &cam, &[48 * 48]),
        Err(DrrError::PixelOutOfRange { index: 2304, .. })
    ));
}

#[test]
fn rays_through_pixel_centres_equal_the_render() {
    let mu = phantom().attenuation().unwrap_or_else(|e| panic!("{e}"));
    let cam = camera(&mu, 32, -0.3);
    let full = Siddon::default().render(&mu, &cam).unwrap_or_else(|e| panic!("{e}"));
    let rays =
        Siddon::default().render_rays(&mu, &cam.source(), &cam.pixel_targets()).unwrap_or_else(|e| panic!("{e}"));
    for (a, b) in full.data().iter().zip(&rays) {
        assert!((a - b).abs() <= 1e-5 * (1.0 + a.abs()), "{a} vs {b}");
    }
}

#[test]
fn channels_of_all_labels_add_up_to_the_drr() {
    let p = phantom();
    let mu = p.attenuation().unwrap_or_else(|e| panic!("{e}"));
    let cam = camera(&mu, 32, 0.7);
    let mut present: Vec<u16> = p.labels().data().to_vec();
    present.sort_unstable();
    present.dedup();
    let groups: Vec<Vec<u16>> = present.iter().map(|l| vec![*l]).collect();
    let channels = Siddon::default().render_channels(&mu, p.labels(), &cam, &groups).unwrap_or_else(|e| panic!("{e}"));
    let full = Siddon::default().render(&mu, &cam).unwrap_or_else(|e| panic!("{e}"));
    for i in 0..full.data().len() {
        let sum: f32 = channels.iter().map(|c| c.data()[i]).sum();
        assert!(
            (sum - full.data()[i]).abs() <= 1e-4 * (1.0 + full.data()[i]),
            "pixel {i}: {sum} vs {}",
            full.data()[i]
        );
    }
    // The bone channel is a strict part of the image.
    let bone =
        Siddon::default().render_channels(&mu, p.labels(), &cam, &[p.bone_labels()]).unwrap_or_else(|e| panic!("{e}"));
    assert!(bone[0].max() > 0.0);
    assert!(bone[0].data().iter().zip(full.data()).all(|(b, f)| *b <= *f + 1e-5));
    // A label map on another grid is refused.
    let other = Phantom::builder().dims([32, 32, 32]).build().unwrap_or_else(|e| panic!("{e}"));
    assert!(matches!(
        Siddon::default().render_channels(&mu, other.labels(), &cam, &groups),
        Err(DrrError::GridMismatch { .. })
    ));
}

#[test]
fn trilinear_converges_to_siddon_on_a_smooth_volume() {
    // A smooth field: trilinear interpolation and nearest-voxel Siddon agree up to O(h^2).
    let base = phantom();
    let hu = base.hu();
    let [nx, ny, nz] = hu.dims();
    let smooth: Vec<f32> = (0..nx * ny * nz)
        .map(|i| {
            let (x, y, z) = ((i % nx) as f32, ((i / nx) % ny) as f32, (i / (nx * ny)) as f32);
            0.01 * (1.0 + (x / 9.0).sin() * (y / 11.0).cos() + 0.5 * (z / 13.0).sin())
        })
        .collect();
    let v = Volume::new(hu.dims(), smooth, *hu.voxel_to_world()).unwrap_or_else(|e| panic!("{e}"));
    let cam = camera(&v, 32, 0.5);
    let s = Siddon::default().render(&v, &cam).unwrap_or_else(|e| panic!("{e}"));
    let t = Trilinear::default().with_step_mm(0.25).and_then(|t| t.render(&v, &cam)).unwrap_or_else(|e| panic!("{e}"));
    let worst = s.data().iter().zip(t.data()).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
    assert!(worst < 0.01 * s.max(), "worst {worst} of {}", s.max());
}

#[test]
fn source_inside_the_volume_is_refused() {
    let mu = phantom().attenuation().unwrap_or_else(|e| panic!("{e}"));
    let d = Detector::square(8, 300.0, 1020.0).unwrap_or_else(|e| panic!("{e}"));
    let inside = CArmPose::ap(50.0, mu.center()); // source 50 mm from the centre of a 320 mm box
    let cam = Camera::new(d, inside.world_to_camera());
    assert!(matches!(Siddon::default().render(&mu, &cam), Err(DrrError::SourceInsideVolume { .. })));
    assert!(matches!(Trilinear::default().render(&mu, &cam), Err(DrrError::SourceInsideVolume { .. })));
    let nan = Point3::new(f64::NAN, 0.0, 0.0);
    assert!(Siddon::default().render_rays(&mu, &nan, &[Point3::origin()]).is_err());
}

#[test]
fn detector_inside_the_box_clips_only_when_asked() {
    let mu = phantom().attenuation().unwrap_or_else(|e| panic!("{e}"));
    // Source 400 mm in front, detector 500 mm behind the source: the detector plane cuts the box.
    let c = mu.center();
    let s = c + Vector3::new(0.0, 400.0, 0.0);
    let t = c + Vector3::new(0.0, -100.0, 0.0);
    let half = Siddon::default().render_rays(&mu, &s, &[t]).unwrap_or_else(|e| panic!("{e}"))[0];
    let clipped = Siddon::default()
        .with_extent(RayExtent::SourceToDetector)
        .render_rays(&mu, &s, &[t])
        .unwrap_or_else(|e| panic!("{e}"))[0];
    assert!(half > clipped && clipped > 0.0, "{half} vs {clipped}");
}

#[test]
fn rendering_is_deterministic() {
    let a = Phantom::builder()
        .seed(11)
        .dims([40, 40, 40])
        .build()
        .and_then(|p| p.attenuation())
        .unwrap_or_else(|e| panic!("{e}"));
    let b = Phantom::builder()
        .seed(11)
        .dims([40, 40, 40])
        .build()
        .and_then(|p| p.attenuation())
        .unwrap_or_else(|e| panic!("{e}"));
    let cam = camera(&a, 24, 0.1);
    let ra = Siddon::default().render(&a, &cam).unwrap_or_else(|e| panic!("{e}"));
    let rb = Siddon::default().render(&b, &cam).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(ra, rb);
}

#[test]
fn a_window_of_the_detector_renders_that_window_of_the_view() {
    let mu = phantom().attenuation().unwrap_or_else(|e| panic!("{e}"));
    let whole = camera(&mu, 48, 0.3);
    let (row, col) = (20, 7);
    let window = Camera::new(
        whole.detector().cropped(row, col, 16, 24).unwrap_or_else(|e| panic!("{e}")),
        *whole.world_to_camera(),
    );
    let full = Siddon::default().render(&mu, &whole).unwrap_or_else(|e| panic!("{e}"));
    let part = Siddon::default().render(&mu, &window).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!((part.height(), part.width()), (16, 24));
    for r in 0..16 {
        for c in 0..24 {
            let (a, b) = (part.data()[r * 24 + c], full.data()[(r + row as usize) * 48 + c + col as usize]);
            assert!((a - b).abs() <= 1e-5 * b.abs().max(1.0), "pixel ({r}, {c}): {a} vs {b}");
        }
    }
}
