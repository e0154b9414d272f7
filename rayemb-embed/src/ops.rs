//! Hand-written CPU kernels, as candle custom ops with their backward passes, for the layers
//! whose composition from candle's generic ops was slow: convolutions (candle's strided copies
//! and concatenations for the im2col took most of a training step), group normalisation (ten
//! broadcasting passes over the activations, twice as many backwards), the subspace InfoNCE of a
//! whole step, the template reads, and the small element-wise joins (residual add + ReLU, the
//! pyramid's upsample + add, dense layers) because every node candle records costs a zero-filled
//! gradient and an add in backward. Element-wise loops are compiled for AVX-512 and AVX2 too
//! (`multiversion!`). Measured with `examples/step_time` and `examples/encoder_probe`.

use candle_core::{CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};
use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};
use rayon::prelude::*;
use std::sync::Mutex;
use std::sync::atomic::{AtomicU64, Ordering};

/// Defines `fn $name` compiled three times, for AVX-512, for AVX2 + FMA and for the baseline
/// target, and run as the best the CPU has (checked at run time, cached by std): the default
/// x86-64 target vectorises four lanes wide, and these loops are arithmetic-bound. Arithmetic is
/// the same in each (no fused multiply-adds are formed without fast-math), so are the results.
macro_rules! multiversion {
    ($(#[$m:meta])* fn $name:ident($($arg:ident: $ty:ty),* $(,)?) $(-> $ret:ty)? $body:block) => {
        $(#[$m])*
        // The one use of `unsafe` in the crate: calling code compiled for features the CPU
        // was just checked to have.
        #[allow(unsafe_code)]
        fn $name($($arg: $ty),*) $(-> $ret)? {
            #[inline(always)]
            fn imp($($arg: $ty),*) $(-> $ret)? $body
            #[cfg(test)]
            if BASELINE_ONLY.load(Ordering::Relaxed) {
                return imp($($arg),*);
            }
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx2,fma")]
                fn avx512($($arg: $ty),*) $(-> $ret)? { imp($($arg),*) }
                #[target_feature(enable = "avx2,fma")]
                fn avx2($($arg: $ty),*) $(-> $ret)? { imp($($arg),*) }
                match simd_level() {
                    // SAFETY: `simd_level` checked that the CPU has the features `avx512` was
                    // compiled for.
                    SimdLevel::Avx512 => return unsafe { avx512($($arg),*) },
                    // SAFETY: as above, for `avx2`.
                    SimdLevel::Avx2 => return unsafe { avx2($($arg),*) },
                    SimdLevel::Baseline => {}
                }
            }
            imp($($arg),*)
        }
    };
}

/// The instruction sets `multiversion!` functions may use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
enum SimdLevel {
    Baseline,
    Avx2,
    Avx512,
}

/// The best instruction set this CPU has, capped by the environment variable `RAYEMB_SIMD`
/// (`baseline`, `avx2` or `avx512`; for measuring what a CPU without the wider ones would do).
/// Decided once per process.
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
fn simd_level() -> SimdLevel {
    static LEVEL: std::sync::OnceLock<SimdLevel> = std::sync::OnceLock::new();
    *LEVEL.get_or_init(|| {
        #[cfg(target_arch = "x86_64")]
        let found = if std::is_x86_feature_detected!("avx512f") {
            SimdLevel::Avx512
        } else if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
            SimdLevel::Avx2
        } else {
            SimdLevel::Baseline
        };
        #[cfg(not(target_arch = "x86_64"))]
        let found = SimdLevel::Baseline;
        let cap = match std::env::var("RAYEMB_SIMD").as_deref() {
            Ok("baseline") => SimdLevel::Baseline,
            Ok("avx2") => SimdLevel::Avx2,
            _ => SimdLevel::Avx512,
        };
        found.min(cap)
    })
}

/// Tests set it to run the baseline versions of `multiversion!` functions.
#[cfg(test)]
static BASELINE_ONLY: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// Nanoseconds spent in each kernel since the last [`take_kernel_times`] (indexed by `Kernel`).
/// Process-wide because candle's custom ops carry no context; only the profiling of examples
/// reads it.
static KERNEL_NANOS: [AtomicU64; 6] = [const { AtomicU64::new(0) }; 6];

/// The hand-written kernels whose time [`take_kernel_times`] reports.
#[derive(Clone, Copy)]
enum Kernel {
    ConvForward,
    ConvBackward,
    NormForward,
    NormBackward,
    LossForward,
    LossBackward,
}

fn tally(kernel: Kernel, since: std::time::Instant) {
    KERNEL_NANOS[kernel as usize].fetch_add(since.elapsed().as_nanos() as u64, Ordering::Relaxed);
}

/// Milliseconds the hand-written kernels spent, summed over every thread of the process, since
/// the previous call (which this one resets), for profiling a training step.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct KernelTimes {
    /// Convolution, forward passes.
    pub conv_forward_ms: f64,
    /// Convolution, backward passes.
    pub conv_backward_ms: f64,
    /// Group normalisation, forward passes.
    pub norm_forward_ms: f64,
    /// Group normalisation, backward passes.
    pub norm_backward_ms: f64,
    /// The fused subspace InfoNCE loss, forward passes.
    pub loss_forward_ms: f64,
    /// The fused subspace InfoNCE loss, backward passes.
    pub loss_backward_ms: f64,
}

/// Reads and resets the kernels' time counters (see [`KernelTimes`]).
///
/// ```
/// let t = rayemb_embed::take_kernel_times();
/// println!("convolutions: {:.0} ms forward, {:.0} ms backward", t.conv_forward_ms, t.conv_backward_ms);
/// ```
pub fn take_kernel_times() -> KernelTimes {
    let ms = |k: Kernel| KERNEL_NANOS[k as usize].swap(0, Ordering::Relaxed) as f64 / 1e6;
    KernelTimes {
        conv_forward_ms: ms(Kernel::ConvForward),
        conv_backward_ms: ms(Kernel::ConvBackward),
        norm_forward_ms: ms(Kernel::NormForward),
        norm_backward_ms: ms(Kernel::NormBackward),
        loss_forward_ms: ms(Kernel::LossForward),
        loss_backward_ms: ms(Kernel::LossBackward),
    }
}

fn slice<'a>(s: &'a CpuStorage, l: &Layout) -> Result<&'a [f32]> {
    let data = s.as_slice::<f32>()?;
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&data[a..b]),
        None => Err(candle_core::Error::Msg("custom op needs a contiguous input".into())),
    }
}

fn values(t: &Tensor) -> Result<Vec<f32>> {
    t.contiguous()?.flatten_all()?.to_vec1::<f32>()
}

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

