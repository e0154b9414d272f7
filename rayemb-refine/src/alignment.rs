//! A check of a registered pose that does not depend on how well the X-ray's contrast matches
//! the DRR's: whether the DRR's bone edges sit where the X-ray's are, tile by tile.
//!
//! The refinement maximises one similarity over the whole image, and a wrong pose can sit on a
//! sharp peak of it: part of the anatomy lines up and pulls the rest along. Whether the
//! similarity is high says little either: scatter's fog and noise lower it at the right pose
//! too. Cut into tiles, the two poses differ plainly. At the right pose every tile's edges match
//! the X-ray's where they are; at a wrong one, each tile matches best somewhere else.
//! [`tile_alignment`] finds, for each tile of the DRR with edges, the shift of the X-ray that
//! its image gradients correlate with best, and counts the tiles whose best shift is about
//! zero. Gradients ignore a smooth fog and a gain, and the correlation is normalised per tile,
//! so a faint tile counts as much as a bright one.

use rayemb_image::Image;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::{RefineError, check_finite, check_weights};
use crate::search::gradients;

/// Settings of [`tile_alignment`]. Lengths are fractions of the images' longer side, so that
/// the check means the same at any working resolution; the pixel counts in the comments are
/// for the 256 px working image of `rayemb`'s default.
///
/// ```
/// let t = rayemb_refine::TileAlignment::default();
/// assert_eq!(t.pixels(256), (32, 6, 1.0));
/// assert!(t.validate().is_ok());
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TileAlignment {
    /// The side of a tile (0-0.5; 1/8: 32 px). Large enough that a tile holds a piece of
    /// bone outline whose best match is unambiguous.
    pub tile: f64,
    /// The largest shift tried along each axis (0-0.25; 6/256: 6 px).
    pub reach: f64,
    /// The largest shift, in length, that counts as aligned (0-0.25; 1/256: 1 px, the four
    /// nearest shifts and none).
    pub tolerance: f64,
    /// A tile takes part when its DRR gradient energy is at least this fraction of the
    /// strongest tile's (0-1): tiles of soft tissue or air have no edges to place.
    pub min_energy: f64,
    /// ... and when at least this fraction of its pixels is inside the mask (0-1).
    pub min_inside: f64,
}

impl Default for TileAlignment {
    /// Tiles of 32, shifts up to 6 and aligned within 1 of every 256 px of the side; tiles
    /// with a tenth of the strongest one's edge energy and three quarters inside the mask.
    fn default() -> Self {
        Self { tile: 32.0 / 256.0, reach: 6.0 / 256.0, tolerance: 1.0 / 256.0, min_energy: 0.1, min_inside: 0.75 }
    }
}

impl TileAlignment {
    /// Checks the ranges documented on the fields.
    ///
    /// ```
    /// let bad = rayemb_refine::TileAlignment { tile: 0.0, ..Default::default() };
    /// assert!(bad.validate().is_err());
    /// ```
    pub fn validate(&self) -> Result<(), RefineError> {
        let check = |what: &'static str, v: f64, lo: f64, hi: f64, open_low: bool| {
            let ok = v.is_finite() && v <= hi && if open_low { v > lo } else { v >= lo };
            if ok {
                Ok(())
            } else {
                let (l, r) = (if open_low { "(" } else { "[" }, format!("{lo}, {hi}]"));
                Err(RefineError::InvalidParameter { what, reason: format!("{v} is not in {l}{r}") })
            }
        };
        check("tile alignment's tile", self.tile, 0.0, 0.5, true)?;
        check("tile alignment's reach", self.reach, 0.0, 0.25, true)?;
        check("tile alignment's tolerance", self.tolerance, 0.0, 0.25, false)?;
        check("tile alignment's min_energy", self.min_energy, 0.0, 1.0, false)?;
        check("tile alignment's min_inside", self.min_inside, 0.0, 1.0, false)
    }

    /// The tile side, the reach (px, at least 1 each) and the tolerance (px) for images whose
    /// longer side is `long` px.
    pub fn pixels(&self, long: usize) -> (usize, usize, f64) {
        let px = |f: f64| ((f * long as f64).round() as usize).max(1);
        (px(self.tile), px(self.reach), self.tolerance * long as f64)
    }
}

/// What [`tile_alignment`] found.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Alignment {
    /// The tiles that took part (with edges in the DRR, inside the mask).
    pub tiles: usize,
    /// Those whose best shift is within [`TileAlignment::tolerance`] of none.
    pub aligned: usize,
}

impl Alignment {
    /// [`aligned`](Self::aligned) over [`tiles`](Self::tiles); 0 when no tile took part.
    ///
    /// ```
    /// assert_eq!(rayemb_refine::Alignment { tiles: 8, aligned: 6 }.fraction(), 0.75);
    /// ```
    pub fn fraction(&self) -> f64 {
        if self.tiles == 0 { 0.0 } else { self.aligned as f64 / self.tiles as f64 }
    }
}

