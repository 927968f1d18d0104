//! DDPM ancestral and strided DDIM samplers: one sampling core for offline, batched and
//! streamed generation.
//!
//! The core ([`Staircase`]) runs the S denoising steps over a sequence of T frames in chunks.
//! A denoiser whose ε̂ at frame f reads x_k only up to frame f + L (L = its per-step
//! look-ahead) lets frames [0, C) become final before the rest of the line exists: step k
//! (k = 0..S−1) computes x_{k+1} up to C + (S − 1 − k)·L, a staircase over the steps, and the
//! next chunk continues each step where it stopped. Every update is pointwise in time and the
//! per-step noise is drawn per frame ([`crate::noise::FrameNoise`]), so the result does not
//! depend on how the line is cut: offline generation is the same core with one chunk.

use std::ops::{ControlFlow, Range};

use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::error::{ModelError, Result};
use crate::noise::{FrameNoise, NoiseSource, SeededNoise};
use crate::schedule::{NoiseSchedule, TimestepGrid};
use crate::steering::{BatchSteer, Steer, SteerMode};

/// Something that predicts the noise in a whole x_t (or v: what its output stands for is the
/// network's [`Prediction`], which the sampler is given separately). Implementors hold their
/// audio condition, which is computed once per clip before sampling starts.
pub trait Denoiser {
    /// The network's output for `x`: [B, T, D] at step `t` (0-based), same shape as `x`: ε̂,
    /// or v̂ for a v-network.
    fn predict(&self, x: Tensor<3>, t: usize) -> Result<Tensor<3>>;
}

impl<T: Denoiser + ?Sized> Denoiser for &T {
    fn predict(&self, x: Tensor<3>, t: usize) -> Result<Tensor<3>> {
        (**self).predict(x, t)
    }
}

/// A denoiser that can compute ε̂ for a range of frames, given the frames of x_k around it
/// and whatever it cached from earlier ranges of the same step.
pub trait ChunkDenoiser {
    /// Frames of x_k after frame f that ε̂(f) reads (the per-step look-ahead L). A denoiser
    /// that reads the whole sequence returns at least its length.
    fn lookahead(&self) -> usize;
    /// Frames of x_k before the first frame of a range that ε̂ reads directly (earlier frames
    /// reach it only through the denoiser's own cache).
    fn lookback(&self) -> usize;
    /// ε̂ at sampler step `step` (diffusion step `t`) for `frames` of x_k: [B, frames.len(), D].
    /// `x` holds x_k's frames `window`, which is `frames` widened by the look-back and the
    /// look-ahead and clamped to the sequence. For one step, ranges come in order and
    /// contiguous, starting at frame 0.
    fn eps_frames(
        &mut self,
        step: usize,
        t: usize,
        x: &Tensor<3>,
        window: Range<usize>,
        frames: Range<usize>,
    ) -> Result<Tensor<3>>;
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
        Self::Ddim { steps: 20, eta: 0.0, grid: TimestepGrid::default() }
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

/// What a network's output stands for. A network says which in its config; the sampler reads
/// it from there, never from the caller.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Prediction {
    /// The noise ε (the paper's networks).
    #[default]
    Eps,
    /// v = √ᾱ·ε − √(1−ᾱ)·x₀ (distilled students). x̂₀ = √ᾱ·x − √(1−ᾱ)·v stays well conditioned
    /// where ᾱ → 0, so one to four steps can start from t = N − 1 on the LDM schedule, where an
    /// ε-network's x̂₀ is its error magnified about 10⁶ times.
    V,
}

