//! Minimal-sample generators (uniform and PROSAC) and the adaptive iteration count.

use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// PROSAC's `T_N`: the number of samples after which it has become uniform sampling.
const PROSAC_GROWTH_MAX_SAMPLES: f64 = 200_000.0;

/// Draws minimal samples of correspondence indices.
#[derive(Debug, Clone)]
pub(crate) enum Sampler {
    /// Uniform over all `n`.
    Uniform { n: usize },
    /// PROSAC over correspondences sorted by decreasing score.
    Prosac(Prosac),
}

impl Sampler {
    /// Fills `out` with distinct indices.
    pub(crate) fn sample(&mut self, rng: &mut ChaCha8Rng, out: &mut [usize]) {
        match self {
            Sampler::Uniform { n } => distinct(rng, *n, out),
            Sampler::Prosac(p) => p.sample(rng, out),
        }
    }
}

/// Fills `out` with distinct indices below `n` (`out.len() <= n`).
fn distinct(rng: &mut ChaCha8Rng, n: usize, out: &mut [usize]) {
    for k in 0..out.len() {
        loop {
            let i = rng.random_range(0..n);
            if !out[..k].contains(&i) {
                out[k] = i;
                break;
            }
        }
    }
}

/// PROSAC (Chum & Matas, CVPR 2005): the `t`-th sample is drawn from the `n(t)` best-scored
/// correspondences, `n(t)` growing so that the progressive sets are sampled as often as uniform
/// sampling would sample them; each new sample contains the newest correspondence.
#[derive(Debug, Clone)]
pub(crate) struct Prosac {
    /// Correspondence indices by decreasing score.
    order: Vec<usize>,
    m: usize,
    subset: usize,
    t: usize,
    t_n: f64,
    t_n_prime: usize,
}

impl Prosac {
    /// From the scores (higher first; ties keep input order) and the sample size `m <= n`.
    pub(crate) fn new(scores: &[f64], m: usize) -> Self {
        let n = scores.len();
        let mut order: Vec<usize> = (0..n).collect();
        order.sort_by(|&a, &b| scores[b].total_cmp(&scores[a]));
        // T_m: the expected number of samples, of T_N, drawn from the first m correspondences only.
        let mut t_n = PROSAC_GROWTH_MAX_SAMPLES;
        for i in 0..m {
            t_n *= (m - i) as f64 / (n - i) as f64;
        }
        Self { order, m, subset: m, t: 0, t_n, t_n_prime: 1 }
    }

    /// PROSAC's termination (Chum & Matas 2005, maximality and non-randomness): with `inlier` the
    /// best pose's inlier mask (input order), the fewest samples after which, for some prefix of
    /// the score order at least as large as the current sampling set, a better pose within it
    /// would have been found with probability `confidence`; only prefixes whose inlier count a
    /// wrong pose would not reach by chance (`delta` per point, three standard deviations) count.
    pub(crate) fn required_iterations(
        &self,
        inlier: &[bool],
        confidence: f64,
        delta: f64,
        max_iterations: usize,
    ) -> usize {
        let m = self.m;
        let mut best = max_iterations;
        let mut count = 0;
        for (k, &i) in self.order.iter().enumerate() {
            count += usize::from(inlier[i]);
            let n = k + 1;
            if n < self.subset.max(m) {
                continue;
            }
            let mean = n as f64 * delta;
            let random = mean + 3.0 * (mean * (1.0 - delta)).sqrt() + m as f64;
            if (count as f64) < random {
                continue;
            }
            best = best.min(required_iterations(count, n, m, confidence, max_iterations));
        }
        best
    }

    fn sample(&mut self, rng: &mut ChaCha8Rng, out: &mut [usize]) {
        let n = self.order.len();
        let m = self.m;
        self.t += 1;
        if self.t > self.t_n_prime && self.subset < n {
            let next = self.t_n * (self.subset + 1) as f64 / (self.subset + 1 - m) as f64;
            self.t_n_prime += (next - self.t_n).ceil().max(0.0) as usize;
            self.t_n = next;
            self.subset += 1;
        }
        if self.t_n_prime < self.t || self.subset >= n {
            distinct(rng, self.subset.min(n), out);
        } else {
            // m - 1 from the first subset - 1, plus the newest.
            distinct(rng, self.subset - 1, &mut out[..m - 1]);
            out[m - 1] = self.subset - 1;
        }
        for i in out.iter_mut() {
            *i = self.order[*i];
        }
    }
}

