//! What runs inside a generation task: the [`GestureEngine`] trait, the real engine around
//! the model and its motion pipeline, where the engine comes from, and its asynchronous
//! loading behind [`EngineStatus`].

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};

use bevy::prelude::*;
use persona_gestor_model::sampler::{SamplerKind, SamplerOptions};
use persona_gestor_model::schedule::TimestepGrid;
use persona_gestor_model::{
    CancelToken, ChunkPlan, GestureGenerator, GestureModel, SmoothedBatch, SmoothedStream, WeightPrecision,
    open_generator_with_student,
};
use persona_gestor_motion::clip::ClipDecoder;
use persona_gestor_motion::contact::{ContactConfig, Leg, estimate_floor, find_legs, foot_lock, world_positions};
use persona_gestor_motion::{ClipFrame, MotionClip, MotionPipeline, Skeleton};

use crate::dialogue::DialogueClip;
use crate::error::GestureError;

/// Everything a job needs, fixed when it starts.
#[derive(Debug, Clone)]
pub struct EngineRequest {
    /// The line's audio.
    pub audio: Arc<DialogueClip>,
    /// Noise seed.
    pub seed: u64,
    /// DDIM steps.
    pub steps: usize,
    /// The timesteps they visit (a distilled student keeps its own grid); `None`: the model's
    /// own grid for that many steps ([`GestureGenerator::grid_for_steps`]).
    pub grid: Option<TimestepGrid>,
    /// DDIM η.
    pub eta: f64,
    /// Bake a foot lock into the clip (needs the whole line, so such a line starts playing
    /// only once it is complete).
    pub foot_lock: bool,
    /// How the line is cut into chunks.
    pub chunks: ChunkPlan,
}

/// Progress shared between a task and the ECS (read by the debug panel).
#[derive(Debug, Default)]
pub struct JobProgress {
    /// Cancellation flag.
    pub cancel: CancelToken,
    /// Denoising updates done.
    pub steps_done: AtomicUsize,
    /// Frames of the line handed to playback.
    pub frames_done: AtomicUsize,
    /// Frames of the line.
    pub frames_total: AtomicUsize,
}

impl JobProgress {
    /// Records one finished denoising update; returns whether to go on.
    pub fn step(&self) -> bool {
        self.steps_done.fetch_add(1, Ordering::Relaxed);
        !self.cancel.is_cancelled()
    }

    /// Whether the job should stop.
    pub fn is_cancelled(&self) -> bool {
        self.cancel.is_cancelled()
    }
}

/// Frames of a line that became final, in order. The first chunk of a line starts its
/// playback.
#[derive(Debug, Clone, PartialEq)]
pub struct LineChunk {
    /// Frames of the whole line.
    pub total_frames: usize,
    /// Frame rate of the clip.
    pub fps: f64,
    /// The next frames.
    pub frames: Vec<ClipFrame>,
}

/// Turns dialogue lines into motion, chunk by chunk. The plugin's worker threads call it: one
/// [`LineStream`] per line, and they interleave the lines' chunks so that every line's next
/// chunk is ready before its playback needs it.
pub trait GestureEngine: Send + Sync + 'static {
    /// Starts a line (cheap work only: the chunks do the generating).
    fn start<'a>(&'a self, request: &EngineRequest) -> Result<Box<dyn LineStream + 'a>, GestureError>;
    /// Starts lines that arrived together as one batch, if the engine can run them through
    /// its network at once (the workers only batch requests with the same steps, η and chunk
    /// plan). `None`: they are started one by one.
    fn start_batch<'a>(
        &'a self,
        _requests: &[EngineRequest],
    ) -> Option<Result<Box<dyn BatchLines + 'a>, GestureError>> {
        None
    }
    /// The skeleton its clips use.
    fn skeleton(&self) -> &Skeleton;
}

/// Several lines generated together, each getting exactly what it would get alone.
pub trait BatchLines {
    /// Frames of each line.
    fn total_frames(&self) -> Vec<usize>;
    /// Frame rate of the clips.
    fn fps(&self) -> f64;
    /// Generates the next chunk of every line (`None` for a line with no new frame). Stops
    /// early with [`GestureError::Cancelled`] when every line's progress is cancelled.
    fn next_chunks(&mut self, progress: &[&JobProgress]) -> Result<Vec<Option<LineChunk>>, GestureError>;
    /// Whether every line is complete.
    fn is_done(&self) -> bool;
}

