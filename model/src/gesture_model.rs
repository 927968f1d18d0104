//! The one entry point: waveform(s) + network + sampler options + seed → gesture features.

use std::ops::ControlFlow;
use std::path::Path;
use std::sync::Arc;

use burn::tensor::Device;

use crate::audio::Waveform;
use crate::error::{ModelError, Result};
use crate::extractor::LocalExtractor;
use crate::gemm::WeightPrecision;
use crate::gesture_generator::OFFLINE_CHUNK;
use crate::net::{AudioCondition, CpuNet, NetStream, PersonaGestorNet};
use crate::noise::FrameNoise;
use crate::options::ModelOptions;
use crate::output::{CancelToken, GestureFeatures};
use crate::sampler::{Guidance, Guided, Staircase, StepEvent, seeded_staircase};
use crate::schedule::NoiseSchedule;
use crate::steering::Steer;
use crate::stream::BatchStream;

pub use crate::sampler::{DEFAULT_CLIP, SamplerOptions};

/// A network with its local extractor on one device.
#[derive(Debug)]
pub struct GestureModel {
    net: PersonaGestorNet,
    extractor: LocalExtractor,
    schedule: NoiseSchedule,
    device: Device,
    /// The down-sampler weight in its streaming layout, made once.
    downsample_weight: burn::tensor::Tensor<2>,
    /// The blocks packed for the CPU path (on the CPU backend; see [`CpuNet`]).
    cpu: Option<Arc<CpuNet>>,
}

impl GestureModel {
    /// Pairs a network with an extractor whose token width it accepts. On the CPU backend it
    /// runs on the CPU kernels with f32 step weights ([`with_options`](Self::with_options) says
    /// otherwise).
    pub fn new(net: PersonaGestorNet, extractor: LocalExtractor, device: Device) -> Self {
        let schedule = net.schedule();
        let downsample_weight = net.downsample_weight();
        let cpu = CpuNet::new(&net).map(Arc::new);
        Self { net, extractor, schedule, device, downsample_weight, cpu }
    }

    /// The CPU kernels on or off and the step weights as `options` say (its `student` is for
    /// [`open_generator_with_student`](crate::open_generator_with_student)).
    pub fn with_options(mut self, options: &ModelOptions) -> Self {
        self.hold_options(options);
        self
    }

    /// [`with_options`](Self::with_options) in place.
    pub(crate) fn hold_options(&mut self, options: &ModelOptions) {
        self.extractor.set_cpu_kernels(options.cpu_kernels);
        if !options.cpu_kernels {
            self.cpu = None;
        } else if self.cpu.is_none() {
            self.cpu = CpuNet::new(&self.net).map(Arc::new);
        }
        self.hold_weights(options.weights);
    }

    /// Loads a network saved with [`PersonaGestorNet::save`]; `wavlm_dir` is needed only when
    /// the config uses WavLM.
    pub fn load(weights: &Path, wavlm_dir: Option<&Path>, device: Device) -> Result<Self> {
        let net = PersonaGestorNet::load(weights, &device)?;
        let extractor = LocalExtractor::from_config(&net.config().local, wavlm_dir, &device)?;
        Ok(Self::new(net, extractor, device))
    }

    /// A log-mel model from its weight and config files' contents (e.g. the bundled demo
    /// checkpoint embedded in a binary).
    pub fn from_bytes(weights: Vec<u8>, config_json: &str, name: &str, device: Device) -> Result<Self> {
        let net = PersonaGestorNet::from_bytes(weights, config_json, name, &device)?;
        let extractor = LocalExtractor::from_config(&net.config().local, None, &device)?;
        Ok(Self::new(net, extractor, device))
    }

    /// The network.
    pub fn net(&self) -> &PersonaGestorNet {
        &self.net
    }

    /// The blocks packed for the CPU path, if the model runs on the CPU backend (its
    /// streams use them).
    pub fn cpu_net(&self) -> Option<&Arc<CpuNet>> {
        self.cpu.as_ref()
    }

    /// The CPU path's step weights in `precision` (bf16: half the bytes a step streams, for
    /// networks whose weights outgrow the cache; the demo model's held-out scores were
    /// unchanged within their seed noise). No effect off the CPU path.
    pub fn with_weights(mut self, precision: WeightPrecision) -> Self {
        self.hold_weights(precision);
        self
    }