/// `out = op(a) · op(b)` for row-major `a` (`m x k`, or `k x m` when `ta`) and `b` (`k x n`, or
/// `n x k` when `tb`), through faer's GEMM.
///
/// Parallel over blocks of rows of `out` on rayon's pool (or, when `out` has few rows, over
/// blocks of the reduction, summed afterwards) with each block's GEMM sequential: candle, faer
/// and rayon each bring a thread pool, and on two cores their spinning barriers cost more than
/// the arithmetic.
#[allow(clippy::too_many_arguments)]
fn gemm(out: &mut [f32], a: &[f32], ta: bool, b: &[f32], tb: bool, m: usize, k: usize, n: usize) {
    let threads = rayon::current_num_threads().max(1);
    let sub = |rows: std::ops::Range<usize>, red: std::ops::Range<usize>, dst: &mut [f32]| {
        let a =
            if ta { MatRef::from_row_major_slice(a, k, m).transpose() } else { MatRef::from_row_major_slice(a, m, k) };
        let b =
            if tb { MatRef::from_row_major_slice(b, n, k).transpose() } else { MatRef::from_row_major_slice(b, k, n) };
        let a = a.subrows(rows.start, rows.len()).subcols(red.start, red.len());
        let b = b.subrows(red.start, red.len());
        let dst = MatMut::from_row_major_slice_mut(dst, rows.len(), n);
        matmul(dst, Accum::Replace, a, b, 1.0f32, Par::Seq);
    };
    if threads == 1 || m * n * k < 1 << 16 {
        sub(0..m, 0..k, out);
    } else if m >= 64 * threads {
        let block = m.div_ceil(threads * 4);
        out.par_chunks_mut(block * n).enumerate().for_each(|(i, dst)| {
            let r0 = i * block;
            sub(r0..r0 + dst.len() / n, 0..k, dst);
        });
    } else {
        let block = k.div_ceil(threads);
        let partial: Vec<Vec<f32>> = (0..threads)
            .into_par_iter()
            .filter(|i| i * block < k)
            .map(|i| {
                let mut dst = vec![0f32; m * n];
                sub(0..m, i * block..((i + 1) * block).min(k), &mut dst);
                dst
            })
            .collect();
        out.fill(0.0);
        for p in partial {
            out.iter_mut().zip(&p).for_each(|(o, v)| *o += v);
        }
    }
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

/// Group normalisation of `B x H x W x C` over each sample's `H x W x C/G` values per group,
/// then `gamma * x + beta` per channel, then (optionally) a ReLU: one pass to gather moments and
/// one to write, each way, instead of a dozen candle ops.
pub(crate) struct GroupNormOp {
    groups: usize,
    eps: f64,
    relu: bool,
    /// Per (sample, group), the forward pass's mean and 1 / std, which the backward reuses.
    stats: Mutex<Vec<(f32, f32)>>,
}

impl GroupNormOp {
    pub(crate) fn new(groups: usize, eps: f64, relu: bool) -> Self {
        Self { groups, eps, relu, stats: Mutex::new(Vec::new()) }
    }
}

/// Pixels per task of the group norm's passes (a task stays within one sample).
const NORM_BLOCK: usize = 1024;

/// `(sample, pixel range)` of each task over `b` samples of `hw` pixels.
fn norm_tasks(b: usize, hw: usize) -> Vec<(usize, std::ops::Range<usize>)> {
    (0..b)
        .flat_map(|n| (0..hw.div_ceil(NORM_BLOCK)).map(move |k| (n, k * NORM_BLOCK..((k + 1) * NORM_BLOCK).min(hw))))
        .collect()
}

/// Per sample and channel, the sums that `moments` gathers over that sample's pixels (`2 x C`
/// per sample: `Σ first`, `Σ second`), reduced in f64 over tasks of [`NORM_BLOCK`] pixels.
fn per_channel_sums(
    b: usize,
    hw: usize,
    c: usize,
    moments: impl Fn(usize, std::ops::Range<usize>, &mut [f32], &mut [f32]) + Sync,
) -> Vec<f64> {
    let tasks = norm_tasks(b, hw);
    let parts: Vec<(usize, Vec<f32>)> = tasks
        .into_par_iter()
        .map(|(n, px)| {
            let mut m = vec![0f32; 2 * c];
            let (m1, m2) = m.split_at_mut(c);
            moments(n, px, m1, m2);
            (n, m)
        })
        .collect();
    let mut sums = vec![0f64; b * 2 * c];
    for (n, m) in parts {
        for (s, v) in sums[n * 2 * c..(n + 1) * 2 * c].iter_mut().zip(&m) {
            *s += f64::from(*v);
        }
    }
    sums
}

multiversion! {
/// Per channel of the pixels `x` (`px x c`): `Σ x` into `m1`, `Σ x²` into `m2`.
fn moments_of(x: &[f32], c: usize, m1: &mut [f32], m2: &mut [f32]) {
    for px in x.chunks_exact(c) {
        for ((a, b), v) in m1.iter_mut().zip(m2.iter_mut()).zip(px) {
            *a += v;
            *b += v * v;
        }
    }
}
}

multiversion! {
/// Per channel: `Σ dy'` into `m1` and `Σ dy' x` into `m2`, `dy'` being `dy` with the ReLU's
/// clamped outputs (`y <= 0`) zeroed when `relu`.
fn grad_moments_of(x: &[f32], y: &[f32], dy: &[f32], c: usize, relu: bool, m1: &mut [f32], m2: &mut [f32]) {
    for ((px, py), pg) in x.chunks_exact(c).zip(y.chunks_exact(c)).zip(dy.chunks_exact(c)) {
        for ch in 0..c {
            let g = if relu && py[ch] <= 0.0 { 0.0 } else { pg[ch] };
            m1[ch] += g;
            m2[ch] += g * px[ch];
        }
    }
}
}

multiversion! {
/// `out = max(a x + b, 0)` (or without the max) per channel, over pixels of `c` channels.
fn affine_rows(x: &[f32], out: &mut [f32], a: &[f32], b: &[f32], relu: bool) {
    let c = a.len();
    for (o, px) in out.chunks_exact_mut(c).zip(x.chunks_exact(c)) {
        for ch in 0..c {
            let v = px[ch] * a[ch] + b[ch];
            o[ch] = if relu && v < 0.0 { 0.0 } else { v };
        }
    }
}
}

multiversion! {
/// `dx = A dy' + B x + C` per channel (`coef` holds `A`, `B`, `C`, `c` each), `dy'` as in
/// [`grad_moments_of`].
fn grad_rows(x: &[f32], y: &[f32], dy: &[f32], dx: &mut [f32], coef: &[f32], relu: bool) {
    let c = coef.len() / 3;
    let (a, rest) = coef.split_at(c);
    let (bc, cc) = rest.split_at(c);
    for (((o, px), py), pg) in dx.chunks_exact_mut(c).zip(x.chunks_exact(c)).zip(y.chunks_exact(c)).zip(dy.chunks_exact(c)) {
        for ch in 0..c {
            let g = if relu && py[ch] <= 0.0 { 0.0 } else { pg[ch] };
            o[ch] = a[ch] * g + bc[ch] * px[ch] + cc[ch];
        }
    }
}
}

/// Per (sample, group) of `B x HW x C`: mean and 1 / std.
fn group_stats(x: &[f32], b: usize, hw: usize, c: usize, groups: usize, eps: f64) -> Vec<(f32, f32)> {
    let sums = per_channel_sums(b, hw, c, |n, px, m1, m2| {
        moments_of(&x[(n * hw + px.start) * c..(n * hw + px.end) * c], c, m1, m2)
    });
    let cg = c / groups;
    let count = (hw * cg) as f64;
    (0..b * groups)
        .map(|ng| {
            let (n, g) = (ng / groups, ng % groups);
            let s = &sums[n * 2 * c..(n + 1) * 2 * c];
            let s1: f64 = s[g * cg..(g + 1) * cg].iter().sum();
            let s2: f64 = s[c + g * cg..c + (g + 1) * cg].iter().sum();
            let mean = s1 / count;
            let var = (s2 / count - mean * mean).max(0.0);
            (mean as f32, (1.0 / (var + eps).sqrt()) as f32)
        })
        .collect()
}

/// A tensor's f32 values in place, for reading in a backward pass without the copy that
/// `to_vec1` makes.
struct HostF32<'a> {
    guard: candle_core::StorageRef<'a>,
    layout: &'a Layout,
}

impl<'a> HostF32<'a> {
    /// `t` must be contiguous (call `.contiguous()` first; it copies only when it is not).
    fn of(t: &'a Tensor) -> Self {
        let (guard, layout) = t.storage_and_layout();
        Self { guard, layout }
    }

    fn slice(&self) -> Result<&[f32]> {
        match &*self.guard {
            candle_core::Storage::Cpu(s) => slice(s, self.layout),
            _ => Err(candle_core::Error::Msg("custom op needs a CPU tensor".into())),
        }
    }
}