/// One line being generated. Chunks come in order and hold `total_frames` frames in all.
pub trait LineStream {
    /// Frames of the whole line.
    fn total_frames(&self) -> usize;
    /// Frame rate of the clip.
    fn fps(&self) -> f64;
    /// Generates the next chunk, `None` once the line is complete. Must check `progress`
    /// between expensive steps and return [`GestureError::Cancelled`] when asked.
    fn next_chunk(&mut self, progress: &JobProgress) -> Result<Option<LineChunk>, GestureError>;
}

/// A gesture model (ours or the authors' released one) with its fitted motion pipeline.
pub struct ModelEngine {
    model: Box<dyn GestureGenerator>,
    pipeline: MotionPipeline,
    smoothing: Option<(usize, usize)>,
}

impl std::fmt::Debug for ModelEngine {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ModelEngine")
            .field("model", &self.model)
            .field("channels", &self.pipeline.dim())
            .finish_non_exhaustive()
    }
}

/// The bundled demo checkpoint: weights, config and motion pipeline, embedded in the binary.
#[cfg(feature = "bundled-model")]
mod bundled {
    pub const WEIGHTS: &[u8] = include_bytes!("../../assets/demo/persona_gestor_demo.safetensors");
    pub const CONFIG: &str = include_str!("../../assets/demo/persona_gestor_demo.json");
    pub const PIPELINE: &str = include_str!("../../assets/demo/persona_gestor_demo.pipeline.json");
    /// Its distilled student (2 guided steps where the checkpoint takes 4; see
    /// docs/model-card.md).
    pub const STUDENT_WEIGHTS: &[u8] = include_bytes!("../../assets/demo/persona_gestor_demo.distilled.safetensors");
    pub const STUDENT_CONFIG: &str = include_str!("../../assets/demo/persona_gestor_demo.distilled.json");
}

impl ModelEngine {
    /// Pairs a model with the pipeline its features were fitted with; smoothing starts at the
    /// model's own default.
    pub fn new(model: impl GestureGenerator + 'static, pipeline: MotionPipeline) -> Result<Self, GestureError> {
        Self::from_boxed(Box::new(model), pipeline)
    }