    /// [`with_weights`](Self::with_weights) in place.
    pub(crate) fn hold_weights(&mut self, precision: WeightPrecision) {
        if self.cpu.as_ref().is_some_and(|c| c.precision() != precision) {
            self.cpu = CpuNet::new(&self.net).map(|c| Arc::new(c.with_precision(precision)));
        }
    }

    /// Generates through the backend's tensor operations even on the CPU (for comparisons:
    /// the CPU path is faster and differs by rounding only).
    pub fn without_cpu_kernels(mut self) -> Self {
        self.cpu = None;
        self.extractor.set_cpu_kernels(false);
        self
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
    pub fn generate(
        &self,
        wave: &Waveform,
        options: SamplerOptions,
        seed: u64,
        cancel: &CancelToken,
    ) -> Result<GestureFeatures> {
        let mut out = self.generate_batch(&[(wave, seed)], options, &mut |_| {
            if cancel.is_cancelled() { ControlFlow::Break(()) } else { ControlFlow::Continue(()) }
        })?;
        out.pop().ok_or_else(|| ModelError::InvalidInput("empty result".into()))
    }

    /// The conditions of a batch of lines: tokens and fused features per line, z_l left for
    /// the sampler to compute as it goes.
    fn conditions(&self, waves: &[&Waveform]) -> Result<Vec<AudioCondition>> {
        let cfg = self.net.config();
        waves
            .iter()
            .map(|wave| {
                wave.require_at_least(cfg.min_seconds())?;
                let tokens = self.extractor.tokens(wave, &self.device)?;
                self.net.audio_condition_with(tokens, self.frames_for(wave), self.downsample_weight.clone())
            })
            .collect()
    }

    /// Starts generating a batch of utterances, each with its own seed, as a stream:
    /// [`ModelStream::next_chunk`] hands out frames in order, each chunk exactly what the
    /// whole generation holds at those frames.
    pub fn stream_batch(&self, items: &[(&Waveform, u64)], options: SamplerOptions) -> Result<ModelStream<'_>> {
        self.stream_batch_steered(items, options, vec![Steer::default(); items.len()])
    }

    /// [`stream_batch`](Self::stream_batch) with line `b` steered towards `steer[b]`
    /// ([`crate::steering`]).
    pub fn stream_batch_steered(
        &self,
        items: &[(&Waveform, u64)],
        options: SamplerOptions,
        steer: Vec<Steer>,
    ) -> Result<ModelStream<'_>> {
        if items.is_empty() {
            return Err(ModelError::InvalidInput("no utterance to generate".into()));
        }
        let waves: Vec<&Waveform> = items.iter().map(|(w, _)| *w).collect();
        let seeds: Vec<u64> = items.iter().map(|(_, s)| *s).collect();
        let conditions = self.conditions(&waves)?;
        // The caller's guidance, else the checkpoint's own (a weight of 1 turns it off).
        let denoiser = match options.guidance.or(self.net.config().guidance).filter(Guidance::is_active) {
            None => Guided::plain(self.net.stream(conditions)?.with_cpu(self.cpu.clone())),
            Some(g) => {
                let uncond = if g.keep_style {
                    self.net
                        .stream(conditions.iter().map(AudioCondition::without_audio).collect())?
                        .with_cpu(self.cpu.clone())
                } else {
                    self.net.stream(conditions.clone())?.with_cpu(self.cpu.clone()).unconditional()
                };
                Guided::new(self.net.stream(conditions)?.with_cpu(self.cpu.clone()), uncond, g)?
            }
        };
        let lengths = denoiser.conditional().lengths().to_vec();
        let cfg = self.net.config();
        let stairs = seeded_staircase(
            denoiser,
            &self.schedule,
            cfg.prediction,
            options,
            &seeds,
            &lengths,
            cfg.motion_channels,
            &self.device,
        )?
        .steered(steer, &lengths)?;
        Ok(ModelStream { stairs, lengths, channels: cfg.motion_channels, fps: cfg.fps })
    }

    /// Generates several utterances in one batch, each with its own seed. Every item gets
    /// what it would get alone: the audio branch runs per item, noise comes from per-item
    /// streams, and padding never reaches a valid frame. `on_step` sees every denoising step
    /// and cancels by returning `Break`. Runs in chunks of [`OFFLINE_CHUNK`] frames (the same
    /// result as one chunk, in bounded memory).
    pub fn generate_batch(
        &self,
        items: &[(&Waveform, u64)],
        options: SamplerOptions,
        on_step: &mut dyn FnMut(&StepEvent<'_>) -> ControlFlow<()>,
    ) -> Result<Vec<GestureFeatures>> {
        let mut stream = self.stream_batch(items, options)?;
        let mut out = stream.next_chunk(OFFLINE_CHUNK, on_step)?;
        while stream.emitted() < stream.frames() {
            for (o, more) in out.iter_mut().zip(stream.next_chunk(OFFLINE_CHUNK, on_step)?) {
                o.frames += more.frames;
                o.data.extend(more.data);
            }
        }
        Ok(out)
    }
}