impl CustomOp3 for GroupNormOp {
    fn name(&self) -> &'static str {
        "group_norm"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let t0 = std::time::Instant::now();
        let (b, h, w, c) = l1.shape().dims4()?;
        non_empty(l1, "group_norm")?;
        let (x, gamma, beta) = (slice(s1, l1)?, slice(s2, l2)?, slice(s3, l3)?);
        if self.groups == 0 || c % self.groups != 0 || gamma.len() != c || beta.len() != c {
            return Err(candle_core::Error::Msg("group_norm: channels, groups and affine parameters disagree".into()));
        }
        let hw = h * w;
        let cg = c / self.groups;
        let stats = group_stats(x, b, hw, c, self.groups, self.eps);
        // Per (sample, channel): y = a x + b.
        let mut ab = vec![0f32; b * 2 * c];
        for n in 0..b {
            for ch in 0..c {
                let (mean, rstd) = stats[n * self.groups + ch / cg];
                let a = rstd * gamma[ch];
                ab[n * 2 * c + ch] = a;
                ab[n * 2 * c + c + ch] = beta[ch] - mean * a;
            }
        }
        let mut out = vec![0f32; x.len()];
        out.par_chunks_mut(hw * c).zip(x.par_chunks(hw * c)).zip(ab.par_chunks(2 * c)).for_each(|((o, xs), ab)| {
            o.par_chunks_mut(NORM_BLOCK * c).zip(xs.par_chunks(NORM_BLOCK * c)).for_each(|(o, xs)| {
                affine_rows(xs, o, &ab[..c], &ab[c..], self.relu);
            });
        });
        *self.stats.lock().map_err(|_| candle_core::Error::Msg("group_norm: poisoned statistics".into()))? = stats;
        tally(Kernel::NormForward, t0);
        Ok((CpuStorage::F32(out), Shape::from((b, h, w, c))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        gamma: &Tensor,
        _beta: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let t0 = std::time::Instant::now();
        let (b, h, w, c) = x.dims4()?;
        let (hw, groups) = (h * w, self.groups);
        let cg = c / groups;
        let (x, res, grad) = (x.contiguous()?, res.contiguous()?, grad.contiguous()?);
        let (xh, yh, gh) = (HostF32::of(&x), HostF32::of(&res), HostF32::of(&grad));
        let (xv, yv, dy) = (xh.slice()?, yh.slice()?, gh.slice()?);
        let gv = values(gamma)?;
        // Cloned, not taken: a graph may be differentiated more than once.
        let stats =
            self.stats.lock().map_err(|_| candle_core::Error::Msg("group_norm: poisoned statistics".into()))?.clone();
        if stats.len() != b * groups {
            return Err(candle_core::Error::Msg("group_norm: backward without its forward".into()));
        }
        let relu = self.relu;
        let sums = per_channel_sums(b, hw, c, |n, px, m1, m2| {
            let r = (n * hw + px.start) * c..(n * hw + px.end) * c;
            grad_moments_of(&xv[r.clone()], &yv[r.clone()], &dy[r], c, relu, m1, m2)
        });
        let count = (hw * cg) as f64;
        let mut dgamma = vec![0f64; c];
        let mut dbeta = vec![0f64; c];
        // Per (sample, channel): dx = A dy' + B x + C.
        let mut coef = vec![0f32; b * 3 * c];
        for n in 0..b {
            let s = &sums[n * 2 * c..(n + 1) * 2 * c];
            for g in 0..groups {
                let (mean, rstd) = stats[n * groups + g];
                let (mean, rstd) = (f64::from(mean), f64::from(rstd));
                let (mut ma, mut mb) = (0f64, 0f64);
                for ch in g * cg..(g + 1) * cg {
                    let t = rstd * (s[c + ch] - mean * s[ch]); // Σ dy' xhat
                    dgamma[ch] += t;
                    dbeta[ch] += s[ch];
                    ma += f64::from(gv[ch]) * s[ch];
                    mb += f64::from(gv[ch]) * t;
                }
                let (ma, mb) = (ma / count, mb / count);
                for ch in g * cg..(g + 1) * cg {
                    let k = &mut coef[n * 3 * c..(n + 1) * 3 * c];
                    k[ch] = (rstd * f64::from(gv[ch])) as f32;
                    k[c + ch] = (-rstd * rstd * mb) as f32;
                    k[2 * c + ch] = (rstd * (rstd * mean * mb - ma)) as f32;
                }
            }
        }
        let mut dx = vec![0f32; xv.len()];
        let block = NORM_BLOCK * c;
        dx.par_chunks_mut(hw * c).enumerate().for_each(|(n, dxn)| {
            let base = n * hw * c;
            dxn.par_chunks_mut(block).enumerate().for_each(|(k, o)| {
                let r = base + k * block..base + k * block + o.len();
                grad_rows(&xv[r.clone()], &yv[r.clone()], &dy[r], o, &coef[n * 3 * c..(n + 1) * 3 * c], relu);
            });
        });
        tally(Kernel::NormBackward, t0);
        let dev = x.device();
        let to = |v: Vec<f64>| Tensor::from_vec(v.into_iter().map(|x| x as f32).collect::<Vec<_>>(), c, dev);
        Ok((Some(Tensor::from_vec(dx, (b, h, w, c), dev)?), Some(to(dgamma)?), Some(to(dbeta)?)))
    }
}

/// An error for an input with no elements: the kernels split their work into chunks of rows,
/// which a zero-sized dimension would make empty.
fn non_empty(l: &Layout, what: &str) -> Result<()> {
    if l.shape().elem_count() == 0 {
        Err(candle_core::Error::Msg(format!("{what}: empty input {:?}", l.shape())))
    } else {
        Ok(())
    }
}

fn same_shape(l1: &Layout, l2: &Layout, what: &str) -> Result<()> {
    if l1.shape() == l2.shape() {
        Ok(())
    } else {
        Err(candle_core::Error::Msg(format!("{what}: shapes {:?} and {:?} differ", l1.shape(), l2.shape())))
    }
}

multiversion! {
/// `out = max(a + b, 0)`.
fn add_relu_into(a: &[f32], b: &[f32], out: &mut [f32]) {
    for ((o, x), y) in out.iter_mut().zip(a).zip(b) {
        let v = x + y;
        *o = if v < 0.0 { 0.0 } else { v };
    }
}
}

multiversion! {
/// `dx = dy` where the ReLU's output `y` is positive, else 0.
fn relu_grad_into(y: &[f32], dy: &[f32], dx: &mut [f32]) {
    for ((o, y), g) in dx.iter_mut().zip(y).zip(dy) {
        *o = if *y > 0.0 { *g } else { 0.0 };
    }
}
}

/// Chunk length of the element-wise ops' parallel passes.
const ELEMENTWISE_BLOCK: usize = 1 << 15;

/// `relu(a + b)`, the end of a residual block: one node where candle records two, whose
/// backward passes each cost a zero-fill and an add of the whole activation.
pub(crate) struct AddRelu;

impl CustomOp2 for AddRelu {
    fn name(&self) -> &'static str {
        "add_relu"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        same_shape(l1, l2, "add_relu")?;
        let (a, b) = (slice(s1, l1)?, slice(s2, l2)?);
        let mut out = vec![0f32; a.len()];
        out.par_chunks_mut(ELEMENTWISE_BLOCK)
            .zip(a.par_chunks(ELEMENTWISE_BLOCK).zip(b.par_chunks(ELEMENTWISE_BLOCK)))
            .for_each(|(o, (a, b))| add_relu_into(a, b, o));
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(&self, _a: &Tensor, _b: &Tensor, res: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (res, grad) = (res.contiguous()?, grad.contiguous()?);
        let (yh, gh) = (HostF32::of(&res), HostF32::of(&grad));
        let (y, dy) = (yh.slice()?, gh.slice()?);
        let mut dx = vec![0f32; y.len()];
        dx.par_chunks_mut(ELEMENTWISE_BLOCK)
            .zip(y.par_chunks(ELEMENTWISE_BLOCK).zip(dy.par_chunks(ELEMENTWISE_BLOCK)))
            .for_each(|(o, (y, g))| relu_grad_into(y, g, o));
        let dx = Tensor::from_vec(dx, res.shape(), res.device())?;
        Ok((Some(dx.clone()), Some(dx)))
    }
}

/// `a + up(p)` with `up` the nearest-neighbour upsampling by 2 of `p` (`B x H/2 x W/2 x C`
/// against `a`'s `B x H x W x C`): the feature pyramid's top-down merge, one node where the
/// reshape-broadcast-reshape-add it replaces records four.
pub(crate) struct AddUpsampled;

impl CustomOp2 for AddUpsampled {
    fn name(&self) -> &'static str {
        "add_upsampled"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let (b, h, w, c) = l1.shape().dims4()?;
        non_empty(l1, "add_upsampled")?;
        if l2.shape().dims4()? != (b, h / 2, w / 2, c) || h % 2 != 0 || w % 2 != 0 {
            return Err(candle_core::Error::Msg("add_upsampled: the coarse map is not half the fine one".into()));
        }
        let (a, p) = (slice(s1, l1)?, slice(s2, l2)?);
        let mut out = a.to_vec();
        out.par_chunks_mut(w * c).enumerate().for_each(|(row, o)| {
            let (n, y) = (row / h, row % h);
            let src = &p[(n * (h / 2) + y / 2) * (w / 2) * c..][..(w / 2) * c];
            for (x, ox) in o.chunks_exact_mut(c).enumerate() {
                ox.iter_mut().zip(&src[(x / 2) * c..][..c]).for_each(|(o, v)| *o += v);
            }
        });
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(&self, _a: &Tensor, p: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (b, h, w, c) = grad.dims4()?;
        let g = grad.contiguous()?;
        let gh = HostF32::of(&g);
        let dy = gh.slice()?;
        let (ho, wo) = (h / 2, w / 2);
        let mut dp = vec![0f32; b * ho * wo * c];
        dp.par_chunks_mut(wo * c).enumerate().for_each(|(row, o)| {
            let (n, y) = (row / ho, row % ho);
            for fy in 0..2 {
                let src = &dy[(n * h + 2 * y + fy) * w * c..][..w * c];
                for (x, ox) in o.chunks_exact_mut(c).enumerate() {
                    for fx in 0..2 {
                        ox.iter_mut().zip(&src[(2 * x + fx) * c..][..c]).for_each(|(o, v)| *o += v);
                    }
                }
            }
        });
        Ok((Some(g.clone()), Some(Tensor::from_vec(dp, p.shape(), p.device())?)))
    }
}

/// `x W + b` over the last (channel) dimension of `x` (`... x in`, `W` of `in x out`): one node
/// for the reshapes, product and broadcast sum a dense layer is in candle's ops.
pub(crate) struct DenseOp;

impl CustomOp3 for DenseOp {
    fn name(&self) -> &'static str {
        "dense"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (cin, cout) = l2.shape().dims2()?;
        non_empty(l1, "dense")?;
        non_empty(l2, "dense")?;
        let dims = l1.shape().dims();
        if dims.last() != Some(&cin) || l3.shape().dims1()? != cout {
            return Err(candle_core::Error::Msg("dense: input, weights and bias disagree".into()));
        }
        let (x, w, bias) = (slice(s1, l1)?, slice(s2, l2)?, slice(s3, l3)?);
        let rows = x.len() / cin;
        let mut out = vec![0f32; rows * cout];
        gemm(&mut out, x, false, w, false, rows, cin, cout);
        out.par_chunks_mut(cout * 256).for_each(|o| {
            for r in o.chunks_exact_mut(cout) {
                r.iter_mut().zip(bias).for_each(|(o, b)| *o += b);
            }
        });
        let mut shape = dims.to_vec();
        if let Some(last) = shape.last_mut() {
            *last = cout;
        }
        Ok((CpuStorage::F32(out), Shape::from(shape)))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        bias: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (cin, cout) = w.dims2()?;
        let (x, w, grad) = (x.contiguous()?, w.contiguous()?, grad.contiguous()?);
        let (xh, wh, gh) = (HostF32::of(&x), HostF32::of(&w), HostF32::of(&grad));
        let (xv, wv, dy) = (xh.slice()?, wh.slice()?, gh.slice()?);
        let rows = xv.len() / cin;
        let mut dx = vec![0f32; rows * cin];
        gemm(&mut dx, dy, false, wv, true, rows, cout, cin);
        let mut dw = vec![0f32; cin * cout];
        gemm(&mut dw, xv, true, dy, false, cin, rows, cout);
        let mut db = vec![0f32; cout];
        for r in dy.chunks_exact(cout) {
            db.iter_mut().zip(r).for_each(|(d, g)| *d += g);
        }
        let dev = x.device();
        Ok((
            Some(Tensor::from_vec(dx, x.shape(), dev)?),
            Some(Tensor::from_vec(dw, (cin, cout), dev)?),
            Some(Tensor::from_vec(db, bias.shape(), dev)?),
        ))
    }
}

