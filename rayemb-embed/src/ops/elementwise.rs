//! The small joins of the encoder as one graph node each: residual add + ReLU ([`AddRelu`]), the
//! pyramid's upsample + add ([`AddUpsampled`]) and dense layers ([`DenseOp`]). Not for their
//! arithmetic, which is little, but because every node candle records costs a zero-filled
//! gradient and an add in backward.

use candle_core::{CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::{HostF32, gemm, non_empty, same_shape, slice};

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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::testing::{same_as_reference, uniform};
    use crate::ops::{ConvOp, GroupNormOp, Window};
    use candle_core::Device;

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
}
