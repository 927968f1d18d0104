//! The paper variant of the Persona-Gestor ε-network.
//!
//! Data flow (shapes for one clip of T gesture frames):
//! tokens [B, T', D_tok] → (Linear to D') → z_a; z_s = GE(z_a) [B, 1, D'];
//! z_l = DS(z_a + z_s) [B, T, H]; c = z_l + n′(t); x_t [B, T, D] → encoder Conv1d(k=3) →
//! M AdaLN blocks (c per token) → final AdaLN layer → decoder → ε̂ [B, T, D].

mod block;
mod config;
mod downsample;
mod step;
mod style;
mod tisa;

pub use block::{AdaLnBlock, FinalLayer, causal_bias, modulate};
pub use config::{LocalExtractorConfig, PersonaGestorConfig};
pub use downsample::{Downsampler, TOKEN_CENTRE_OFFSET, TOKEN_HOP, resample_tokens};
pub use step::StepEmbedding;
pub use style::GlobalStyleExtractor;
pub use tisa::Tisa;

use std::path::Path;

use burn::module::Module;
use burn::nn::conv::{Conv1d, Conv1dConfig};
use burn::nn::{Linear, LinearConfig};
use burn::store::{ModuleSnapshot, SafetensorsStore};
use burn::tensor::{Device, Int, Tensor, TensorData};

use crate::error::{ModelError, Result};
use crate::schedule::NoiseSchedule;

/// The audio condition of a batch, computed once per clip and reused at every step.
#[derive(Debug, Clone)]
pub struct Condition {
    /// z_l padded with zeros past each item's length: [B, T_max, H].
    pub features: Tensor<3>,
    /// Valid frames per item.
    pub lengths: Vec<usize>,
    /// Per block: TISA scores plus the causal mask, [h, T_max, T_max].
    pub attention_bias: Vec<Tensor<3>>,
}

impl Condition {
    /// Longest item, in frames.
    pub fn frames(&self) -> usize {
        self.features.dims()[1]
    }
}

/// The ε-network.
#[derive(Module, Debug)]
pub struct PersonaGestorNet {
    token_proj: Option<Linear>,
    style: GlobalStyleExtractor,
    downsampler: Downsampler,
    step: StepEmbedding,
    encoder: Conv1d,
    blocks: Vec<AdaLnBlock>,
    final_layer: FinalLayer,
    #[module(skip)]
    config: PersonaGestorConfig,
}

