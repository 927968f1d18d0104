//! Steering the sampler towards known values of some channels (a script cue's key pose, the
//! rest pose in a long pause) inside the denoising loop, not on top of its result.
//!
//! At every step the sampler forms its clean-sample estimate x̂₀ for the frames it updates;
//! where a [`ChannelSpan`] has weight w > 0 the estimate becomes x̂₀ + w·(target − x̂₀) and the
//! step is taken from that. The network sees the steered state at the next step, so the
//! unconstrained joints and the following frames adapt to it, and at the last step (which
//! lands on x̂₀ itself) a frame of weight 1 is the target exactly. Frames without weight are
//! not touched: with a causal denoiser every frame before `first_active − steps × look-ahead`
//! is bit-identical to the run without steering.

use std::ops::Range;

use burn::tensor::{Tensor, TensorData};
use persona_gestor_motion::activity::{ActivityConfig, pauses, speech_activity};
use persona_gestor_motion::cue::{Cue, CueKind, MAX_EASE, cue_spans};
use persona_gestor_motion::{ChannelSpan, MotionPipeline};
use serde::{Deserialize, Serialize};

use crate::error::{ModelError, Result};
use crate::pauses::{BandActivity, speech_frames};

/// How a step follows the steered estimate.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SteerMode {
    /// Guidance on x̂₀: the step is taken from the steered x̂₀ and the ε̂ consistent with it and
    /// the current state (a softer pull at the middle steps).
    #[default]
    Estimate,
    /// Replacement: the steered x̂₀ with the network's own ε̂ (DDIM's deterministic
    /// re-noising of a known part, the usual inpainting).
    Replace,
}

/// The steering of one line: spans over its frames and how to follow them.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Steer {
    /// Targets with their per-frame weights.
    pub spans: Vec<ChannelSpan>,
    /// How a step follows them.
    pub mode: SteerMode,
}

impl Steer {
    /// Spans followed in the default mode.
    pub fn new(spans: Vec<ChannelSpan>) -> Self {
        Self { spans, mode: SteerMode::default() }
    }

    /// The targets of a line's script cues ([`cue_spans`]) for a model whose features
    /// `pipeline` made, on a line of `frames` frames (`words`: the transcript's word start
    /// times, for cues on a word). An unknown joint, a cue outside the line or a bad
    /// parameter is an error.
    pub fn from_cues(pipeline: &MotionPipeline, cues: &[Cue], frames: usize, words: Option<&[f64]>) -> Result<Self> {
        let spans = cue_spans(pipeline, cues, frames, words).map_err(|e| ModelError::InvalidInput(e.to_string()))?;
        Ok(Self::new(spans))
    }

    /// Whether it steers nothing.
    pub fn is_empty(&self) -> bool {
        self.spans.iter().all(|s| s.first_active().is_none())
    }

    /// The first frame it can change, if any.
    pub fn first_active(&self) -> Option<usize> {
        self.spans.iter().filter_map(ChannelSpan::first_active).min()
    }

    /// The same steering cut into `count` windows of `window` frames (a line generated as a
    /// batch of independent windows): item w holds the parts of the spans over frames
    /// [w·window, (w + 1)·window), counted from the window's start.
    pub fn split_windows(&self, window: usize, count: usize) -> Vec<Steer> {
        (0..count)
            .map(|w| {
                let (lo, hi) = (w * window, (w + 1) * window);
                let spans = self
                    .spans
                    .iter()
                    .filter_map(|s| {
                        let (a, b) = (s.start.max(lo), s.end().min(hi));
                        (a < b).then(|| {
                            let k = s.channels.len();
                            ChannelSpan {
                                start: a - lo,
                                channels: s.channels.clone(),
                                values: s.values[(a - s.start) * k..(b - s.start) * k].to_vec(),
                                weights: s.weights[a - s.start..b - s.start].to_vec(),
                            }
                        })
                    })
                    .collect();
                Steer { spans, mode: self.mode }
            })
            .collect()
    }

