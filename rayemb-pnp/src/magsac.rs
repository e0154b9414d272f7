//! MAGSAC++ scoring (Barath, Noskova, Ivashechkin, Matas, CVPR 2020): the quality of a pose is the
//! likelihood of its residuals marginalised over the noise scale `sigma in [0, sigma_max]`, and
//! its IRLS weights are what σ-consensus++ and the final fit use.
//!
//! A reprojection residual is 2D, so for an inlier with noise `sigma` per axis `r / sigma` follows
//! a chi distribution with `nu = 2` degrees of freedom, truncated at its 0.99 quantile
//! `k = sqrt(-2 ln 0.01) = 3.035`. The threshold `tau` is the largest residual an inlier may have,
//! `tau = k sigma_max`. With `x = r^2 / (2 sigma_max^2)`, `x_k = k^2 / 2`, the upper incomplete
//! gamma `Γ(a, x)` and the lower `γ(a, x)`, marginalising gives (up to constants)
//!
//! - the weight `w(r) = Γ(1/2, x) - Γ(1/2, x_k)` for `r < tau`, else 0;
//! - the loss `ρ(r) = sigma_max^2 [γ(3/2, x) + x (Γ(1/2, x) - Γ(1/2, x_k))]` for `r < tau`, else
//!   `ρ(tau) = sigma_max^2 γ(3/2, x_k)`,
//!
//! and `ρ'(r) = r w(r)`, so iteratively reweighted least squares with `w` minimises the sum of `ρ`.
//! This module normalises both: `w(0) = 1` and `ρ = 1` for an outlier, so a pose's loss is the
//! number of outliers plus a fraction for each inlier (lower is better).

use crate::error::PnpError;

/// `sqrt` of the 0.99 quantile of the chi-square distribution with 2 degrees of freedom.
pub const SIGMA_QUANTILE: f64 = 3.034_854_258_770_293;
/// Entries of the loss lookup table over `r^2 / tau^2 in [0, 1]`.
const TABLE_SIZE: usize = 4096;

/// The MAGSAC++ loss and weight of a reprojection residual, for a threshold `tau` (pixels).
///
/// ```
/// use rayemb_pnp::MagsacLoss;
/// let m = MagsacLoss::new(4.0)?;
/// assert_eq!(m.loss(0.0), 0.0);
/// assert_eq!(m.loss(16.0), 1.0);           // at the threshold: an outlier
/// assert_eq!(m.weight(0.0), 1.0);
/// assert_eq!(m.weight(16.0), 0.0);
/// assert!(m.loss(4.0) < m.loss(9.0) && m.weight(4.0) > m.weight(9.0));
/// # Ok::<(), rayemb_pnp::PnpError>(())
/// ```
#[derive(Debug, Clone)]
pub struct MagsacLoss {
    threshold: f64,
    threshold_sq: f64,
    sigma_max: f64,
    /// `Γ(1/2, x_k)`.
    upper_gamma_k: f64,
    /// `γ(3/2, x_k)`: the outlier loss before normalisation.
    lower_gamma_k: f64,
    /// `w(0)` before normalisation.
    weight_zero: f64,
    /// The lookup tables (shared: normalised, they do not depend on the threshold).
    tables: &'static Tables,
}

/// Normalised loss at `r^2 / tau^2 = i / TABLE_SIZE` and weight at `r / tau = i / TABLE_SIZE`
/// (the weight is smooth in `r`, not in `r^2`), one extra entry each for the end.
#[derive(Debug)]
struct Tables {
    loss: Vec<f64>,
    weight: Vec<f64>,
}

static TABLES: std::sync::OnceLock<Tables> = std::sync::OnceLock::new();
static EMPTY_TABLES: Tables = Tables { loss: Vec::new(), weight: Vec::new() };

impl MagsacLoss {
    /// The loss for threshold `tau` pixels (finite, `> 0`).
    ///
    /// ```
    /// use rayemb_pnp::MagsacLoss;
    /// assert!(MagsacLoss::new(0.0).is_err());
    /// assert!((MagsacLoss::new(10.0)?.sigma_max() - 10.0 / 3.0349).abs() < 1e-3);
    /// # Ok::<(), rayemb_pnp::PnpError>(())
    /// ```
    pub fn new(threshold: f64) -> Result<Self, PnpError> {
        if !(threshold.is_finite() && threshold > 0.0) {
            return Err(PnpError::InvalidConfig {
                what: "threshold_px",
                value: threshold,
                reason: "must be finite and > 0",
            });
        }
        let xk = SIGMA_QUANTILE * SIGMA_QUANTILE / 2.0;
        let upper_gamma_k = upper_gamma_half(xk);
        let lower_gamma_k = lower_gamma(1.5, xk);
        let weight_zero = std::f64::consts::PI.sqrt() - upper_gamma_k;
        let tables = TABLES.get_or_init(|| {
            let unit = Self {
                threshold: 1.0,
                threshold_sq: 1.0,
                sigma_max: 1.0 / SIGMA_QUANTILE,
                upper_gamma_k,
                lower_gamma_k,
                weight_zero,
                tables: &EMPTY_TABLES,
            };
            let grid = |i: usize| i as f64 / TABLE_SIZE as f64;
            Tables {
                loss: (0..=TABLE_SIZE).map(|i| unit.loss_of_t(grid(i))).collect(),
                weight: (0..=TABLE_SIZE).map(|i| unit.weight(grid(i) * grid(i))).collect(),
            }
        });
        Ok(Self {
            threshold,
            threshold_sq: threshold * threshold,
            sigma_max: threshold / SIGMA_QUANTILE,
            upper_gamma_k,
            lower_gamma_k,
            weight_zero,
            tables,
        })
    }