/// The number of samples needed to draw an all-inlier sample of size `m` with probability
/// `confidence`, given `inliers` of `n`, capped at `max_iterations`.
pub(crate) fn required_iterations(inliers: usize, n: usize, m: usize, confidence: f64, max_iterations: usize) -> usize {
    if n == 0 || inliers < m {
        return max_iterations;
    }
    let p_good = (inliers as f64 / n as f64).powi(m as i32);
    if p_good >= 1.0 {
        return 1;
    }
    let denom = (-p_good).ln_1p();
    if !(denom < 0.0) {
        return max_iterations;
    }
    let k = ((1.0 - confidence).ln() / denom).ceil();
    if k.is_finite() && k < max_iterations as f64 { (k as usize).max(1) } else { max_iterations }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn iteration_count_follows_the_formula() {
        // log(1 - 0.99) / log(1 - 0.5^4) = 71.4.
        assert_eq!(required_iterations(50, 100, 4, 0.99, 10_000), 72);
        assert_eq!(required_iterations(100, 100, 4, 0.99, 10_000), 1);
        assert_eq!(required_iterations(3, 100, 4, 0.99, 10_000), 10_000);
        assert_eq!(required_iterations(10, 100, 4, 0.9999, 500), 500);
    }

    #[test]
    fn prosac_starts_with_the_best_and_grows() {
        let scores: Vec<f64> = (0..50).map(|i| i as f64).collect(); // best is index 49
        let mut p = Sampler::Prosac(Prosac::new(&scores, 4));
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut s = [0usize; 4];
        p.sample(&mut rng, &mut s);
        let mut first = s;
        first.sort_unstable();
        assert_eq!(first, [46, 47, 48, 49]);
        let mut seen_low = false;
        for _ in 0..210_000 {
            p.sample(&mut rng, &mut s);
            let mut d = s;
            d.sort_unstable();
            assert!(d.windows(2).all(|w| w[0] != w[1]));
            seen_low |= s.iter().any(|&i| i < 5);
        }
        assert!(seen_low, "PROSAC must reach the worst-scored correspondences eventually");
    }

    #[test]
    fn prosac_stops_early_when_the_best_scored_are_inliers() {
        // 400 correspondences, the 100 best-scored inliers, 50 more inliers among the rest.
        let scores: Vec<f64> = (0..400).map(|i| -(i as f64)).collect();
        let inlier: Vec<bool> = (0..400).map(|i| i < 100 || i % 6 == 0).collect();
        let p = Prosac::new(&scores, 4);
        let inliers = inlier.iter().filter(|x| **x).count();
        let uniform = required_iterations(inliers, 400, 4, 0.9999, 10_000);
        let prosac = p.required_iterations(&inlier, 0.9999, 0.01, 10_000);
        // The first 100 are all inliers: one sample suffices for any confidence.
        assert_eq!(prosac, 1);
        assert!(uniform > 100);
        // With no inliers above chance nothing is certified.
        assert_eq!(p.required_iterations(&[false; 400], 0.9999, 0.01, 10_000), 10_000);
    }

    #[test]
    fn uniform_samples_are_distinct_and_cover() {
        let mut u = Sampler::Uniform { n: 6 };
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let mut hits = [0usize; 6];
        let mut s = [0usize; 4];
        for _ in 0..600 {
            u.sample(&mut rng, &mut s);
            let mut d = s;
            d.sort_unstable();
            assert!(d.windows(2).all(|w| w[0] != w[1]));
            for i in s {
                hits[i] += 1;
            }
        }
        assert!(hits.iter().all(|&h| h > 300), "{hits:?}");
    }
}
