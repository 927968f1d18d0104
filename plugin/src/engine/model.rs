//! The real engine: a gesture model (ours or the authors' released one) with the motion
//! pipeline its features were fitted with, and the bundled demo checkpoint embedded in the
//! binary.

use std::task::Poll;

use persona_gestor_model::sampler::{SamplerKind, SamplerOptions};
use persona_gestor_model::steering::{SettlePauses, Steer};
use persona_gestor_model::{
    ChunkPlan, GestureGenerator, GestureModel, ModelOptions, SmoothedBatch, SmoothedStream, WeightPrecision,
    open_generator_with_student,
};
use persona_gestor_motion::MotionPipeline;
use persona_gestor_motion::Skeleton;
use persona_gestor_motion::clip::ClipDecoder;
use persona_gestor_motion::cue::cue_spans;

use crate::engine::traits::{BatchLines, EngineRequest, GestureEngine, JobProgress, LineChunk, LineStream, unsliced};
use crate::error::GestureError;
use crate::foot::bake_foot_lock;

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
    #[cfg(not(feature = "bundled-bf16"))]
    pub const WEIGHTS: &[u8] = include_bytes!("../../../assets/demo/persona_gestor_demo.safetensors");
    /// Rounded to bf16 by build.rs.
    #[cfg(feature = "bundled-bf16")]
    pub const WEIGHTS: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/persona_gestor_demo.bf16.safetensors"));
    pub const CONFIG: &str = include_str!("../../../assets/demo/persona_gestor_demo.json");
    pub const PIPELINE: &str = include_str!("../../../assets/demo/persona_gestor_demo.pipeline.json");
    /// Its distilled student (2 guided steps where the checkpoint takes 4; see
    /// docs/model-card.md).
    #[cfg(feature = "bundled-student")]
    pub const STUDENT_WEIGHTS: &[u8] = include_bytes!("../../../assets/demo/persona_gestor_demo.distilled.safetensors");
    #[cfg(feature = "bundled-student")]
    pub const STUDENT_CONFIG: &str = include_str!("../../../assets/demo/persona_gestor_demo.distilled.json");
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
    /// [`open_generator_with_student`]), run as `options` say. `wavlm` is the HF WavLM folder
    /// for models that need one and lack it.
    pub fn load(
        weights: &std::path::Path,
        wavlm: Option<&std::path::Path>,
        device: burn::tensor::Device,
        options: &ModelOptions,
    ) -> Result<Self, GestureError> {
        let model = open_generator_with_student(weights, wavlm, device, options)?;
        let pipeline = MotionPipeline::load(&weights.with_extension("pipeline.json"))?;
        Self::from_boxed(model, pipeline)
    }

    /// The bundled demo checkpoint (embedded with the `bundled-model` feature), with its
    /// distilled student for the step count it was trained for (as
    /// [`open_generator_with_student`] pairs a checkpoint file with the student beside it;
    /// `options.student` off, or a build without the `bundled-student` feature, leaves it
    /// out), run as `options` say.
    #[cfg(feature = "bundled-model")]
    pub fn bundled(device: burn::tensor::Device, options: &ModelOptions) -> Result<Self, GestureError> {
        let teacher = GestureModel::from_bytes(
            bundled::WEIGHTS.to_vec(),
            bundled::CONFIG,
            "bundled demo checkpoint",
            device.clone(),
        )?
        .with_options(options);
        let pipeline = MotionPipeline::from_json(bundled::PIPELINE)?;
        if !options.student {
            return Self::new(teacher, pipeline);
        }
        Self::with_bundled_student(teacher, pipeline, device, options)
    }

    /// The checkpoint with the embedded student for the steps it was trained for.
    #[cfg(feature = "bundled-student")]
    fn with_bundled_student(
        teacher: GestureModel,
        pipeline: MotionPipeline,
        device: burn::tensor::Device,
        options: &ModelOptions,
    ) -> Result<Self, GestureError> {
        let student = GestureModel::from_bytes(
            bundled::STUDENT_WEIGHTS.to_vec(),
            bundled::STUDENT_CONFIG,
            "bundled demo student",
            device,
        )?
        .with_options(options);
        Self::new(
            persona_gestor_model::WithStudent::new(
                Box::new(teacher),
                student,
                persona_gestor_model::STUDENT_MAX_STEPS,
            )?,
            pipeline,
        )
    }

    /// Built without the student: the checkpoint alone.
    #[cfg(all(feature = "bundled-model", not(feature = "bundled-student")))]
    fn with_bundled_student(
        teacher: GestureModel,
        pipeline: MotionPipeline,
        _device: burn::tensor::Device,
        _options: &ModelOptions,
    ) -> Result<Self, GestureError> {
        Self::new(teacher, pipeline)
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
    /// [`GestureModel::with_weights`]; on wgpu the weights stay as they are).
    pub fn with_weights(mut self, precision: WeightPrecision) -> Self {
        self.model.set_weights(precision);
        self
    }

    /// The model's CPU kernels and step weights as `options` say (see
    /// [`GestureModel::with_options`]; on wgpu the weights stay as they are).
    pub fn with_options(mut self, options: &ModelOptions) -> Self {
        self.model.set_options(options);
        self
    }
}