    /// Refuses spans that do not fit a line of `frames` frames of `dim` channels.
    pub fn check(&self, frames: usize, dim: usize) -> Result<()> {
        for s in &self.spans {
            s.check(dim).map_err(|e| ModelError::InvalidInput(format!("steering: {e}")))?;
            if s.end() > frames {
                return Err(ModelError::InvalidInput(format!(
                    "steering frames {}..{} past the line's {frames}",
                    s.start,
                    s.end()
                )));
            }
        }
        Ok(())
    }
}

/// Pause settling: the arms steered to rest through every pause in the speech, so a
/// character stops gesturing when nobody speaks whatever the voice or the room. Pauses come
/// from the line's own audio: its level against its own noise floor
/// ([`speech_activity`]), or, where that finds almost no speech (a soft voice under
/// stationary noise), its mel bands against theirs ([`crate::pauses`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SettlePauses {
    /// Shortest pause settled, seconds.
    pub min_pause: f64,
    /// Seconds from the end of the speech to full rest (the retraction), at most [`MAX_EASE`].
    pub ease_in: f64,
    /// Seconds over which the arms are freed before the speech resumes (at most
    /// [`MAX_EASE`]), ending `release` seconds before it.
    pub ease_out: f64,
    /// Seconds before the speech resumes at which the arms are free again (the next
    /// gesture's preparation).
    pub release: f64,
    /// Share of the floor-to-speech level range above which a frame is speech. The speech
    /// activity's own default is 0.3; 0.45 ends a reverberant or telephone-band pause's tail
    /// sooner (on the real-voice set the worst pause fell from 0.101 to 0.060 m/s).
    pub threshold: f64,
    /// The band-by-band detector, used when the level finds speech in under
    /// [`SettlePauses::FALLBACK_BELOW`] of the line and the bands find at least twice as much.
    pub bands: BandActivity,
}

impl SettlePauses {
    /// Share of a line's frames under which the level's speech activity is doubted.
    pub const FALLBACK_BELOW: f64 = 0.15;
}

impl Default for SettlePauses {
    fn default() -> Self {
        Self {
            min_pause: 1.0,
            ease_in: 0.6,
            ease_out: 0.45,
            release: 0.15,
            threshold: 0.45,
            bands: BandActivity::default(),
        }
    }
}

impl SettlePauses {
    /// Rest cues for the pauses of `samples` (16 kHz) on a line of `frames` frames at `fps`.
    pub fn cues(&self, samples: &[f32], fps: f64, frames: usize) -> Vec<Cue> {
        let config = ActivityConfig { threshold: self.threshold, ..ActivityConfig::default() };
        let mut activity = speech_activity(samples, 16_000, fps, frames, &config);
        let share = |a: &[bool]| a.iter().filter(|&&s| s).count() as f64 / a.len().max(1) as f64;
        if share(&activity) < Self::FALLBACK_BELOW {
            // A soft voice under stationary noise leaves a few dB between the quietest and the
            // loudest frames: the level calls it silence, the bands still find it.
            let bands = speech_frames(samples, fps, frames, &self.bands);
            if share(&bands) >= 2.0 * share(&activity) {
                activity = bands;
            }
        }
        let min = (self.min_pause * fps).ceil() as usize;
        let seconds = frames as f64 / fps;
        pauses(&activity, min.max(1))
            .into_iter()
            .filter_map(|(a, b)| {
                let (ta, tb) = (a as f64 / fps, b as f64 / fps);
                // To the line's end the arms stay at rest; before speech they are freed early.
                let until = if b >= frames { seconds } else { tb - self.release };
                let room = until - ta;
                if room <= 0.1 {
                    return None;
                }
                // A short pause scales both ramps down to fit.
                let fit = (room / (self.ease_in + self.ease_out)).min(1.0);
                let (ein, eout) =
                    ((self.ease_in * fit).clamp(0.05, MAX_EASE), (self.ease_out * fit).clamp(0.05, MAX_EASE));
                let apex = ta + ein;
                (apex < seconds).then(|| {
                    Cue::new(CueKind::Rest, apex)
                        .with_ease(ein)
                        .with_ease_out(eout)
                        .with_hold((room - ein - eout).max(0.0))
                })
            })
            .collect()
    }

