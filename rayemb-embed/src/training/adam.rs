//! Adam, written out so that its moments can be saved in a checkpoint and a run resumed exactly.

use candle_core::{Tensor, Var};

use crate::error::EmbedError;

/// Adam (no weight decay; the paper's optimiser) with its moments, so that training resumes
/// exactly.
pub(super) struct Adam {
    pub(super) lr: f64,
    beta: (f64, f64),
    eps: f64,
    pub(super) t: usize,
    pub(super) m: Vec<Tensor>,
    pub(super) v: Vec<Tensor>,
}

impl Adam {
    pub(super) fn new(vars: &[Var], lr: f64) -> Result<Self, EmbedError> {
        let zeros = |v: &Var| v.as_tensor().zeros_like();
        Ok(Self {
            lr,
            beta: (0.9, 0.999),
            eps: 1e-8,
            t: 0,
            m: vars.iter().map(zeros).collect::<candle_core::Result<_>>()?,
            v: vars.iter().map(zeros).collect::<candle_core::Result<_>>()?,
        })
    }

    pub(super) fn step(&mut self, vars: &[Var], grads: &[Tensor]) -> Result<(), EmbedError> {
        self.t += 1;
        let (b1, b2) = self.beta;
        let c1 = 1.0 - b1.powi(self.t as i32);
        let c2 = 1.0 - b2.powi(self.t as i32);
        for (i, (var, g)) in vars.iter().zip(grads).enumerate() {
            // Detached: otherwise each moment would keep the previous step's moment, and through
            // the gradients that step's whole graph, alive (a leak of one graph per step).
            self.m[i] = ((&self.m[i] * b1)? + (g * (1.0 - b1))?)?.detach();
            self.v[i] = ((&self.v[i] * b2)? + (g.sqr()? * (1.0 - b2))?)?.detach();
            let mhat = (&self.m[i] / c1)?;
            let vhat = (&self.v[i] / c2)?;
            let update = (mhat / (vhat.sqrt()? + self.eps)?)?;
            var.set(&(var.as_tensor() - (update * self.lr)?)?)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn the_first_steps_move_by_the_rate_against_the_gradient() {
        let x = Var::from_vec(vec![1.0f32, -2.0, 3.0], 3, &Device::Cpu).unwrap_or_else(|e| panic!("{e}"));
        let mut adam = Adam::new(std::slice::from_ref(&x), 0.1).unwrap_or_else(|e| panic!("{e}"));
        // With bias correction, Adam's first step is lr * g / |g| per coordinate.
        let g = Tensor::new(&[4.0f32, -0.5, 0.0], &Device::Cpu).unwrap_or_else(|e| panic!("{e}"));
        adam.step(std::slice::from_ref(&x), &[g]).unwrap_or_else(|e| panic!("{e}"));
        let v = x.as_tensor().to_vec1::<f32>().unwrap_or_else(|e| panic!("{e}"));
        assert!((v[0] - 0.9).abs() < 1e-5 && (v[1] + 1.9).abs() < 1e-5 && (v[2] - 3.0).abs() < 1e-6, "{v:?}");
        assert_eq!(adam.t, 1);
        // A constant gradient keeps the step at lr.
        let g = Tensor::new(&[4.0f32, -0.5, 0.0], &Device::Cpu).unwrap_or_else(|e| panic!("{e}"));
        adam.step(std::slice::from_ref(&x), &[g]).unwrap_or_else(|e| panic!("{e}"));
        let v = x.as_tensor().to_vec1::<f32>().unwrap_or_else(|e| panic!("{e}"));
        assert!((v[0] - 0.8).abs() < 1e-4 && (v[1] + 1.8).abs() < 1e-4, "{v:?}");
    }
}
