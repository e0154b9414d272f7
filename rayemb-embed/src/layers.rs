//! The encoder's building blocks in channels-last (`B x H x W x C`) layout, each a hand-written
//! candle op with its backward ([`crate::ops`]): convolutions as GEMMs over gathered windows,
//! group norm (with an optional ReLU), dense layers, the residual's add + ReLU and the feature
//! pyramid's upsample + add.
//!
//! candle's own `conv2d` backpropagates to its input through `conv_transpose2d`, which is slow on
//! CPU, and its fused layer norm and softmax pass no gradient at all (see PITFALLS); composed
//! from candle's basic ops the same layers recorded many nodes, each costing a zero-filled
//! gradient and an add in backward.

use std::collections::BTreeMap;

use candle_core::{Device, Result, Tensor, Var};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::ops::{AddRelu, AddUpsampled, ConvOp, DenseOp, GroupNormOp, Window};

/// Named parameters, in name order (the safetensors keys).
#[derive(Debug, Clone)]
pub(crate) struct Params {
    pub(crate) vars: BTreeMap<String, Var>,
    rng: ChaCha8Rng,
    device: Device,
}

impl Params {
    pub(crate) fn new(seed: u64, device: &Device) -> Self {
        Self { vars: BTreeMap::new(), rng: ChaCha8Rng::seed_from_u64(seed), device: device.clone() }
    }

    /// A parameter of `shape` drawn from N(0, std²) with the store's seeded generator (candle's
    /// CPU initialisers cannot be seeded).
    fn normal(&mut self, name: String, shape: &[usize], std: f64) -> Result<Tensor> {
        use rand::Rng;
        let n: usize = shape.iter().product();
        // Box-Muller: rand's distributions live in another crate.
        let mut v = Vec::with_capacity(n);
        while v.len() < n {
            let u1: f64 = self.rng.random::<f64>().max(1e-300);
            let u2: f64 = self.rng.random::<f64>();
            let r = (-2.0 * u1.ln()).sqrt();
            v.push((r * (std::f64::consts::TAU * u2).cos() * std) as f32);
            v.push((r * (std::f64::consts::TAU * u2).sin() * std) as f32);
        }
        v.truncate(n);
        self.insert(name, Tensor::from_vec(v, shape, &self.device)?)
    }

    fn constant(&mut self, name: String, shape: &[usize], value: f32) -> Result<Tensor> {
        let n: usize = shape.iter().product();
        self.insert(name, Tensor::from_vec(vec![value; n], shape, &self.device)?)
    }

    fn insert(&mut self, name: String, t: Tensor) -> Result<Tensor> {
        let var = Var::from_tensor(&t)?;
        let out = var.as_tensor().clone();
        self.vars.insert(name, var);
        Ok(out)
    }
}

/// A dense layer over the last (channel) dimension: `x W + b`, `W` of `in x out`.
#[derive(Debug, Clone)]
pub(crate) struct Dense {
    w: Tensor,
    b: Tensor,
}

impl Dense {
    /// He-initialised (`fan_in` inputs feed each output), with a zero bias.
    pub(crate) fn new(p: &mut Params, name: &str, fan_in: usize, out: usize) -> Result<Self> {
        let w = p.normal(format!("{name}.weight"), &[fan_in, out], (2.0 / fan_in as f64).sqrt())?;
        let b = p.constant(format!("{name}.bias"), &[out], 0.0)?;
        Ok(Self { w, b })
    }

    /// `x`: `... x in` -> `... x out`.
    pub(crate) fn forward(&self, x: &Tensor) -> Result<Tensor> {
        x.contiguous()?.apply_op3(&self.w, &self.b, DenseOp)
    }
}

/// A 3x3 convolution, stride 1, zero padding 1, no bias (a group norm follows it).
#[derive(Debug, Clone)]
pub(crate) struct Conv3x3 {
    w: Tensor,
}

impl Conv3x3 {
    pub(crate) fn new(p: &mut Params, name: &str, cin: usize, out: usize) -> Result<Self> {
        Ok(Self { w: p.normal(format!("{name}.weight"), &[9 * cin, out], (2.0 / (9 * cin) as f64).sqrt())? })
    }

