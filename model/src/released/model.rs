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
use crate::stream::{BatchStream, FeatureStream, SingleLine};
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

    /// The 20 s windows of a waveform, [W · 320 000] samples: zero-padded at the end, scaled
    /// per position, then normalised over all of them when the WavLM asks for it (the
    /// authors' statistics are over the whole batch of a line's windows, so a window's
    /// values depend on the line, not on when the window is generated).
    fn windows(&self, wave: &Waveform) -> (usize, Vec<f32>) {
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
        (n, data)
    }
}

impl GestureGenerator for ReleasedModel {
    fn motion_channels(&self) -> usize {
        self.net.dims().motion
    }

    /// bf16 step weights apply to the CPU kernels; without them (another device, or the
    /// kernels set off) the network stays f32, and asking for bf16 there says so (once).
    fn set_weights(&mut self, precision: crate::gemm::WeightPrecision) {
        if self.net.has_cpu_kernels() {
            self.net.set_precision(precision);
        } else if precision != crate::gemm::WeightPrecision::F32 {
            static SAID: std::sync::Once = std::sync::Once::new();
            SAID.call_once(|| {
                log::warn!("the released network is not on the CPU kernels: its weights stay f32 ({precision:?} asked)")
            });
        }
    }

    fn set_options(&mut self, options: &crate::options::ModelOptions) {
        self.net.set_cpu_kernels(options.cpu_kernels);
        self.wavlm.set_cpu_kernels(options.cpu_kernels);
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
        let steer = std::slice::from_ref(steer);
        self.check_batch(1, options, steer)?;
        Ok(Box::new(SingleLine(self.batch(&[(wave, seed)], options, steer)?)))
    }

    /// Lines started together step their windows as one batch: window w of every line that
    /// has one, together. Only on the CPU kernels, which give a window the same bits alone as
    /// in a batch; burn's products may round a batch differently, so there the lines go one
    /// by one (`None`).
    fn stream_batch_steered<'a>(
        &'a self,
        items: &[(&Waveform, u64)],
        options: SamplerOptions,
        steer: &[Steer],
    ) -> Option<Result<Box<dyn BatchStream + 'a>>> {
        if items.len() > 1 && !(self.net.has_cpu_kernels() && self.device == Device::flex()) {
            return None;
        }
        if let Err(e) = self.check_batch(items.len(), options, steer) {
            return Some(Err(e));
        }
        match self.batch(items, options, steer) {
            Ok(b) => Some(Ok(Box::new(b))),
            // A line that cannot start (too short, steering past its end) fails alone: the
            // lines then start one by one.
            Err(_) if items.len() > 1 => None,
            Err(e) => Some(Err(e)),
        }
    }
}

impl ReleasedModel {
    /// What is wrong with a batch as a whole, before its lines are looked at.
    fn check_batch(&self, lines: usize, options: SamplerOptions, steer: &[Steer]) -> Result<()> {
        if lines == 0 || steer.len() != lines {
            return Err(ModelError::InvalidInput(format!(
                "{lines} lines with {} steerings: needs one each, and at least one line",
                steer.len()
            )));
        }
        if options.guidance.is_some_and(|g| g.is_active()) {
            return Err(ModelError::InvalidInput("the released networks were trained with their audio always present: they have no unconditional output to guide against".into()));
        }
        Ok(())
    }

