//! One interface over both model families, so that the CLI and the plugin drive the demo
//! model and the authors' released checkpoints alike. It sits below both: each family
//! implements it, and [`open_generator`](crate::generator::open_generator) picks one.

use std::ops::ControlFlow;

use crate::audio::Waveform;
use crate::error::Result;
use crate::gemm::WeightPrecision;
use crate::options::ModelOptions;
use crate::output::{CancelToken, GestureFeatures};
use crate::sampler::{SamplerOptions, StepEvent};
use crate::schedule::TimestepGrid;
use crate::steering::Steer;
use crate::stream::{BatchStream, FeatureStream};

/// Frames an offline generation computes at once (20 s at 20 fps): large enough that per-step
/// overhead does not matter, small enough that a 5-minute line needs no more memory than a
/// 20-second one.
pub const OFFLINE_CHUNK: usize = 400;

/// Speech in, standardised gesture features out.
///
/// Both families implement it ([`GestureModel`](crate::GestureModel), the released network),
/// and so does a checkpoint paired with its student ([`WithStudent`](crate::WithStudent)); code
/// that takes a `&dyn GestureGenerator` runs any of them. Here an untrained network of the
/// `small` preset (noise-shaped motion, as for a smoke test):
///
/// ```
/// use burn::tensor::Device;
/// use persona_gestor_model::audio::Waveform;
/// use persona_gestor_model::extractor::LocalExtractor;
/// use persona_gestor_model::net::{PersonaGestorConfig, PersonaGestorNet};
/// use persona_gestor_model::sampler::SamplerKind;
/// use persona_gestor_model::{CancelToken, GestureGenerator, GestureModel, SamplerOptions};
///
/// fn frames_for_a_second(model: &dyn GestureGenerator) -> persona_gestor_model::Result<usize> {
///     let wave = Waveform::from_samples_16k(vec![0.0; 16_000])?;
///     let options = SamplerOptions::new(SamplerKind::Ddim { steps: 2, eta: 0.0, grid: model.grid_for_steps(2) });
///     let clip = model.generate_cancellable(&wave, options, 0, &CancelToken::new())?;
///     assert_eq!(clip.channels, model.motion_channels());
///     Ok(clip.frames)
/// }
///
/// let device = Device::flex();
/// let config = PersonaGestorConfig::preset("small", 71)?;
/// let extractor = LocalExtractor::from_config(&config.local, None, &device)?;
/// let model = GestureModel::new(PersonaGestorNet::new(config, &device)?, extractor, device);
/// assert_eq!(frames_for_a_second(&model)?, 20);
/// # Ok::<(), persona_gestor_model::ModelError>(())
/// ```
pub trait GestureGenerator: Send + Sync + std::fmt::Debug {
    /// Feature channels per frame.
    fn motion_channels(&self) -> usize;
    /// Output frame rate.
    fn fps(&self) -> f64;
    /// Shortest audio accepted, seconds.
    fn min_seconds(&self) -> f64;
    /// Frames it makes for `wave` (what a stream's `total_frames` will say, without starting
    /// one).
    fn frames_for_wave(&self, wave: &Waveform) -> usize {
        (wave.seconds() * self.fps()).round() as usize
    }
    /// Savitzky–Golay post-filter (window, order) its output is meant to get, if any.
    fn default_smoothing(&self) -> Option<(usize, usize)> {
        None
    }
    /// The grid of a `steps`-step DDIM run whose caller names none ([`TimestepGrid::for_steps`]
    /// with this model's few-step grid; the truncated one unless its config says otherwise).
    fn grid_for_steps(&self, steps: usize) -> TimestepGrid {
        TimestepGrid::for_steps(steps, TimestepGrid::Truncated)
    }
    /// Starts generating one utterance as a stream of chunks (see [`FeatureStream`]), the
    /// sampler steered towards `steer`'s targets (script cues, rest in pauses:
    /// [`crate::steering`]; an empty one steers nothing).
    fn stream_steered<'a>(
        &'a self,
        wave: &Waveform,
        options: SamplerOptions,
        seed: u64,
        steer: &Steer,
    ) -> Result<Box<dyn FeatureStream + 'a>>;

    /// [`stream_steered`](Self::stream_steered) without steering.
    fn stream<'a>(
        &'a self,
        wave: &Waveform,
        options: SamplerOptions,
        seed: u64,
    ) -> Result<Box<dyn FeatureStream + 'a>> {
        self.stream_steered(wave, options, seed, &Steer::default())
    }

    /// Starts several utterances as one batch stream ([`BatchStream`]), line `b` steered
    /// towards `steer[b]`, if this model can run them through the network together; `None`:
    /// stream them one by one.
    fn stream_batch_steered<'a>(
        &'a self,
        _items: &[(&Waveform, u64)],
        _options: SamplerOptions,
        _steer: &[Steer],
    ) -> Option<Result<Box<dyn BatchStream + 'a>>> {
        None
    }

    /// [`stream_batch_steered`](Self::stream_batch_steered) without steering.
    fn stream_batch<'a>(
        &'a self,
        items: &[(&Waveform, u64)],
        options: SamplerOptions,
    ) -> Option<Result<Box<dyn BatchStream + 'a>>> {
        self.stream_batch_steered(items, options, &vec![Steer::default(); items.len()])
    }

    /// Generates one utterance; `on_step` sees every denoising step and cancels by returning
    /// `Break`. Deterministic for a given seed and backend. The stream, read in chunks of
    /// [`OFFLINE_CHUNK`] frames: the same clip as one chunk (streaming is exact), with memory
    /// bounded by the chunk instead of growing with the line.
    fn generate_with(
        &self,
        wave: &Waveform,
        options: SamplerOptions,
        seed: u64,
        on_step: &mut dyn FnMut(&StepEvent<'_>) -> ControlFlow<()>,
    ) -> Result<GestureFeatures> {
        self.generate_steered(wave, options, seed, &Steer::default(), on_step)
    }

    /// [`generate_with`](Self::generate_with) steered towards `steer`'s targets
    /// ([`stream_steered`](Self::stream_steered)).
    fn generate_steered(
        &self,
        wave: &Waveform,
        options: SamplerOptions,
        seed: u64,
        steer: &Steer,
        on_step: &mut dyn FnMut(&StepEvent<'_>) -> ControlFlow<()>,
    ) -> Result<GestureFeatures> {
        let mut stream = self.stream_steered(wave, options, seed, steer)?;
        let mut out = stream.next_chunk(OFFLINE_CHUNK, on_step)?;
        while !stream.is_done() {
            out.data.extend(stream.next_chunk(OFFLINE_CHUNK, on_step)?.data);
        }
        out.frames = out.data.len() / out.channels.max(1);
        Ok(out)
    }

    /// [`generate_with`](Self::generate_with), cancelled through a token.
    fn generate_cancellable(
        &self,
        wave: &Waveform,
        options: SamplerOptions,
        seed: u64,
        cancel: &CancelToken,
    ) -> Result<GestureFeatures> {
        self.generate_with(wave, options, seed, &mut |_| {
            if cancel.is_cancelled() { ControlFlow::Break(()) } else { ControlFlow::Continue(()) }
        })
    }

    /// Holds the CPU path's step weights in `precision` ([`GestureModel::with_weights`](crate::GestureModel::with_weights)); a
    /// generator without that path (on wgpu, say) keeps its own.
    fn set_weights(&mut self, _precision: WeightPrecision) {}

    /// Runs as `options` say: the CPU kernels on or off and their step weights
    /// ([`GestureModel::with_options`](crate::GestureModel::with_options)); a generator without
    /// that path (on wgpu, say) keeps its own.
    fn set_options(&mut self, _options: &ModelOptions) {}
}
