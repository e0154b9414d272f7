//! [`tile_alignment`]: at the true pose the phantom's DRR lines up with its X-ray tile by tile,
//! also under a fog, a gain and a circular field of view; moved a few millimetres across the
//! beam or a few degrees, most tiles match best elsewhere; moved along the beam, they do not.

mod common;

use common::{phantom, start, truth};
use rayemb_drr::{Renderer, Siddon, Volume};
use rayemb_geom::Camera;
use rayemb_geom::nalgebra::Vector6;
use rayemb_image::Image;
use rayemb_refine::{RefineError, TileAlignment, tile_alignment};

const SIZE: usize = 256;

fn drr(mu: &Volume<f32>, camera: &Camera) -> Image {
    Siddon::default().render(mu, camera).unwrap_or_else(|e| panic!("{e}"))
}

/// `lines` as a C-arm with scatter would show them: the transmission plus a blurred share of
/// itself (twice the primary on average), log-converted, times a gain.
fn fogged(lines: &Image) -> Image {
    let (h, w) = (lines.height(), lines.width());
    let t: Vec<f32> = lines.data().iter().map(|l| (-l).exp()).collect();
    let spread = rayemb_image::gaussian_blur(&t, h, w, w as f32 / 4.0);
    let k = 2.0 * t.iter().sum::<f32>() / spread.iter().sum::<f32>();
    let out = t.iter().zip(&spread).map(|(t, s)| -3.0 * (t + k * s).ln()).collect();
    Image::new(h, w, out).unwrap_or_else(|e| panic!("{e}"))
}

fn circle(h: usize, w: usize, radius: f64) -> Image {
    let (cr, cc) = ((h as f64 - 1.0) / 2.0, (w as f64 - 1.0) / 2.0);
    let data = (0..h * w)
        .map(|i| {
            let (r, c) = ((i / w) as f64 - cr, (i % w) as f64 - cc);
            f32::from(r * r + c * c < radius * radius)
        })
        .collect();
    Image::new(h, w, data).unwrap_or_else(|e| panic!("{e}"))
}

#[test]
fn at_the_true_pose_the_tiles_line_up_under_a_fog_a_gain_and_a_field_of_view() {
    let mu = phantom();
    let truth = truth(&mu, SIZE);
    let lines = drr(&mu, &truth);
    let t = TileAlignment::default();
    let clean = tile_alignment(&lines, &lines, None, &t).unwrap_or_else(|e| panic!("{e}"));
    assert!(clean.tiles >= 8 && clean.aligned == clean.tiles, "{clean:?}");
    let xray = fogged(&lines);
    let fov = circle(SIZE, SIZE, 0.45 * SIZE as f64);
    let a = tile_alignment(&lines, &xray, Some(&fov), &t).unwrap_or_else(|e| panic!("{e}"));
    // The circle leaves out the corner tiles.
    assert!(a.tiles >= 6 && a.tiles < clean.tiles, "{a:?} of {clean:?}");
    assert!(a.fraction() >= 0.9, "{a:?}");
}

#[test]
fn a_pose_a_few_millimetres_or_degrees_off_leaves_most_tiles_misaligned() {
    let mu = phantom();
    let truth = truth(&mu, SIZE);
    let xray = fogged(&drr(&mu, &truth));
    let t = TileAlignment::default();
    // Across the beam (4 px at the phantom), and a turn about an axis across it.
    for xi in [Vector6::new(8.0, 0.0, 0.0, 0.0, 0.0, 0.0), Vector6::new(0.0, 0.0, 0.0, 0.12, 0.0, 0.0)] {
        let off = drr(&mu, &start(&truth, &mu, &xi));
        let a = tile_alignment(&off, &xray, None, &t).unwrap_or_else(|e| panic!("{e}"));
        assert!(a.tiles >= 6 && a.fraction() < 0.5, "{xi:?}: {a:?}");
    }
    // A move across the beam smaller than the tolerance does not; nor does one along it, which
    // changes the projection only by a slight magnification: the check cannot see depth.
    for xi in [Vector6::new(0.5, 0.0, 0.0, 0.0, 0.0, 0.0), Vector6::new(0.0, 0.0, 5.0, 0.0, 0.0, 0.0)] {
        let near = drr(&mu, &start(&truth, &mu, &xi));
        let a = tile_alignment(&near, &xray, None, &t).unwrap_or_else(|e| panic!("{e}"));
        assert!(a.fraction() >= 0.9, "{xi:?}: {a:?}");
    }
}

#[test]
fn without_edges_no_tile_takes_part_and_bad_inputs_are_errors() {
    let flat = Image::new(64, 64, vec![0.5; 4096]).unwrap_or_else(|e| panic!("{e}"));
    let t = TileAlignment::default();
    let a = tile_alignment(&flat, &flat, None, &t).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!((a.tiles, a.fraction()), (0, 0.0));
    // An empty mask leaves no tile either.
    let none = Image::new(64, 64, vec![0.0; 4096]).unwrap_or_else(|e| panic!("{e}"));
    let ramp = Image::new(64, 64, (0..4096).map(|i| ((i % 64) as f32 * 0.3).sin()).collect::<Vec<f32>>())
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(tile_alignment(&ramp, &ramp, Some(&none), &t).map(|a| a.tiles).ok(), Some(0));

    let small = Image::new(32, 32, vec![0.5; 1024]).unwrap_or_else(|e| panic!("{e}"));
    let e = tile_alignment(&flat, &small, None, &t).unwrap_err();
    assert!(matches!(e, RefineError::SizeMismatch { .. }), "{e}");
    let e = tile_alignment(&flat, &flat, Some(&small), &t).unwrap_err();
    assert!(matches!(e, RefineError::MaskSize { .. }), "{e}");
    let mut data = vec![0.5; 4096];
    data[100] = f32::NAN;
    let nan = Image::new(64, 64, data).unwrap_or_else(|e| panic!("{e}"));
    for (d, x) in [(&nan, &flat), (&flat, &nan)] {
        let e = tile_alignment(d, x, None, &t).unwrap_err();
        assert!(matches!(e, RefineError::NonFinite { .. }) && e.to_string().contains("tile alignment"), "{e}");
    }
    let two = Image::new(64, 64, vec![2.0; 4096]).unwrap_or_else(|e| panic!("{e}"));
    assert!(matches!(tile_alignment(&flat, &flat, Some(&two), &t), Err(RefineError::InvalidMask { .. })));
    for bad in [
        TileAlignment { tile: 0.0, ..t },
        TileAlignment { reach: 0.5, ..t },
        TileAlignment { tolerance: f64::NAN, ..t },
        TileAlignment { min_energy: 1.5, ..t },
        TileAlignment { min_inside: -0.1, ..t },
    ] {
        let e = tile_alignment(&flat, &flat, None, &bad).unwrap_err();
        assert!(matches!(e, RefineError::InvalidParameter { .. }), "{bad:?}: {e}");
    }
}
