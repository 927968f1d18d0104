//! The paper variant of the Persona-Gestor ε-network.
//!
//! Data flow (shapes for one clip of T gesture frames):
//! tokens [B, T', D_tok] → (Linear to D') → z_a; z_s = GE(z_a) [B, 1, D'];
//! z_l = DS(z_a + z_s) [B, T, H]; c = z_l + n′(t); x_t [B, T, D] → encoder Conv1d(k=3) →
//! M AdaLN blocks (c per token) → final AdaLN layer → decoder → ε̂ [B, T, D].

mod block;
mod config;
mod cpu;
mod cpu_downsample;
mod downsample;
mod step;
mod stream;
mod style;
mod tisa;

pub use block::{ATTENTION_TILE, AdaLnBlock, FinalLayer, KvCache, modulate};
pub use config::{DEFAULT_CONTEXT_FRAMES, DEFAULT_SMOOTHING, LocalExtractorConfig, PersonaGestorConfig};
pub use cpu::CpuNet;
pub use downsample::{Downsampler, TOKEN_CENTRE_OFFSET, TOKEN_HOP, resample_tokens, resample_tokens_at};
pub use step::StepEmbedding;
pub use stream::{AudioCondition, NetStream};
pub use style::GlobalStyleExtractor;
pub use tisa::{MASKED, Tisa};

use std::ops::Range;
use std::path::Path;

use burn::module::Module;
use burn::nn::conv::{Conv1d, Conv1dConfig};
use burn::nn::{Linear, LinearConfig};
use burn::store::{ModuleSnapshot, SafetensorsStore};
use burn::tensor::{Device, Int, Tensor, TensorData};

use crate::error::{ModelError, Result};
use crate::sampler::Prediction;
use crate::schedule::NoiseSchedule;

/// The audio condition of a whole batch (training and whole-sequence evaluation), computed
/// once per clip and reused at every step.
#[derive(Debug, Clone)]
pub struct Condition {
    /// z_l padded with zeros past each item's length: [B, T_max, H].
    pub features: Tensor<3>,
    /// Valid frames per item.
    pub lengths: Vec<usize>,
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
    /// A network initialised from `seed`: the same weights on every run of every build, whatever
    /// runs beside it ([`seeded`](crate::backend::seeded)).
    pub fn new_seeded(config: PersonaGestorConfig, device: &Device, seed: u64) -> Result<Self> {
        crate::backend::seeded(device, seed, || Self::init(config, device))
    }

    /// A freshly initialised network (from burn's generator as it stands: see
    /// [`new_seeded`](Self::new_seeded)).
    pub fn new(config: PersonaGestorConfig, device: &Device) -> Result<Self> {
        crate::backend::unseeded(|| Self::init(config, device))
    }