    /// The targets of those cues for a model whose features `pipeline` made: none for a
    /// model without arm features (its arms cannot be steered, and its lines are not failed for
    /// it).
    pub fn spans(&self, pipeline: &MotionPipeline, samples: &[f32], frames: usize) -> Result<Vec<ChannelSpan>> {
        let cues = self.cues(samples, pipeline.config.fps, frames);
        let rest = Cue::new(CueKind::Rest, 0.0).key_pose(0.0);
        let steerable = rest
            .iter()
            .any(|(name, q)| pipeline.skeleton.index(name).and_then(|j| pipeline.rotation_channels(j, *q)).is_some());
        if cues.is_empty() || !steerable {
            return Ok(Vec::new());
        }
        cue_spans(pipeline, &cues, frames, None).map_err(|e| ModelError::InvalidInput(e.to_string()))
    }

    /// The steering of those spans alone.
    pub fn steer(&self, pipeline: &MotionPipeline, samples: &[f32], frames: usize) -> Result<Steer> {
        Ok(Steer::new(self.spans(pipeline, samples, frames)?))
    }
}

/// The steering of a batch, item by item, as the staircase applies it.
#[derive(Debug, Clone)]
pub(crate) struct BatchSteer {
    items: Vec<Steer>,
}

impl BatchSteer {
    /// `items[b]` for batch item `b` of `lengths[b]` frames; `None` when nothing is steered.
    pub(crate) fn new(items: Vec<Steer>, lengths: &[usize], dim: usize) -> Result<Option<Self>> {
        if items.len() != lengths.len() {
            return Err(ModelError::InvalidInput(format!(
                "steering for {} lines of a batch of {}",
                items.len(),
                lengths.len()
            )));
        }
        for (s, &len) in items.iter().zip(lengths) {
            s.check(len, dim)?;
        }
        Ok((!items.iter().all(Steer::is_empty)).then_some(Self { items }))
    }

    /// Whether any weight above 0 falls in `frames`.
    pub(crate) fn touches(&self, frames: &Range<usize>) -> bool {
        self.items.iter().flat_map(|s| &s.spans).any(|s| {
            let (lo, hi) = (frames.start.max(s.start), frames.end.min(s.end()));
            lo < hi && s.weights[lo - s.start..hi - s.start].iter().any(|&w| w > 0.0)
        })
    }

    /// `next` (the step's result at `frames`, [B, n, D]) moved by gain·w·(target − x̂₀) at
    /// every steered value (x̂₀ at `frames` in `x0`), where `gains` gives the gain of each item's mode: how the step's
    /// result depends on x̂₀. Unsteered values are copied, bit for bit.
    pub(crate) fn apply(
        &self,
        next: Tensor<3>,
        x0: Tensor<3>,
        frames: &Range<usize>,
        gains: impl Fn(SteerMode) -> f64,
    ) -> Result<Tensor<3>> {
        let [b, n, d] = next.dims();
        let device = next.device();
        let read = |t: Tensor<3>| {
            t.into_data()
                .convert::<f32>()
                .try_into_vec::<f32>()
                .map_err(|e| ModelError::InvalidInput(format!("reading the sampler state: {e:?}")))
        };
        let mut out = read(next)?;
        // Spans that overlap blend in turn: each from the estimate the one before left.
        let mut x0: Vec<f64> = read(x0)?.into_iter().map(f64::from).collect();
        for (item, steer) in self.items.iter().enumerate().take(b) {
            let gain = gains(steer.mode);
            for s in &steer.spans {
                let (lo, hi) = (frames.start.max(s.start), frames.end.min(s.end()));
                for f in lo..hi {
                    let w = f64::from(s.weights[f - s.start]);
                    if w <= 0.0 {
                        continue;
                    }
                    let row = (item * n + f - frames.start) * d;
                    let targets = &s.values[(f - s.start) * s.channels.len()..][..s.channels.len()];
                    for (&c, &target) in s.channels.iter().zip(targets) {
                        let at = row + c;
                        let steered = x0[at] + w * (f64::from(target) - x0[at]);
                        out[at] = (f64::from(out[at]) + gain * (steered - x0[at])) as f32;
                        x0[at] = steered;
                    }
                }
            }
        }
        Ok(Tensor::from_data(TensorData::new(out, [b, n, d]), &device))
    }
}
