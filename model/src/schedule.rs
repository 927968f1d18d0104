//! Diffusion noise schedules (computed in f64, indexed by 0-based step t).

use serde::{Deserialize, Serialize};

/// How β grows over the N steps.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum BetaSchedule {
    /// LDM "linear": linear in √β, β_t = (√β₀ + t/(N−1)·(√β_end − √β₀))². The released
    /// default is 1e-4 → 0.08.
    ScaledLinear {
        /// β at t = 0.
        beta_start: f64,
        /// β at t = N − 1.
        beta_end: f64,
    },
    /// Plain linear β (the DDPM paper: 1e-4 → 0.02).
    Linear {
        /// β at t = 0.
        beta_start: f64,
        /// β at t = N − 1.
        beta_end: f64,
    },
}

impl BetaSchedule {
    /// The Persona-Gestor default: scaled-linear 1e-4 → 0.08.
    pub const LDM: Self = Self::ScaledLinear { beta_start: 1e-4, beta_end: 0.08 };
    /// The DDPM paper's linear 1e-4 → 0.02.
    pub const DDPM_LINEAR: Self = Self::Linear { beta_start: 1e-4, beta_end: 0.02 };
}

/// Precomputed schedule arrays for `steps` diffusion steps.
#[derive(Debug, Clone, PartialEq)]
pub struct NoiseSchedule {
    /// β_t.
    pub betas: Vec<f64>,
    /// ᾱ_t = Π_{s≤t} (1 − β_s).
    pub alphas_cumprod: Vec<f64>,
}

impl NoiseSchedule {
    /// Builds the arrays for `n` steps.
    pub fn new(kind: BetaSchedule, n: usize) -> Self {
        let denom = (n.max(2) - 1) as f64;
        let betas: Vec<f64> = (0..n)
            .map(|t| {
                let frac = t as f64 / denom;
                match kind {
                    BetaSchedule::ScaledLinear { beta_start, beta_end } => {
                        let (a, b) = (beta_start.sqrt(), beta_end.sqrt());
                        (a + frac * (b - a)).powi(2)
                    }
                    BetaSchedule::Linear { beta_start, beta_end } => beta_start + frac * (beta_end - beta_start),
                }
            })
            .collect();
        let mut prod = 1.0;
        let alphas_cumprod = betas
            .iter()
            .map(|b| {
                prod *= 1.0 - b;
                prod
            })
            .collect();
        Self { betas, alphas_cumprod }
    }

    /// Number of steps N.
    pub fn len(&self) -> usize {
        self.betas.len()
    }

    /// Whether the schedule has no steps.
    pub fn is_empty(&self) -> bool {
        self.betas.is_empty()
    }

    /// ᾱ_{t−1}, with ᾱ_{−1} = 1.
    pub fn alpha_cumprod_prev(&self, t: usize) -> f64 {
        if t == 0 { 1.0 } else { self.alphas_cumprod[t - 1] }
    }

    /// Posterior variance β̃_t = β_t (1 − ᾱ_{t−1}) / (1 − ᾱ_t); exactly 0 at t = 0.
    pub fn posterior_variance(&self, t: usize) -> f64 {
        self.betas[t] * (1.0 - self.alpha_cumprod_prev(t)) / (1.0 - self.alphas_cumprod[t])
    }

    /// Training-time forward process coefficients (√ᾱ_t, √(1−ᾱ_t)).
    pub fn q_sample_coefs(&self, t: usize) -> (f64, f64) {
        let a = self.alphas_cumprod[t];
        (a.sqrt(), (1.0 - a).sqrt())
    }

    /// Signal-to-noise ratio ᾱ_t / (1 − ᾱ_t).
    pub fn snr(&self, t: usize) -> f64 {
        let a = self.alphas_cumprod[t];
        a / (1.0 - a).max(f64::MIN_POSITIVE)
    }

