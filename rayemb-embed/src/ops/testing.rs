//! What the kernels' tests share: seeded uniform inputs, finite-difference gradient checks and
//! the comparison of an op with its composition from candle's ops, values and gradients.

use candle_core::{Device, Result, Shape, Tensor, Var};
use rand::{Rng, SeedableRng};

use super::values;

/// A seeded uniform tensor (candle's CPU `rand` cannot be seeded; these tests must not be
/// flaky: a finite difference across a ReLU kink fails).
pub(super) fn uniform(lo: f32, hi: f32, shape: impl Into<Shape>, seed: u64) -> Tensor {
    let shape = shape.into();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let v: Vec<f32> = (0..shape.elem_count()).map(|_| rng.random_range(lo..hi)).collect();
    Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
}

/// Central finite differences of `f` at `x` along a few coordinates, against autograd.
pub(super) fn check_grad(f: impl Fn(&Tensor) -> Result<Tensor>, x: &Var, coords: &[usize]) {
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

/// Checks that `ours` and `reference` (functions of `inputs`, each giving a tensor of the
/// same shape) agree in value and in every input's gradient of a seeded weighted sum.
pub(super) fn same_as_reference(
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