/// The subspace InfoNCE of one query (Eqs. 6 and 8) fused into one op: for points `i` with
/// orthonormal bases `U_i` (`N x T x D`) and the query's pixel embeddings `e_x` (`P x D`),
/// `loss_i = logsumexp_x(s_ix / τ) - s_i,target / τ` with `s_ix = |U_iᵀ e_x| / |e_x|`.
///
/// Composed from candle's ops this is a dozen `N x P` tensors (each a pass over memory forward,
/// two backward, plus a zero-fill and an add per node); fused it is one GEMM and one pass
/// forward, three GEMMs and two passes backward, which recompute the scores rather than keep
/// them.
pub(crate) struct SubspaceInfoNce {
    pub(crate) targets: Vec<u32>,
    pub(crate) temperature: f32,
}

/// `1 / |e_x|` with the same small constant as the unfused similarity.
fn inverse_norms(e: &[f32], d: usize) -> Vec<f32> {
    e.chunks(d).map(|x| 1.0 / (x.iter().map(|v| v * v).sum::<f32>() + 1e-12).sqrt()).collect()
}

impl SubspaceInfoNce {
    /// `G = U Eᵀ` (`N·T x P`), then per point the scores (overwriting its first template row of a
    /// separate `N x P` buffer) and the log-sum-exp of the logits.
    fn scores(
        &self,
        u: &[f32],
        e: &[f32],
        (n, t, d, p): (usize, usize, usize, usize),
    ) -> (Vec<f32>, Vec<f32>, Vec<f32>, Vec<f32>) {
        let mut g = vec![0f32; n * t * p];
        gemm(&mut g, u, false, e, true, n * t, d, p);
        let inv = inverse_norms(e, d);
        let mut s = vec![0f32; n * p];
        let inv_tau = 1.0 / self.temperature;
        let lse: Vec<f32> = s
            .par_chunks_mut(p)
            .enumerate()
            .map(|(i, si)| {
                let gi = &g[i * t * p..(i + 1) * t * p];
                let mut max = f32::NEG_INFINITY;
                for (x, sx) in si.iter_mut().enumerate() {
                    let mut proj = 0f32;
                    for k in 0..t {
                        let v = gi[k * p + x];
                        proj += v * v;
                    }
                    *sx = (proj + 1e-12).sqrt() * inv[x];
                    max = max.max(*sx * inv_tau);
                }
                max + exp_sum(si, inv_tau, max).ln() as f32
            })
            .collect();
        (g, s, inv, lse)
    }
}

impl CustomOp2 for SubspaceInfoNce {
    fn name(&self) -> &'static str {
        "subspace_info_nce"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let (n, t, d) = l1.shape().dims3()?;
        let (p, d2) = l2.shape().dims2()?;
        if d != d2 || self.targets.len() != n || self.targets.iter().any(|x| *x as usize >= p) {
            return Err(candle_core::Error::Msg("subspace_info_nce: mismatched shapes or targets".into()));
        }
        let (_, s, _, lse) = self.scores(slice(s1, l1)?, slice(s2, l2)?, (n, t, d, p));
        let inv_tau = 1.0 / self.temperature;
        let out: Vec<f32> = (0..n).map(|i| lse[i] - s[i * p + self.targets[i] as usize] * inv_tau).collect();
        Ok((CpuStorage::F32(out), Shape::from(n)))
    }

    fn bwd(
        &self,
        basis: &Tensor,
        pixels: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (n, t, d) = basis.dims3()?;
        let p = pixels.dim(0)?;
        let (u, e, go) = (values(basis)?, values(pixels)?, values(grad)?);
        let (mut g, mut s, inv, lse) = self.scores(&u, &e, (n, t, d, p));
        let inv_tau = 1.0 / self.temperature;
        // a_ix = dloss_i/ds_ix; then g becomes B = a g / (r |e|) (the gradient wrt G) and s
        // becomes a s / |e|² (for the gradient through |e|).
        g.par_chunks_mut(t * p).zip(s.par_chunks_mut(p)).enumerate().for_each(|(i, (gi, si))| {
            let target = self.targets[i] as usize;
            for x in 0..p {
                let soft = fast_exp(si[x] * inv_tau - lse[i]);
                let a = go[i] * (soft - f32::from(u8::from(x == target))) * inv_tau;
                // r = s |e|, so a / (r |e|) = a / (s |e|²).
                let r = si[x] / inv[x];
                let scale = a * inv[x] / r.max(1e-30);
                for k in 0..t {
                    gi[k * p + x] *= scale;
                }
                si[x] = a * si[x] * inv[x] * inv[x];
            }
        });
        let mut du = vec![0f32; n * t * d];
        gemm(&mut du, &g, false, &e, false, n * t, p, d);
        let mut de = vec![0f32; p * d];
        gemm(&mut de, &g, true, &u, false, p, n * t, d);
        de.par_chunks_mut(d).enumerate().for_each(|(x, dex)| {
            let c: f32 = (0..n).map(|i| s[i * p + x]).sum();
            for (o, ev) in dex.iter_mut().zip(&e[x * d..(x + 1) * d]) {
                *o -= c * ev;
            }
        });
        let dev = basis.device();
        Ok((Some(Tensor::from_vec(du, (n, t, d), dev)?), Some(Tensor::from_vec(de, (p, d), dev)?)))
    }
}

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

/// [`SubspaceInfoNce`] of a step's queries at once, on the encoder's raw `B x h x w x D` cells
/// instead of pixel embeddings: point `i` is scored against the pixels of image `slots[i]` of
/// the batch, upsampled bilinearly inside the op. The values are those of
/// `subspace_info_nce(basis_i, upsample_to_pixels(raw[slots[i]]))`.
///
/// One graph node for a step's whole loss: selecting each query's cells with `narrow` costs, in
/// backward, a zero-filled gradient of the whole batch per query. Per query the product
/// `U Eᵀ` is one GEMM at pixel resolution (faster than gathering four cells per pixel per
/// template row), and the backward, which recomputes the scores rather than keep them, is two
/// more and the adjoint of the upsampling.
pub(crate) struct RawSubspaceInfoNce {
    /// Per point, the batch image of its query.
    pub(crate) slots: Vec<u32>,
    /// Per point, the pixel (row-major index) of its true projection.
    pub(crate) targets: Vec<u32>,
    pub(crate) temperature: f32,
    /// `(H, W)`, the pixel grid.
    pub(crate) pixels: (usize, usize),
}

/// A pixel's four cells (flat indices) and their bilinear weights.
type PixelTaps = ([usize; 4], [f32; 4]);