/// How many tiles of `drr` line up with `xray` (the same size, line integrals or any monotone
/// function of them): for each tile of `drr` with edges, the shift of `xray` (up to
/// [`reach`](TileAlignment::reach)) whose image gradients correlate best with the tile's,
/// counted aligned when that shift is about none. `mask` (weights in `[0, 1]`, the images'
/// size) keeps pixels of weight 0.5 or more: the field of view, and where the scan covers the
/// rays (outside it the DRR renders air where the X-ray shows body).
///
/// The DRR is compared as rendered, without intensity matching; the gradient correlation of a
/// tile (the normalised inner product of the two gradient fields) is unchanged by an offset,
/// a gain or a fog that varies slowly across the tile.
///
/// ```
/// use rayemb_image::Image;
/// use rayemb_refine::{TileAlignment, tile_alignment};
/// // Rings: edges in every direction.
/// let rings = |dx: f32| Image::new(128, 128, (0..128 * 128).map(|i| {
///     let (r, c) = ((i / 128) as f32 - 64.0, (i % 128) as f32 - 64.0 - dx);
///     ((r * r + c * c).sqrt() / 5.0).sin()
/// }).collect::<Vec<f32>>());
/// let (here, moved) = (rings(0.0)?, rings(3.0)?);
/// let t = TileAlignment::default();
/// assert_eq!(tile_alignment(&here, &here, None, &t)?.fraction(), 1.0);
/// assert!(tile_alignment(&here, &moved, None, &t)?.fraction() < 0.2);
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
///
/// Errors: images of different sizes, or a mask of another size; non-finite pixels or weights
/// outside `[0, 1]`; invalid settings.
pub fn tile_alignment(
    drr: &Image,
    xray: &Image,
    mask: Option<&Image>,
    config: &TileAlignment,
) -> Result<Alignment, RefineError> {
    config.validate()?;
    let (h, w) = (drr.height(), drr.width());
    if (xray.height(), xray.width()) != (h, w) {
        return Err(RefineError::SizeMismatch {
            what: "X-ray for the tile alignment",
            expected: h * w,
            got: xray.data().len(),
        });
    }
    check_finite("DRR for the tile alignment", drr.data())?;
    check_finite("X-ray for the tile alignment", xray.data())?;
    let inside: Vec<bool> = match mask {
        Some(m) => {
            if (m.height(), m.width()) != (h, w) {
                return Err(RefineError::MaskSize { expected: [h, w], got: [m.height(), m.width()] });
            }
            check_weights("mask for the tile alignment", m.data())?;
            m.data().iter().map(|v| *v >= 0.5).collect()
        }
        None => vec![true; h * w],
    };
    let (tile, reach, tolerance) = config.pixels(h.max(w));
    let [dx, dy, _] = gradients(drr.data(), &inside, h, w);
    let [xx, xy, _] = gradients(xray.data(), &inside, h, w);

    // Tiles on a grid whose every shift stays inside the image; (row, col, energy).
    let mut tiles = Vec::new();
    let mut r0 = reach + 1;
    while r0 + tile + reach < h {
        let mut c0 = reach + 1;
        while c0 + tile + reach < w {
            let (mut n_in, mut energy) = (0usize, 0f64);
            for r in r0..r0 + tile {
                for c in c0..c0 + tile {
                    let i = r * w + c;
                    n_in += usize::from(inside[i]);
                    energy += f64::from(dx[i] * dx[i] + dy[i] * dy[i]);
                }
            }
            if n_in as f64 >= config.min_inside * (tile * tile) as f64 {
                tiles.push((r0, c0, energy));
            }
            c0 += tile;
        }
        r0 += tile;
    }
    let strongest = tiles.iter().map(|t| t.2).fold(0.0, f64::max);
    if strongest <= 0.0 {
        return Ok(Alignment { tiles: 0, aligned: 0 });
    }
    tiles.retain(|t| t.2 >= config.min_energy * strongest);
    let reach = reach as isize;
    let aligned = tiles
        .par_iter()
        .filter(|&&(r0, c0, energy)| {
            let (mut best, mut best_len) = (f64::NEG_INFINITY, 0.0);
            for sy in -reach..=reach {
                for sx in -reach..=reach {
                    let (mut num, mut xe) = (0f64, 0f64);
                    for r in r0..r0 + tile {
                        let a = r * w + c0;
                        let b = (r as isize + sy) as usize * w + (c0 as isize + sx) as usize;
                        let (mut n, mut e) = (0f32, 0f32);
                        for k in 0..tile {
                            let (gx, gy) = (xx[b + k], xy[b + k]);
                            n += dx[a + k] * gx + dy[a + k] * gy;
                            e += gx * gx + gy * gy;
                        }
                        num += f64::from(n);
                        xe += f64::from(e);
                    }
                    let score = num / (energy * xe).sqrt().max(1e-30);
                    if score > best {
                        best = score;
                        best_len = ((sx * sx + sy * sy) as f64).sqrt();
                    }
                }
            }
            best_len <= tolerance
        })
        .count();
    Ok(Alignment { tiles: tiles.len(), aligned })
}