    /// Min-SNR-γ weight of the ε-loss at step t (Hang et al. 2023): min(SNR, γ) / SNR. It
    /// caps the weight of the near-clean steps, whose ε error says little about the clip's
    /// global shape, so that the mid-noise steps where style and posture are decided get
    /// their share of the gradient.
    pub fn min_snr_weight(&self, t: usize, gamma: f64) -> f64 {
        let snr = self.snr(t);
        snr.min(gamma) / snr.max(f64::MIN_POSITIVE)
    }

    /// A v-network's loss weight that puts min(max(SNR, `floor`), `gamma`) on x̂₀'s squared
    /// error (either bound optional; with neither the weight is 1, plain v-MSE, which puts
    /// SNR + 1 on it). A v error is x̂₀'s error × √(SNR + 1), so `gamma` alone is min-SNR-γ with
    /// the same weight on x̂₀ as [`min_snr_weight`](Self::min_snr_weight) gives an ε-network,
    /// and `floor` 1 is Salimans & Ho's truncated SNR, which keeps the noisy steps (SNR < 1,
    /// where a sample's amplitude is decided) at full weight instead of SNR.
    pub fn v_weight(&self, t: usize, floor: Option<f64>, gamma: Option<f64>) -> f64 {
        let snr = self.snr(t);
        if floor.is_none() && gamma.is_none() {
            return 1.0;
        }
        let w = gamma.map_or(snr, |g| snr.min(g));
        floor.map_or(w, |f| w.max(f)) / (snr + 1.0)
    }
}

/// Which steps a strided DDIM run visits.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum TimestepGrid {
    /// τ = round_half_even(linspace(0, N−1, S)): always includes t = N−1 and t = 0 (the
    /// spec's recommendation; its last step, from t = 0, barely changes the sample).
    Trailing,
    /// τ = {0, c, 2c, …}, c = ⌊N/S⌋ (misses the noisiest steps on the LDM schedule).
    Uniform,
    /// τᵢ = round(N − i·N/S) − 1, i = 0..S (diffusers' `trailing`): from t = N − 1 in strides
    /// of N/S, the last step jumping to the sample from t = N/S − 1 rather than spending a
    /// step at t = 0, where the sample is already final. The default: on the demo model's
    /// held-out lines it gives DDIM-10 a feature FGD of 0.115 where `Trailing` gives 0.393.
    #[default]
    Strided,
    /// τᵢ = round(M − i·M/S) − 1, i = 0..S, M = ⌊0.8·N⌋: the strided grid over the lower
    /// 80 % of the schedule. On the LDM schedule ᾱ < 10⁻⁶ above t = 800, where an
    /// ε-network's x̂₀ is its error magnified over 10³ times and a step lands where α′ ≈ 0:
    /// the strided grid's steps up there barely move the sample (DDIM-5 strided, from 999,
    /// scores as DDIM-4 here from 799: FGD 0.388 / 0.399 on the demo model's held-out lines).
    /// Halving S keeps every other step (for even S), so progressive distillation's students
    /// run on it; at 4 steps it gives the demo model FGD 0.399 where `Strided` gives 5.9.
    Truncated,
}

impl TimestepGrid {
    /// Below this many steps [`TimestepGrid::for_steps`] picks a network's few-step grid.
    pub const TRUNCATED_BELOW: usize = 10;

    /// The grid for an S-step run when the caller names none: `few_step` (a network's own,
    /// [`PersonaGestorConfig::few_step_grid`](crate::net::PersonaGestorConfig::few_step_grid))
    /// below 10 steps, [`TimestepGrid::Strided`] from 10. For the ε demo model of the first
    /// rounds the few-step grid was the truncated one: on its 36 held-out lines truncated
    /// against strided scored FGD 0.40 / 5.98 at 4 steps, 0.31 / 0.71 at 6, 0.11 / 0.76 at 8
    /// and 0.31 / 0.40 at 9, but 0.18 / 0.11 at 10 and 0.098 / 0.086 at 20.
    pub fn for_steps(s: usize, few_step: TimestepGrid) -> Self {
        if s < Self::TRUNCATED_BELOW { few_step } else { TimestepGrid::Strided }
    }

