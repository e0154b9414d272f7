//! Hand-written CPU kernels, as candle custom ops with their backward passes, for the layers
//! whose composition from candle's generic ops was slow: convolutions (candle's strided copies
//! and concatenations for the im2col took most of a training step), group normalisation (ten
//! broadcasting passes over the activations, twice as many backwards), the subspace InfoNCE of a
//! whole step, the template reads, and the small element-wise joins (residual add + ReLU, the
//! pyramid's upsample + add, dense layers) because every node candle records costs a zero-filled
//! gradient and an add in backward. Element-wise loops are compiled for AVX-512 and AVX2 too
//! (`multiversion!`). Measured with `examples/step_time` and `examples/encoder_probe`.

use candle_core::{CpuStorage, Layout, Result, Tensor};
use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};
use rayon::prelude::*;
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
            if $crate::ops::BASELINE_ONLY.load(::std::sync::atomic::Ordering::Relaxed) {
                return imp($($arg),*);
            }
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx2,fma")]
                fn avx512($($arg: $ty),*) $(-> $ret)? { imp($($arg),*) }
                #[target_feature(enable = "avx2,fma")]
                fn avx2($($arg: $ty),*) $(-> $ret)? { imp($($arg),*) }
                match $crate::ops::simd_level() {
                    // SAFETY: `simd_level` checked that the CPU has the features `avx512` was
                    // compiled for.
                    $crate::ops::SimdLevel::Avx512 => return unsafe { avx512($($arg),*) },
                    // SAFETY: as above, for `avx2`.
                    $crate::ops::SimdLevel::Avx2 => return unsafe { avx2($($arg),*) },
                    $crate::ops::SimdLevel::Baseline => {}
                }
            }
            imp($($arg),*)
        }
    };
}

// Declared after `multiversion!`, which the kernels' modules use: a `macro_rules!` macro is in
// scope only in the text after its definition. It names what it needs by full path, so those
// modules import nothing for it.
mod conv;
mod elementwise;
#[cfg(feature = "train")]
mod info_nce;
mod norm;
#[cfg(feature = "train")]
mod sample;
mod taps;
#[cfg(test)]
mod testing;

pub(crate) use conv::{ConvOp, Window};
pub(crate) use elementwise::{AddRelu, AddUpsampled, DenseOp};
#[cfg(feature = "train")]
pub(crate) use info_nce::{RawSubspaceInfoNce, SubspaceInfoNce};
pub(crate) use norm::GroupNormOp;
#[cfg(feature = "train")]
pub(crate) use sample::SampleCells;
pub(crate) use taps::linear_taps;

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

#[cfg(test)]
mod tests {
    use super::testing::uniform;
    use super::*;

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
}
