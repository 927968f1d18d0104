//! One interface over both model families, so that the CLI and the plugin drive the demo
//! model and the authors' released checkpoints alike.

use std::ops::ControlFlow;
use std::path::Path;

use burn::tensor::Device;

use crate::audio::Waveform;
use crate::error::{ModelError, Result};
use crate::pipeline::{CancelToken, GestureFeatures, GestureModel, ModelStream, SamplerOptions};
use crate::released::{ReleasedModel, is_released};
use crate::sampler::StepEvent;
use crate::stream::{BatchStream, FeatureStream};

/// The Savitzky–Golay post-filter of spec §c.14: window 21 frames, order 4.
pub const DEFAULT_SMOOTHING: (usize, usize) = (21, 4);

/// Frames an offline generation computes at once (20 s at 20 fps): large enough that per-step
/// overhead does not matter, small enough that a 5-minute line needs no more memory than a
/// 20-second one.
pub const OFFLINE_CHUNK: usize = 400;

/// Speech in, standardised gesture features out.
pub trait GestureGenerator: Send + Sync + std::fmt::Debug {
    /// Feature channels per frame.
    fn motion_channels(&self) -> usize;
    /// Output frame rate.
    fn fps(&self) -> f64;
    /// Shortest audio accepted, seconds.
    fn min_seconds(&self) -> f64;
    /// Savitzky–Golay post-filter (window, order) its output is meant to get, if any.
    fn default_smoothing(&self) -> Option<(usize, usize)> {
        None
    }
    /// Starts generating one utterance as a stream of chunks (see [`FeatureStream`]).
    fn stream<'a>(&'a self, wave: &Waveform, options: SamplerOptions, seed: u64) -> Result<Box<dyn FeatureStream + 'a>>;

    /// Starts several utterances as one batch stream ([`BatchStream`]), if this model can run
    /// them through the network together; `None`: stream them one by one.
    fn stream_batch<'a>(&'a self, _items: &[(&Waveform, u64)], _options: SamplerOptions) -> Option<Result<Box<dyn BatchStream + 'a>>> {
        None
    }

    /// Generates one utterance; `on_step` sees every denoising step and cancels by returning
    /// `Break`. Deterministic for a given seed and backend. The stream, read in chunks of
    /// [`OFFLINE_CHUNK`] frames: the same clip as one chunk (streaming is exact), with memory
    /// bounded by the chunk instead of growing with the line.
    fn generate_with(&self, wave: &Waveform, options: SamplerOptions, seed: u64, on_step: &mut dyn FnMut(&StepEvent<'_>) -> ControlFlow<()>) -> Result<GestureFeatures> {
        let mut stream = self.stream(wave, options, seed)?;
        let mut out = stream.next_chunk(OFFLINE_CHUNK, on_step)?;
        while !stream.is_done() {
            out.data.extend(stream.next_chunk(OFFLINE_CHUNK, on_step)?.data);
        }
        out.frames = out.data.len() / out.channels.max(1);
        Ok(out)
    }

    /// [`generate_with`](Self::generate_with), cancelled through a token.
    fn generate_cancellable(&self, wave: &Waveform, options: SamplerOptions, seed: u64, cancel: &CancelToken) -> Result<GestureFeatures> {
        self.generate_with(wave, options, seed, &mut |_| if cancel.is_cancelled() { ControlFlow::Break(()) } else { ControlFlow::Continue(()) })
    }
}

impl GestureGenerator for GestureModel {
    fn motion_channels(&self) -> usize {
        self.net().config().motion_channels
    }

    fn fps(&self) -> f64 {
        self.net().config().fps
    }

    fn min_seconds(&self) -> f64 {
        self.net().config().min_seconds()
    }

    /// The authors' optional 21/4 filter, on for our models: it removes the frame-to-frame
    /// jitter of a small, briefly trained denoiser without moving the beats. (The released
    /// large models were evaluated without it, so [`ReleasedModel`] keeps `None`.)
    fn default_smoothing(&self) -> Option<(usize, usize)> {
        Some(DEFAULT_SMOOTHING)
    }

    fn stream<'a>(&'a self, wave: &Waveform, options: SamplerOptions, seed: u64) -> Result<Box<dyn FeatureStream + 'a>> {
        Ok(Box::new(SingleLine(GestureModel::stream_batch(self, &[(wave, seed)], options)?)))
    }

    fn stream_batch<'a>(&'a self, items: &[(&Waveform, u64)], options: SamplerOptions) -> Option<Result<Box<dyn BatchStream + 'a>>> {
        Some(GestureModel::stream_batch(self, items, options).map(|s| Box::new(s) as Box<dyn BatchStream + 'a>))
    }
}

/// One line of a [`ModelStream`].
struct SingleLine<'a>(ModelStream<'a>);

impl FeatureStream for SingleLine<'_> {
    fn total_frames(&self) -> usize {
        self.0.frames()
    }
    fn emitted(&self) -> usize {
        self.0.emitted()
    }
    fn next_chunk(&mut self, frames: usize, on_step: &mut dyn FnMut(&StepEvent<'_>) -> ControlFlow<()>) -> Result<GestureFeatures> {
        if self.is_done() {
            return Err(ModelError::InvalidInput("the line is complete".into()));
        }
        self.0.next_chunk(frames, on_step)?.pop().ok_or_else(|| ModelError::InvalidInput("empty result".into()))
    }
}

/// Opens whichever family a weight file holds: the authors' released network (a `.ckpt`, or
/// safetensors with their key names) or one of ours (safetensors + `.json` config).
/// `wavlm_dir` is the HF WavLM folder for models that need one and do not carry it.
pub fn open_generator(weights: &Path, wavlm_dir: Option<&Path>, device: Device) -> Result<Box<dyn GestureGenerator>> {
    if !weights.exists() {
        return Err(ModelError::Io { path: weights.to_owned(), source: std::io::Error::from(std::io::ErrorKind::NotFound) });
    }
    if is_released(weights) {
        Ok(Box::new(ReleasedModel::open(weights, wavlm_dir, device)?))
    } else {
        Ok(Box::new(GestureModel::load(weights, wavlm_dir, device)?))
    }
}
