//! The authors' inference path end to end (spec §c.1, §c.13–c.14, §e.3): 16 kHz audio → 20 s
//! windows → per-position audio scaler → whole-batch normalisation (WavLM-Large) → WavLM hidden
//! state 12 → released ε-network → DDPM-1000 or strided DDIM → windows concatenated and cut to
//! the audio's length. The output is in the motion scaler's units, like our own model's.

use std::ops::ControlFlow;
use std::path::{Path, PathBuf};

use burn::tensor::{Device, Tensor, TensorData};

use super::{ReleasedCheckpoint, ReleasedCondition, ReleasedNet, WINDOW_FRAMES, WINDOW_SAMPLES};
use crate::audio::Waveform;
use crate::error::{ModelError, Result};
use crate::gesture_generator::GestureGenerator;
use crate::output::GestureFeatures;
use crate::sampler::{Denoiser, Prediction, SamplerOptions, StepEvent, WholeSequence, seeded_staircase};
use crate::schedule::NoiseSchedule;
use crate::steering::Steer;
use crate::stream::FeatureStream;
use crate::wavlm::{FeatExtractNorm, WavLm};
use crate::weights::read_safetensors;

/// The WavLM hidden state the released configs condition on (`wavlm_layer: 12`).
pub const WAVLM_LAYER: usize = 12;

/// Gesture frame rate of the released models.
const FPS: f64 = 20.0;

/// Samples per gesture frame (16 kHz / 20 fps).
const SAMPLES_PER_FRAME: usize = WINDOW_SAMPLES / WINDOW_FRAMES;

/// The per-sample-position StandardScaler of `input_scaler.sav` (one mean and scale for each
/// of the 320 000 positions of a window).
#[derive(Debug, Clone, PartialEq)]
pub struct AudioScaler {
    /// μ_p.
    pub mean: Vec<f32>,
    /// σ_p.
    pub scale: Vec<f32>,
}

impl AudioScaler {
    /// Reads the export script's `<checkpoint>.input_scaler.safetensors` (`mean`, `scale`).
    pub fn load(path: &Path) -> Result<Self> {
        let (mut t, _) = read_safetensors(path)?;
        let mut take = |k: &str| t.remove(k).map(|v| v.data).filter(|v| v.len() == WINDOW_SAMPLES);
        match (take("mean"), take("scale")) {
            (Some(mean), Some(scale)) if scale.iter().all(|s| s.is_finite() && *s > 0.0) => Ok(Self { mean, scale }),
            _ => Err(ModelError::BadFile {
                path: path.to_owned(),
                reason: format!("needs `mean` and positive `scale`, {WINDOW_SAMPLES} values each"),
            }),
        }
    }

    fn apply(&self, window: &mut [f32]) {
        for ((a, m), s) in window.iter_mut().zip(&self.mean).zip(&self.scale) {
            *a = (*a - m) / s;
        }
    }
}

/// The authors' model, ready to generate.
#[derive(Debug)]
pub struct ReleasedModel {
    net: ReleasedNet,
    schedule: NoiseSchedule,
    wavlm: WavLm,
    input_scaler: Option<AudioScaler>,
    /// WavLM-Large's `cfg.normalize`: layer norm over the whole batch tensor of waveforms.
    normalize: bool,
    device: Device,
}

struct Conditioned<'a> {
    net: &'a ReleasedNet,
    cond: &'a ReleasedCondition,
    windows: usize,
}

impl Denoiser for Conditioned<'_> {
    fn predict(&self, x: Tensor<3>, t: usize) -> Result<Tensor<3>> {
        self.net.predict_eps(x, self.cond, &vec![t; self.windows])
    }
}

/// `<checkpoint>.input_scaler.safetensors`, where the export script writes the audio scaler.
pub fn input_scaler_path(checkpoint: &Path) -> PathBuf {
    checkpoint.with_extension("input_scaler.safetensors")
}