/// The [`PixelTaps`] of each pixel, row-major pixels.
fn pixel_taps((hp, wp): (usize, usize), (h, w): (usize, usize)) -> Vec<PixelTaps> {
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

/// One image's pixel embeddings `E` (`P x D`, interpolated from its cells `raw`, `h·w x D`) and
/// `1 / |e(x)|` per pixel, with the same small constant as the unfused similarity.
fn upsample_cells(raw: &[f32], taps: &[PixelTaps], d: usize) -> (Vec<f32>, Vec<f32>) {
    const BLOCK: usize = 512;
    let mut e = vec![0f32; taps.len() * d];
    let mut inv = vec![0f32; taps.len()];
    e.par_chunks_mut(BLOCK * d).zip(inv.par_chunks_mut(BLOCK)).enumerate().for_each(|(blk, (eb, ib))| {
        interpolate_pixels(raw, &taps[blk * BLOCK..], d, eb, ib);
    });
    (e, inv)
}

multiversion! {
/// [`upsample_cells`] for the pixels of `eb` (`ib.len()` of them, from `taps[0]` on).
fn interpolate_pixels(raw: &[f32], taps: &[PixelTaps], d: usize, eb: &mut [f32], ib: &mut [f32]) {
    for ((ex, ix), (c, wt)) in eb.chunks_mut(d).zip(ib.iter_mut()).zip(taps) {
        let r = [&raw[c[0] * d..][..d], &raw[c[1] * d..][..d], &raw[c[2] * d..][..d], &raw[c[3] * d..][..d]];
        for k in 0..d {
            ex[k] = wt[0] * r[0][k] + wt[1] * r[1][k] + wt[2] * r[2][k] + wt[3] * r[3][k];
        }
        let mut acc = [0f32; 8];
        let mut chunks = ex.chunks_exact(8);
        for c in &mut chunks {
            for (a, v) in acc.iter_mut().zip(c) {
                *a += v * v;
            }
        }
        let n2 = acc.iter().sum::<f32>() + chunks.remainder().iter().map(|v| v * v).sum::<f32>();
        *ix = 1.0 / (n2 + 1e-12).sqrt();
    }
}
}

/// The adjoint of [`upsample_cells`]' interpolation: adds each pixel's gradient `de` to its
/// cells in `draw`.
fn spread_to_cells(de: &[f32], taps: &[PixelTaps], d: usize, draw: &mut [f32]) {
    for ((c, wt), g) in taps.iter().zip(de.chunks(d)) {
        for j in 0..4 {
            let dst = &mut draw[c[j] * d..][..d];
            for (o, v) in dst.iter_mut().zip(g) {
                *o += wt[j] * v;
            }
        }
    }
}

multiversion! {
/// One point's scores `s_x = |U_iᵀ e(x)| / |e(x)|` from its rows of `G = U Eᵀ` (`T x P`) into `s`,
/// and their log-sum-exp at `1 / τ`. In blocks of 16 pixels, all `T` rows at once, so that one
/// pass over `s` vectorises.
fn point_scores(gi: &[f32], inv: &[f32], inv_tau: f32, s: &mut [f32]) -> f32 {
    const L: usize = 16;
    let p = s.len();
    let t = gi.len() / p;
    let mut maxv = [f32::NEG_INFINITY; L];
    let full = p / L * L;
    for x0 in (0..full).step_by(L) {
        let mut acc = [1e-12f32; L];
        for k in 0..t {
            let row = &gi[k * p + x0..k * p + x0 + L];
            for j in 0..L {
                acc[j] += row[j] * row[j];
            }
        }
        let (iv, out) = (&inv[x0..x0 + L], &mut s[x0..x0 + L]);
        for j in 0..L {
            out[j] = acc[j].sqrt() * iv[j];
            maxv[j] = if out[j] > maxv[j] { out[j] } else { maxv[j] };
        }
    }
    let mut max = maxv.iter().fold(f32::NEG_INFINITY, |m, v| m.max(*v));
    for x in full..p {
        let proj: f32 = (0..t).map(|k| gi[k * p + x] * gi[k * p + x]).sum();
        s[x] = (proj + 1e-12).sqrt() * inv[x];
        max = max.max(s[x]);
    }
    let max = max * inv_tau;
    max + exp_sum(s, inv_tau, max).ln() as f32
}
}

multiversion! {
/// One point's backward: with `gi` its rows of `G = U Eᵀ`, `a_x = dloss/ds_x` (softmax part
/// minus the target's one, times the output gradient `go_tau` / τ), `gi` becomes the gradient wrt
/// `G`, `a g / (|U_iᵀ e| |e|)`, and `ci` holds `a s / |e|²`, `e(x)`'s coefficient in the gradient
/// through `1 / |e(x)|`; `s` is scratch. Whole-row passes, so that they vectorise.
fn point_gradient(gi: &mut [f32], ci: &mut [f32], s: &mut [f32], inv: &[f32], inv_tau: f32, go_tau: f32, target: usize) {
    let p = s.len();
    let lse = point_scores(gi, inv, inv_tau, s);
    let s_target = s[target];
    // |U_iᵀ e| = s |e| = s / inv.
    for ((sx, cx), ix) in s.iter_mut().zip(ci.iter_mut()).zip(inv) {
        let a = go_tau * fast_exp(*sx * inv_tau - lse);
        let i2 = ix * ix;
        *cx = a * *sx * i2;
        *sx = a * i2 / sx.max(1e-30);
    }
    let i2 = inv[target] * inv[target];
    ci[target] -= go_tau * s_target * i2;
    s[target] -= go_tau * i2 / s_target.max(1e-30);
    for row in gi.chunks_exact_mut(p) {
        row.iter_mut().zip(s.iter()).for_each(|(g, scale)| *g *= scale);
    }
}
}

/// The points of each query: `(slot, point indices)`, in order of first appearance.
fn points_by_slot(slots: &[u32]) -> Vec<(usize, Vec<usize>)> {
    let mut groups: Vec<(usize, Vec<usize>)> = Vec::new();
    for (i, s) in slots.iter().enumerate() {
        match groups.iter_mut().find(|g| g.0 == *s as usize) {
            Some(g) => g.1.push(i),
            None => groups.push((*s as usize, vec![i])),
        }
    }
    groups
}

/// The rows of `u` (`N x T·D`) of the points `idx`, side by side.
fn gather_points(u: &[f32], idx: &[usize], row: usize) -> Vec<f32> {
    idx.iter().flat_map(|i| u[i * row..(i + 1) * row].iter().copied()).collect()
}

impl RawSubspaceInfoNce {
    fn dims(&self, l1: &Layout, l2: &Layout) -> Result<(usize, usize, usize, usize, usize, usize)> {
        let (n, t, d) = l1.shape().dims3()?;
        let (b, h, w, d2) = l2.shape().dims4()?;
        let p = self.pixels.0 * self.pixels.1;
        let bad_target = self.targets.iter().any(|x| *x as usize >= p);
        let bad_slot = self.slots.iter().any(|x| *x as usize >= b);
        if d != d2 || self.targets.len() != n || self.slots.len() != n || bad_target || bad_slot || h * w * t * d == 0 {
            return Err(candle_core::Error::Msg("raw_subspace_info_nce: mismatched shapes, slots or targets".into()));
        }
        Ok((n, t, d, b, h, w))
    }
}

/// `Σ exp(scale · s - shift)` in lanes of 16 that the compiler vectorises.
#[inline(always)]
fn exp_sum(s: &[f32], scale: f32, shift: f32) -> f64 {
    let mut acc = [0f32; 16];
    let mut chunks = s.chunks_exact(16);
    for c in &mut chunks {
        for (a, v) in acc.iter_mut().zip(c) {
            *a += fast_exp(v * scale - shift);
        }
    }
    let tail: f64 = chunks.remainder().iter().map(|v| f64::from(fast_exp(v * scale - shift))).sum();
    acc.iter().map(|a| f64::from(*a)).sum::<f64>() + tail
}

/// `exp(x)` to below 5e-7 relative error (tested), branch-free so that loops over it vectorise: the
/// softmax over all pixels takes hundreds of thousands per point and glibc's scalar `expf` took
/// most of the loss's time. Exactly 0 below -87 (where f32 would go subnormal).
#[inline(always)]
fn fast_exp(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    // Round to nearest by the 1.5·2²³ trick: `f32::floor` is a libm call on the baseline x86-64
    // target (no SSE4.1), which stops the loop from vectorising.
    const ROUND: f32 = 12_582_912.0;
    let xc = x.clamp(-87.0, 88.0);
    let n = (xc * LOG2E + ROUND) - ROUND;
    let r = xc - n * LN2_HI - n * LN2_LO;
    let p = 1.0 + r * (1.0 + r * (0.5 + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0))))));
    let scale = f32::from_bits(((n as i32 + 127) as u32) << 23);
    if x < -87.0 { 0.0 } else { p * scale }
}