    /// The lines' windows prepared, nothing generated yet (the batch passed
    /// [`check_batch`](Self::check_batch)); a line that cannot start is an error.
    fn batch(&self, items: &[(&Waveform, u64)], options: SamplerOptions, steer: &[Steer]) -> Result<ReleasedBatch<'_>> {
        let (lines, lengths) = items
            .iter()
            .zip(steer)
            .map(|(&(wave, seed), steer)| {
                wave.require_at_least(self.min_seconds())?;
                let frames = self.frames_for_wave(wave);
                steer.check(frames, self.net.dims().motion)?;
                let (windows, samples) = self.windows(wave);
                let line = BatchLine {
                    seed,
                    samples,
                    steers: steer.split_windows(WINDOW_FRAMES, windows),
                    windows,
                    generated: Vec::with_capacity(windows * WINDOW_FRAMES * self.net.dims().motion),
                };
                Ok((line, frames))
            })
            .collect::<Result<Vec<_>>>()?
            .into_iter()
            .unzip();
        Ok(ReleasedBatch { model: self, options, lines, lengths, windows_done: 0, emitted: 0 })
    }

    /// Window w of several lines, sampled as one batch: each window's WavLM tokens and
    /// condition made alone, then every step of the sampler for all of them together (window
    /// w of a line draws its noise from the line's seed's stream w), → per window [400 · D]
    /// in the scaler's units. The windows are independent (the network sees one window; the
    /// normalisation statistics are the line's), so a line generated window by window
    /// computes what the authors' batch of all windows does (on the CPU kernels the
    /// ε-network's step and WavLM get the same bits alone as in a batch; the condition on
    /// burn's path may round differently). Within a window there is no earlier exact result:
    /// the masked first row of every block's attention averages all 400 frames, and every
    /// later frame attends to it.
    fn generate_windows(
        &self,
        windows: &[(&[f32], u64, Steer)],
        options: SamplerOptions,
        on_step: &mut dyn FnMut(&StepEvent<'_>) -> ControlFlow<()>,
    ) -> Result<Vec<Vec<f32>>> {
        let conditions = windows
            .iter()
            .map(|(samples, _, _)| {
                let batch = Tensor::from_data(TensorData::new(samples.to_vec(), [1, WINDOW_SAMPLES]), &self.device);
                self.net.condition(self.wavlm.hidden_state(batch, WAVLM_LAYER)?)
            })
            .collect::<Result<Vec<_>>>()?;
        let cond = ReleasedCondition::stack(&conditions)
            .ok_or_else(|| ModelError::InvalidInput("the windows' conditions do not stack".into()))?;
        let d = self.net.dims().motion;
        let lengths = vec![WINDOW_FRAMES; windows.len()];
        let seeds: Vec<u64> = windows.iter().map(|w| w.1).collect();
        let steers = windows.iter().map(|w| w.2.clone()).collect();
        let denoiser =
            WholeSequence::new(Conditioned { net: &self.net, cond: &cond, windows: windows.len() }, WINDOW_FRAMES);
        let mut stairs =
            seeded_staircase(denoiser, &self.schedule, Prediction::Eps, options, &seeds, &lengths, d, &self.device)?
                .steered(steers, &lengths)?;
        let x0 = stairs
            .advance(WINDOW_FRAMES, on_step)?
            .into_data()
            .convert::<f32>()
            .try_into_vec::<f32>()
            .map_err(|e| ModelError::InvalidInput(format!("reading the result: {e:?}")))?;
        if d == 0 || x0.len() != windows.len() * WINDOW_FRAMES * d {
            return Err(ModelError::InvalidInput(format!(
                "the sampler gave {} values for {} windows of {WINDOW_FRAMES} × {d}",
                x0.len(),
                windows.len()
            )));
        }
        Ok(x0.chunks_exact(WINDOW_FRAMES * d).map(<[f32]>::to_vec).collect())
    }
}

/// Window w's noise seed: the line's seed moved along its stream by w.
fn window_seed(seed: u64, w: usize) -> u64 {
    seed.wrapping_add((w as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15))
}

/// One line of a [`ReleasedBatch`].
struct BatchLine {
    seed: u64,
    /// The line's windows, prepared ([`ReleasedModel::windows`]), [windows · 320 000].
    samples: Vec<f32>,
    /// Each window's share of the steering.
    steers: Vec<Steer>,
    windows: usize,
    /// The generated windows' frames, [generated · 400 · D].
    generated: Vec<f32>,
}

/// Released-model lines, generated one 20 s window at a time as their chunks are asked for
/// (a line's first motion waits for its first window, not for all of them), window w of
/// every line in one batch.
struct ReleasedBatch<'a> {
    model: &'a ReleasedModel,
    options: SamplerOptions,
    lines: Vec<BatchLine>,
    lengths: Vec<usize>,
    windows_done: usize,
    emitted: usize,
}

impl BatchStream for ReleasedBatch<'_> {
    fn lengths(&self) -> &[usize] {
        &self.lengths
    }

    fn emitted(&self) -> usize {
        self.emitted
    }

    fn next_chunk(
        &mut self,
        frames: usize,
        on_step: &mut dyn FnMut(&StepEvent<'_>) -> ControlFlow<()>,
    ) -> Result<Vec<GestureFeatures>> {
        let longest = self.lengths.iter().copied().max().unwrap_or(0);
        if self.emitted >= longest {
            return Err(ModelError::InvalidInput("the lines are complete".into()));
        }
        let d = self.model.net.dims().motion;
        let end = (self.emitted + frames.max(1)).min(longest);
        while self.windows_done * WINDOW_FRAMES < end {
            let w = self.windows_done;
            let members: Vec<usize> = (0..self.lines.len()).filter(|&b| self.lines[b].windows > w).collect();
            let windows: Vec<(&[f32], u64, Steer)> = members
                .iter()
                .map(|&b| {
                    let line = &self.lines[b];
                    let samples = &line.samples[w * WINDOW_SAMPLES..(w + 1) * WINDOW_SAMPLES];
                    (samples, window_seed(line.seed, w), line.steers[w].clone())
                })
                .collect();
            let x0 = self.model.generate_windows(&windows, self.options, on_step)?;
            for (&b, x) in members.iter().zip(x0) {
                self.lines[b].generated.extend_from_slice(&x);
            }
            self.windows_done += 1;
        }
        let start = self.emitted;
        self.emitted = end;
        Ok(self
            .lines
            .iter()
            .zip(&self.lengths)
            .map(|(line, &len)| {
                let valid = len.min(end).saturating_sub(start);
                GestureFeatures {
                    frames: valid,
                    channels: d,
                    fps: FPS,
                    data: if valid == 0 { Vec::new() } else { line.generated[start * d..(start + valid) * d].to_vec() },
                }
            })
            .collect())
    }
}
