//! What runs inside a generation task: the [`GestureEngine`] trait, the real engine around the
//! model and the motion pipeline, and a stub engine for tests and tools.

use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use persona_gestor_model::audio::{Waveform, decode_wav, load_wav};
use persona_gestor_model::sampler::SamplerKind;
use persona_gestor_model::schedule::TimestepGrid;
use persona_gestor_model::{CancelToken, GestureGenerator, ModelError, SamplerOptions, open_generator};
use persona_gestor_motion::contact::{ContactConfig, find_legs, foot_lock};
use persona_gestor_motion::{MotionClip, MotionPipeline, Quat, Skeleton};

/// Why a line produced no motion.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GestureError {
    /// The audio could not be decoded or is unusable.
    #[error("audio: {0}")]
    Audio(String),
    /// The model failed.
    #[error("model: {0}")]
    Model(String),
    /// Features could not be decoded into motion.
    #[error("motion: {0}")]
    Motion(String),
    /// Cancelled by a newer request or a despawn.
    #[error("cancelled")]
    Cancelled,
    /// The request named an entity without a `Speaker`.
    #[error("entity is not a speaker")]
    NotASpeaker,
}

impl From<ModelError> for GestureError {
    fn from(e: ModelError) -> Self {
        match e {
            ModelError::Cancelled => Self::Cancelled,
            ModelError::EmptyAudio
            | ModelError::AudioTooShort { .. }
            | ModelError::NonFiniteSample { .. }
            | ModelError::UnsupportedAudio(_)
            | ModelError::CorruptAudio(_)
            | ModelError::Resample(_) => Self::Audio(e.to_string()),
            other => Self::Model(other.to_string()),
        }
    }
}

/// The audio of a dialogue line.
#[derive(Debug, Clone)]
pub enum DialogueLine {
    /// A WAV file on disk.
    File(std::path::PathBuf),
    /// WAV file bytes (e.g. from an asset).
    WavBytes(Arc<[u8]>),
    /// Mono samples at a sample rate.
    Samples {
        /// The samples.
        samples: Arc<[f32]>,
        /// Their rate in Hz.
        sample_rate: u32,
    },
}

impl DialogueLine {
    /// Decodes and resamples to 16 kHz mono (inside the task, never on the frame).
    pub fn decode(&self) -> Result<Waveform, GestureError> {
        let wave = match self {
            Self::File(p) => load_wav(p),
            Self::WavBytes(b) => decode_wav(std::io::Cursor::new(b.as_ref())),
            Self::Samples { samples, sample_rate } => Waveform::from_interleaved(samples, 1, *sample_rate),
        };
        wave.map_err(GestureError::from)
    }
}

/// Everything a job needs, fixed when it starts.
#[derive(Debug, Clone)]
pub struct EngineRequest {
    /// The line.
    pub line: DialogueLine,
    /// Noise seed.
    pub seed: u64,
    /// DDIM steps.
    pub steps: usize,
    /// DDIM η.
    pub eta: f64,
    /// Bake a foot lock into the clip.
    pub foot_lock: bool,
}

/// Progress shared between a task and the ECS (read by the debug panel).
#[derive(Debug, Default)]
pub struct JobProgress {
    /// Cancellation flag.
    pub cancel: CancelToken,
    /// Denoising steps done.
    pub steps_done: AtomicUsize,
    /// Steps in total.
    pub steps_total: AtomicUsize,
}

impl JobProgress {
    /// Records one finished step; returns whether to go on.
    pub fn step(&self, done: usize, total: usize) -> bool {
        self.steps_done.store(done, Ordering::Relaxed);
        self.steps_total.store(total, Ordering::Relaxed);
        !self.cancel.is_cancelled()
    }
}

/// The legs of a clip's skeleton and the floor its feet stand on (for the skate check).
#[derive(Debug, Clone, PartialEq)]
pub struct FeetInfo {
    /// Left and right leg chains.
    pub legs: [persona_gestor_motion::contact::Leg; 2],
    /// Floor height in skeleton units.
    pub floor: f64,
}