impl BatchStream for ModelStream<'_> {
    fn lengths(&self) -> &[usize] {
        &self.lengths
    }
    fn emitted(&self) -> usize {
        self.stairs.emitted()
    }
    fn next_chunk(
        &mut self,
        frames: usize,
        on_step: &mut dyn FnMut(&StepEvent<'_>) -> ControlFlow<()>,
    ) -> Result<Vec<GestureFeatures>> {
        ModelStream::next_chunk(self, frames, on_step)
    }
    fn poll_chunk(
        &mut self,
        frames: usize,
        on_step: &mut dyn FnMut(&StepEvent<'_>) -> ControlFlow<()>,
        go_on: &mut dyn FnMut() -> bool,
    ) -> Result<std::task::Poll<Vec<GestureFeatures>>> {
        Ok(self.next_chunk_sliced(frames, on_step, go_on)?.map_or(std::task::Poll::Pending, std::task::Poll::Ready))
    }
}

/// A batch of lines being generated chunk by chunk through the one sampling core.
#[derive(Debug)]
pub struct ModelStream<'a> {
    stairs: Staircase<Guided<NetStream<'a>>, FrameNoise>,
    lengths: Vec<usize>,
    channels: usize,
    fps: f64,
}

impl ModelStream<'_> {
    /// Frames of the longest line.
    pub fn frames(&self) -> usize {
        self.stairs.frames()
    }

    /// Frames handed out so far.
    pub fn emitted(&self) -> usize {
        self.stairs.emitted()
    }

    /// Denoising steps per frame.
    pub fn steps(&self) -> usize {
        self.stairs.steps()
    }

    /// Generates the next `frames` frames (at least one, at most what is left) of every
    /// line; a line that has ended gets an empty chunk.
    pub fn next_chunk(
        &mut self,
        frames: usize,
        on_step: &mut dyn FnMut(&StepEvent<'_>) -> ControlFlow<()>,
    ) -> Result<Vec<GestureFeatures>> {
        match self.next_chunk_sliced(frames, on_step, &mut || true)? {
            Some(out) => Ok(out),
            None => Err(ModelError::InvalidInput("an unbudgeted chunk paused".into())),
        }
    }

    /// [`next_chunk`](Self::next_chunk) a denoising step at a time while `go_on` says there is
    /// time ([`Staircase::advance_sliced`]): `None` when it ran out before the chunk was final;
    /// call again with the same `frames` to go on. The chunk is bit for bit the unsliced one.
    pub fn next_chunk_sliced(
        &mut self,
        frames: usize,
        on_step: &mut dyn FnMut(&StepEvent<'_>) -> ControlFlow<()>,
        go_on: &mut dyn FnMut() -> bool,
    ) -> Result<Option<Vec<GestureFeatures>>> {
        let start = self.stairs.emitted();
        let until = (start + frames.max(1)).min(self.stairs.frames());
        let Some(x) = self.stairs.advance_sliced(until, on_step, go_on)? else { return Ok(None) };
        let n = until - start;
        let data = x
            .into_data()
            .convert::<f32>()
            .try_into_vec::<f32>()
            .map_err(|e| ModelError::InvalidInput(format!("reading the result: {e:?}")))?;
        let per_item = n * self.channels;
        Ok(Some(
            self.lengths
                .iter()
                .enumerate()
                .map(|(b, &len)| {
                    let valid = len.min(until).saturating_sub(start);
                    GestureFeatures {
                        frames: valid,
                        channels: self.channels,
                        fps: self.fps,
                        data: data[b * per_item..b * per_item + valid * self.channels].to_vec(),
                    }
                })
                .collect(),
        ))
    }
}