    /// [`new`](Self::new) for a model already boxed (what [`persona_gestor_model::open_generator`] returns).
    pub fn from_boxed(model: Box<dyn GestureGenerator>, pipeline: MotionPipeline) -> Result<Self, GestureError> {
        let d = model.motion_channels();
        if d != pipeline.dim() {
            return Err(GestureError::Model(format!("model has {d} channels, pipeline {}", pipeline.dim())));
        }
        pipeline.validate().map_err(GestureError::Motion)?;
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
    /// beside it, with the distilled student beside it if there is one (see
    /// [`open_generator_with_student`]). `wavlm` is the HF WavLM folder for models that need
    /// one and lack it.
    pub fn load(
        weights: &std::path::Path,
        wavlm: Option<&std::path::Path>,
        device: burn::tensor::Device,
    ) -> Result<Self, GestureError> {
        let model = open_generator_with_student(weights, wavlm, device)?;
        let pipeline = MotionPipeline::load(&weights.with_extension("pipeline.json"))?;
        Self::from_boxed(model, pipeline)
    }

    /// The bundled demo checkpoint (embedded with the `bundled-model` feature), with its
    /// distilled student for the step count it was trained for (as
    /// [`open_generator_with_student`] pairs a checkpoint file with the student beside it;
    /// `PERSONA_GESTOR_STUDENT=off` leaves it out).
    #[cfg(feature = "bundled-model")]
    pub fn bundled(device: burn::tensor::Device) -> Result<Self, GestureError> {
        let teacher = GestureModel::from_bytes(
            bundled::WEIGHTS.to_vec(),
            bundled::CONFIG,
            "bundled demo checkpoint",
            device.clone(),
        )?;
        let pipeline = MotionPipeline::from_json(bundled::PIPELINE)?;
        if !persona_gestor_model::students_enabled() {
            return Self::new(teacher, pipeline);
        }
        let student = GestureModel::from_bytes(
            bundled::STUDENT_WEIGHTS.to_vec(),
            bundled::STUDENT_CONFIG,
            "bundled demo student",
            device,
        )?;
        Self::new(
            persona_gestor_model::WithStudent::new(
                Box::new(teacher),
                student,
                persona_gestor_model::STUDENT_MAX_STEPS,
            )?,
            pipeline,
        )
    }

    /// A checkpoint of ours loaded as an asset.
    pub fn from_checkpoint(
        checkpoint: &crate::checkpoint::GestureCheckpoint,
        device: burn::tensor::Device,
    ) -> Result<Self, GestureError> {
        Self::from_parts(
            checkpoint.weights.to_vec(),
            &checkpoint.config,
            &checkpoint.pipeline,
            &checkpoint.name,
            device,
        )
    }

    fn from_parts(
        weights: Vec<u8>,
        config: &str,
        pipeline: &str,
        name: &str,
        device: burn::tensor::Device,
    ) -> Result<Self, GestureError> {
        let model = GestureModel::from_bytes(weights, config, name, device)?;
        Self::new(model, MotionPipeline::from_json(pipeline)?)
    }

    /// The motion pipeline.
    pub fn pipeline(&self) -> &MotionPipeline {
        &self.pipeline
    }

    /// The model's CPU step weights in `precision` (see
    /// [`GestureModel::with_weights`]; the released family and wgpu keep theirs).
    pub fn with_weights(mut self, precision: WeightPrecision) -> Self {
        self.model.set_weights(precision);
        self
    }

    /// [`with_weights`](Self::with_weights) where `weights` says so, else as loaded.
    pub(crate) fn holding(self, weights: Option<WeightPrecision>) -> Self {
        match weights {
            Some(p) => self.with_weights(p),
            None => self,
        }
    }
}

impl ModelEngine {
    /// A request's DDIM run: at least one step, on the grid it names or the model's own.
    fn sampler(&self, request: &EngineRequest) -> SamplerKind {
        let steps = request.steps.max(1);
        SamplerKind::Ddim {
            steps,
            eta: request.eta,
            grid: request.grid.unwrap_or_else(|| self.model.grid_for_steps(steps)),
        }
    }
}

impl GestureEngine for ModelEngine {
    fn start<'a>(&'a self, request: &EngineRequest) -> Result<Box<dyn LineStream + 'a>, GestureError> {
        let kind = self.sampler(request);
        let stream = self.model.stream(&request.audio.model_input, SamplerOptions::new(kind), request.seed)?;
        // A foot-locked line needs all its frames before the lock: one chunk.
        let plan = if request.foot_lock { ChunkPlan::whole() } else { request.chunks };
        let smoothed = SmoothedStream::new(stream, self.model.motion_channels(), self.smoothing, plan);
        Ok(Box::new(ModelLine {
            smoothed,
            decoder: ClipDecoder::new(&self.pipeline),
            pipeline: &self.pipeline,
            foot_lock: request.foot_lock,
            done: 0,
        }))
    }

    fn start_batch<'a>(&'a self, requests: &[EngineRequest]) -> Option<Result<Box<dyn BatchLines + 'a>, GestureError>> {
        let first = requests.first()?;
        if requests.iter().any(|r| {
            r.foot_lock
                || r.steps != first.steps
                || r.grid != first.grid
                || r.eta != first.eta
                || r.chunks != first.chunks
        }) {
            return None;
        }
        let kind = self.sampler(first);
        let items: Vec<(&persona_gestor_model::audio::Waveform, u64)> =
            requests.iter().map(|r| (&*r.audio.model_input, r.seed)).collect();
        let stream = match self.model.stream_batch(&items, SamplerOptions::new(kind))? {
            Ok(s) => s,
            Err(e) => return Some(Err(e.into())),
        };
        let smoothed = SmoothedBatch::new(stream, self.model.motion_channels(), self.smoothing, first.chunks);
        let decoders = requests.iter().map(|_| ClipDecoder::new(&self.pipeline)).collect();
        Some(Ok(Box::new(ModelBatch { smoothed, decoders, pipeline: &self.pipeline })))
    }

    fn skeleton(&self) -> &Skeleton {
        &self.pipeline.skeleton
    }
}

/// Lines of a [`ModelEngine`] run as one batch.
struct ModelBatch<'a> {
    smoothed: SmoothedBatch<'a>,
    decoders: Vec<ClipDecoder<'a>>,
    pipeline: &'a MotionPipeline,
}

impl BatchLines for ModelBatch<'_> {
    fn total_frames(&self) -> Vec<usize> {
        self.smoothed.lengths().to_vec()
    }

    fn fps(&self) -> f64 {
        self.pipeline.config.fps
    }

    fn next_chunks(&mut self, progress: &[&JobProgress]) -> Result<Vec<Option<LineChunk>>, GestureError> {
        let mut on_step = |_: &persona_gestor_model::sampler::StepEvent<'_>| {
            let live = progress.iter().map(|p| p.step()).fold(false, |a, b| a | b);
            if live { std::ops::ControlFlow::Continue(()) } else { std::ops::ControlFlow::Break(()) }
        };
        let totals = self.smoothed.lengths().to_vec();
        let before = self.smoothed.emitted().to_vec();
        let fps = self.fps();
        let chunks = self.smoothed.next_chunk(&mut on_step)?;
        chunks
            .into_iter()
            .enumerate()
            .map(|(b, c)| {
                if let Some(i) = c.data.iter().position(|v| !v.is_finite()) {
                    return Err(GestureError::NonFinite { frame: before[b] + i / c.channels.max(1) });
                }
                let decoder = &mut self.decoders[b];
                let mut frames = decoder.push(&c.data)?;
                if before[b] + c.frames >= totals[b] {
                    frames.extend(decoder.finish());
                }
                Ok((!frames.is_empty()).then(|| LineChunk { total_frames: totals[b], fps, frames }))
            })
            .collect()
    }

    fn is_done(&self) -> bool {
        self.smoothed.is_done()
    }
}