impl ModelEngine {
    /// The steering of a request: rest in its pauses (if asked), then its cues, which win
    /// where they overlap a pause.
    fn steer(&self, request: &EngineRequest) -> Result<Steer, GestureError> {
        let wave = &request.audio.model_input;
        let frames = self.model.frames_for_wave(wave);
        let mut spans = if request.settle_pauses {
            SettlePauses::default().spans(&self.pipeline, wave.samples(), frames)?
        } else {
            Vec::new()
        };
        if !request.cues.is_empty() {
            spans.extend(cue_spans(&self.pipeline, &request.cues, frames, request.word_times.as_deref())?);
        }
        Ok(Steer::new(spans))
    }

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
        let steer = self.steer(request)?;
        let stream =
            self.model.stream_steered(&request.audio.model_input, SamplerOptions::new(kind), request.seed, &steer)?;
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
        // A line whose cues cannot be played fails alone: the lines start one by one.
        let steer = requests.iter().map(|r| self.steer(r)).collect::<Result<Vec<_>, _>>().ok()?;
        let stream = match self.model.stream_batch_steered(&items, SamplerOptions::new(kind), &steer)? {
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
        unsliced(self.poll_chunks(progress, &mut || true)?)
    }

    fn poll_chunks(
        &mut self,
        progress: &[&JobProgress],
        go_on: &mut dyn FnMut() -> bool,
    ) -> Result<Poll<Vec<Option<LineChunk>>>, GestureError> {
        let mut on_step = |_: &persona_gestor_model::sampler::StepEvent<'_>| {
            let live = progress.iter().map(|p| p.step()).fold(false, |a, b| a | b);
            if live { std::ops::ControlFlow::Continue(()) } else { std::ops::ControlFlow::Break(()) }
        };
        let totals = self.smoothed.lengths().to_vec();
        let before = self.smoothed.emitted().to_vec();
        let fps = self.fps();
        let Poll::Ready(chunks) = self.smoothed.poll_chunk(&mut on_step, go_on)? else { return Ok(Poll::Pending) };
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
            .collect::<Result<_, _>>()
            .map(Poll::Ready)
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
        unsliced(self.poll_chunk(progress, &mut || true)?)
    }

    fn poll_chunk(
        &mut self,
        progress: &JobProgress,
        go_on: &mut dyn FnMut() -> bool,
    ) -> Result<Poll<Option<LineChunk>>, GestureError> {
        let mut on_step = |_: &persona_gestor_model::sampler::StepEvent<'_>| {
            if progress.step() { std::ops::ControlFlow::Continue(()) } else { std::ops::ControlFlow::Break(()) }
        };
        let total = self.smoothed.total_frames();
        let fps = self.fps();
        loop {
            let chunk = match self.smoothed.poll_chunk(&mut on_step, go_on)? {
                Poll::Ready(Some(chunk)) => chunk,
                Poll::Ready(None) => return Ok(Poll::Ready(None)),
                Poll::Pending => return Ok(Poll::Pending),
            };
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
                return Ok(Poll::Ready(Some(LineChunk { total_frames: total, fps, frames })));
            }
        }
    }
}
