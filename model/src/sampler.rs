//! DDPM ancestral and strided DDIM samplers over any ε-predictor.

use std::ops::ControlFlow;

use burn::tensor::Tensor;
use serde::{Deserialize, Serialize};

use crate::error::{ModelError, Result};
use crate::noise::NoiseSource;
use crate::schedule::{NoiseSchedule, TimestepGrid};

/// Something that predicts the noise in x_t. Implementors hold their audio condition, which is
/// computed once per clip before sampling starts.
pub trait Denoiser {
    /// ε̂ for `x`: [B, T, D] at step `t` (0-based), same shape as `x`.
    fn predict_eps(&self, x: Tensor<3>, t: usize) -> Result<Tensor<3>>;
}

/// Which sampler to run.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum SamplerKind {
    /// Ancestral sampling over all N steps with variance β̃ (paper Algorithm 2).
    Ddpm,
    /// Strided DDIM over `steps` steps of `grid`; `eta` = 0 is deterministic, 1 is DDPM-like.
    Ddim {
        /// Number of denoising steps S.
        steps: usize,
        /// Stochasticity η.
        eta: f64,
        /// Which timesteps to visit.
        #[serde(default)]
        grid: TimestepGrid,
    },
}

impl Default for SamplerKind {
    fn default() -> Self {
        Self::Ddim { steps: 20, eta: 0.0, grid: TimestepGrid::Trailing }
    }
}

impl SamplerKind {
    /// The timesteps visited, in execution order.
    pub fn timesteps(&self, n: usize) -> Vec<usize> {
        match *self {
            SamplerKind::Ddpm => (0..n).rev().collect(),
            SamplerKind::Ddim { steps, grid, .. } => grid.timesteps(n, steps),
        }
    }
}

/// What the sampler reports after each update.
#[derive(Debug)]
pub struct StepEvent<'a> {
    /// 0-based index of the step just done.
    pub index: usize,
    /// Total steps of this run.
    pub total: usize,
    /// The diffusion step t that was denoised.
    pub t: usize,
    /// The state after the update.
    pub state: &'a Tensor<3>,
}

/// Runs the sampler from `x_t` (the starting noise) down to a clean sample, without clipping
/// (the released setting); see [`sample_clipped`].
///
/// `on_step` is called after every update; returning `ControlFlow::Break(())` cancels between
/// steps with [`ModelError::Cancelled`].
pub fn sample(
    denoiser: &dyn Denoiser,
    schedule: &NoiseSchedule,
    kind: SamplerKind,
    x_t: Tensor<3>,
    noise: &mut dyn NoiseSource,
    on_step: &mut dyn FnMut(&StepEvent<'_>) -> ControlFlow<()>,
) -> Result<Tensor<3>> {
    sample_clipped(denoiser, schedule, kind, x_t, noise, None, on_step)
}

/// [`sample`] with x̂₀ clamped to ±`clip` at every step (and ε̂ made consistent with it).
///
/// On the LDM schedule ᾱ₉₉₉ ≈ 4.9e-13, so x̂₀ at t = 999 is ε̂'s error magnified about 1.4e6
/// times; a few-step DDIM carries that straight into the sample. Standardised gesture features
/// never exceed a few units, so clamping x̂₀ keeps strided sampling stable.
#[allow(clippy::too_many_arguments)]
pub fn sample_clipped(
    denoiser: &dyn Denoiser,
    schedule: &NoiseSchedule,
    kind: SamplerKind,
    x_t: Tensor<3>,
    noise: &mut dyn NoiseSource,
    clip: Option<f64>,
    on_step: &mut dyn FnMut(&StepEvent<'_>) -> ControlFlow<()>,
) -> Result<Tensor<3>> {
    let n = schedule.len();
    if n == 0 {
        return Err(ModelError::InvalidConfig("empty noise schedule".into()));
    }
    let timesteps = kind.timesteps(n);
    let device = x_t.device();
    let shape = x_t.dims();
    let mut x = x_t;
    for (index, &t) in timesteps.iter().enumerate() {
        let eps = denoiser.predict_eps(x.clone(), t)?;
        if eps.dims() != shape {
            return Err(ModelError::InvalidInput(format!(
                "denoiser returned {:?} for a state of {:?}",
                eps.dims(),
                shape
            )));
        }
        let abar_t = schedule.alphas_cumprod[t];
        let eps = match clip {
            // Clamp x̂₀ and re-derive ε̂ from it, then take the step below with the same formulas.
            Some(c) => {
                let (sa, sb) = (abar_t.sqrt(), (1.0 - abar_t).sqrt());
                let x0 = ((x.clone() - eps * (sb as f32)) * ((1.0 / sa) as f32)).clamp(-c as f32, c as f32);
                (x.clone() - x0 * (sa as f32)) * ((1.0 / sb) as f32)
            }
            None => eps,
        };
        // Every update is written as c_x·x + c_e·ε̂ + σ·z with coefficients formed in f64, which
        // avoids the huge intermediate x̂₀ (≈1e6 at t = 999 on the LDM schedule) in f32.
        let (c_x, c_e, sigma) = match kind {
            SamplerKind::Ddpm => {
                let beta = schedule.betas[t];
                let alpha = 1.0 - beta;
                let sigma = if t > 0 { schedule.posterior_variance(t).sqrt() } else { 0.0 };
                (1.0 / alpha.sqrt(), -beta / (alpha.sqrt() * (1.0 - abar_t).sqrt()), sigma)
            }
            SamplerKind::Ddim { eta, .. } => {
                let abar_prev = timesteps.get(index + 1).map_or(1.0, |&tp| schedule.alphas_cumprod[tp]);
                let sigma = eta * ((1.0 - abar_prev) / (1.0 - abar_t)).sqrt() * (1.0 - abar_t / abar_prev).sqrt();
                let dir = (1.0 - abar_prev - sigma * sigma).max(0.0).sqrt();
                let c_x = (abar_prev / abar_t).sqrt();
                let c_e = dir - (abar_prev * (1.0 - abar_t) / abar_t).sqrt();
                (c_x, c_e, sigma)
            }
        };
        let mut next = x * (c_x as f32) + eps * (c_e as f32);
        if sigma > 0.0 {
            next = next + noise.normal(shape, &device) * (sigma as f32);
        }
        x = next;
        let event = StepEvent { index, total: timesteps.len(), t, state: &x };
        if on_step(&event).is_break() {
            return Err(ModelError::Cancelled);
        }
    }
    Ok(x)
}