    /// The threshold `tau` (pixels).
    ///
    /// ```
    /// assert_eq!(rayemb_pnp::MagsacLoss::new(4.0)?.threshold(), 4.0);
    /// # Ok::<(), rayemb_pnp::PnpError>(())
    /// ```
    pub fn threshold(&self) -> f64 {
        self.threshold
    }

    /// The largest noise scale marginalised over, `tau / k` (pixels).
    ///
    /// ```
    /// let m = rayemb_pnp::MagsacLoss::new(4.0)?;
    /// assert!((m.sigma_max() * rayemb_pnp::SIGMA_QUANTILE - 4.0).abs() < 1e-12);
    /// # Ok::<(), rayemb_pnp::PnpError>(())
    /// ```
    pub fn sigma_max(&self) -> f64 {
        self.sigma_max
    }

    /// Normalised loss at `t = r^2 / tau^2`.
    fn loss_of_t(&self, t: f64) -> f64 {
        if t >= 1.0 {
            return 1.0;
        }
        let x = t * SIGMA_QUANTILE * SIGMA_QUANTILE / 2.0;
        let rho = lower_gamma(1.5, x) + x * (upper_gamma_half(x) - self.upper_gamma_k);
        (rho / self.lower_gamma_k).clamp(0.0, 1.0)
    }

    /// The normalised loss of a squared residual (px^2): 0 for a perfect fit, rising to 1 at the
    /// threshold, 1 beyond (an outlier).
    ///
    /// ```
    /// let m = rayemb_pnp::MagsacLoss::new(2.0)?;
    /// assert_eq!(m.loss(100.0), 1.0);
    /// assert!(m.loss(1.0) > 0.0 && m.loss(1.0) < 1.0);
    /// # Ok::<(), rayemb_pnp::PnpError>(())
    /// ```
    pub fn loss(&self, squared_residual: f64) -> f64 {
        if !(squared_residual < self.threshold_sq) {
            return 1.0;
        }
        self.loss_of_t(squared_residual.max(0.0) / self.threshold_sq)
    }

    /// The loss from the lookup table (linear interpolation, error below 1e-5): the scoring loop's.
    #[inline(always)]
    pub(crate) fn loss_fast(&self, squared_residual: f64) -> f64 {
        let s = squared_residual * (TABLE_SIZE as f64 / self.threshold_sq);
        if !(s < TABLE_SIZE as f64) {
            return 1.0;
        }
        let i = s as usize;
        let f = s - i as f64;
        let table = &self.tables.loss;
        let a = table[i];
        a + f * (table[i + 1] - a)
    }

    /// The normalised IRLS weight of a squared residual (px^2): 1 for a perfect fit, falling to 0
    /// at the threshold.
    ///
    /// ```
    /// let m = rayemb_pnp::MagsacLoss::new(10.0)?;
    /// assert!(m.weight(1.0) < 1.0 && m.weight(1.0) > m.weight(25.0));
    /// assert_eq!(m.weight(f64::INFINITY), 0.0);
    /// # Ok::<(), rayemb_pnp::PnpError>(())
    /// ```
    pub fn weight(&self, squared_residual: f64) -> f64 {
        if !(squared_residual < self.threshold_sq) {
            return 0.0;
        }
        let x = squared_residual.max(0.0) / (2.0 * self.sigma_max * self.sigma_max);
        ((upper_gamma_half(x) - self.upper_gamma_k) / self.weight_zero).clamp(0.0, 1.0)
    }

    /// The weight from the lookup table (linear interpolation in `r`, error below 1e-6).
    #[inline]
    pub(crate) fn weight_fast(&self, squared_residual: f64) -> f64 {
        if !(squared_residual < self.threshold_sq) {
            return 0.0;
        }
        let s = squared_residual.max(0.0).sqrt() * (TABLE_SIZE as f64 / self.threshold);
        let i = (s as usize).min(TABLE_SIZE - 1);
        let f = s - i as f64;
        let table = &self.tables.weight;
        let a = table[i];
        a + f * (table[i + 1] - a)
    }