impl PersonaGestorNet {
    /// A freshly initialised network.
    pub fn new(config: PersonaGestorConfig, device: &Device) -> Result<Self> {
        config.validate()?;
        let c = &config;
        let token_dim = c.local.token_dim();
        Ok(Self {
            token_proj: (token_dim != c.audio_dim).then(|| LinearConfig::new(token_dim, c.audio_dim).init(device)),
            style: GlobalStyleExtractor::new(c.audio_dim, c.style_kernel, device),
            downsampler: Downsampler::new(c.audio_dim, c.hidden, c.downsample_kernel, c.cond_dropout, device),
            step: StepEmbedding::new(c.step_embed_dim, c.hidden, device),
            encoder: Conv1dConfig::new(c.motion_channels, c.hidden, 3).init(device),
            blocks: (0..c.blocks).map(|_| AdaLnBlock::new(c.hidden, c.heads, c.mlp_ratio, c.tisa_kernels, c.zero_init, device)).collect(),
            final_layer: FinalLayer::new(c.hidden, c.motion_channels, c.zero_init, device),
            config,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &PersonaGestorConfig {
        &self.config
    }

    /// The blocks (for inspection in tests and tools).
    pub fn blocks(&self) -> &[AdaLnBlock] {
        &self.blocks
    }

    /// The diffusion schedule the network was trained for.
    pub fn schedule(&self) -> NoiseSchedule {
        NoiseSchedule::new(self.config.beta_schedule, self.config.diffusion_steps)
    }

    /// Number of scalar parameters.
    pub fn parameter_count(&self) -> usize {
        self.num_params()
    }

    /// Fuzzy features of one clip: `tokens` [1, T', D_tok] → z_l [1, frames, H].
    pub fn fuzzy_features(&self, tokens: Tensor<3>, frames: usize) -> Tensor<3> {
        let z_a = match &self.token_proj {
            Some(p) => p.forward(tokens),
            None => tokens,
        };
        let z_s = self.style.forward(z_a.clone());
        self.downsampler.forward(z_a + z_s, frames, self.config.fps)
    }

    /// The condition of a batch: each item's tokens [1, T'_b, D_tok] with its frame count.
    /// Items are processed one by one (so padding never leaks into the audio branch) and then
    /// zero-padded to the longest.
    pub fn condition(&self, items: Vec<(Tensor<3>, usize)>) -> Result<Condition> {
        let Some(max) = items.iter().map(|(_, f)| *f).max() else {
            return Err(ModelError::InvalidInput("empty batch".into()));
        };
        if items.iter().any(|(tok, f)| *f == 0 || tok.dims()[1] == 0 || tok.dims()[0] != 1) {
            return Err(ModelError::InvalidInput("every item needs one row of tokens and at least one frame".into()));
        }
        let lengths: Vec<usize> = items.iter().map(|(_, f)| *f).collect();
        let feats = items
            .into_iter()
            .map(|(tok, frames)| {
                let z = self.fuzzy_features(tok, frames);
                if frames < max { z.pad((0, 0, 0, max - frames), 0.0) } else { z }
            })
            .collect();
        let features = Tensor::cat(feats, 0);
        let causal = causal_bias(max, &features.device());
        let attention_bias = self.blocks.iter().map(|b| b.attention_bias(causal.clone())).collect();
        Ok(Condition { features, lengths, attention_bias })
    }

    /// ε̂(x_t, condition, t): `x` [B, T, D] with per-item steps `t` → [B, T, D].
    pub fn predict_eps(&self, x: Tensor<3>, cond: &Condition, t: &[usize]) -> Result<Tensor<3>> {
        let [b, frames, d] = x.dims();
        if d != self.config.motion_channels || b != cond.lengths.len() || frames != cond.frames() || t.len() != b {
            return Err(ModelError::InvalidInput(format!(
                "x {:?} does not fit a condition of {} items × {} frames with {} channels and {} steps",
                x.dims(),
                cond.lengths.len(),
                cond.frames(),
                self.config.motion_channels,
                t.len()
            )));
        }
        if let Some(&bad) = t.iter().find(|&&s| s >= self.config.diffusion_steps) {
            return Err(ModelError::InvalidInput(format!("step {bad} ≥ N = {}", self.config.diffusion_steps)));
        }
        let device = x.device();
        let c = cond.features.clone() + self.step.forward(t, &device).unsqueeze_dim::<3>(1);
        let h = self.encode(x, &cond.lengths);
        let h = self.blocks.iter().zip(&cond.attention_bias).fold(h, |h, (blk, bias)| blk.forward(h, c.clone(), bias.clone()));
        Ok(self.final_layer.forward(h, c))
    }

    /// Gesture encoder Conv1d(k=3) with replicate padding at each item's own ends, so a padded
    /// batch gives every item exactly what it would get alone.
    fn encode(&self, x: Tensor<3>, lengths: &[usize]) -> Tensor<3> {
        let [b, t, d] = x.dims();
        let device = x.device();
        // Index t' clamped to [0, len−1] on a grid extended by one frame on each side.
        let idx: Vec<i64> = lengths
            .iter()
            .flat_map(|&len| (0..t + 2).map(move |i| (i as i64 - 1).clamp(0, len.max(1) as i64 - 1)))
            .collect();
        let idx = Tensor::<2, Int>::from_data(TensorData::new(idx, [b, t + 2]), &device);
        let padded = x.gather(1, idx.unsqueeze_dim::<3>(2).expand([b, t + 2, d]));
        self.encoder.forward(padded.swap_dims(1, 2)).swap_dims(1, 2)
    }

    /// Epsilon-MSE of paper Algorithm 1 over the valid frames: x_t = √ᾱ x₀ + √(1−ᾱ) ε.
    /// `x0`, `noise`: [B, T, D]; `t`: one step per item.
    pub fn loss(&self, x0: Tensor<3>, cond: &Condition, t: &[usize], noise: Tensor<3>, schedule: &NoiseSchedule) -> Result<Tensor<1>> {
        self.loss_weighted(x0, cond, t, noise, schedule, &vec![1.0; t.len()])
    }

    /// [`loss`](Self::loss) with one weight per item (e.g. [`NoiseSchedule::min_snr_weight`]).
    pub fn loss_weighted(&self, x0: Tensor<3>, cond: &Condition, t: &[usize], noise: Tensor<3>, schedule: &NoiseSchedule, weights: &[f32]) -> Result<Tensor<1>> {
        let [b, frames, d] = x0.dims();
        let device = x0.device();
        if t.iter().any(|&s| s >= schedule.len()) {
            return Err(ModelError::InvalidInput("training step outside the schedule".into()));
        }
        if weights.len() != b || weights.iter().any(|w| !w.is_finite() || *w < 0.0) {
            return Err(ModelError::InvalidInput(format!("need {b} finite, non-negative item weights, got {weights:?}")));
        }
        let (sa, sb): (Vec<f32>, Vec<f32>) = t.iter().map(|&s| { let (a, b) = schedule.q_sample_coefs(s); (a as f32, b as f32) }).unzip();
        let col = |v: Vec<f32>| Tensor::<1>::from_data(TensorData::new(v, [b]), &device).reshape([b, 1, 1]);
        let x_t = x0 * col(sa) + noise.clone() * col(sb);
        let eps = self.predict_eps(x_t, cond, t)?;
        let mask: Vec<f32> = cond.lengths.iter().zip(weights).flat_map(|(&len, &w)| (0..frames).map(move |i| if i < len { w } else { 0.0 })).collect();
        let mask = Tensor::<1>::from_data(TensorData::new(mask, [b * frames]), &device).reshape([b, frames, 1]);
        let valid = (cond.lengths.iter().sum::<usize>() * d).max(1) as f64;
        Ok(((eps - noise).powi_scalar(2) * mask).sum() / valid)
    }

    /// Saves the weights as safetensors and the config as JSON beside them (`<stem>.json`).
    pub fn save(&self, weights: &Path) -> Result<()> {
        let mut store = SafetensorsStore::from_file(weights).overwrite(true);
        self.save_into(&mut store).map_err(|e| ModelError::BadFile { path: weights.to_owned(), reason: e.to_string() })?;
        let json = serde_json::to_string_pretty(&self.config).map_err(|e| ModelError::InvalidConfig(e.to_string()))?;
        let cfg_path = weights.with_extension("json");
        std::fs::write(&cfg_path, json).map_err(|source| ModelError::Io { path: cfg_path, source })
    }

    /// Loads what [`save`](Self::save) wrote; any missing, unexpected or mis-shaped tensor is
    /// named in the error.
    pub fn load(weights: &Path, device: &Device) -> Result<Self> {
        let cfg_path = weights.with_extension("json");
        let text = std::fs::read_to_string(&cfg_path).map_err(|source| ModelError::Io { path: cfg_path.clone(), source })?;
        let config: PersonaGestorConfig = serde_json::from_str(&text).map_err(|e| ModelError::BadFile { path: cfg_path, reason: e.to_string() })?;
        let mut net = Self::new(config, device)?;
        let mut store = SafetensorsStore::from_file(weights).allow_partial(true);
        let res = net.load_from(&mut store).map_err(|e| ModelError::BadFile { path: weights.to_owned(), reason: e.to_string() })?;
        let mut problems: Vec<String> = res.missing.iter().map(|(p, _)| format!("missing tensor `{p}`")).collect();
        problems.extend(res.unused.iter().map(|p| format!("unexpected tensor `{p}`")));
        problems.extend(res.errors.iter().map(|e| format!("{e:?}")));
        if problems.is_empty() {
            Ok(net)
        } else {
            Err(ModelError::WeightMismatch { source_name: weights.display().to_string(), problems })
        }
    }
}