/// Sampler settings of one generation call.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SamplerOptions {
    /// DDPM or strided DDIM.
    pub kind: SamplerKind,
    /// Clamp x̂₀ to ±this at every step (standardised features); `None` samples unclipped.
    pub clip_denoised: Option<f64>,
    /// Classifier-free guidance ([`Guidance`]): a second, unconditional pass per guided step.
    /// Only a network trained with `train --drop-condition` (or `--drop-audio`, for
    /// [`Guidance::keep_style`]) knows what to do without its audio. `None` takes the
    /// checkpoint's own ([`PersonaGestorConfig::guidance`](crate::net::PersonaGestorConfig::guidance));
    /// a weight of 1 runs the conditional network alone.
    #[serde(default)]
    pub guidance: Option<Guidance>,
}

/// Classifier-free guidance: the network's output is taken as u + w·(c − u), c with the audio
/// condition and u without it, at the diffusion steps `steps` (inclusive); the other steps
/// take c alone and skip the second pass.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Guidance {
    /// The weight w (1: c alone; 0: u alone).
    pub weight: f64,
    /// Lowest and highest diffusion step guided.
    #[serde(default = "Guidance::every_step")]
    pub steps: (usize, usize),
    /// What u is without: the whole condition (z_l = 0, for networks trained with
    /// `train --drop-condition`; `false`) or the audio alone, keeping the persona's style
    /// token (z_l = DS(z_s), for `train --drop-audio`; `true`).
    #[serde(default)]
    pub keep_style: bool,
}

impl Guidance {
    /// Weight `weight` at every step, against the network without its whole condition.
    pub fn new(weight: f64) -> Self {
        Self { weight, steps: Self::every_step(), keep_style: false }
    }

    fn every_step() -> (usize, usize) {
        (0, usize::MAX)
    }

    /// Whether diffusion step `t` is guided.
    pub fn applies(&self, t: usize) -> bool {
        (self.steps.0..=self.steps.1).contains(&t)
    }

    /// Refuses a weight that is not a finite number of at least 0, and a range of steps whose
    /// first exceeds its last (it would guide nothing, silently).
    pub fn check(&self) -> Result<()> {
        let w = self.weight;
        if !w.is_finite() || w < 0.0 {
            return Err(ModelError::InvalidInput(format!(
                "guidance weight {w}: it must be a finite number of at least 0"
            )));
        }
        let (lo, hi) = self.steps;
        if lo > hi {
            return Err(ModelError::InvalidInput(format!(
                "guided steps {lo}..={hi}: the first must not exceed the last"
            )));
        }
        Ok(())
    }

    /// Whether it changes anything: a weight other than 1 on a non-empty range of steps.
    pub fn is_active(&self) -> bool {
        self.weight != 1.0 && self.steps.0 <= self.steps.1
    }
}

impl Default for SamplerOptions {
    fn default() -> Self {
        Self { kind: SamplerKind::default(), clip_denoised: Some(DEFAULT_CLIP), guidance: None }
    }
}

/// Default x̂₀ clamp: standardised features beyond ±6 σ do not occur in motion data.
pub const DEFAULT_CLIP: f64 = 6.0;

