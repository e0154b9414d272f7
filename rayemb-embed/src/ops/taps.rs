//! Linear-interpolation taps: the 1D ones of the encoder's bilinear upsampling ([`linear_taps`])
//! and the four cells per pixel that the raw-cell loss and the template reads weigh.

/// The two taps of 1D linear interpolation from `inp` samples to `out`: output sample `o` reads
/// `w0 · in[i0] + w1 · in[i1]`, sample `i` of a grid of `n` covering `[i, i + 1)` in units of its
/// own pitch (centres at `i + 0.5`), clamped at the outer centres.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Taps {
    pub(crate) i0: usize,
    pub(crate) w0: f32,
    pub(crate) i1: usize,
    pub(crate) w1: f32,
}

/// [`Taps`] of every output sample.
pub(crate) fn linear_taps(out: usize, inp: usize) -> Vec<Taps> {
    let scale = inp as f64 / out as f64;
    (0..out)
        .map(|o| {
            let x = ((o as f64 + 0.5) * scale - 0.5).clamp(0.0, (inp - 1) as f64);
            let i0 = x.floor() as usize;
            let f = (x - i0 as f64) as f32;
            Taps { i0, w0: 1.0 - f, i1: (i0 + 1).min(inp - 1), w1: f }
        })
        .collect()
}

/// A pixel's four cells (flat indices) and their bilinear weights.
#[cfg(feature = "train")]
pub(super) type PixelTaps = ([usize; 4], [f32; 4]);

/// The [`PixelTaps`] of each pixel, row-major pixels.
#[cfg(feature = "train")]
pub(super) fn pixel_taps((hp, wp): (usize, usize), (h, w): (usize, usize)) -> Vec<PixelTaps> {
    let (ty, tx) = (linear_taps(hp, h), linear_taps(wp, w));
    let mut out = Vec::with_capacity(hp * wp);
    for a in &ty {
        for b in &tx {
            out.push((
                [a.i0 * w + b.i0, a.i0 * w + b.i1, a.i1 * w + b.i0, a.i1 * w + b.i1],
                [a.w0 * b.w0, a.w0 * b.w1, a.w1 * b.w0, a.w1 * b.w1],
            ));
        }
    }
    out
}
