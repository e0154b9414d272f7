//! Adam (with the AMSGrad variant) on six pose parameters with per-parameter learning rates, and
//! PyTorch's `StepLR` schedule.

use nalgebra::Vector6;

/// Adam's moment estimates for six parameters, minimising. With `amsgrad`, the second moment
/// in the denominator is the running maximum (Reddi et al.), as PyTorch's `amsgrad=True`.
///
/// ```
/// use rayemb_geom::nalgebra::Vector6;
/// use rayemb_refine::Adam;
/// let mut adam = Adam::new(true);
/// let lr = Vector6::repeat(0.1);
/// let mut x = Vector6::repeat(1.0);
/// for _ in 0..200 {
///     let grad = x * 2.0; // d/dx of |x|^2
///     x -= adam.step(&grad, &lr);
/// }
/// assert!(x.norm() < 0.05);
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct Adam {
    beta1: f64,
    beta2: f64,
    eps: f64,
    amsgrad: bool,
    t: i32,
    m: Vector6<f64>,
    v: Vector6<f64>,
    v_max: Vector6<f64>,
}

impl Adam {
    /// PyTorch's defaults: betas (0.9, 0.999), eps 1e-8.
    ///
    /// ```
    /// let _ = rayemb_refine::Adam::new(false);
    /// ```
    pub fn new(amsgrad: bool) -> Self {
        Self {
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            amsgrad,
            t: 0,
            m: Vector6::zeros(),
            v: Vector6::zeros(),
            v_max: Vector6::zeros(),
        }
    }

    /// The update to subtract from the parameters for the gradient `grad` (of the loss to
    /// minimise) at learning rates `lr`.
    ///
    /// ```
    /// use rayemb_geom::nalgebra::Vector6;
    /// let mut adam = rayemb_refine::Adam::new(true);
    /// // The first step is lr times the gradient's sign, whatever its scale.
    /// let s = adam.step(&Vector6::new(1e-6, -3e4, 0.0, 1.0, 1.0, 1.0), &Vector6::repeat(0.5));
    /// assert!((s[0] - 0.5).abs() < 1e-2 && (s[1] + 0.5).abs() < 1e-6 && s[2] == 0.0);
    /// ```
    pub fn step(&mut self, grad: &Vector6<f64>, lr: &Vector6<f64>) -> Vector6<f64> {
        self.t += 1;
        self.m = self.m * self.beta1 + grad * (1.0 - self.beta1);
        self.v = self.v * self.beta2 + grad.component_mul(grad) * (1.0 - self.beta2);
        let bc1 = 1.0 - self.beta1.powi(self.t);
        let bc2 = 1.0 - self.beta2.powi(self.t);
        let second = if self.amsgrad {
            self.v_max = self.v_max.sup(&self.v);
            self.v_max
        } else {
            self.v
        };
        Vector6::from_fn(|i, _| lr[i] / bc1 * self.m[i] / ((second[i] / bc2).sqrt() + self.eps))
    }
}

/// PyTorch's `StepLR`: the learning rate times `gamma` every `step_size` iterations.
///
/// ```
/// use rayemb_refine::StepLr;
/// let s = StepLr::default();
/// assert_eq!((s.step_size, s.gamma), (25, 0.9));
/// assert_eq!(s.factor(24), 1.0);
/// assert!((s.factor(50) - 0.81).abs() < 1e-12);
/// ```
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct StepLr {
    /// Iterations between decays (>= 1).
    pub step_size: usize,
    /// The factor per decay.
    pub gamma: f64,
}

impl Default for StepLr {
    /// The paper's StepLR(25, 0.9).
    fn default() -> Self {
        Self { step_size: 25, gamma: 0.9 }
    }
}

impl StepLr {
    /// The factor on the base learning rate at (0-based) iteration `iteration`.
    ///
    /// ```
    /// assert_eq!(rayemb_refine::StepLr { step_size: 0, gamma: 0.5 }.factor(10), 1.0); // 0: never decays
    /// ```
    pub fn factor(&self, iteration: usize) -> f64 {
        if self.step_size == 0 {
            return 1.0;
        }
        self.gamma.powi((iteration / self.step_size) as i32)
    }
}