impl SamplerOptions {
    /// These sampler settings with the default clamp.
    pub fn new(kind: SamplerKind) -> Self {
        Self { kind, ..Self::default() }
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
    /// Frames of the state this update computed.
    pub frames: Range<usize>,
    /// The state after the update at those frames: [B, frames.len(), D].
    pub state: &'a Tensor<3>,
}

/// The update x_{k+1} = c_x·x_k + c_e·ε̂ + σ·z of one step, with coefficients formed in f64,
/// which avoids the huge intermediate x̂₀ (≈1e6 at t = 999 on the LDM schedule) in f32.
#[derive(Debug, Clone, Copy, PartialEq)]
struct StepCoefs {
    t: usize,
    abar: f64,
    c_x: f64,
    c_e: f64,
    sigma: f64,
    /// DDIM only: √ᾱ of the step it lands on, and the coefficient of ε̂ there, for the update
    /// written through x̂₀ (x_{k+1} = √ᾱ′·x̂₀ + dir·ε̂ + σ·z) that a v-network takes.
    ddim: Option<(f64, f64)>,
    /// How x_{k+1} moves with x̂₀, at a fixed x_k: with the ε̂ consistent with x̂₀ (steering's
    /// [`SteerMode::Estimate`]) and with the network's own ε̂ kept ([`SteerMode::Replace`]).
    x0_gain: (f64, f64),
}

impl StepCoefs {
    fn steer_gain(&self, mode: SteerMode) -> f64 {
        match mode {
            SteerMode::Estimate => self.x0_gain.0,
            SteerMode::Replace => self.x0_gain.1,
        }
    }
}

fn step_coefs(schedule: &NoiseSchedule, kind: SamplerKind, timesteps: &[usize]) -> Vec<StepCoefs> {
    timesteps
        .iter()
        .enumerate()
        .map(|(index, &t)| {
            let abar = schedule.alphas_cumprod[t];
            let (c_x, c_e, sigma) = match kind {
                SamplerKind::Ddpm => {
                    let beta = schedule.betas[t];
                    let alpha = 1.0 - beta;
                    let sigma = if t > 0 { schedule.posterior_variance(t).sqrt() } else { 0.0 };
                    (1.0 / alpha.sqrt(), -beta / (alpha.sqrt() * (1.0 - abar).sqrt()), sigma)
                }
                SamplerKind::Ddim { eta, .. } => {
                    let abar_prev = timesteps.get(index + 1).map_or(1.0, |&tp| schedule.alphas_cumprod[tp]);
                    let sigma = eta * ((1.0 - abar_prev) / (1.0 - abar)).sqrt() * (1.0 - abar / abar_prev).sqrt();
                    let dir = (1.0 - abar_prev - sigma * sigma).max(0.0).sqrt();
                    let c_x = (abar_prev / abar).sqrt();
                    let c_e = dir - (abar_prev * (1.0 - abar) / abar).sqrt();
                    (c_x, c_e, sigma)
                }
            };
            let ddim = match kind {
                SamplerKind::Ddpm => None,
                SamplerKind::Ddim { eta, .. } => {
                    let abar_prev = timesteps.get(index + 1).map_or(1.0, |&tp| schedule.alphas_cumprod[tp]);
                    let sigma = eta * ((1.0 - abar_prev) / (1.0 - abar)).sqrt() * (1.0 - abar / abar_prev).sqrt();
                    Some((abar_prev.sqrt(), (1.0 - abar_prev - sigma * sigma).max(0.0).sqrt()))
                }
            };
            let consistent = -c_e * abar.sqrt() / (1.0 - abar).sqrt();
            let replace = match ddim {
                Some((sa_prev, _)) => sa_prev,
                // DDPM's posterior mean weighs x̂₀ by β·√ᾱ_{t−1} / (1 − ᾱ_t).
                None => {
                    let abar_prev = if t > 0 { schedule.alphas_cumprod[t - 1] } else { 1.0 };
                    schedule.betas[t] * abar_prev.sqrt() / (1.0 - abar)
                }
            };
            StepCoefs { t, abar, c_x, c_e, sigma, ddim, x0_gain: (consistent, replace) }
        })
        .collect()
}

/// One update from a v-network's output `v` at `x`: x̂₀ = √ᾱ·x − √(1−ᾱ)·v (clamped to ±clip),
/// ε̂ = (x − √ᾱ·x̂₀)/√(1−ᾱ), then DDIM through x̂₀, or DDPM's ε-form (whose coefficients are
/// tame).
fn v_update(c: &StepCoefs, x: Tensor<3>, v: Tensor<3>, clip: Option<f64>) -> (Tensor<3>, Tensor<3>) {
    let (sa, sb) = (c.abar.sqrt(), (1.0 - c.abar).sqrt());
    let x0 = x.clone() * (sa as f32) - v * (sb as f32);
    let x0 = match clip {
        Some(clip) => x0.clamp(-clip as f32, clip as f32),
        None => x0,
    };
    let eps = (x.clone() - x0.clone() * (sa as f32)) * ((1.0 / sb) as f32);
    let next = match c.ddim {
        Some((sa_prev, dir)) => x0.clone() * (sa_prev as f32) + eps * (dir as f32),
        None => x * (c.c_x as f32) + eps * (c.c_e as f32),
    };
    (next, x0)
}

/// Where the starting noise x_T comes from.
#[derive(Debug)]
pub enum StartNoise {
    /// A given [B, T, D] tensor.
    Tensor(Tensor<3>),
    /// Per-item sequential streams, read frame after frame as the staircase needs them.
    Seeded(SeededNoise),
}

/// Frames [start, start + len) of one level x_k of the staircase.
#[derive(Debug)]
struct Level {
    start: usize,
    data: Option<Tensor<3>>,
}

impl Level {
    fn end(&self) -> usize {
        self.start + self.data.as_ref().map_or(0, |d| d.dims()[1])
    }