impl ReleasedModel {
    /// Pairs a checkpoint with a WavLM. `normalize` follows the WavLM: Large normalises the
    /// waveform batch, Base+ does not (spec §c.1 step 4).
    pub fn new(
        checkpoint: ReleasedCheckpoint,
        wavlm: WavLm,
        input_scaler: Option<AudioScaler>,
        device: Device,
    ) -> Result<Self> {
        let ReleasedCheckpoint { net, schedule, .. } = checkpoint;
        if wavlm.hidden_size() != net.dims().audio {
            return Err(ModelError::InvalidConfig(format!(
                "WavLM width {} does not match the network's {}",
                wavlm.hidden_size(),
                net.dims().audio
            )));
        }
        if wavlm.config().num_hidden_layers < WAVLM_LAYER {
            return Err(ModelError::InvalidConfig(format!(
                "WavLM has {} layers; the released model reads hidden state {WAVLM_LAYER}",
                wavlm.config().num_hidden_layers
            )));
        }
        if input_scaler.is_none() {
            log::warn!(
                "no audio input scaler: using raw waveforms (harmless for WavLM-Large, whose normalisation cancels it; Base+ models need it)"
            );
        }
        let normalize = wavlm.config().feat_extract_norm == FeatExtractNorm::Layer;
        Ok(Self { net, schedule, wavlm, input_scaler, normalize, device })
    }

    /// Opens a checkpoint (`.ckpt` or exported safetensors), its WavLM (inside the checkpoint,
    /// else the HF folder `wavlm_dir`) and, when present, the exported input scaler beside it.
    pub fn open(checkpoint: &Path, wavlm_dir: Option<&Path>, device: Device) -> Result<Self> {
        let mut ckpt = ReleasedCheckpoint::open(checkpoint, &device)?;
        let wavlm = match (ckpt.wavlm.take(), wavlm_dir) {
            (_, Some(dir)) => WavLm::from_hf_dir(dir, &device)?,
            (Some(w), None) => w,
            (None, None) => {
                return Err(ModelError::InvalidConfig(format!(
                    "{} holds no WavLM: pass the HF WavLM-Large folder",
                    checkpoint.display()
                )));
            }
        };
        let scaler_path = input_scaler_path(checkpoint);
        let scaler = scaler_path.exists().then(|| AudioScaler::load(&scaler_path)).transpose()?;
        Self::new(ckpt, wavlm, scaler, device)
    }

    /// The ε-network.
    pub fn net(&self) -> &ReleasedNet {
        &self.net
    }

    /// The 20 s windows of a waveform as a [W, 320 000] batch: zero-padded at the end, scaled
    /// per position, then normalised over the whole batch when the WavLM asks for it.
    fn windows(&self, wave: &Waveform) -> (usize, Tensor<2>) {
        let samples = wave.samples();
        let n = samples.len().div_ceil(WINDOW_SAMPLES).max(1);
        let mut data = vec![0.0f32; n * WINDOW_SAMPLES];
        data[..samples.len()].copy_from_slice(samples);
        if let Some(s) = &self.input_scaler {
            data.chunks_mut(WINDOW_SAMPLES).for_each(|w| s.apply(w));
        }
        if self.normalize {
            let len = data.len() as f64;
            let mean = data.iter().map(|&v| f64::from(v)).sum::<f64>() / len;
            let var = data.iter().map(|&v| (f64::from(v) - mean).powi(2)).sum::<f64>() / len;
            let inv = 1.0 / (var + 1e-5).sqrt();
            data.iter_mut().for_each(|v| *v = ((f64::from(*v) - mean) * inv) as f32);
        }
        (n, Tensor::from_data(TensorData::new(data, [n, WINDOW_SAMPLES]), &self.device))
    }
}

impl GestureGenerator for ReleasedModel {
    fn motion_channels(&self) -> usize {
        self.net.dims().motion
    }

    /// bf16 step weights apply to the CPU kernels; off the CPU device (burn's operations)
    /// the network stays f32, and asking for bf16 there says so (once).
    fn set_weights(&mut self, precision: crate::gemm::WeightPrecision) {
        if self.net.has_cpu_kernels() {
            self.net.set_precision(precision);
        } else if precision != crate::gemm::WeightPrecision::F32 {
            static SAID: std::sync::Once = std::sync::Once::new();
            SAID.call_once(|| {
                log::warn!("the released network is not on the CPU device: its weights stay f32 ({precision:?} asked)")
            });
        }
    }

    fn set_options(&mut self, options: &crate::options::ModelOptions) {
        self.set_weights(options.weights);
    }

    fn fps(&self) -> f64 {
        FPS
    }

    fn frames_for_wave(&self, wave: &Waveform) -> usize {
        wave.samples().len().div_ceil(SAMPLES_PER_FRAME).max(1)
    }

