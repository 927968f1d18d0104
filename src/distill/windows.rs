//! The training takes as windows: what pair distillation samples the teacher on and what
//! progressive stages draw.

use burn::tensor::{Device, Tensor};
use persona_gestor_model::ModelError;
use persona_gestor_model::audio::{MODEL_SAMPLE_RATE, Waveform};
use persona_gestor_model::extractor::LocalExtractor;
use persona_gestor_model::net::PersonaGestorConfig;
use persona_gestor_model::noise::Xoshiro;
use persona_gestor_motion::MotionPipeline;

use super::DistillOptions;
use crate::train::{Take, load_data};

pub(super) fn window_audio(take: &Take, start: usize, frames: usize, spf: usize) -> Result<Waveform, ModelError> {
    let a0 = (start * spf).min(take.audio.len());
    let a1 = ((start + frames) * spf).min(take.audio.len());
    Waveform::from_samples_16k(take.audio[a0..a1].to_vec())
}

/// Shortest take a progressive stage draws, in frames (2 s at the demo's 20 fps).
pub(super) const MIN_DRAW_FRAMES: usize = 40;

/// The training takes cut into windows of the teacher's context (pair distillation samples the
/// teacher on them; progressive stages draw real motion with its audio).
pub(super) struct Windows {
    pub(super) takes: Vec<Take>,
    /// Takes at least a window long, with their audio (pair distillation's windows).
    pub(super) long: Vec<usize>,
    /// Takes a progressive stage draws: at least [`MIN_DRAW_FRAMES`] (or a window) long.
    pub(super) drawable: Vec<usize>,
    pub(super) frames: usize,
    /// Audio samples per frame.
    pub(super) spf: usize,
}

/// One batch of windows: motion [B·T·D] and each window's audio tokens (for the student's
/// autodiff graph and for the teacher's plain one), `frames` long.
pub(super) struct Drawn {
    pub(super) frames: usize,
    pub(super) x0: Vec<f32>,
    pub(super) items: Vec<(Tensor<3>, usize)>,
    pub(super) titems: Vec<(Tensor<3>, usize)>,
}

impl Windows {
    pub(super) fn load(opts: &DistillOptions, tcfg: &PersonaGestorConfig) -> Result<Self, ModelError> {
        let pipeline = MotionPipeline::load(&opts.teacher.with_extension("pipeline.json"))
            .map_err(|e| ModelError::InvalidInput(e.to_string()))?;
        let (_, takes) = load_data(&opts.data, pipeline.config.mirror, Some(pipeline))?;
        let frames = ((opts.window.min(20.0) * tcfg.fps).round() as usize).clamp(4, tcfg.context_frames.max(4));
        let spf = (f64::from(MODEL_SAMPLE_RATE) / tcfg.fps).round() as usize;
        Self::new(takes, frames, spf)
    }

    /// `takes` in windows of up to `frames`, `spf` audio samples a frame.
    pub(super) fn new(takes: Vec<Take>, frames: usize, spf: usize) -> Result<Self, ModelError> {
        let avail = |t: &Take| t.frames.min(t.audio.len() / spf.max(1));
        let long: Vec<usize> = (0..takes.len()).filter(|&i| avail(&takes[i]) >= frames).collect();
        let drawable: Vec<usize> =
            (0..takes.len()).filter(|&i| avail(&takes[i]) >= frames.min(MIN_DRAW_FRAMES)).collect();
        if drawable.is_empty() {
            return Err(ModelError::InvalidInput(format!(
                "no take is {} frames long with its audio",
                frames.min(MIN_DRAW_FRAMES)
            )));
        }
        Ok(Self { takes, long, drawable, frames, spf: spf.max(1) })
    }

    /// Frames of take `i` that have their audio.
    fn avail(&self, i: usize) -> usize {
        self.takes[i].frames.min(self.takes[i].audio.len() / self.spf)
    }

    /// A progressive stage's batch. It is as long as its first take allows, up to a window,
    /// and the rest are drawn from takes at least that long: most lines are shorter than the
    /// network's context, and fixed windows kept only the longest takes (16 of the 480 in
    /// `big` are 6 s long), which every student had been trained on alone.
    pub(super) fn draw(
        &self,
        rng: &mut Xoshiro,
        b: usize,
        d: usize,
        extractor: &LocalExtractor,
        device: &Device,
        ad: &Device,
    ) -> Result<Drawn, ModelError> {
        let first = self.drawable[rng.below(self.drawable.len())];
        let frames = self.avail(first).min(self.frames);
        let fit: Vec<usize> = self.drawable.iter().copied().filter(|&i| self.avail(i) >= frames).collect();
        let mut x0 = Vec::with_capacity(b * frames * d);
        let (mut items, mut titems) = (Vec::with_capacity(b), Vec::with_capacity(b));
        for k in 0..b {
            let i = if k == 0 { first } else { fit[rng.below(fit.len())] };
            let take = &self.takes[i];
            let start = rng.below(self.avail(i) - frames + 1);
            x0.extend_from_slice(&take.features[start * d..(start + frames) * d]);
            let tokens = extractor.tokens(&window_audio(take, start, frames, self.spf)?, device)?;
            items.push((Tensor::from_data(tokens.clone().into_data(), ad), frames));
            titems.push((tokens, frames));
        }
        Ok(Drawn { frames, x0, items, titems })
    }
}