    fn slice(&self, frames: Range<usize>) -> Option<Tensor<3>> {
        let d = self.data.as_ref()?;
        (frames.start >= self.start && frames.end <= self.end())
            .then(|| d.clone().narrow(1, frames.start - self.start, frames.len()))
    }

    fn append(&mut self, x: Tensor<3>) {
        self.data = Some(match self.data.take() {
            Some(d) => Tensor::cat(vec![d, x], 1),
            None => x,
        });
    }

    /// Drops frames before `keep_from`.
    fn trim(&mut self, keep_from: usize) {
        if keep_from <= self.start {
            return;
        }
        let end = self.end();
        let keep_from = keep_from.min(end);
        self.data = self
            .data
            .take()
            .and_then(|d| (end > keep_from).then(|| d.narrow(1, keep_from - self.start, end - keep_from)));
        self.start = keep_from;
    }
}

/// The sampling core: S steps over [B, T, D], run as a staircase so that any prefix of the
/// clean sample can be taken before the rest is computed.
pub struct Staircase<D, N> {
    denoiser: D,
    coefs: Vec<StepCoefs>,
    clip: Option<f64>,
    prediction: Prediction,
    shape: [usize; 3],
    /// levels[k] holds x_k (levels[0] = x_T, levels[S] = the clean sample).
    levels: Vec<Level>,
    start: Option<StartNoise>,
    noise: N,
    emitted: usize,
    device: Device,
    /// Targets the clean-sample estimate is steered towards, if any.
    steer: Option<BatchSteer>,
}

impl<D, N> std::fmt::Debug for Staircase<D, N> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Staircase")
            .field("steps", &self.coefs.len())
            .field("shape", &self.shape)
            .field("emitted", &self.emitted)
            .finish_non_exhaustive()
    }
}