    fn min_seconds(&self) -> f64 {
        // WavLM's receptive field; shorter lines are padded to a full window anyway.
        0.025
    }

    fn stream_steered<'a>(
        &'a self,
        wave: &Waveform,
        options: SamplerOptions,
        seed: u64,
        steer: &Steer,
    ) -> Result<Box<dyn FeatureStream + 'a>> {
        wave.require_at_least(self.min_seconds())?;
        if options.guidance.is_some_and(|g| g.is_active()) {
            return Err(ModelError::InvalidInput("the released networks were trained with their audio always present: they have no unconditional output to guide against".into()));
        }
        let frames = wave.samples().len().div_ceil(SAMPLES_PER_FRAME).max(1);
        steer.check(frames, self.net.dims().motion)?;
        Ok(Box::new(ReleasedStream {
            model: self,
            wave: wave.clone(),
            options,
            seed,
            steer: steer.clone(),
            frames,
            whole: None,
            emitted: 0,
        }))
    }
}

impl ReleasedModel {
    /// All windows of the line form one batch, as in the authors' script; window w draws its
    /// noise from the seed's stream w. The Conformer convolution in every block gives each
    /// step a look-ahead of one frame per block, and the windows are independent, so the
    /// line is sampled whole (the shared core with one chunk per window batch).
    fn generate_whole(
        &self,
        wave: &Waveform,
        options: SamplerOptions,
        seed: u64,
        steer: &Steer,
        on_step: &mut dyn FnMut(&StepEvent<'_>) -> ControlFlow<()>,
    ) -> Result<GestureFeatures> {
        let (n, batch) = self.windows(wave);
        let tokens = self.wavlm.hidden_state(batch, WAVLM_LAYER)?;
        let cond = self.net.condition(tokens)?;
        let d = self.net.dims().motion;
        let seeds: Vec<u64> = (0..n as u64).map(|w| seed.wrapping_add(w.wrapping_mul(0x9E37_79B9_7F4A_7C15))).collect();
        let lengths = vec![WINDOW_FRAMES; n];
        let denoiser = WholeSequence::new(Conditioned { net: &self.net, cond: &cond, windows: n }, WINDOW_FRAMES);
        let mut stairs =
            seeded_staircase(denoiser, &self.schedule, Prediction::Eps, options, &seeds, &lengths, d, &self.device)?
                .steered(steer.split_windows(WINDOW_FRAMES, n), &lengths)?;
        let x0 = stairs.advance(WINDOW_FRAMES, on_step)?;
        let mut data = x0
            .into_data()
            .convert::<f32>()
            .try_into_vec::<f32>()
            .map_err(|e| ModelError::InvalidInput(format!("reading the result: {e:?}")))?;
        let frames = wave.samples().len().div_ceil(SAMPLES_PER_FRAME).clamp(1, n * WINDOW_FRAMES);
        data.truncate(frames * d);
        Ok(GestureFeatures { frames, channels: d, fps: FPS, data })
    }
}

/// A released-model line: generated whole on the first chunk, then handed out in pieces.
struct ReleasedStream<'a> {
    model: &'a ReleasedModel,
    wave: Waveform,
    options: SamplerOptions,
    seed: u64,
    steer: Steer,
    frames: usize,
    whole: Option<GestureFeatures>,
    emitted: usize,
}

impl FeatureStream for ReleasedStream<'_> {
    fn total_frames(&self) -> usize {
        self.frames
    }

    fn emitted(&self) -> usize {
        self.emitted
    }

    fn next_chunk(
        &mut self,
        frames: usize,
        on_step: &mut dyn FnMut(&StepEvent<'_>) -> ControlFlow<()>,
    ) -> Result<GestureFeatures> {
        if self.emitted >= self.frames {
            return Err(ModelError::InvalidInput("the line is complete".into()));
        }
        if self.whole.is_none() {
            self.whole = Some(self.model.generate_whole(&self.wave, self.options, self.seed, &self.steer, on_step)?);
        }
        let whole = self.whole.as_ref().ok_or_else(|| ModelError::InvalidInput("no result".into()))?;
        let (a, b) = (self.emitted, (self.emitted + frames.max(1)).min(whole.frames));
        self.emitted = b;
        Ok(GestureFeatures {
            frames: b - a,
            channels: whole.channels,
            fps: whole.fps,
            data: whole.data[a * whole.channels..b * whole.channels].to_vec(),
        })
    }
}
