//! Convolutions ([`ConvOp`]): 3x3 same-size and `k x k` patch (downsampling) windows, each a
//! GEMM over the gathered windows of a few output rows at a time, with the backward of both
//! inputs. Candle's strided copies and concatenations for the im2col took most of a step.

use candle_core::{CpuStorage, CustomOp2, Layout, Result, Shape, Tensor};
use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};
use rayon::prelude::*;

use super::{HostF32, Kernel, non_empty, slice, tally};

/// Output rows `y0..y1` of image `n`'s 3x3 neighbourhoods (zero padded) of `B x H x W x C`,
/// as `(y1 - y0)·W x 9C` rows into `cols`, order `(dy, dx, c)`.
fn im2col_rows(x: &[f32], (_, h, w, c): (usize, usize, usize, usize), (n, y0, y1): Tile, cols: &mut [f32]) {
    cols.fill(0.0);
    for (r, y) in (y0..y1).enumerate() {
        let o = &mut cols[r * w * 9 * c..(r + 1) * w * 9 * c];
        for dy in 0..3 {
            let sy = y as isize + dy as isize - 1;
            if sy < 0 || sy >= h as isize {
                continue;
            }
            let row = &x[(n * h + sy as usize) * w * c..][..w * c];
            for xx in 0..w {
                for dx in 0..3 {
                    let sx = xx as isize + dx as isize - 1;
                    if sx < 0 || sx >= w as isize {
                        continue;
                    }
                    let dst = (xx * 9 + dy * 3 + dx) * c;
                    o[dst..dst + c].copy_from_slice(&row[sx as usize * c..][..c]);
                }
            }
        }
    }
}

/// Space to depth of output rows `y0..y1` of image `n`: `k x k` patches of `B x H x W x C` as
/// `(y1 - y0)·(W/k) x k·k·C` rows into `cols`, order `(ky, kx, c)`.
fn patches_rows(x: &[f32], (_, h, w, c): (usize, usize, usize, usize), k: usize, (n, y0, y1): Tile, cols: &mut [f32]) {
    let wo = w / k;
    for (r, yo) in (y0..y1).enumerate() {
        for xo in 0..wo {
            for ky in 0..k {
                let src = ((n * h + yo * k + ky) * w + xo * k) * c;
                let dst = ((r * wo + xo) * k + ky) * k * c;
                cols[dst..dst + k * c].copy_from_slice(&x[src..src + k * c]);
            }
        }
    }
}

/// The adjoint of [`patches_rows`] into the input rows `y0·k..y1·k` of one image (`dx`, which
/// holds exactly those rows): the patches do not overlap, so it is a permutation.
fn unpatch_rows(cols: &[f32], (_, _, w, c): (usize, usize, usize, usize), k: usize, rows: usize, dx: &mut [f32]) {
    let wo = w / k;
    for r in 0..rows {
        for xo in 0..wo {
            for ky in 0..k {
                let src = ((r * wo + xo) * k + ky) * k * c;
                let dst = ((r * k + ky) * w + xo * k) * c;
                dx[dst..dst + k * c].copy_from_slice(&cols[src..src + k * c]);
            }
        }
    }
}

/// The output rows of one image that a convolution task covers: `(image, first row, end row)`.
type Tile = (usize, usize, usize);

/// Sequential `dst (+)= op(a) · b` (row-major; `a` is `m x k`, or `k x m` when `ta`; `b` is
/// `k x n`, or `n x k` when `tb`), for the convolution tiles, which rayon already spreads.
#[allow(clippy::too_many_arguments)]
fn gemm_seq(
    dst: &mut [f32],
    accumulate: bool,
    a: &[f32],
    ta: bool,
    b: &[f32],
    tb: bool,
    (m, k, n): (usize, usize, usize),
) {
    let a = if ta { MatRef::from_row_major_slice(a, k, m).transpose() } else { MatRef::from_row_major_slice(a, m, k) };
    let b = if tb { MatRef::from_row_major_slice(b, n, k).transpose() } else { MatRef::from_row_major_slice(b, k, n) };
    let accum = if accumulate { Accum::Add } else { Accum::Replace };
    matmul(MatMut::from_row_major_slice_mut(dst, m, n), accum, a, b, 1.0f32, Par::Seq);
}

/// How a [`ConvOp`] gathers each output pixel's inputs.
#[derive(Clone, Copy)]
pub(crate) enum Window {
    /// 3x3, stride 1, zero padding 1.
    Same3x3,
    /// `k x k` with stride `k` (downsampling).
    Patch(usize),
}