/// A line of a [`ModelEngine`]: the streamed sampler, its post-filter and the feature decoder.
struct ModelLine<'a> {
    smoothed: SmoothedStream<'a>,
    decoder: ClipDecoder<'a>,
    pipeline: &'a MotionPipeline,
    foot_lock: bool,
    done: usize,
}

impl LineStream for ModelLine<'_> {
    fn total_frames(&self) -> usize {
        self.smoothed.total_frames()
    }

    fn fps(&self) -> f64 {
        self.pipeline.config.fps
    }

    fn next_chunk(&mut self, progress: &JobProgress) -> Result<Option<LineChunk>, GestureError> {
        let mut on_step = |_: &persona_gestor_model::sampler::StepEvent<'_>| {
            if progress.step() { std::ops::ControlFlow::Continue(()) } else { std::ops::ControlFlow::Break(()) }
        };
        let total = self.smoothed.total_frames();
        let fps = self.fps();
        loop {
            let Some(chunk) = self.smoothed.next_chunk(&mut on_step)? else { return Ok(None) };
            if let Some(i) = chunk.data.iter().position(|v| !v.is_finite()) {
                return Err(GestureError::NonFinite { frame: self.done + i / chunk.channels.max(1) });
            }
            self.done += chunk.frames;
            let mut frames = self.decoder.push(&chunk.data)?;
            if self.smoothed.is_done() {
                frames.extend(self.decoder.finish());
            }
            if self.foot_lock {
                frames = bake_foot_lock(&self.pipeline.skeleton, fps, frames);
            }
            // The decoder holds frame 0 back for one row; a chunk can come out empty.
            if !frames.is_empty() {
                return Ok(Some(LineChunk { total_frames: total, fps, frames }));
            }
        }
    }
}

/// Runs the motion crate's foot lock over a whole clip (only leg rotations change).
pub fn bake_foot_lock(skeleton: &Skeleton, fps: f64, frames: Vec<ClipFrame>) -> Vec<ClipFrame> {
    let mut clip = MotionClip { skeleton: skeleton.clone(), fps, frames };
    let Some(legs) = find_legs(&clip.skeleton) else { return clip.frames };
    let poses = clip.to_poses(Default::default());
    let locked = foot_lock(&clip.skeleton, &poses, &legs, clip.fps, &ContactConfig::default(), 2);
    for (frame, pose) in clip.frames.iter_mut().zip(locked) {
        for leg in &legs {
            for j in [leg.hip, leg.knee, leg.ankle] {
                frame.rotations[j] = pose.rotations[j];
            }
        }
    }
    clip.frames
}

/// The legs of a clip's skeleton and the floor its feet stand on (for the skate check).
#[derive(Debug, Clone, PartialEq)]
pub struct FeetInfo {
    /// Left and right leg chains.
    pub legs: [Leg; 2],
    /// Floor height in skeleton units.
    pub floor: f64,
}

/// Finds the legs and estimates the floor from the frames of a line's first chunk.
pub fn analyse_feet(skeleton: &Skeleton, fps: f64, frames: &[ClipFrame]) -> Option<FeetInfo> {
    let legs = find_legs(skeleton)?;
    let clip = MotionClip { skeleton: skeleton.clone(), fps, frames: frames.to_vec() };
    let pos = world_positions(skeleton, &clip.to_poses(Default::default()));
    let floor = estimate_floor(&pos, &legs);
    Some(FeetInfo { legs, floor })
}

/// The device a checkpoint runs on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Reflect)]
#[non_exhaustive]
pub enum ComputeDevice {
    /// burn's CPU backend (flex), on the plugin's worker threads.
    #[default]
    Cpu,
    /// The GPU through burn's wgpu backend (the `wgpu` feature).
    #[cfg(feature = "wgpu")]
    Wgpu,
}

impl ComputeDevice {
    /// The burn device.
    pub fn device(self) -> burn::tensor::Device {
        match self {
            Self::Cpu => burn::tensor::Device::flex(),
            #[cfg(feature = "wgpu")]
            Self::Wgpu => burn::tensor::Device::wgpu(Default::default()),
        }
    }
}