    /// The total loss of a set of squared residuals: the MAGSAC++ score (lower is better).
    ///
    /// ```
    /// let m = rayemb_pnp::MagsacLoss::new(4.0)?;
    /// assert_eq!(m.total_loss(&[0.0, 100.0, 1e6]), 2.0);
    /// # Ok::<(), rayemb_pnp::PnpError>(())
    /// ```
    pub fn total_loss(&self, squared_residuals: &[f64]) -> f64 {
        squared_residuals.iter().map(|r| self.loss(*r)).sum()
    }
}

/// The lower incomplete gamma function `γ(a, x)` by its power series, accurate to about 1e-15 for
/// the `x <= k^2 / 2 = 4.6` used here.
fn lower_gamma(a: f64, x: f64) -> f64 {
    if x <= 0.0 {
        return 0.0;
    }
    let mut term = 1.0 / a;
    let mut sum = term;
    let mut k = 1.0;
    while k < 200.0 {
        term *= x / (a + k);
        sum += term;
        if term < sum * 1e-17 {
            break;
        }
        k += 1.0;
    }
    sum * (a * x.ln() - x).exp()
}

/// `Γ(1/2, x) = sqrt(π) - γ(1/2, x)`.
fn upper_gamma_half(x: f64) -> f64 {
    std::f64::consts::PI.sqrt() - lower_gamma(0.5, x)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `Γ(1/2, x) = sqrt(π) erfc(sqrt(x))`; erfc values from tables (Abramowitz & Stegun 7.1).
    #[test]
    fn incomplete_gamma_matches_tabulated_erfc() {
        let sqrt_pi = std::f64::consts::PI.sqrt();
        for (z, erfc) in
            [(0.5, 0.479_500_122_186_953_5), (1.0, 0.157_299_207_050_285_1), (2.0, 0.004_677_734_981_047_266)]
        {
            let g = upper_gamma_half(z * z);
            assert!((g / sqrt_pi - erfc).abs() < 1e-13, "{z}: {}", g / sqrt_pi);
        }
        // γ(3/2, x) = sqrt(π)/2 erf(sqrt(x)) - sqrt(x) e^-x.
        let x: f64 = 1.0;
        let expected = sqrt_pi / 2.0 * (1.0 - 0.157_299_207_050_285_1) - x.sqrt() * (-x).exp();
        assert!((lower_gamma(1.5, x) - expected).abs() < 1e-13);
    }

    #[test]
    fn chi_quantile_is_the_99th_percentile() {
        // P(r < k sigma) = 1 - exp(-k^2 / 2) for a chi distribution with 2 degrees of freedom.
        assert!((1.0 - (-SIGMA_QUANTILE * SIGMA_QUANTILE / 2.0).exp() - 0.99).abs() < 1e-14);
    }

    #[test]
    fn weight_is_the_derivative_of_the_loss() -> Result<(), PnpError> {
        // rho'(r) = r w(r) up to the normalisations: d loss / d r = r w(r) w0 / (sigma^2 γ_k).
        let m = MagsacLoss::new(5.0)?;
        let c = m.weight_zero / (m.sigma_max * m.sigma_max * m.lower_gamma_k);
        for r in [0.3, 1.0, 2.0, 3.5, 4.8] {
            let h = 1e-5;
            let d = (m.loss((r + h) * (r + h)) - m.loss((r - h) * (r - h))) / (2.0 * h);
            let expected = r * m.weight(r * r) * c;
            assert!((d - expected).abs() < 1e-6 * (1.0 + expected.abs()), "r {r}: {d} vs {expected}");
        }
        Ok(())
    }

    #[test]
    fn table_matches_exact_loss_and_is_monotone() -> Result<(), PnpError> {
        let m = MagsacLoss::new(4.0)?;
        let mut last = -1.0;
        for i in 0..=2000 {
            let r2 = 16.0 * i as f64 / 2000.0 * 1.01;
            let (a, b) = (m.loss(r2), m.loss_fast(r2));
            assert!((a - b).abs() < 1e-5, "{r2}: {a} vs {b}");
            assert!(a >= last);
            last = a;
        }
        assert_eq!(m.loss_fast(f64::NAN), 1.0);
        for i in 0..=2000 {
            let r2 = 16.0 * i as f64 / 2000.0;
            assert!((m.weight(r2) - m.weight_fast(r2)).abs() < 1e-6, "{r2}");
        }
        assert_eq!(m.loss(f64::NAN), 1.0);
        Ok(())
    }
}