    fn init(config: PersonaGestorConfig, device: &Device) -> Result<Self> {
        config.validate()?;
        let c = &config;
        let token_dim = c.local.token_dim();
        Ok(Self {
            token_proj: (token_dim != c.audio_dim).then(|| LinearConfig::new(token_dim, c.audio_dim).init(device)),
            style: GlobalStyleExtractor::new(c.audio_dim, c.style_kernel, device),
            downsampler: Downsampler::new(c.audio_dim, c.hidden, c.downsample_kernel, c.cond_dropout, device),
            step: StepEmbedding::new(c.step_embed_dim, c.hidden, device),
            encoder: Conv1dConfig::new(c.motion_channels, c.hidden, 3).init(device),
            blocks: (0..c.blocks)
                .map(|_| AdaLnBlock::new(c.hidden, c.heads, c.mlp_ratio, c.tisa_kernels, c.zero_init, device))
                .collect(),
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
        self.downsampler.forward(self.fused_tokens(tokens), frames, self.config.fps)
    }

    /// z_a + z_s: the projected tokens with the clip's style token added, [1, T', D'].
    /// The style token pools the whole clip; everything after it is local in time.
    pub(crate) fn fused_tokens(&self, tokens: Tensor<3>) -> Tensor<3> {
        self.fused_and_style(tokens).0
    }

    /// z_a + z_s, and z_s alone in the same shape (the tokens without their audio), both
    /// [1, T', D'].
    pub(crate) fn fused_and_style(&self, tokens: Tensor<3>) -> (Tensor<3>, Tensor<3>) {
        let z_a = match &self.token_proj {
            Some(p) => p.forward(tokens),
            None => tokens,
        };
        let z_s = self.style.forward(z_a.clone());
        (z_a.clone() + z_s.clone(), z_a.zeros_like() + z_s)
    }

    /// Frames `range` of z_l from fused tokens (see [`Downsampler::forward_unfolded`]).
    pub(crate) fn fuzzy_frames(
        &self,
        fused: Tensor<3>,
        frames: usize,
        range: Range<usize>,
        weight: &Tensor<2>,
    ) -> Tensor<3> {
        self.downsampler.forward_unfolded(fused, frames, self.config.fps, range, weight)
    }

    /// The down-sampler's weight in the layout streamed conditions use (8 MB for the paper's
    /// sizes: make it once per model, not per line).
    pub fn downsample_weight(&self) -> Tensor<2> {
        self.downsampler.unfolded_weight()
    }

    /// The per-step embedding n′(t) of each item: [B, H].
    pub(crate) fn step_embedding(&self, t: &[usize], device: &Device) -> Tensor<2> {
        self.step.forward(t, device)
    }

    /// The condition of a batch: each item's tokens [1, T'_b, D_tok] with its frame count.
    /// Items are processed one by one (so padding never leaks into the audio branch) and then
    /// zero-padded to the longest.
    pub fn condition(&self, items: Vec<(Tensor<3>, usize)>) -> Result<Condition> {
        let keep = vec![true; items.len()];
        self.condition_keeping_audio(items, &keep)
    }

    /// [`condition`](Self::condition) with the audio taken out of the items whose `keep_audio`
    /// is false: their z_l is DS(z_s), the down-sampled style token alone, so they keep the
    /// persona the whole clip gives (what `train --drop-audio` trains on, and the
    /// unconditional pass of guidance that keeps the style).
    pub fn condition_keeping_audio(&self, items: Vec<(Tensor<3>, usize)>, keep_audio: &[bool]) -> Result<Condition> {
        let Some(max) = items.iter().map(|(_, f)| *f).max() else {
            return Err(ModelError::InvalidInput("empty batch".into()));
        };
        if items.iter().any(|(tok, f)| *f == 0 || tok.dims()[1] == 0 || tok.dims()[0] != 1) {
            return Err(ModelError::InvalidInput("every item needs one row of tokens and at least one frame".into()));
        }
        if keep_audio.len() != items.len() {
            return Err(ModelError::InvalidInput(format!(
                "{} audio flags for {} items",
                keep_audio.len(),
                items.len()
            )));
        }
        let lengths: Vec<usize> = items.iter().map(|(_, f)| *f).collect();
        let feats = items
            .into_iter()
            .zip(keep_audio)
            .map(|((tok, frames), &keep)| {
                let (fused, style) = self.fused_and_style(tok);
                let z = self.downsampler.forward(if keep { fused } else { style }, frames, self.config.fps);
                if frames < max { z.pad((0, 0, 0, max - frames), 0.0) } else { z }
            })
            .collect();
        let features = Tensor::cat(feats, 0);
        Ok(Condition { features, lengths })
    }

    /// The network's output at (x_t, condition, t), ε̂ or v̂ as its config's
    /// [`prediction`](PersonaGestorConfig::prediction) says: `x` [B, T, D] with per-item steps
    /// `t` → [B, T, D].
    pub fn predict(&self, x: Tensor<3>, cond: &Condition, t: &[usize]) -> Result<Tensor<3>> {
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
        let h = self.encode(x, &cond.lengths, 0..frames, 0..frames, frames);
        let ctx = self.config.context_frames;
        let h = self.blocks.iter().fold(h, |h, blk| {
            blk.forward(h, c.clone(), 0..frames, ctx, &mut KvCache::default(), &mut |nq, nk, off| {
                blk.tisa().band_bias(nq, nk, off, ctx)
            })
        });
        Ok(self.final_layer.forward(h, c))
    }

    /// The network's x̂₀ at per-item steps `t`, unclamped: (x − √(1−ᾱ)·ε̂) / √ᾱ for an
    /// ε-network, √ᾱ·x − √(1−ᾱ)·v̂ for a v-network. `x` [B, T, D] → [B, T, D].
    pub fn predict_x0(&self, x: Tensor<3>, cond: &Condition, t: &[usize]) -> Result<Tensor<3>> {
        let out = self.predict(x.clone(), cond, t)?;
        let schedule = self.schedule();
        let device = x.device();
        let col = |f: &dyn Fn(f64, f64) -> f64| {
            let v: Vec<f32> = t
                .iter()
                .map(|&s| {
                    let (a, b) = schedule.q_sample_coefs(s);
                    f(a, b) as f32
                })
                .collect();
            Tensor::<1>::from_data(TensorData::new(v, [t.len()]), &device).reshape([t.len(), 1, 1])
        };
        Ok(match self.config.prediction {
            Prediction::Eps => (x - out * col(&|_, b| b)) * col(&|a, _| 1.0 / a),
            Prediction::V => x * col(&|a, _| a) - out * col(&|_, b| b),
        })
    }

    /// Per-step look-ahead of ε̂ in frames: the gesture encoder's half kernel (attention is
    /// causal and everything else acts per frame).
    pub fn lookahead(&self) -> usize {
        self.encoder.kernel_size / 2
    }

    /// Gesture encoder Conv1d(k=3) for `frames`, reading x's frames `window` ([B, window
    /// length, D]), with replicate padding at each item's own ends, so a padded batch gives
    /// every item exactly what it would get alone: [B, rows, H], where rows past the range
    /// (`rows` ≥ `frames.len()`) are padding.
    pub(crate) fn encode(
        &self,
        x: Tensor<3>,
        lengths: &[usize],
        window: Range<usize>,
        frames: Range<usize>,
        rows: usize,
    ) -> Tensor<3> {
        let [b, w, d] = x.dims();
        let device = x.device();
        let k = self.encoder.kernel_size;
        let reach = self.lookahead() as i64;
        let n = rows.max(frames.len());
        // For output row r and tap j: frame start + r + j − reach, clamped to the item's
        // [0, len − 1], then located in the window.
        let idx: Vec<i64> = lengths
            .iter()
            .flat_map(|&len| {
                let (w0, last, a) = (window.start as i64, w as i64 - 1, frames.start as i64);
                (0..n as i64).flat_map(move |r| {
                    (0..k as i64)
                        .map(move |j| ((a + r + j - reach).clamp(0, len.max(1) as i64 - 1) - w0).clamp(0, last))
                })
            })
            .collect();
        let idx = Tensor::<2, Int>::from_data(TensorData::new(idx, [b, n * k]), &device);
        // The conv as one product over the unfolded taps: every row gets the same rounding
        // whatever the number of rows (a direct conv rounds its tail positions differently).
        let taps = x.gather(1, idx.unsqueeze_dim::<3>(2).expand([b, n * k, d])).reshape([b, n, k * d]);
        let weight = self.encoder.weight.val().permute([2, 1, 0]).reshape([k * d, self.config.hidden]); // [k·D, H]
        let y = taps.matmul(weight.unsqueeze_dim::<3>(0));
        match &self.encoder.bias {
            Some(bias) => y + bias.val().reshape([1, 1, self.config.hidden]),
            None => y,
        }
    }

    /// The blocks and the final layer, for the streaming denoiser.
    pub(crate) fn layers(&self) -> (&[AdaLnBlock], &FinalLayer) {
        (&self.blocks, &self.final_layer)
    }

    /// MSE of the network's output against its target over the valid frames, with x_t = √ᾱ x₀ +
    /// √(1−ᾱ) ε: the noise ε for an ε-network (paper Algorithm 1), v = √ᾱ ε − √(1−ᾱ) x₀ for a
    /// v-network (the config's `prediction` says which). `x0`, `noise`: [B, T, D]; `t`: one
    /// step per item.
    pub fn loss(
        &self,
        x0: Tensor<3>,
        cond: &Condition,
        t: &[usize],
        noise: Tensor<3>,
        schedule: &NoiseSchedule,
    ) -> Result<Tensor<1>> {
        self.loss_weighted(x0, cond, t, noise, schedule, &vec![1.0; t.len()])
    }

    /// [`loss`](Self::loss) with one weight per item (e.g. [`NoiseSchedule::min_snr_weight`]).
    pub fn loss_weighted(
        &self,
        x0: Tensor<3>,
        cond: &Condition,
        t: &[usize],
        noise: Tensor<3>,
        schedule: &NoiseSchedule,
        weights: &[f32],
    ) -> Result<Tensor<1>> {
        self.loss_with_velocity(x0, cond, t, noise, schedule, weights, 0.0)
    }

    /// [`loss_weighted`](Self::loss_weighted) plus `velocity` × the same weighted MSE of the
    /// residual's frame-to-frame differences, `r[i+1] − r[i]` with r = ε̂ − ε (or v̂ − v), over pairs of valid
    /// frames. An error that flips sign every frame costs 1 + 4·`velocity` times its plain MSE, a
    /// constant one 1×: the sample's last DDIM jump turns frame-to-frame error into jitter,
    /// which a post-filter can only remove along with real motion.
    #[allow(clippy::too_many_arguments)]
    pub fn loss_with_velocity(
        &self,
        x0: Tensor<3>,
        cond: &Condition,
        t: &[usize],
        noise: Tensor<3>,
        schedule: &NoiseSchedule,
        weights: &[f32],
        velocity: f32,
    ) -> Result<Tensor<1>> {
        let [b, frames, d] = x0.dims();
        if !velocity.is_finite() || velocity < 0.0 {
            return Err(ModelError::InvalidInput(format!(
                "velocity weight must be finite and non-negative, got {velocity}"
            )));
        }
        let device = x0.device();
        if t.iter().any(|&s| s >= schedule.len()) {
            return Err(ModelError::InvalidInput("training step outside the schedule".into()));
        }
        if weights.len() != b || weights.iter().any(|w| !w.is_finite() || *w < 0.0) {
            return Err(ModelError::InvalidInput(format!(
                "need {b} finite, non-negative item weights, got {weights:?}"
            )));
        }
        let (sa, sb): (Vec<f32>, Vec<f32>) = t
            .iter()
            .map(|&s| {
                let (a, b) = schedule.q_sample_coefs(s);
                (a as f32, b as f32)
            })
            .unzip();
        let col = |v: Vec<f32>| Tensor::<1>::from_data(TensorData::new(v, [b]), &device).reshape([b, 1, 1]);
        let x_t = x0.clone() * col(sa.clone()) + noise.clone() * col(sb.clone());
        let out = self.predict(x_t, cond, t)?;
        let target = match self.config.prediction {
            Prediction::Eps => noise,
            Prediction::V => noise * col(sa) - x0 * col(sb),
        };
        let mask: Vec<f32> = cond
            .lengths
            .iter()
            .zip(weights)
            .flat_map(|(&len, &w)| (0..frames).map(move |i| if i < len { w } else { 0.0 }))
            .collect();
        let mask = Tensor::<1>::from_data(TensorData::new(mask, [b * frames]), &device).reshape([b, frames, 1]);
        let valid = (cond.lengths.iter().sum::<usize>() * d).max(1) as f64;
        let residual = out - target;
        let plain = (residual.clone().powi_scalar(2) * mask).sum() / valid;
        if velocity == 0.0 || frames < 2 {
            return Ok(plain);
        }
        // Pair (i, i + 1) counts when both frames are valid.
        let pairs: Vec<f32> = cond
            .lengths
            .iter()
            .zip(weights)
            .flat_map(|(&len, &w)| (0..frames - 1).map(move |i| if i + 1 < len { w } else { 0.0 }))
            .collect();
        let valid_pairs = (cond.lengths.iter().map(|&l| l.saturating_sub(1)).sum::<usize>() * d).max(1) as f64;
        let pairs =
            Tensor::<1>::from_data(TensorData::new(pairs, [b * (frames - 1)]), &device).reshape([b, frames - 1, 1]);
        let diff = residual.clone().narrow(1, 1, frames - 1) - residual.narrow(1, 0, frames - 1);
        Ok(plain + (diff.powi_scalar(2) * pairs).sum() * (f64::from(velocity) / valid_pairs))
    }

    /// The same network reading the tokens of another local extractor whose first channels are
    /// this one's (e.g. the log-mel bands with prosody channels after them): the token
    /// projection gains zero input rows for the new channels, so the widened network computes
    /// what this one did until training teaches it the rest. Refused when the network has no
    /// projection (token width = audio width), or the new tokens are narrower.
    pub fn widen_tokens(mut self, local: LocalExtractorConfig) -> Result<Self> {
        let (old, new) = (self.config.local.token_dim(), local.token_dim());
        let Some(proj) = self.token_proj.take() else {
            return Err(ModelError::InvalidConfig(
                "this network has no token projection (its tokens are its audio width): it cannot widen them".into(),
            ));
        };
        if new < old {
            return Err(ModelError::InvalidConfig(format!(
                "tokens of width {new} cannot replace this network's {old}: they must start with them"
            )));
        }
        let weight = proj.weight.val();
        let [_, out] = weight.dims();
        let rows = Tensor::<2>::zeros([new - old, out], &weight.device());
        self.token_proj = Some(Linear {
            // Detached: on an autodiff device the joined tensor is a result, not a parameter.
            weight: burn::module::Param::from_tensor(Tensor::cat(vec![weight, rows], 0).detach()),
            bias: proj.bias,
        });
        self.config.local = local;
        self.config.validate()?;
        Ok(self)
    }

    /// Saves the weights as safetensors and the config as JSON beside them (`<stem>.json`).
    pub fn save(&self, weights: &Path) -> Result<()> {
        let mut store = SafetensorsStore::from_file(weights).overwrite(true);
        self.save_into(&mut store)
            .map_err(|e| ModelError::BadFile { path: weights.to_owned(), reason: e.to_string() })?;
        let json = serde_json::to_string_pretty(&self.config).map_err(|e| ModelError::InvalidConfig(e.to_string()))?;
        let cfg_path = weights.with_extension("json");
        std::fs::write(&cfg_path, json).map_err(|source| ModelError::Io { path: cfg_path, source })
    }

    /// Loads what [`save`](Self::save) wrote; any missing, unexpected or mis-shaped tensor is
    /// named in the error.
    pub fn load(weights: &Path, device: &Device) -> Result<Self> {
        let cfg_path = weights.with_extension("json");
        let text =
            std::fs::read_to_string(&cfg_path).map_err(|source| ModelError::Io { path: cfg_path.clone(), source })?;
        let bytes = std::fs::read(weights).map_err(|source| ModelError::Io { path: weights.to_owned(), source })?;
        Self::from_bytes(bytes, &text, &weights.display().to_string(), device)
    }

    /// [`load`](Self::load) from the two files' contents (e.g. embedded in a binary).
    /// `name` labels errors.
    pub fn from_bytes(weights: Vec<u8>, config_json: &str, name: &str, device: &Device) -> Result<Self> {
        let bad_config = |reason: String| ModelError::BadFile { path: format!("{name} (config)").into(), reason };
        persona_gestor_motion::error::check_json_size("network config", config_json)
            .map_err(|e| bad_config(e.to_string()))?;
        let config: PersonaGestorConfig = serde_json::from_str(config_json).map_err(|e| bad_config(e.to_string()))?;
        config.validate()?;
        // Before the network is allocated: a config that describes more parameters than the
        // file could hold (2 bytes each, in half precision) is not this file's. The per-frame
        // weights alone are a lower bound on the parameter count.
        let at_least = config.flops_per_step(1) / 2.0;
        if at_least * 2.0 > weights.len() as f64 {
            return Err(ModelError::WeightMismatch {
                source_name: name.to_owned(),
                problems: vec![format!(
                    "the config describes at least {at_least:.0} parameters; the file holds {} bytes",
                    weights.len()
                )],
            });
        }
        // NaN or inf in a weight would make every frame non-finite: refuse it here, by name.
        let (tensors, _) = crate::weights::parse_safetensors(&weights)
            .map_err(|reason| ModelError::BadFile { path: name.into(), reason })?;
        let problems: Vec<String> = tensors
            .iter()
            .filter_map(|(k, t)| {
                t.data
                    .iter()
                    .position(|v| !v.is_finite())
                    .map(|i| format!("tensor `{k}` holds a non-finite value ({} at flat index {i})", t.data[i]))
            })
            .collect();
        if !problems.is_empty() {
            return Err(ModelError::WeightMismatch { source_name: name.to_owned(), problems });
        }
        drop(tensors);
        let weights = crate::weights::widen_to_f32(weights)
            .map_err(|reason| ModelError::BadFile { path: name.into(), reason })?;
        Self::load_store(config, SafetensorsStore::from_bytes(Some(weights)), name, device)
    }

    fn load_store(config: PersonaGestorConfig, store: SafetensorsStore, name: &str, device: &Device) -> Result<Self> {
        let mut net = Self::new(config, device)?;
        let mut store = store.allow_partial(true);
        let res =
            net.load_from(&mut store).map_err(|e| ModelError::BadFile { path: name.into(), reason: e.to_string() })?;
        let mut problems: Vec<String> = res.missing.iter().map(|(p, _)| format!("missing tensor `{p}`")).collect();
        problems.extend(res.unused.iter().map(|p| format!("unexpected tensor `{p}`")));
        problems.extend(res.errors.iter().map(|e| format!("{e:?}")));
        if problems.is_empty() {
            Ok(net)
        } else {
            Err(ModelError::WeightMismatch { source_name: name.to_owned(), problems })
        }
    }
}
