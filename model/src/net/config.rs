//! Configuration of the paper variant, with presets.

use serde::{Deserialize, Serialize};

use crate::error::{ModelError, Result};
use crate::mel::LogMelConfig;
use crate::sampler::{Guidance, Prediction};
use crate::schedule::{BetaSchedule, TimestepGrid};
use crate::wavlm::WavLmConfig;

/// Which local extractor produces the audio tokens (50 tokens/s either way).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum LocalExtractorConfig {
    /// A frozen WavLM; tokens are its hidden state `layer`.
    Wavlm {
        /// The WavLM geometry (weights come from an HF folder).
        wavlm: WavLmConfig,
        /// HF `hidden_states` index (12 in the paper).
        layer: usize,
        /// Whole-clip zero-mean/unit-variance normalisation of the waveform first
        /// (WavLM-Large checkpoints have `normalize = True`).
        normalize_waveform: bool,
    },
    /// Log-mel bands, for small models trained from scratch.
    LogMel(LogMelConfig),
}

impl LocalExtractorConfig {
    /// Width of one token.
    pub fn token_dim(&self) -> usize {
        match self {
            Self::Wavlm { wavlm, .. } => wavlm.hidden_size,
            Self::LogMel(m) => m.token_dim(),
        }
    }
}

/// Hyper-parameters of the paper-variant ε-network and its diffusion process.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PersonaGestorConfig {
    /// Local extractor.
    pub local: LocalExtractorConfig,
    /// Width D' of the fused audio features. When it differs from the extractor's token width a
    /// learned Linear projects the tokens first.
    pub audio_dim: usize,
    /// Depthwise kernel of the global style extractor, in tokens (odd).
    pub style_kernel: usize,
    /// Kernel of the downsampler on the 2×fps token grid (201 in the paper).
    pub downsample_kernel: usize,
    /// Model width H.
    pub hidden: usize,
    /// Number of AdaLN blocks M.
    pub blocks: usize,
    /// Attention heads.
    pub heads: usize,
    /// MLP width as a multiple of H.
    pub mlp_ratio: f64,
    /// Radial-basis kernels per head in TISA.
    pub tisa_kernels: usize,
    /// Width of the sinusoidal step table.
    pub step_embed_dim: usize,
    /// Gesture channels D.
    pub motion_channels: usize,
    /// Gesture frame rate.
    pub fps: f64,
    /// Diffusion steps N.
    pub diffusion_steps: usize,
    /// β schedule.
    pub beta_schedule: BetaSchedule,
    /// Dropout on the audio condition (training only).
    pub cond_dropout: f64,
    /// adaLN-Zero: modulation and output layers start at zero, so every block starts as the
    /// identity. Turn off only to exercise an untrained network in tests.
    pub zero_init: bool,
    /// Attention context in frames: each frame attends to itself and the frames before it,
    /// at most this many in all. Set to the training window (a network never saw a longer
    /// past), it bounds attention memory and cost per frame, so any line length runs in
    /// linear memory, streamed or not. Configs without it get [`DEFAULT_CONTEXT_FRAMES`].
    #[serde(default = "default_context")]
    pub context_frames: usize,
    /// What the network predicts: ε (the paper; configs without the field) or v (a distilled
    /// few-step student).
    #[serde(default)]
    pub prediction: Prediction,
    /// The Savitzky–Golay post-filter (window, order) this network's output is meant to get,
    /// `None` for raw output. Configs without the field get the spec's [`DEFAULT_SMOOTHING`].
    /// It belongs to the checkpoint: how much jitter there is to remove depends on how the
    /// network was trained, and a wider window also removes real motion (a 21-frame window at
    /// 20 fps passes 0.36 of a 2 Hz gesture) and holds streamed output back by window / 2
    /// frames.
    #[serde(default = "default_smoothing")]
    pub smoothing: Option<(usize, usize)>,
    /// The DDIM step count a progressive student's last stage trained it for: a checkpoint's
    /// [`WithStudent`](crate::WithStudent) hands it requests of that many steps only (such a
    /// student, an ε-network from the teacher, cannot take one or two steps). `None`: no such
    /// student (teachers, and pair students, which take 1 to 4 steps).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub student_steps: Option<usize>,
    /// The classifier-free guidance this network is sampled with when the caller names none
    /// ([`SamplerOptions::guidance`](crate::sampler::SamplerOptions::guidance)): set on a
    /// network trained with `train --drop-condition` (or `--drop-audio`), whose unguided
    /// samples are the audio's conditional mean, too still. `None`: unguided (the paper's
    /// networks, and students that learnt a guided teacher's jumps, so one pass per step).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub guidance: Option<Guidance>,
    /// The grid of this network's few-step runs: DDIM runs of fewer than
    /// [`TimestepGrid::TRUNCATED_BELOW`] steps take it when the caller names none, and a
    /// distilled student runs every request on it (the grid it was distilled on). Which grid
    /// wins at few steps depends on the network: an ε-network's steps above t = 800 barely move
    /// the sample, so the truncated grid (configs without the field) is its better one; the
    /// guided v-network of `assets/demo` scores DDIM-4 FGD 0.10 strided against 0.47 truncated.
    #[serde(default = "default_few_step_grid")]
    pub few_step_grid: TimestepGrid,
}