/// Finds the legs and estimates the floor of a clip (run in the worker task).
pub fn analyse_feet(clip: &MotionClip) -> Option<FeetInfo> {
    let legs = find_legs(&clip.skeleton)?;
    let pos = persona_gestor_motion::contact::world_positions(&clip.skeleton, &clip.to_poses(Default::default()));
    let floor = persona_gestor_motion::contact::estimate_floor(&pos, &legs);
    Some(FeetInfo { legs, floor })
}

/// A generated line: its motion and the 16 kHz audio it was generated from.
#[derive(Debug, Clone)]
pub struct GeneratedLine {
    /// The motion.
    pub clip: MotionClip,
    /// The audio to play with it (16 kHz mono).
    pub audio: Arc<[f32]>,
    /// Wall time the job took.
    pub compute: Duration,
}

/// Turns a dialogue line into motion. Runs on a task-pool thread; must poll
/// `progress.cancel` between expensive steps.
pub trait GestureEngine: Send + Sync + 'static {
    /// Generates the line.
    fn generate(&self, request: &EngineRequest, progress: &JobProgress) -> Result<GeneratedLine, GestureError>;
    /// The skeleton its clips use.
    fn skeleton(&self) -> &Skeleton;
}

/// Default Savitzky–Golay post-filter of our models: window 21 frames, order 4 (spec §c.14).
pub use persona_gestor_model::DEFAULT_SMOOTHING;

/// A gesture model (ours or the authors' released one) with its fitted motion pipeline.
pub struct ModelEngine {
    model: Box<dyn GestureGenerator>,
    pipeline: MotionPipeline,
    smoothing: Option<(usize, usize)>,
}

impl std::fmt::Debug for ModelEngine {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ModelEngine").field("model", &self.model).field("channels", &self.pipeline.dim()).finish_non_exhaustive()
    }
}

impl ModelEngine {
    /// Pairs a model with the pipeline its features were fitted with; smoothing starts at the
    /// model's own default.
    pub fn new(model: impl GestureGenerator + 'static, pipeline: MotionPipeline) -> Result<Self, GestureError> {
        Self::from_boxed(Box::new(model), pipeline)
    }

    /// [`new`](Self::new) for a model already boxed (what [`open_generator`] returns).
    pub fn from_boxed(model: Box<dyn GestureGenerator>, pipeline: MotionPipeline) -> Result<Self, GestureError> {
        let d = model.motion_channels();
        if d != pipeline.dim() {
            return Err(GestureError::Model(format!("model has {d} channels, pipeline {}", pipeline.dim())));
        }
        let smoothing = model.default_smoothing();
        Ok(Self { model, pipeline, smoothing })
    }

    /// Savitzky–Golay smoothing of generated features (`window`, `order`), `None` for raw
    /// output.
    pub fn with_smoothing(mut self, smoothing: Option<(usize, usize)>) -> Self {
        self.smoothing = smoothing;
        self
    }

    /// Loads a checkpoint of either family (ours: `<weights>` + `.json`; the authors': a
    /// `.ckpt` or its safetensors export) and the motion pipeline `<weights>.pipeline.json`
    /// beside it. `wavlm` is the HF WavLM folder for models that need one and lack it.
    pub fn load(weights: &Path, wavlm: Option<&Path>, device: burn::tensor::Device) -> Result<Self, GestureError> {
        let model = open_generator(weights, wavlm, device)?;
        let pipeline = MotionPipeline::load(&weights.with_extension("pipeline.json")).map_err(|e| GestureError::Motion(e.to_string()))?;
        Self::from_boxed(model, pipeline)
    }
}

