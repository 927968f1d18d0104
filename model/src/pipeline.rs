//! The one entry point: waveform(s) + network + sampler options + seed → gesture features.

use std::ops::ControlFlow;
use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::audio::Waveform;
use crate::error::{ModelError, Result};
use crate::extractor::LocalExtractor;
use crate::net::{Condition, PersonaGestorNet};
use crate::noise::{NoiseSource, SeededNoise};
use crate::sampler::{Denoiser, SamplerKind, StepEvent, sample_clipped};
use crate::schedule::NoiseSchedule;

/// Sampler settings of one generation call.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SamplerOptions {
    /// DDPM or strided DDIM.
    pub kind: SamplerKind,
    /// Clamp x̂₀ to ±this at every step (standardised features); `None` samples unclipped.
    pub clip_denoised: Option<f64>,
}

impl Default for SamplerOptions {
    fn default() -> Self {
        Self { kind: SamplerKind::default(), clip_denoised: Some(DEFAULT_CLIP) }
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

/// Normalised gesture features of one utterance, row-major [frames, channels].
#[derive(Debug, Clone, PartialEq)]
pub struct GestureFeatures {
    /// Frames at `fps`.
    pub frames: usize,
    /// Channels per frame.
    pub channels: usize,
    /// Frame rate.
    pub fps: f64,
    /// Values, frame after frame.
    pub data: Vec<f32>,
}

impl GestureFeatures {
    /// One frame.
    pub fn frame(&self, i: usize) -> &[f32] {
        &self.data[i * self.channels..(i + 1) * self.channels]
    }
}

/// Cooperative cancellation flag shared with whoever may cancel (a game system, a UI).
#[derive(Debug, Clone, Default)]
pub struct CancelToken(Arc<AtomicBool>);

impl CancelToken {
    /// A fresh, uncancelled token.
    pub fn new() -> Self {
        Self::default()
    }
    /// Asks the generation to stop at the next step boundary.
    pub fn cancel(&self) {
        self.0.store(true, Ordering::Relaxed);
    }
    /// Whether cancellation was asked for.
    pub fn is_cancelled(&self) -> bool {
        self.0.load(Ordering::Relaxed)
    }
}

/// The ε-network bound to one batch's condition.
struct Conditioned<'a> {
    net: &'a PersonaGestorNet,
    cond: &'a Condition,
}

impl Denoiser for Conditioned<'_> {
    fn predict_eps(&self, x: Tensor<3>, t: usize) -> Result<Tensor<3>> {
        self.net.predict_eps(x, self.cond, &vec![t; self.cond.lengths.len()])
    }
}

/// A network with its local extractor on one device.
#[derive(Debug)]
pub struct GestureModel {
    net: PersonaGestorNet,
    extractor: LocalExtractor,
    schedule: NoiseSchedule,
    device: Device,
}

impl GestureModel {
    /// Pairs a network with an extractor whose token width it accepts.
    pub fn new(net: PersonaGestorNet, extractor: LocalExtractor, device: Device) -> Self {
        let schedule = net.schedule();
        Self { net, extractor, schedule, device }
    }

    /// Loads a network saved with [`PersonaGestorNet::save`]; `wavlm_dir` is needed only when
    /// the config uses WavLM.
    pub fn load(weights: &Path, wavlm_dir: Option<&Path>, device: Device) -> Result<Self> {
        let net = PersonaGestorNet::load(weights, &device)?;
        let extractor = LocalExtractor::from_config(&net.config().local, wavlm_dir, &device)?;
        Ok(Self::new(net, extractor, device))
    }

    /// The network.
    pub fn net(&self) -> &PersonaGestorNet {
        &self.net
    }

    /// The device it runs on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Frames the model will produce for a waveform.
    pub fn frames_for(&self, wave: &Waveform) -> usize {
        self.net.config().frames_for_seconds(wave.seconds())
    }

    /// Generates one utterance. Deterministic for a given seed and backend.
    pub fn generate(&self, wave: &Waveform, options: SamplerOptions, seed: u64, cancel: &CancelToken) -> Result<GestureFeatures> {
        let mut out = self.generate_batch(&[(wave, seed)], options, &mut |_| {
            if cancel.is_cancelled() { ControlFlow::Break(()) } else { ControlFlow::Continue(()) }
        })?;
        out.pop().ok_or_else(|| ModelError::InvalidInput("empty result".into()))
    }

    /// Generates several utterances in one batch, each with its own seed. Every item gets
    /// what it would get alone: the audio branch runs per item, noise comes from per-item
    /// streams, and padding never reaches a valid frame. `on_step` sees every denoising step
    /// and cancels by returning `Break`.
    pub fn generate_batch(
        &self,
        items: &[(&Waveform, u64)],
        options: SamplerOptions,
        on_step: &mut dyn FnMut(&StepEvent<'_>) -> ControlFlow<()>,
    ) -> Result<Vec<GestureFeatures>> {
        if items.is_empty() {
            return Err(ModelError::InvalidInput("no utterance to generate".into()));
        }
        let cfg = self.net.config();
        let mut cond_items = Vec::with_capacity(items.len());
        for (wave, _) in items {
            wave.require_at_least(cfg.min_seconds())?;
            let tokens = self.extractor.tokens(wave, &self.device)?;
            cond_items.push((tokens, self.frames_for(wave)));
        }
        let cond = self.net.condition(cond_items)?;
        let seeds: Vec<u64> = items.iter().map(|(_, s)| *s).collect();
        let shape = [items.len(), cond.frames(), cfg.motion_channels];
        // x_T and the per-step noise come from separate streams of the same seed.
        let x_t = SeededNoise::new(&seeds, &cond.lengths).normal(shape, &self.device);
        let step_seeds: Vec<u64> = seeds.iter().map(|s| s ^ 0x5DEE_CE66_D1CE_5EED).collect();
        let mut noise = SeededNoise::new(&step_seeds, &cond.lengths);
        let denoiser = Conditioned { net: &self.net, cond: &cond };
        let x0 = sample_clipped(&denoiser, &self.schedule, options.kind, x_t, &mut noise, options.clip_denoised, on_step)?;
        let data = x0
            .into_data()
            .convert::<f32>()
            .try_into_vec::<f32>()
            .map_err(|e| ModelError::InvalidInput(format!("reading the result: {e:?}")))?;
        let per_item = cond.frames() * cfg.motion_channels;
        Ok(cond
            .lengths
            .iter()
            .enumerate()
            .map(|(b, &len)| GestureFeatures {
                frames: len,
                channels: cfg.motion_channels,
                fps: cfg.fps,
                data: data[b * per_item..b * per_item + len * cfg.motion_channels].to_vec(),
            })
            .collect())
    }
}