/// The Savitzky–Golay post-filter of spec §c.14: window 21 frames, order 4.
pub const DEFAULT_SMOOTHING: (usize, usize) = (21, 4);

fn default_few_step_grid() -> TimestepGrid {
    TimestepGrid::Truncated
}

fn default_smoothing() -> Option<(usize, usize)> {
    Some(DEFAULT_SMOOTHING)
}

/// Attention context of configs that do not name one: the longest training window
/// (20 s at 20 fps).
pub const DEFAULT_CONTEXT_FRAMES: usize = 400;

fn default_context() -> usize {
    DEFAULT_CONTEXT_FRAMES
}

impl PersonaGestorConfig {
    /// The paper: WavLM-Large layer 12, 12 blocks, 16 heads, width 1280.
    pub fn paper(motion_channels: usize) -> Self {
        Self {
            local: LocalExtractorConfig::Wavlm { wavlm: WavLmConfig::large(), layer: 12, normalize_waveform: true },
            audio_dim: 1024,
            style_kernel: 31,
            downsample_kernel: 201,
            hidden: 1280,
            blocks: 12,
            heads: 16,
            mlp_ratio: 4.0,
            tisa_kernels: 5,
            step_embed_dim: 256,
            motion_channels,
            fps: 20.0,
            diffusion_steps: 1000,
            beta_schedule: BetaSchedule::LDM,
            cond_dropout: 0.1,
            zero_init: true,
            context_frames: DEFAULT_CONTEXT_FRAMES,
            prediction: Prediction::Eps,
            smoothing: Some(DEFAULT_SMOOTHING),
            student_steps: None,
            guidance: None,
            few_step_grid: TimestepGrid::Truncated,
        }
    }

    /// Sized for real time on a CPU: 80-band log-mel, width 256, 4 blocks of 4 heads.
    pub fn small(motion_channels: usize) -> Self {
        Self {
            local: LocalExtractorConfig::LogMel(LogMelConfig::new(80)),
            audio_dim: 128,
            hidden: 256,
            blocks: 4,
            heads: 4,
            ..Self::paper(motion_channels)
        }
    }

    /// The bundled demo checkpoint's size: small enough to ship (≈ 4 M parameters, ≈ 16 MB in
    /// f32) and to run many NPCs on a CPU: 80-band log-mel, audio width 64, width 160, 4 blocks.
    pub fn demo(motion_channels: usize) -> Self {
        Self { audio_dim: 64, hidden: 160, blocks: 4, heads: 4, ..Self::small(motion_channels) }
    }

    /// A very small network for tests and smoke runs.
    pub fn tiny(motion_channels: usize) -> Self {
        Self {
            local: LocalExtractorConfig::LogMel(LogMelConfig::new(16)),
            audio_dim: 16,
            style_kernel: 9,
            hidden: 32,
            blocks: 2,
            heads: 2,
            tisa_kernels: 3,
            step_embed_dim: 32,
            ..Self::paper(motion_channels)
        }
    }

    /// Preset by name: `paper`, `small`, `demo` or `tiny`.
    pub fn preset(name: &str, motion_channels: usize) -> Result<Self> {
        match name {
            "paper" => Ok(Self::paper(motion_channels)),
            "small" => Ok(Self::small(motion_channels)),
            "demo" => Ok(Self::demo(motion_channels)),
            "tiny" => Ok(Self::tiny(motion_channels)),
            other => Err(ModelError::InvalidConfig(format!("unknown preset `{other}` (paper, small, demo, tiny)"))),
        }
    }