impl GestureEngine for ModelEngine {
    fn generate(&self, request: &EngineRequest, progress: &JobProgress) -> Result<GeneratedLine, GestureError> {
        let start = Instant::now();
        let wave = request.line.decode()?;
        let kind = SamplerKind::Ddim { steps: request.steps, eta: request.eta, grid: TimestepGrid::Trailing };
        let mut feats = self.model.generate_with(&wave, SamplerOptions::new(kind), request.seed, &mut |e| {
            if progress.step(e.index + 1, e.total) { std::ops::ControlFlow::Continue(()) } else { std::ops::ControlFlow::Break(()) }
        })?;
        if let Some((w, o)) = self.smoothing {
            persona_gestor_motion::filter::savgol_smooth(&mut feats.data, feats.channels, w, o);
        }
        let mut clip = MotionClip::from_features(&self.pipeline, &feats.data).map_err(|e| GestureError::Motion(e.to_string()))?;
        if request.foot_lock {
            bake_foot_lock(&mut clip);
        }
        Ok(GeneratedLine { clip, audio: wave.into_samples().into(), compute: start.elapsed() })
    }

    fn skeleton(&self) -> &Skeleton {
        &self.pipeline.skeleton
    }
}

/// Runs the motion crate's foot lock over a whole clip (only leg rotations change).
pub fn bake_foot_lock(clip: &mut MotionClip) {
    let Some(legs) = find_legs(&clip.skeleton) else { return };
    let poses = clip.to_poses(Default::default());
    let locked = foot_lock(&clip.skeleton, &poses, &legs, clip.fps, &ContactConfig::default(), 2);
    for (frame, pose) in clip.frames.iter_mut().zip(locked) {
        for leg in &legs {
            for j in [leg.hip, leg.knee, leg.ankle] {
                frame.rotations[j] = pose.rotations[j];
            }
        }
    }
}

/// A model-free engine: arm and head beats at 2 Hz on the canonical skeleton, the length of
/// the audio, after `steps` sleeps of `step_time` (so tests can make it slow). It checks
/// cancellation between "steps" exactly like the real engine.
#[derive(Debug, Clone)]
pub struct StubEngine {
    /// The skeleton its clips use (the canonical humanoid without fingers by default).
    pub skeleton: Skeleton,
    /// Simulated denoising steps.
    pub steps: usize,
    /// Time per simulated step.
    pub step_time: Duration,
    /// Forward velocity of the root, metres per second (for root-motion tests).
    pub walk_speed: f64,
    /// Yaw rate, radians per second.
    pub turn_rate: f64,
}

impl Default for StubEngine {
    fn default() -> Self {
        Self { skeleton: Skeleton::canonical_humanoid(false), steps: 4, step_time: Duration::from_millis(1), walk_speed: 0.0, turn_rate: 0.0 }
    }
}

impl GestureEngine for StubEngine {
    fn generate(&self, request: &EngineRequest, progress: &JobProgress) -> Result<GeneratedLine, GestureError> {
        let start = Instant::now();
        let wave = request.line.decode()?;
        for i in 0..self.steps {
            std::thread::sleep(self.step_time);
            if !progress.step(i + 1, self.steps) {
                return Err(GestureError::Cancelled);
            }
        }
        let fps = 20.0;
        let frames = ((wave.seconds() * fps).round() as usize).max(1);
        let s = &self.skeleton;
        let arm = s.index("RightArm");
        let left = s.index("LeftArm");
        let head = s.index("Head");
        let rest = s.rest_pose();
        let clip_frames = (0..frames)
            .map(|t| {
                let phase = 2.0 * std::f64::consts::PI * 2.0 * t as f64 / fps + request.seed as f64;
                let mut rotations = rest.rotations.clone();
                if let Some(a) = arm {
                    rotations[a] = Quat::about(2, 0.9 + 0.3 * phase.sin());
                }
                if let Some(l) = left {
                    rotations[l] = Quat::about(2, -1.2);
                }
                if let Some(h) = head {
                    rotations[h] = Quat::about(0, 0.1 * phase.cos());
                }
                persona_gestor_motion::ClipFrame {
                    rotations,
                    root_height: rest.translations[0][1],
                    velocity: [0.0, self.walk_speed / fps],
                    yaw_rate: self.turn_rate / fps,
                }
            })
            .collect();
        let clip = MotionClip { skeleton: s.clone(), fps, frames: clip_frames };
        Ok(GeneratedLine { clip, audio: wave.into_samples().into(), compute: start.elapsed() })
    }

    fn skeleton(&self) -> &Skeleton {
        &self.skeleton
    }
}