    /// The S steps in execution order (descending). `S` is clamped to 1..=N.
    pub fn timesteps(self, n: usize, s: usize) -> Vec<usize> {
        let s = s.clamp(1, n);
        let mut ts: Vec<usize> = match self {
            TimestepGrid::Trailing if s == 1 => vec![n - 1],
            TimestepGrid::Trailing => {
                (0..s).map(|i| ((i as f64) * (n - 1) as f64 / (s - 1) as f64).round_ties_even() as usize).collect()
            }
            TimestepGrid::Strided => strided(n, n, s),
            TimestepGrid::Truncated => strided(n, (n * 4 / 5).max(1), s),
            TimestepGrid::Uniform => {
                let c = n / s;
                (0..s).map(|i| i * c).collect()
            }
        };
        ts.dedup();
        ts.reverse();
        ts
    }
}

/// `s` ascending steps round(m − i·m/s) − 1 (clamped to 0..n), from t = m − 1 in strides of
/// m/s.
fn strided(n: usize, m: usize, s: usize) -> Vec<usize> {
    (0..s)
        .rev()
        .map(|i| ((m as f64 - i as f64 * m as f64 / s as f64).round() as usize).saturating_sub(1).min(n - 1))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ldm_schedule_endpoints() {
        let s = NoiseSchedule::new(BetaSchedule::LDM, 1000);
        assert!((s.betas[0] - 1e-4).abs() < 1e-15);
        assert!((s.betas[999] - 0.08).abs() < 1e-15);
        assert!((s.alphas_cumprod[999] - 4.891e-13).abs() / 4.891e-13 < 1e-3);
        assert_eq!(s.posterior_variance(0), 0.0);
    }

    #[test]
    fn trailing_grid_rounds_half_to_even() {
        assert_eq!(TimestepGrid::Trailing.timesteps(1000, 10), vec![999, 888, 777, 666, 555, 444, 333, 222, 111, 0]);
        let g = TimestepGrid::Trailing.timesteps(1000, 13);
        assert!(g.contains(&166) && g.contains(&832), "{g:?}");
        assert_eq!(TimestepGrid::Uniform.timesteps(1000, 10)[0], 900);
    }

    #[test]
    fn strided_grid_starts_at_the_top_and_skips_t_zero() {
        assert_eq!(TimestepGrid::default(), TimestepGrid::Strided);
        let t = TimestepGrid::Truncated;
        assert_eq!(TimestepGrid::for_steps(20, t), TimestepGrid::Strided);
        assert_eq!(TimestepGrid::for_steps(10, t), TimestepGrid::Strided);
        assert_eq!(TimestepGrid::for_steps(9, t), TimestepGrid::Truncated);
        assert_eq!(TimestepGrid::for_steps(4, t), TimestepGrid::Truncated);
        assert_eq!(TimestepGrid::for_steps(0, t), TimestepGrid::Truncated);
        assert_eq!(TimestepGrid::for_steps(4, t).timesteps(1000, 4), vec![799, 599, 399, 199]);
        assert_eq!(TimestepGrid::for_steps(4, TimestepGrid::Strided).timesteps(1000, 4), vec![999, 749, 499, 249]);
        assert_eq!(TimestepGrid::for_steps(12, TimestepGrid::Truncated), TimestepGrid::Strided);
        assert_eq!(TimestepGrid::Strided.timesteps(1000, 4), vec![999, 749, 499, 249]);
        assert_eq!(TimestepGrid::Strided.timesteps(1000, 1), vec![999]);
        let g = TimestepGrid::Strided.timesteps(1000, 20);
        assert_eq!((g.len(), g[0], g[1], g[19]), (20, 999, 949, 49));
        // Non-divisible S rounds each stride: 1000/3 → 999, 666, 332.
        assert_eq!(TimestepGrid::Strided.timesteps(1000, 3), vec![999, 666, 332]);
        assert_eq!(TimestepGrid::Strided.timesteps(1000, 1000), (0..1000).rev().collect::<Vec<_>>());
    }

    #[test]
    fn truncated_grid_strides_below_t_800_and_nests_under_halving() {
        let g = |s| TimestepGrid::Truncated.timesteps(1000, s);
        assert_eq!(g(4), vec![799, 599, 399, 199]);
        assert_eq!(g(1), vec![799]);
        assert_eq!(g(16)[..3], [799, 749, 699]);
        assert_eq!(*g(16).last().unwrap(), 49);
        for s in [1, 2, 3, 4, 5, 8, 10] {
            let half: Vec<usize> = g(2 * s).into_iter().step_by(2).collect();
            assert_eq!(half, g(s), "{s} in {}", 2 * s);
        }
        // Past 800 steps the grid has no room left: it stops at every t below 800 once.
        assert_eq!(g(5000), (0..800).rev().collect::<Vec<_>>());
        assert_eq!(TimestepGrid::Truncated.timesteps(1, 3), vec![0]);
    }
}