impl CustomOp2 for RawSubspaceInfoNce {
    fn name(&self) -> &'static str {
        "raw_subspace_info_nce"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let t0 = std::time::Instant::now();
        let (n, t, d, _, h, w) = self.dims(l1, l2)?;
        let (u, raw) = (slice(s1, l1)?, slice(s2, l2)?);
        let (hw, p) = (h * w, self.pixels.0 * self.pixels.1);
        let taps = pixel_taps(self.pixels, (h, w));
        let inv_tau = 1.0 / self.temperature;
        let mut out = vec![0f32; n];
        for (slot, idx) in points_by_slot(&self.slots) {
            let ug = gather_points(u, &idx, t * d);
            let (e, inv) = upsample_cells(&raw[slot * hw * d..(slot + 1) * hw * d], &taps, d);
            let mut g = vec![0f32; idx.len() * t * p];
            gemm(&mut g, &ug, false, &e, true, idx.len() * t, d, p);
            let losses: Vec<f32> = g
                .par_chunks(t * p)
                .zip(&idx)
                .map_init(
                    || vec![0f32; p],
                    |s, (gi, i)| {
                        let lse = point_scores(gi, &inv, inv_tau, s);
                        lse - s[self.targets[*i] as usize] * inv_tau
                    },
                )
                .collect();
            for (i, l) in idx.iter().zip(losses) {
                out[*i] = l;
            }
        }
        tally(Kernel::LossForward, t0);
        Ok((CpuStorage::F32(out), Shape::from(n)))
    }

    fn bwd(
        &self,
        basis: &Tensor,
        raw: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let t0 = std::time::Instant::now();
        let (n, t, d) = basis.dims3()?;
        let (b, h, w, _) = raw.dims4()?;
        let (hw, p) = (h * w, self.pixels.0 * self.pixels.1);
        let (u, r, go) = (values(basis)?, values(raw)?, values(grad)?);
        let taps = pixel_taps(self.pixels, (h, w));
        let inv_tau = 1.0 / self.temperature;
        let mut du = vec![0f32; n * t * d];
        let mut dr = vec![0f32; b * hw * d];
        for (slot, idx) in points_by_slot(&self.slots) {
            let ng = idx.len();
            let ug = gather_points(&u, &idx, t * d);
            let (e, inv) = upsample_cells(&r[slot * hw * d..(slot + 1) * hw * d], &taps, d);
            let mut g = vec![0f32; ng * t * p];
            gemm(&mut g, &ug, false, &e, true, ng * t, d, p);
            // a_ix = dloss_i/ds_ix; then g becomes the gradient wrt G, a g / (|U_iᵀ e| |e|), and
            // coef holds a s / |e|², e(x)'s coefficient in the gradient through 1 / |e(x)|. In
            // whole-row passes (the softmax part, then the target's -1) so that they vectorise.
            let mut coef = vec![0f32; ng * p];
            g.par_chunks_mut(t * p).zip(coef.par_chunks_mut(p)).zip(&idx).for_each_init(
                || vec![0f32; p],
                |s, ((gi, ci), i)| {
                    let target = self.targets[*i] as usize;
                    point_gradient(gi, ci, s, &inv, inv_tau, go[*i] * inv_tau, target);
                },
            );
            let mut dug = vec![0f32; ng * t * d];
            gemm(&mut dug, &g, false, &e, false, ng * t, p, d);
            for (j, i) in idx.iter().enumerate() {
                du[i * t * d..(i + 1) * t * d].copy_from_slice(&dug[j * t * d..(j + 1) * t * d]);
            }
            let mut de = vec![0f32; p * d];
            gemm(&mut de, &g, true, &ug, false, p, ng * t, d);
            let mut csum = vec![0f32; p];
            for row in coef.chunks_exact(p) {
                csum.iter_mut().zip(row).for_each(|(c, v)| *c += v);
            }
            de.par_chunks_mut(d).zip(e.par_chunks(d)).zip(&csum).for_each(|((dex, ex), c)| {
                for (o, ev) in dex.iter_mut().zip(ex) {
                    *o -= c * ev;
                }
            });
            spread_to_cells(&de, &taps, d, &mut dr[slot * hw * d..(slot + 1) * hw * d]);
        }
        let dev = basis.device();
        tally(Kernel::LossBackward, t0);
        Ok((Some(Tensor::from_vec(du, (n, t, d), dev)?), Some(Tensor::from_vec(dr, (b, h, w, d), dev)?)))
    }
}

/// Bilinear reads of the encoder's raw cells at points' projections in the templates: read `j`
/// of the output (`M x T x D`, row-major over `(point, template)`) is
/// `Σ weights · raw[slot, cells]`, or zeros for a point outside that template. One graph node in
/// place of a sampling matrix, a product and a `narrow` per template (each `narrow` costing a
/// zero-filled gradient of the whole batch in backward).
pub(crate) struct SampleCells {
    reads: Vec<Option<(usize, PixelTaps)>>,
    points: usize,
    templates: usize,
}

impl SampleCells {
    /// `reads` (`points · templates` of them): the batch image and pixel position `(u, v)` of
    /// each, `None` where the point is outside the template; the cells form an `h x w` grid
    /// `stride` pixels apart (cell `(i, j)` centred at pixel `((j + 0.5) stride, (i + 0.5) stride)`),
    /// clamped at the outer cell centres.
    pub(crate) fn new(
        reads: &[Option<(usize, (f64, f64))>],
        (points, templates): (usize, usize),
        (h, w): (usize, usize),
        stride: f64,
    ) -> Self {
        let reads = reads
            .iter()
            .map(|r| {
                r.map(|(slot, (u, v))| {
                    let x = (u / stride - 0.5).clamp(0.0, (w - 1) as f64);
                    let y = (v / stride - 0.5).clamp(0.0, (h - 1) as f64);
                    let (x0, y0) = (x.floor() as usize, y.floor() as usize);
                    let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
                    let (fx, fy) = ((x - x0 as f64) as f32, (y - y0 as f64) as f32);
                    let cells = [y0 * w + x0, y0 * w + x1, y1 * w + x0, y1 * w + x1];
                    (slot, (cells, [(1.0 - fx) * (1.0 - fy), fx * (1.0 - fy), (1.0 - fx) * fy, fx * fy]))
                })
            })
            .collect();
        Self { reads, points, templates }
    }
}