/// A convolution without bias on `B x H x W x C` with weights `taps·C x out`, as GEMMs over the
/// gathered windows of a few output rows at a time (an L2-sized scratch, not the whole im2col,
/// which for 10 images of 64 x 64 x 32 is 47 MB to fault in and stream each pass); backward is
/// the same for the weights' gradient, and for the input's either the 3x3 convolution of the
/// output gradient with the flipped, transposed weights or the patches' permutation. One graph
/// node instead of the dozen candle would record (each costing a zero-fill and an add in
/// backward).
pub(crate) struct ConvOp(pub(crate) Window);

/// Floats of gathered windows per convolution task (256 KB, about an L2 cache).
const CONV_SCRATCH: usize = 1 << 16;

impl ConvOp {
    fn taps(&self) -> usize {
        match self.0 {
            Window::Same3x3 => 9,
            Window::Patch(k) => k * k,
        }
    }

    fn out_hw(&self, h: usize, w: usize) -> (usize, usize) {
        match self.0 {
            Window::Same3x3 => (h, w),
            Window::Patch(k) => (h / k, w / k),
        }
    }

    /// Output rows per task: the most, dividing the output height, whose windows fit
    /// [`CONV_SCRATCH`] (at least one).
    fn rows_per_tile(&self, (_, h, w, c): (usize, usize, usize, usize)) -> usize {
        let (ho, wo) = self.out_hw(h, w);
        let per_row = wo * self.taps() * c;
        (1..=ho).rev().find(|r| ho % r == 0 && r * per_row <= CONV_SCRATCH).unwrap_or(1)
    }

    fn gather(&self, x: &[f32], dims: (usize, usize, usize, usize), tile: Tile, cols: &mut Vec<f32>) {
        let (_, wo) = self.out_hw(dims.1, dims.2);
        cols.resize((tile.2 - tile.1) * wo * self.taps() * dims.3, 0.0);
        match self.0 {
            Window::Same3x3 => im2col_rows(x, dims, tile, cols),
            Window::Patch(k) => patches_rows(x, dims, k, tile, cols),
        }
    }

    /// `out = windows(x) · w` for `x` of `dims` and `w` of `taps·C x co`, tile by tile.
    fn apply(&self, x: &[f32], dims: (usize, usize, usize, usize), w: &[f32], co: usize) -> Vec<f32> {
        let (ho, wo) = self.out_hw(dims.1, dims.2);
        let kc = self.taps() * dims.3;
        let r = self.rows_per_tile(dims);
        let mut out = vec![0f32; dims.0 * ho * wo * co];
        out.par_chunks_mut(r * wo * co).enumerate().for_each_init(Vec::new, |cols, (i, dst)| {
            let (n, y0) = (i / (ho / r), (i % (ho / r)) * r);
            self.gather(x, dims, (n, y0, y0 + r), cols);
            gemm_seq(dst, false, cols, false, w, false, (r * wo, kc, co));
        });
        out
    }
}