#[cfg(test)]
mod weight_tests {
    use super::{BetaSchedule, NoiseSchedule};

    #[test]
    fn min_snr_weight_caps_only_the_clean_steps() {
        let s = NoiseSchedule::new(BetaSchedule::LDM, 1000);
        // t = 0: ᾱ = 1 − 1e-4, SNR = 9999, so the weight is γ / 9999.
        assert!((s.snr(0) - 9999.0).abs() < 1e-6, "{}", s.snr(0));
        assert!((s.min_snr_weight(0, 5.0) - 5.0 / 9999.0).abs() < 1e-12);
        // Below SNR γ the loss is unweighted.
        let t = (0..1000).find(|&t| s.snr(t) < 5.0).expect("a noisy step");
        assert!(t > 100 && t < 200, "SNR crosses 5 at t = {t}");
        assert_eq!(s.min_snr_weight(t, 5.0), 1.0);
        assert_eq!(s.min_snr_weight(999, 5.0), 1.0);
        assert!(s.min_snr_weight(t - 1, 5.0) < 1.0);
    }

    #[test]
    fn v_weights_weigh_x0_as_named() {
        let s = NoiseSchedule::new(BetaSchedule::LDM, 1000);
        for t in [0, 50, 150, 400, 700, 999] {
            let (a, b) = s.q_sample_coefs(t);
            // Per unit of x̂₀'s squared error: ε error² = SNR·e², v error² = (SNR + 1)·e².
            let (snr, eps_per_x0, v_per_x0) = (s.snr(t), (a / b).powi(2), 1.0 / (b * b));
            assert!((eps_per_x0 - snr).abs() <= 1e-9 * snr.max(1.0), "t = {t}");
            let close = |got: f64, want: f64| (got - want).abs() <= 1e-9 * want.max(1e-12);
            // γ alone: the ε-network's min-SNR weight on x̂₀.
            let want = s.min_snr_weight(t, 5.0) * eps_per_x0;
            assert!(close(s.v_weight(t, None, Some(5.0)) * v_per_x0, want), "t = {t}");
            // Floor 1 and γ 5: x̂₀ weighed by SNR clamped to [1, 5].
            assert!(close(s.v_weight(t, Some(1.0), Some(5.0)) * v_per_x0, snr.clamp(1.0, 5.0)), "t = {t}");
            // Floor alone: max(SNR, 1).
            assert!(close(s.v_weight(t, Some(1.0), None) * v_per_x0, snr.max(1.0)), "t = {t}");
            // Neither: plain v-MSE.
            assert_eq!(s.v_weight(t, None, None), 1.0);
        }
        // t = 0: SNR 9999, so 5 / 10000 with γ 5.
        assert!((s.v_weight(0, Some(1.0), Some(5.0)) - 5.0 / 10_000.0).abs() < 1e-9);
        // Pure noise: min-SNR's weight vanishes, the floor keeps it at 1.
        assert!(s.v_weight(999, None, Some(5.0)) < 1e-6);
        assert!((s.v_weight(999, Some(1.0), Some(5.0)) - 1.0).abs() < 1e-6);
    }
}