impl candle_core::CustomOp1 for SampleCells {
    fn name(&self) -> &'static str {
        "sample_cells"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout) -> Result<(CpuStorage, Shape)> {
        let (b, h, w, d) = l1.shape().dims4()?;
        let raw = slice(s1, l1)?;
        let hw = h * w;
        let ok = self.reads.len() == self.points * self.templates
            && self.reads.iter().flatten().all(|(slot, (c, _))| *slot < b && c.iter().all(|c| *c < hw));
        if !ok {
            return Err(candle_core::Error::Msg("sample_cells: reads outside the batch's cells".into()));
        }
        let mut out = vec![0f32; self.reads.len() * d];
        for (o, read) in out.chunks_mut(d).zip(&self.reads) {
            if let Some((slot, (c, wt))) = read {
                let base = &raw[slot * hw * d..];
                for j in 0..4 {
                    for (o, v) in o.iter_mut().zip(&base[c[j] * d..][..d]) {
                        *o += wt[j] * v;
                    }
                }
            }
        }
        Ok((CpuStorage::F32(out), Shape::from((self.points, self.templates, d))))
    }

    fn bwd(&self, raw: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let (b, h, w, d) = raw.dims4()?;
        let hw = h * w;
        let g = values(grad)?;
        let mut dr = vec![0f32; b * hw * d];
        for (gj, read) in g.chunks(d).zip(&self.reads) {
            if let Some((slot, (c, wt))) = read {
                for j in 0..4 {
                    let dst = &mut dr[(slot * hw + c[j]) * d..][..d];
                    for (o, v) in dst.iter_mut().zip(gj) {
                        *o += wt[j] * v;
                    }
                }
            }
        }
        Ok(Some(Tensor::from_vec(dr, (b, h, w, d), raw.device())?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};
    use rand::{Rng, SeedableRng};

    /// A seeded uniform tensor (candle's CPU `rand` cannot be seeded; these tests must not be
    /// flaky: a finite difference across a ReLU kink fails).
    fn uniform(lo: f32, hi: f32, shape: impl Into<Shape>, seed: u64) -> Tensor {
        let shape = shape.into();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let v: Vec<f32> = (0..shape.elem_count()).map(|_| rng.random_range(lo..hi)).collect();
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
    }

    /// Central finite differences of `f` at `x` along a few coordinates, against autograd.
    fn check_grad(f: impl Fn(&Tensor) -> Result<Tensor>, x: &Var, coords: &[usize]) {
        let loss = f(x.as_tensor()).unwrap();
        let grads = loss.backward().unwrap();
        let g = values(grads.get(x.as_tensor()).unwrap()).unwrap();
        let base = values(x.as_tensor()).unwrap();
        for &i in coords {
            let eps = 1e-2f32;
            let mut plus = base.clone();
            plus[i] += eps;
            let mut minus = base.clone();
            minus[i] -= eps;
            let shape = x.as_tensor().shape().clone();
            let dev = Device::Cpu;
            let lp = f(&Tensor::from_vec(plus, shape.clone(), &dev).unwrap()).unwrap().to_scalar::<f32>().unwrap();
            let lm = f(&Tensor::from_vec(minus, shape, &dev).unwrap()).unwrap().to_scalar::<f32>().unwrap();
            let fd = (lp - lm) / (2.0 * eps);
            assert!((fd - g[i]).abs() < 2e-2 * (1.0 + fd.abs()), "coord {i}: fd {fd} vs autograd {}", g[i]);
        }
    }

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
    fn kernel_times_count_the_kernels_that_ran() {
        let x = uniform(-1f32, 1f32, (1, 64, 64, 16), 7);
        let w = uniform(-1f32, 1f32, (9 * 16, 16), 8);
        let before = take_kernel_times();
        let y = x.apply_op2(&w, ConvOp(Window::Same3x3)).unwrap();
        assert_eq!(y.dims4().unwrap(), (1, 64, 64, 16));
        // Other tests' kernels may run meanwhile and add to the counters, never take from them.
        assert!(take_kernel_times().conv_forward_ms > 0.0, "before: {before:?}");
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
    fn group_norm_normalises_and_its_gradients_match_finite_differences() {
        let x = uniform(-2f32, 3f32, (2, 3, 3, 8), 4);
        let gamma = uniform(0.5f32, 1.5f32, 8, 5);
        let beta = uniform(-1f32, 1f32, 8, 6);
        let y = x
            .apply_op3(&gamma.ones_like().unwrap(), &gamma.zeros_like().unwrap(), GroupNormOp::new(2, 1e-5, false))
            .unwrap();
        // Each (sample, group) has mean 0 and variance 1.
        let yg = y.reshape((2, 9, 2, 4)).unwrap();
        let mean = yg.mean_keepdim((1, 3)).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        let var = yg.sqr().unwrap().mean_keepdim((1, 3)).unwrap();
        let var_err = (var - 1.0).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(mean < 1e-5 && var_err < 1e-3, "{mean} {var_err}");
        let weights = uniform(-1f32, 1f32, (2, 3, 3, 8), 7);
        let vx = Var::from_tensor(&x).unwrap();
        check_grad(
            |t| t.apply_op3(&gamma, &beta, GroupNormOp::new(2, 1e-5, false))?.mul(&weights)?.sum_all(),
            &vx,
            &[0, 5, 40, 143],
        );
        check_grad(
            |t| t.apply_op3(&gamma, &beta, GroupNormOp::new(2, 1e-5, true))?.mul(&weights)?.sum_all(),
            &vx,
            &[1, 6, 41, 140],
        );
        let vg = Var::from_tensor(&gamma).unwrap();
        check_grad(
            |t| x.apply_op3(t, &beta, GroupNormOp::new(2, 1e-5, false))?.mul(&weights)?.sum_all(),
            &vg,
            &[0, 3, 7],
        );
    }

    #[test]
    fn fused_subspace_info_nce_matches_the_composed_loss_and_its_gradients() {
        let dev = Device::Cpu;
        let (n, t, d, p) = (3, 4, 6, 50);
        let f = uniform(-1f32, 1f32, (n, t, d), 8);
        let mask = Tensor::ones((n, t), candle_core::DType::F32, &dev).unwrap();
        let basis = crate::loss::gram_schmidt(&f, &mask).unwrap();
        let e = uniform(-1f32, 1f32, (p, d), 9);
        let targets = vec![3u32, 17, 49];
        let tau = 0.05;
        let composed = |b: &Tensor, e: &Tensor| -> Result<Tensor> {
            let sim = crate::loss::subspace_similarity(b, e)?;
            crate::loss::info_nce(&sim, &targets, &[1.0; 3], tau)
        };
        let fused = |b: &Tensor, e: &Tensor| -> Result<Tensor> {
            b.apply_op2(e, SubspaceInfoNce { targets: targets.clone(), temperature: tau as f32 })?.mean_all()
        };
        let ve = same_loss_and_gradients(composed, fused, &basis, &e);
        check_grad(|x| fused(&basis, x), &ve, &[0, 40, 133, 299]);
    }

    /// Checks that two losses of `(basis, embeddings)` agree in value and in both gradients;
    /// returns the embeddings as a variable for further checks.
    fn same_loss_and_gradients(
        reference: impl Fn(&Tensor, &Tensor) -> Result<Tensor>,
        ours: impl Fn(&Tensor, &Tensor) -> Result<Tensor>,
        basis: &Tensor,
        e: &Tensor,
    ) -> Var {
        let a = reference(basis, e).unwrap().to_scalar::<f32>().unwrap();
        let b = ours(basis, e).unwrap().to_scalar::<f32>().unwrap();
        assert!((a - b).abs() < 1e-4 * (1.0 + a.abs()), "{a} vs {b}");
        let vb = Var::from_tensor(basis).unwrap();
        let ve = Var::from_tensor(e).unwrap();
        let ga = reference(vb.as_tensor(), ve.as_tensor()).unwrap().backward().unwrap();
        let gb = ours(vb.as_tensor(), ve.as_tensor()).unwrap().backward().unwrap();
        for v in [&vb, &ve] {
            let x = values(ga.get(v.as_tensor()).unwrap()).unwrap();
            let y = values(gb.get(v.as_tensor()).unwrap()).unwrap();
            let scale = x.iter().fold(0f32, |m, v| m.max(v.abs()));
            let err = x.iter().zip(&y).fold(0f32, |m, (a, b)| m.max((a - b).abs()));
            assert!(scale > 1e-3 && err < 1e-3 * scale, "gradient error {err} of scale {scale}");
        }
        ve
    }

    /// Checks that `ours` and `reference` (functions of `inputs`, each giving a tensor of the
    /// same shape) agree in value and in every input's gradient of a seeded weighted sum.
    fn same_as_reference(
        reference: impl Fn(&[Tensor]) -> Result<Tensor>,
        ours: impl Fn(&[Tensor]) -> Result<Tensor>,
        inputs: &[Tensor],
    ) {
        let vars: Vec<Var> = inputs.iter().map(|t| Var::from_tensor(t).unwrap()).collect();
        let ts: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
        let (a, b) = (reference(&ts).unwrap(), ours(&ts).unwrap());
        assert_eq!(a.dims(), b.dims());
        let (va, vb) = (values(&a).unwrap(), values(&b).unwrap());
        let scale = va.iter().fold(1f32, |m, v| m.max(v.abs()));
        let err = va.iter().zip(&vb).fold(0f32, |m, (x, y)| m.max((x - y).abs()));
        assert!(err < 1e-5 * scale, "values differ by {err} (scale {scale})");
        let weights = uniform(-1f32, 1f32, a.shape().clone(), 99);
        let ga = a.mul(&weights).unwrap().sum_all().unwrap().backward().unwrap();
        let gb = b.mul(&weights).unwrap().sum_all().unwrap().backward().unwrap();
        for (i, v) in vars.iter().enumerate() {
            let x = values(ga.get(v.as_tensor()).unwrap()).unwrap();
            let y = values(gb.get(v.as_tensor()).unwrap()).unwrap();
            let scale = x.iter().fold(0f32, |m, v| m.max(v.abs()));
            let err = x.iter().zip(&y).fold(0f32, |m, (a, b)| m.max((a - b).abs()));
            assert!(scale > 1e-3 && err < 1e-4 * scale, "input {i}: gradient error {err} of scale {scale}");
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

    #[test]
    fn group_norm_over_many_blocks_matches_candle_ops() {
        // More pixels than one task's block, several samples, with and without the ReLU.
        let (b, h, w, c, groups) = (3, 40, 36, 8, 4);
        let x = (uniform(-2f32, 3f32, (b, h, w, c), 22) * 1.5).unwrap();
        let gamma = uniform(0.5f32, 1.5f32, c, 23);
        let beta = uniform(-1f32, 1f32, c, 24);
        for relu in [false, true] {
            let reference = |t: &[Tensor]| -> Result<Tensor> {
                let xg = t[0].reshape((b, h * w, groups, c / groups))?;
                let mean = xg.mean_keepdim((1, 3))?;
                let centred = xg.broadcast_sub(&mean)?;
                let var = centred.sqr()?.mean_keepdim((1, 3))?;
                let xhat = centred.broadcast_div(&(var + 1e-5)?.sqrt()?)?.reshape((b, h, w, c))?;
                let y = xhat.broadcast_mul(&t[1])?.broadcast_add(&t[2])?;
                if relu { y.relu() } else { Ok(y) }
            };
            let ours = |t: &[Tensor]| t[0].apply_op3(&t[1], &t[2], GroupNormOp::new(groups, 1e-5, relu));
            same_as_reference(reference, ours, &[x.clone(), gamma.clone(), beta.clone()]);
        }
    }

    #[test]
    fn fused_residual_merge_and_dense_ops_match_candle_ops() {
        let a = uniform(-1f32, 1f32, (2, 8, 6, 5), 25);
        let b = uniform(-1f32, 1f32, (2, 8, 6, 5), 26);
        same_as_reference(|t| (&t[0] + &t[1])?.relu(), |t| t[0].apply_op2(&t[1], AddRelu), &[a.clone(), b]);
        let p = uniform(-1f32, 1f32, (2, 4, 3, 5), 27);
        let up = |p: &Tensor| -> Result<Tensor> {
            let (b, h, w, c) = p.dims4()?;
            p.reshape((b, h, 1, w, 1, c))?.broadcast_as((b, h, 2, w, 2, c))?.reshape((b, 2 * h, 2 * w, c))
        };
        same_as_reference(|t| &t[0] + up(&t[1])?, |t| t[0].apply_op2(&t[1], AddUpsampled), &[a.clone(), p.clone()]);
        assert!(a.apply_op2(&a, AddUpsampled).is_err());
        // Empty inputs are errors, not panics in the kernels' chunking.
        let empty = Tensor::zeros((0, 4, 4, 5), candle_core::DType::F32, &Device::Cpu).unwrap();
        assert!(empty.apply_op2(&uniform(-1f32, 1f32, (45, 3), 30), ConvOp(Window::Same3x3)).is_err());
        assert!(empty.apply_op2(&uniform(-1f32, 1f32, (20, 3), 31), ConvOp(Window::Patch(2))).is_err());
        let (g, b) = (uniform(0.5f32, 1.5f32, 5, 32), uniform(-1f32, 1f32, 5, 33));
        assert!(empty.apply_op3(&g, &b, GroupNormOp::new(1, 1e-5, true)).is_err());
        let w = uniform(-1f32, 1f32, (5, 7), 28);
        let bias = uniform(-1f32, 1f32, 7, 29);
        same_as_reference(
            |t| t[0].reshape((96, 5))?.matmul(&t[1])?.broadcast_add(&t[2])?.reshape((2, 8, 6, 7)),
            |t| t[0].apply_op3(&t[1], &t[2], DenseOp),
            &[a, w, bias],
        );
    }

    #[test]
    fn every_instruction_set_gives_the_same_scores() {
        let gi: Vec<f32> = (0..4 * 1000).map(|i| ((i * 37) % 101) as f32 / 50.0 - 1.0).collect();
        let inv: Vec<f32> = (0..1000).map(|i| 0.5 + (i % 13) as f32 / 10.0).collect();
        let (mut a, mut b) = (vec![0f32; 1000], vec![0f32; 1000]);
        let best = point_scores(&gi, &inv, 20.0, &mut a);
        BASELINE_ONLY.store(true, Ordering::Relaxed);
        let baseline = point_scores(&gi, &inv, 20.0, &mut b);
        BASELINE_ONLY.store(false, Ordering::Relaxed);
        assert!((best - baseline).abs() <= 1e-6 * best.abs(), "{best} vs {baseline}");
        assert!(a.iter().zip(&b).all(|(x, y)| (x - y).abs() <= 1e-6 * x.abs().max(1e-6)));
    }

    #[test]
    fn fast_exp_matches_exp() {
        let mut worst = 0f64;
        for i in 0..=20_000 {
            let x = -87.0 + 175.0 * i as f32 / 20_000.0;
            let (a, b) = (f64::from(fast_exp(x)), f64::from(x).exp());
            worst = worst.max((a - b).abs() / b);
        }
        assert!(worst < 5e-7, "relative error {worst}");
        assert_eq!(fast_exp(-1e4), 0.0);
        let s = [0.1f32, 0.5, 0.9];
        let direct: f64 = s.iter().map(|v| (f64::from(*v) * 10.0 - 2.0).exp()).sum();
        assert!((exp_sum(&s, 10.0, 2.0) - direct).abs() < 1e-5 * direct);
    }

    #[test]
    fn raw_subspace_info_nce_matches_the_loss_on_upsampled_pixels() {
        let dev = Device::Cpu;
        let (n, t, d, b, h, w, hp, wp) = (5, 4, 6, 3, 3, 4, 12, 16);
        let f = uniform(-1f32, 1f32, (n, t, d), 10);
        let mask = Tensor::ones((n, t), candle_core::DType::F32, &dev).unwrap();
        let basis = crate::loss::gram_schmidt(&f, &mask).unwrap();
        let raw = uniform(-1f32, 1f32, (b, h, w, d), 11);
        // Two queries of a batch of three, their points interleaved.
        let slots = vec![2u32, 0, 2, 0, 2];
        let targets = vec![5u32, 100, 191, 0, 77];
        let tau = 0.05;
        let upsampled = |u: &Tensor, r: &Tensor| -> Result<Tensor> {
            let px = crate::Encoder::upsample_to_pixels(r, hp, wp)?;
            let mut total = Tensor::zeros((), candle_core::DType::F32, &dev)?;
            for (i, (s, target)) in slots.iter().zip(&targets).enumerate() {
                let e = px.narrow(0, *s as usize, 1)?.reshape((hp * wp, d))?;
                let op = SubspaceInfoNce { targets: vec![*target], temperature: tau };
                total = (total + u.narrow(0, i, 1)?.apply_op2(&e, op)?.sum_all()?)?;
            }
            total / n as f64
        };
        let folded = |u: &Tensor, r: &Tensor| -> Result<Tensor> {
            let op = RawSubspaceInfoNce {
                slots: slots.clone(),
                targets: targets.clone(),
                temperature: tau,
                pixels: (hp, wp),
            };
            u.apply_op2(r, op)?.mean_all()
        };
        let vr = same_loss_and_gradients(upsampled, folded, &basis, &raw);
        check_grad(|x| folded(&basis, x), &vr, &[0, 17, 40, 71, 200]);
        // Mismatched inputs are an error, not a panic.
        let bad = RawSubspaceInfoNce { slots: vec![0], targets: vec![999], temperature: tau, pixels: (hp, wp) };
        assert!(basis.narrow(0, 0, 1).unwrap().apply_op2(&raw, bad).is_err());
        let bad = RawSubspaceInfoNce { slots: vec![3], targets: vec![0], temperature: tau, pixels: (hp, wp) };
        assert!(basis.narrow(0, 0, 1).unwrap().apply_op2(&raw, bad).is_err());
    }

    #[test]
    fn sampled_cells_match_the_sampling_matrix_and_scatter_back() {
        let dev = Device::Cpu;
        let (b, h, w, d) = (2, 4, 5, 3);
        let raw = uniform(-1f32, 1f32, (b, h, w, d), 12);
        let uv = [(3.0, 5.0), (0.2, 15.9), (19.0, 1.0)];
        let reads: Vec<Option<(usize, (f64, f64))>> = vec![Some((1, uv[0])), None, Some((0, uv[1])), Some((1, uv[2]))];
        let op = || SampleCells::new(&reads, (2, 2), (h, w), 4.0);
        let ours = values(&raw.apply_op1(op()).unwrap()).unwrap();
        for (j, read) in reads.iter().enumerate() {
            let expect = match read {
                Some((slot, p)) => {
                    let m = crate::loss::bilinear_sampling_matrix(&[*p], h, w, 4.0, &dev).unwrap();
                    values(&m.matmul(&raw.narrow(0, *slot, 1).unwrap().reshape((h * w, d)).unwrap()).unwrap()).unwrap()
                }
                None => vec![0.0; d],
            };
            for k in 0..d {
                assert!((ours[j * d + k] - expect[k]).abs() < 1e-6, "read {j}: {:?} vs {expect:?}", &ours[j * d..]);
            }
        }
        let weights = uniform(-1f32, 1f32, (2, 2, d), 13);
        let vr = Var::from_tensor(&raw).unwrap();
        check_grad(|x| x.apply_op1(op())?.mul(&weights)?.sum_all(), &vr, &[0, 20, 61, 100]);
        let outside = SampleCells::new(&[Some((2, (1.0, 1.0)))], (1, 1), (h, w), 4.0);
        assert!(raw.apply_op1(outside).is_err());
    }
}