impl<D: ChunkDenoiser, N: NoiseSource> Staircase<D, N> {
    /// A sampler over a [B, T, D] sequence. `clip` clamps x̂₀ to ±clip at every step (see
    /// [`sample_clipped`]).
    // Public API: each argument is an independent setting; a settings struct would break callers.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        denoiser: D,
        schedule: &NoiseSchedule,
        kind: SamplerKind,
        shape: [usize; 3],
        start: StartNoise,
        noise: N,
        clip: Option<f64>,
        device: Device,
    ) -> Result<Self> {
        if schedule.is_empty() {
            return Err(ModelError::InvalidConfig("empty noise schedule".into()));
        }
        if shape.contains(&0) {
            return Err(ModelError::InvalidInput(format!("cannot sample an empty sequence {shape:?}")));
        }
        if let StartNoise::Tensor(x) = &start
            && x.dims() != shape
        {
            return Err(ModelError::InvalidInput(format!("x_T is {:?}, the sequence {shape:?}", x.dims())));
        }
        let coefs = step_coefs(schedule, kind, &kind.timesteps(schedule.len()));
        let levels = (0..=coefs.len()).map(|_| Level { start: 0, data: None }).collect();
        Ok(Self {
            denoiser,
            coefs,
            clip,
            prediction: Prediction::Eps,
            shape,
            levels,
            start: Some(start),
            noise,
            emitted: 0,
            device,
            steer: None,
        })
    }

    /// The same sampler steered item by item (`steer[b]` for batch item `b`, whose line has
    /// `lengths[b]` frames): see [`crate::steering`]. Spans that do not fit are an error.
    pub fn steered(mut self, steer: Vec<Steer>, lengths: &[usize]) -> Result<Self> {
        self.steer = BatchSteer::new(steer, lengths, self.shape[2])?;
        Ok(self)
    }

    /// The same sampler for a denoiser whose output is `prediction` (ε unless told).
    pub fn predicting(mut self, prediction: Prediction) -> Self {
        self.prediction = prediction;
        self
    }

    /// Frames in the sequence.
    pub fn frames(&self) -> usize {
        self.shape[1]
    }

    /// Frames of the clean sample handed out so far.
    pub fn emitted(&self) -> usize {
        self.emitted
    }

    /// Denoising steps S.
    pub fn steps(&self) -> usize {
        self.coefs.len()
    }

    /// The denoiser.
    pub fn denoiser(&self) -> &D {
        &self.denoiser
    }

    /// Frames of x_k needed for the clean sample to reach `until`: t_S = until,
    /// t_k = min(T, t_{k+1} + L).
    fn targets(&self, until: usize) -> Vec<usize> {
        let (s, t) = (self.coefs.len(), self.frames());
        let l = self.denoiser.lookahead();
        let mut out = vec![until; s + 1];
        for k in (0..s).rev() {
            out[k] = out[k + 1].saturating_add(l).min(t);
        }
        out
    }

    fn fill_start(&mut self, until: usize) {
        let have = self.levels[0].end();
        if until <= have {
            return;
        }
        let [_, t, d] = self.shape;
        let add = match self.start.as_mut() {
            Some(StartNoise::Seeded(s)) => s.next_frames(until - have, d, &self.device),
            // A given x_T is taken whole the first time.
            Some(StartNoise::Tensor(_)) => match self.start.take() {
                Some(StartNoise::Tensor(x)) => x.narrow(1, have, t - have),
                _ => return,
            },
            None => return,
        };
        self.levels[0].append(add);
    }

    /// Runs the staircase until frames [emitted, until) of the clean sample are final and
    /// returns them: [B, until − emitted, D]. `on_step` sees every update and cancels by
    /// returning `Break` ([`ModelError::Cancelled`]).
    pub fn advance(
        &mut self,
        until: usize,
        on_step: &mut dyn FnMut(&StepEvent<'_>) -> ControlFlow<()>,
    ) -> Result<Tensor<3>> {
        self.advance_sliced(until, on_step, &mut || true)?
            .ok_or_else(|| ModelError::InvalidInput("an unbudgeted advance paused".into()))
    }

    /// [`advance`](Self::advance) in slices: after every update, `go_on` says whether there
    /// is time for another. When it says no before the chunk is final the staircase keeps
    /// what it did and returns `None`; the next call with the same `until`
    /// continues from there. Each update is the same computation whatever the slicing, so the
    /// chunk comes out bit for bit as from one call (a main thread that must never block a
    /// frame runs a line a step at a time between frames).
    pub fn advance_sliced(
        &mut self,
        until: usize,
        on_step: &mut dyn FnMut(&StepEvent<'_>) -> ControlFlow<()>,
        go_on: &mut dyn FnMut() -> bool,
    ) -> Result<Option<Tensor<3>>> {
        let t_total = self.frames();
        if until <= self.emitted || until > t_total {
            return Err(ModelError::InvalidInput(format!("chunk end {until} outside ({}, {t_total}]", self.emitted)));
        }
        let targets = self.targets(until);
        self.fill_start(targets[0]);
        let [b, _, d] = self.shape;
        let back = self.denoiser.lookback();
        let ahead = self.denoiser.lookahead();
        let total = self.coefs.len();
        for k in 0..total {
            let c = self.coefs[k];
            let frames = self.levels[k + 1].end()..targets[k + 1];
            if frames.is_empty() {
                continue;
            }
            let window = frames.start.saturating_sub(back)..frames.end.saturating_add(ahead).min(t_total);
            let x_win = self.levels[k].slice(window.clone()).ok_or_else(|| {
                ModelError::InvalidInput(format!("step {k}: frames {window:?} of its input are not available"))
            })?;
            let eps = self.denoiser.eps_frames(k, c.t, &x_win, window.clone(), frames.clone())?;
            let want = [b, frames.len(), d];
            if eps.dims() != want {
                return Err(ModelError::InvalidInput(format!(
                    "denoiser returned {:?} for frames of {want:?}",
                    eps.dims()
                )));
            }
            let x = x_win.narrow(1, frames.start - window.start, frames.len());
            let steer = self.steer.as_ref().filter(|s| s.touches(&frames));
            let (sa, sb) = (c.abar.sqrt(), (1.0 - c.abar).sqrt());
            let (mut next, x0) = match self.prediction {
                Prediction::Eps => {
                    let (eps, x0) = match self.clip {
                        // Clamp x̂₀ and re-derive ε̂ from it, then take the step with the same formulas.
                        Some(clip) => {
                            let x0 = ((x.clone() - eps * (sb as f32)) * ((1.0 / sa) as f32))
                                .clamp(-clip as f32, clip as f32);
                            ((x.clone() - x0.clone() * (sa as f32)) * ((1.0 / sb) as f32), steer.map(|_| x0))
                        }
                        None => {
                            let x0 = steer.map(|_| (x.clone() - eps.clone() * (sb as f32)) * ((1.0 / sa) as f32));
                            (eps, x0)
                        }
                    };
                    (x * (c.c_x as f32) + eps * (c.c_e as f32), x0)
                }
                Prediction::V => {
                    let (next, x0) = v_update(&c, x, eps, self.clip);
                    (next, Some(x0))
                }
            };
            if c.sigma > 0.0 {
                next = next + self.noise.step_noise(k, frames.clone(), b, d, &self.device) * (c.sigma as f32);
            }
            if let (Some(steer), Some(x0)) = (steer, x0) {
                next = steer.apply(next, x0, &frames, |mode| c.steer_gain(mode))?;
            }
            let event = StepEvent { index: k, total, t: c.t, frames: frames.clone(), state: &next };
            let go = on_step(&event);
            self.levels[k + 1].append(next);
            // The next range of this step starts at frames.end and reads `back` frames before it.
            self.levels[k].trim(frames.end.saturating_sub(back));
            if go.is_break() {
                return Err(ModelError::Cancelled);
            }
            if k + 1 < total && !go_on() {
                return Ok(None);
            }
        }
        let out = self.levels[total]
            .slice(self.emitted..until)
            .ok_or_else(|| ModelError::InvalidInput("the clean sample fell behind its chunk".into()))?;
        self.levels[total].trim(until);
        self.emitted = until;
        Ok(Some(out))
    }
}

/// The sampling core for a batch of seeded items of `lengths[b]` frames (the batch is as long
/// as the longest): x_T from each seed's sequential stream, per-(step, frame) noise from the
/// same seed. Both families and every entry point start here, so a clip depends only on its
/// own seed, settings and audio.
// Public API: each argument is an independent setting; a settings struct would break callers.
#[allow(clippy::too_many_arguments)]
pub fn seeded_staircase<D: ChunkDenoiser>(
    denoiser: D,
    schedule: &NoiseSchedule,
    prediction: Prediction,
    options: SamplerOptions,
    seeds: &[u64],
    lengths: &[usize],
    channels: usize,
    device: &Device,
) -> Result<Staircase<D, FrameNoise>> {
    if seeds.len() != lengths.len() || seeds.is_empty() {
        return Err(ModelError::InvalidInput(format!("{} seeds for {} items", seeds.len(), lengths.len())));
    }
    let frames = lengths.iter().copied().max().unwrap_or(0);
    let shape = [seeds.len(), frames, channels];
    let start = StartNoise::Seeded(SeededNoise::new(seeds, lengths));
    Ok(Staircase::new(
        denoiser,
        schedule,
        options.kind,
        shape,
        start,
        FrameNoise::new(seeds, lengths),
        options.clip_denoised,
        device.clone(),
    )?
    .predicting(prediction))
}

/// Classifier-free guidance over two chunk denoisers of one batch: `cond` sees the audio,
/// `uncond` the same lines without it; their outputs combine as u + w·(c − u) at the guided
/// steps. Both keep their own caches, so streaming stays exact. Without `uncond` it is `cond`
/// alone.
#[derive(Debug)]
pub struct Guided<D> {
    cond: D,
    uncond: Option<(D, Guidance)>,
}

impl<D: ChunkDenoiser> Guided<D> {
    /// `cond` alone.
    pub fn plain(cond: D) -> Self {
        Self { cond, uncond: None }
    }

    /// `cond` guided away from `uncond` (weight finite and at least 0; 1 is `cond`).
    pub fn new(cond: D, uncond: D, guidance: Guidance) -> Result<Self> {
        guidance.check()?;
        Ok(Self { cond, uncond: Some((uncond, guidance)) })
    }

    /// The conditional denoiser.
    pub fn conditional(&self) -> &D {
        &self.cond
    }
}

impl<D: ChunkDenoiser> ChunkDenoiser for Guided<D> {
    fn lookahead(&self) -> usize {
        self.cond.lookahead()
    }
    fn lookback(&self) -> usize {
        self.cond.lookback()
    }
    fn eps_frames(
        &mut self,
        step: usize,
        t: usize,
        x: &Tensor<3>,
        window: Range<usize>,
        frames: Range<usize>,
    ) -> Result<Tensor<3>> {
        let c = self.cond.eps_frames(step, t, x, window.clone(), frames.clone())?;
        match &mut self.uncond {
            Some((uncond, g)) if g.applies(t) => {
                let u = uncond.eps_frames(step, t, x, window, frames)?;
                Ok(u.clone() + (c - u) * (g.weight as f32))
            }
            _ => Ok(c),
        }
    }
}

/// A whole-sequence [`Denoiser`] seen as a chunk denoiser whose look-ahead is the whole
/// sequence, so the staircase computes every frame of every step in the first chunk.
#[derive(Debug)]
pub struct WholeSequence<D> {
    inner: D,
    frames: usize,
}

impl<D: Denoiser> WholeSequence<D> {
    /// `inner` over sequences of `frames` frames.
    pub fn new(inner: D, frames: usize) -> Self {
        Self { inner, frames }
    }
}

impl<D: Denoiser> ChunkDenoiser for WholeSequence<D> {
    fn lookahead(&self) -> usize {
        self.frames
    }
    fn lookback(&self) -> usize {
        0
    }
    fn eps_frames(
        &mut self,
        _step: usize,
        t: usize,
        x: &Tensor<3>,
        window: Range<usize>,
        frames: Range<usize>,
    ) -> Result<Tensor<3>> {
        if window != (0..self.frames) || frames != window {
            return Err(ModelError::InvalidInput(format!("a whole-sequence denoiser got frames {frames:?}")));
        }
        self.inner.predict(x.clone(), t)
    }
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

/// [`sample`] with x̂₀ clamped to ±`clip` at every step (and ε̂ made consistent with it): the
/// [`Staircase`] core with one chunk.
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
    let shape = x_t.dims();
    let device = x_t.device();
    let whole = WholeSequence::new(denoiser, shape[1]);
    let mut stairs = Staircase::new(whole, schedule, kind, shape, StartNoise::Tensor(x_t), noise, clip, device)?;
    stairs.advance(shape[1], on_step)
}