/// Where the engine comes from.
#[derive(Clone)]
#[non_exhaustive]
pub enum EngineSource {
    /// The demo checkpoint embedded in the binary (the default, with the `bundled-model`
    /// feature): the real model, working with no file to ship.
    #[cfg(feature = "bundled-model")]
    Bundled,
    /// A checkpoint with `<weights>.pipeline.json` beside it: one of ours (`<weights>` with its
    /// `.json` config) or the authors' released model (their `.ckpt`, or the safetensors that
    /// `tools/export_released.py` writes); the kind is told from the file.
    Checkpoint {
        /// The weights file.
        weights: PathBuf,
        /// HF WavLM folder, for checkpoints that use WavLM.
        wavlm: Option<PathBuf>,
    },
    /// A checkpoint of ours in the game's asset folder, loaded through the `AssetServer`: the
    /// asset path of its `.safetensors`, with `.json` and `.pipeline.json` beside it (see
    /// [`GestureCheckpoint`](crate::checkpoint::GestureCheckpoint)). Needs `AssetPlugin`.
    Asset(String),
    /// Any engine (a test engine, a remote service, a custom model).
    Custom(Arc<dyn GestureEngine>),
}

impl Default for EngineSource {
    fn default() -> Self {
        #[cfg(feature = "bundled-model")]
        return Self::Bundled;
        #[cfg(not(feature = "bundled-model"))]
        Self::Checkpoint { weights: PathBuf::from("assets/demo/persona_gestor_demo.safetensors"), wavlm: None }
    }
}

impl std::fmt::Debug for EngineSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            #[cfg(feature = "bundled-model")]
            Self::Bundled => f.write_str("Bundled"),
            Self::Checkpoint { weights, .. } => write!(f, "Checkpoint({})", weights.display()),
            Self::Asset(path) => write!(f, "Asset({path})"),
            Self::Custom(_) => f.write_str("Custom"),
        }
    }
}

impl EngineSource {
    /// Builds the engine (slow for checkpoints: run it off the frame).
    pub fn open(&self, device: ComputeDevice) -> Result<Arc<dyn GestureEngine>, GestureError> {
        self.open_with_weights(device, None)
    }

    /// [`open`](Self::open) with the model's CPU step weights in `weights` (`None`: f32, or
    /// what `PERSONA_GESTOR_WEIGHTS` says); a custom engine is as it was made.
    pub fn open_with_weights(
        &self,
        device: ComputeDevice,
        weights: Option<WeightPrecision>,
    ) -> Result<Arc<dyn GestureEngine>, GestureError> {
        match self {
            #[cfg(feature = "bundled-model")]
            Self::Bundled => Ok(Arc::new(ModelEngine::bundled(device.device())?.holding(weights))),
            Self::Checkpoint { weights: path, wavlm } => {
                Ok(Arc::new(ModelEngine::load(path, wavlm.as_deref(), device.device())?.holding(weights)))
            }
            Self::Asset(path) => Err(GestureError::EngineUnavailable(format!(
                "{path}: a checkpoint asset loads through the AssetServer (add AssetPlugin)"
            ))),
            Self::Custom(e) => Ok(e.clone()),
        }
    }
}

/// Whether the engine can take lines yet.
#[derive(Resource, Debug, Clone, PartialEq, Eq, Default)]
#[non_exhaustive]
pub enum EngineStatus {
    /// Loading on a task; requests wait.
    #[default]
    Loading,
    /// Ready: lines are generated.
    Ready,
    /// Loading failed: every request fails with [`GestureError::EngineUnavailable`].
    Failed(String),
}

/// The engine's status changed (sent once when loading ends, either way).
#[derive(Message, Debug, Clone, PartialEq, Eq)]
pub struct EngineStatusChanged(pub EngineStatus);

/// The engine's skeleton (what clips and rigs are mapped against).
#[derive(Resource, Debug, Clone)]
pub struct ModelSkeleton(pub Skeleton);

/// The engine every job runs, and the thread pool its tensor maths runs on (the global rayon
/// pool when `None`).
#[derive(Resource, Clone)]
pub struct EngineHandle {
    /// The engine.
    pub engine: Arc<dyn GestureEngine>,
    /// Dedicated worker threads for the model's maths.
    pub threads: Option<Arc<rayon::ThreadPool>>,
}

impl std::fmt::Debug for EngineHandle {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("EngineHandle")
            .field("threads", &self.threads.as_ref().map(|t| t.current_num_threads()))
            .finish_non_exhaustive()
    }
}