    /// Checks the numbers the network relies on.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: &str| Err(ModelError::InvalidConfig(m.to_owned()));
        if self.heads == 0 || !self.hidden.is_multiple_of(self.heads) {
            return bad("hidden must be divisible by heads");
        }
        if self.downsample_kernel.is_multiple_of(2) || self.style_kernel.is_multiple_of(2) {
            return bad("downsample_kernel and style_kernel must be odd");
        }
        if self.motion_channels == 0
            || self.audio_dim == 0
            || self.blocks == 0
            || !self.step_embed_dim.is_multiple_of(2)
        {
            return bad("motion_channels, audio_dim and blocks must be positive, step_embed_dim even");
        }
        if !(self.fps > 0.0) || self.diffusion_steps < 2 {
            return bad("fps must be positive and diffusion_steps at least 2");
        }
        if self.context_frames == 0 {
            return bad("context_frames must be at least 1");
        }
        // Bounds far above any real model, checked before anything is allocated for it.
        let caps: [(&str, usize, usize); 9] = [
            ("hidden", self.hidden, 16_384),
            ("blocks", self.blocks, 256),
            ("heads", self.heads, 1024),
            ("motion_channels", self.motion_channels, 8192),
            ("audio_dim", self.audio_dim, 16_384),
            ("step_embed_dim", self.step_embed_dim, 16_384),
            ("downsample_kernel", self.downsample_kernel.max(self.style_kernel), 4095),
            ("tisa_kernels", self.tisa_kernels, 1024),
            ("diffusion_steps", self.diffusion_steps, 100_000),
        ];
        if let Some((name, v, cap)) = caps.iter().find(|(_, v, cap)| v > cap) {
            return Err(ModelError::InvalidConfig(format!("{name} = {v} is over the limit of {cap}")));
        }
        if !(self.mlp_ratio > 0.0 && self.mlp_ratio <= 64.0) {
            return Err(ModelError::InvalidConfig(format!("mlp_ratio = {} is outside (0, 64]", self.mlp_ratio)));
        }
        if let Some(e) = self.guidance.and_then(|g| g.check().err()) {
            return Err(ModelError::InvalidConfig(format!("guidance: {e}")));
        }
        if let Some(problem) = self.smoothing.and_then(|(w, o)| persona_gestor_motion::filter::savgol_problem(w, o)) {
            return Err(ModelError::InvalidConfig(format!("smoothing: {problem}")));
        }
        if let LocalExtractorConfig::Wavlm { wavlm, layer, .. } = &self.local {
            wavlm.validate()?;
            if *layer > wavlm.num_hidden_layers {
                return bad("WavLM layer index exceeds its layer count");
            }
        }
        Ok(())
    }

    /// Gesture frames for `seconds` of audio: round(seconds × fps).
    pub fn frames_for_seconds(&self, seconds: f64) -> usize {
        (seconds * self.fps).round() as usize
    }

    /// Multiply-add FLOPs (2 per MAC) of one ε-network evaluation on `frames` frames, batch 1
    /// (the audio condition excluded: it runs once per clip).
    pub fn flops_per_step(&self, frames: usize) -> f64 {
        let (t, h, d) = (frames as f64, self.hidden as f64, self.motion_channels as f64);
        let mlp = (self.hidden as f64 * self.mlp_ratio).round();
        let encoder = 2.0 * t * 3.0 * d * h;
        let ctx = t.min(self.context_frames as f64);
        let block = 2.0 * t * h * (6.0 * h + 3.0 * h + h + 2.0 * mlp) + 4.0 * t * ctx * h;
        let last = 2.0 * t * h * (2.0 * h + d);
        let step = 2.0 * (self.step_embed_dim as f64 * h + h * h);
        encoder + self.blocks as f64 * block + last + step
    }

    /// FLOPs of the audio condition for `frames` frames (style extractor and downsampler,
    /// excluding the local extractor).
    pub fn flops_condition(&self, frames: usize, tokens: usize) -> f64 {
        let (a, h) = (self.audio_dim as f64, self.hidden as f64);
        let proj = 2.0 * tokens as f64 * self.local.token_dim() as f64 * a;
        let style = 2.0 * tokens as f64 * a * (2.0 * a + self.style_kernel as f64 + a);
        let down = 2.0 * frames as f64 * self.downsample_kernel as f64 * a * h;
        proj + style + down
    }

    /// Shortest audio the network takes: one token window and at least one frame.
    pub fn min_seconds(&self) -> f64 {
        (crate::mel::WINDOW as f64 / f64::from(crate::audio::MODEL_SAMPLE_RATE)).max(0.5 / self.fps + 1e-6)
    }
}