    pub(crate) fn forward(&self, x: &Tensor) -> Result<Tensor> {
        x.contiguous()?.apply_op2(&self.w, ConvOp(Window::Same3x3))
    }
}

/// A `k x k` convolution with stride `k`, no bias: the downsampling step.
#[derive(Debug, Clone)]
pub(crate) struct Patchify {
    k: usize,
    w: Tensor,
}

impl Patchify {
    pub(crate) fn new(p: &mut Params, name: &str, k: usize, cin: usize, out: usize) -> Result<Self> {
        let fan_in = k * k * cin;
        Ok(Self { k, w: p.normal(format!("{name}.weight"), &[fan_in, out], (2.0 / fan_in as f64).sqrt())? })
    }

    pub(crate) fn forward(&self, x: &Tensor) -> Result<Tensor> {
        x.contiguous()?.apply_op2(&self.w, ConvOp(Window::Patch(self.k)))
    }
}

/// Group normalisation over `H x W x C/G` per sample and group, then a per-channel affine map
/// and optionally a ReLU.
#[derive(Debug, Clone)]
pub(crate) struct GroupNorm {
    groups: usize,
    gamma: Tensor,
    beta: Tensor,
}

impl GroupNorm {
    pub(crate) fn new(p: &mut Params, name: &str, channels: usize, groups: usize) -> Result<Self> {
        let gamma = p.constant(format!("{name}.weight"), &[channels], 1.0)?;
        let beta = p.constant(format!("{name}.bias"), &[channels], 0.0)?;
        Ok(Self { groups, gamma, beta })
    }

    pub(crate) fn forward(&self, x: &Tensor, relu: bool) -> Result<Tensor> {
        x.contiguous()?.apply_op3(&self.gamma, &self.beta, GroupNormOp::new(self.groups, 1e-5, relu))
    }
}

/// Conv 3x3, group norm, ReLU.
#[derive(Debug, Clone)]
pub(crate) struct ConvBlock {
    conv: Conv3x3,
    norm: GroupNorm,
}

impl ConvBlock {
    pub(crate) fn new(p: &mut Params, name: &str, cin: usize, out: usize, groups: usize) -> Result<Self> {
        Ok(Self {
            conv: Conv3x3::new(p, &format!("{name}.conv"), cin, out)?,
            norm: GroupNorm::new(p, &format!("{name}.norm"), out, groups)?,
        })
    }

    pub(crate) fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.norm.forward(&self.conv.forward(x)?, true)
    }
}

/// A residual block: `relu(x + norm(conv(relu(norm(conv(x))))))`.
#[derive(Debug, Clone)]
pub(crate) struct Residual {
    first: ConvBlock,
    conv: Conv3x3,
    norm: GroupNorm,
}

impl Residual {
    pub(crate) fn new(p: &mut Params, name: &str, channels: usize, groups: usize) -> Result<Self> {
        Ok(Self {
            first: ConvBlock::new(p, &format!("{name}.a"), channels, channels, groups)?,
            conv: Conv3x3::new(p, &format!("{name}.b.conv"), channels, channels)?,
            norm: GroupNorm::new(p, &format!("{name}.b.norm"), channels, groups)?,
        })
    }

    pub(crate) fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let y = self.norm.forward(&self.conv.forward(&self.first.forward(x)?)?, false)?;
        x.contiguous()?.apply_op2(&y.contiguous()?, AddRelu)
    }
}

/// `a + up(p)`, `up` the nearest-neighbour upsampling by 2: the feature pyramid's top-down
/// merge.
pub(crate) fn add_upsampled(a: &Tensor, p: &Tensor) -> Result<Tensor> {
    a.contiguous()?.apply_op2(&p.contiguous()?, AddUpsampled)
}

/// The `out x inp` matrix of 1D linear interpolation from `inp` samples to `out`, with sample
/// `i` of a grid of `n` covering `[i, i + 1)` in units of its own pitch (centres at `i + 0.5`).
pub(crate) fn interpolation_matrix(out: usize, inp: usize, device: &Device) -> Result<Tensor> {
    let mut m = vec![0f32; out * inp];
    for (o, t) in crate::ops::linear_taps(out, inp).iter().enumerate() {
        m[o * inp + t.i0] += t.w0;
        m[o * inp + t.i1] += t.w1;
    }
    Tensor::from_vec(m, (out, inp), device)
}