impl CustomOp2 for ConvOp {
    fn name(&self) -> &'static str {
        "conv"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let t0 = std::time::Instant::now();
        let dims = l1.shape().dims4()?;
        let (k, co) = l2.shape().dims2()?;
        non_empty(l1, "conv")?;
        non_empty(l2, "conv")?;
        let (ho, wo) = self.out_hw(dims.1, dims.2);
        let fits = match self.0 {
            Window::Same3x3 => true,
            Window::Patch(p) => p > 0 && dims.1 % p == 0 && dims.2 % p == 0,
        };
        if !fits || k != self.taps() * dims.3 {
            return Err(candle_core::Error::Msg("conv: input and weights disagree".into()));
        }
        let out = self.apply(slice(s1, l1)?, dims, slice(s2, l2)?, co);
        tally(Kernel::ConvForward, t0);
        Ok((CpuStorage::F32(out), Shape::from((dims.0, ho, wo, co))))
    }

    fn bwd(&self, x: &Tensor, w: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let t0 = std::time::Instant::now();
        let dims = x.dims4()?;
        let (k, co) = w.dims2()?;
        let (ho, wo) = self.out_hw(dims.1, dims.2);
        let (x, w, grad) = (x.contiguous()?, w.contiguous()?, grad.contiguous()?);
        let (xh, wh, gh) = (HostF32::of(&x), HostF32::of(&w), HostF32::of(&grad));
        let (xv, wv, dy) = (xh.slice()?, wh.slice()?, gh.slice()?);
        let r = self.rows_per_tile(dims);
        let tile_out = r * wo * co;
        // dW = Σ_tiles windowsᵀ · dy, one partial sum per rayon job.
        let dw = (0..dims.0 * (ho / r))
            .into_par_iter()
            .fold(
                || (Vec::new(), vec![0f32; k * co]),
                |(mut cols, mut dw), i| {
                    let (n, y0) = (i / (ho / r), (i % (ho / r)) * r);
                    self.gather(xv, dims, (n, y0, y0 + r), &mut cols);
                    gemm_seq(&mut dw, true, &cols, true, &dy[i * tile_out..(i + 1) * tile_out], false, (k, r * wo, co));
                    (cols, dw)
                },
            )
            .map(|(_, dw)| dw)
            .reduce(
                || vec![0f32; k * co],
                |mut a, b| {
                    a.iter_mut().zip(&b).for_each(|(x, y)| *x += y);
                    a
                },
            );
        let c = dims.3;
        let dx = match self.0 {
            Window::Same3x3 => {
                // dx = conv3x3(dy, W'), W'[(8 - tap)·co + o][i] = W[tap·c + i][o].
                let mut flipped = vec![0f32; 9 * co * c];
                for tap in 0..9 {
                    for i in 0..c {
                        for o in 0..co {
                            flipped[((8 - tap) * co + o) * c + i] = wv[(tap * c + i) * co + o];
                        }
                    }
                }
                self.apply(dy, (dims.0, dims.1, dims.2, co), &flipped, c)
            }
            Window::Patch(p) => {
                let mut dx = vec![0f32; xv.len()];
                let tile_in = r * p * dims.2 * c;
                dx.par_chunks_mut(tile_in).enumerate().for_each_init(Vec::new, |cols, (i, dst)| {
                    cols.resize(r * wo * k, 0.0);
                    gemm_seq(cols, false, &dy[i * tile_out..(i + 1) * tile_out], false, wv, true, (r * wo, co, k));
                    unpatch_rows(cols, dims, p, r, dst);
                });
                dx
            }
        };
        let dev = x.device();
        tally(Kernel::ConvBackward, t0);
        Ok((Some(Tensor::from_vec(dx, dims, dev)?), Some(Tensor::from_vec(dw, (k, co), dev)?)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::testing::{check_grad, same_as_reference, uniform};
    use candle_core::Var;

    /// The reference convolution from candle's own ops (shifted copies, concatenation, matmul).
    fn reference_conv(x: &Tensor, w: &Tensor, window: Window) -> Result<Tensor> {
        let (b, h, wd, c) = x.dims4()?;
        let cols = match window {
            Window::Same3x3 => {
                let padded = x.pad_with_zeros(1, 1, 1)?.pad_with_zeros(2, 1, 1)?;
                let mut parts = vec![];
                for dy in 0..3 {
                    for dx in 0..3 {
                        parts.push(padded.narrow(1, dy, h)?.narrow(2, dx, wd)?);
                    }
                }
                Tensor::cat(&parts, 3)?.reshape((b * h * wd, 9 * c))?
            }
            Window::Patch(k) => x
                .reshape((b, h / k, k, wd / k, k, c))?
                .permute((0, 1, 3, 2, 4, 5))?
                .reshape((b * (h / k) * (wd / k), k * k * c))?,
        };
        cols.matmul(w)
    }

    #[test]
    fn convolutions_match_candle_ops_and_their_gradients() {
        for (window, taps) in [(Window::Same3x3, 9), (Window::Patch(2), 4)] {
            let x = uniform(-1f32, 1f32, (2, 6, 4, 3), 1);
            let w = uniform(-1f32, 1f32, (taps * 3, 5), 2);
            let ours = x.apply_op2(&w, ConvOp(window)).unwrap().flatten_all().unwrap();
            let reference = reference_conv(&x, &w, window).unwrap().flatten_all().unwrap();
            let diff = (ours - reference).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
            assert!(diff < 1e-5, "{diff}");
            let (ho, wo) = if taps == 9 { (6, 4) } else { (3, 2) };
            let weights = uniform(-1f32, 1f32, (2, ho, wo, 5), 3);
            let vx = Var::from_tensor(&x).unwrap();
            check_grad(|t| t.apply_op2(&w, ConvOp(window))?.mul(&weights)?.sum_all(), &vx, &[0, 7, 33, 140]);
            let vw = Var::from_tensor(&w).unwrap();
            check_grad(|t| x.apply_op2(t, ConvOp(window))?.mul(&weights)?.sum_all(), &vw, &[0, 4, 11]);
        }
    }

    #[test]
    fn convolutions_over_many_tiles_match_candle_ops() {
        // Sizes whose windows exceed one task's scratch, so the rows are split into tiles.
        for (window, taps, dims) in [(Window::Same3x3, 9, (2, 24, 20, 16)), (Window::Patch(2), 4, (2, 48, 40, 64))] {
            assert!(ConvOp(window).rows_per_tile(dims) < ConvOp(window).out_hw(dims.1, dims.2).0);
            let x = uniform(-1f32, 1f32, dims, 20);
            let w = uniform(-1f32, 1f32, (taps * dims.3, 8), 21);
            same_as_reference(
                |t| reference_conv(&t[0], &t[1], window),
                |t| t[0].apply_op2(&t[1], ConvOp(window))?.flatten_to(2),
                &[x, w],
            );
        }
    }
}
