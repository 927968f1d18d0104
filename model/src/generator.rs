//! Opening a checkpoint as a [`GestureGenerator`] of whichever family it holds
//! ([`open_generator`]), paired with its distilled student ([`WithStudent`]), and
//! [`GestureModel`]'s side of that interface.

use std::path::{Path, PathBuf};

use burn::tensor::Device;

use crate::audio::Waveform;
use crate::error::{ModelError, Result};
use crate::gemm::WeightPrecision;
use crate::gesture_model::{GestureModel, SamplerOptions};
use crate::options::ModelOptions;
use crate::released::{ReleasedModel, is_released};
use crate::sampler::SamplerKind;
use crate::schedule::TimestepGrid;
use crate::steering::Steer;
use crate::stream::{BatchStream, FeatureStream, SingleLine};

pub use crate::gesture_generator::{GestureGenerator, OFFLINE_CHUNK};
pub use crate::net::DEFAULT_SMOOTHING;

impl GestureGenerator for GestureModel {
    fn motion_channels(&self) -> usize {
        self.net().config().motion_channels
    }

    fn set_weights(&mut self, precision: WeightPrecision) {
        self.hold_weights(precision);
    }

    fn set_options(&mut self, options: &ModelOptions) {
        self.hold_options(options);
    }

    fn fps(&self) -> f64 {
        self.net().config().fps
    }

    fn min_seconds(&self) -> f64 {
        self.net().config().min_seconds()
    }

    /// The checkpoint's own filter ([`PersonaGestorConfig::smoothing`](crate::net::PersonaGestorConfig::smoothing)):
    /// it removes the frame-to-frame jitter of a small, briefly trained denoiser. (The released
    /// large models were evaluated without one, so [`ReleasedModel`] keeps `None`.)
    fn default_smoothing(&self) -> Option<(usize, usize)> {
        self.net().config().smoothing
    }

    fn grid_for_steps(&self, steps: usize) -> TimestepGrid {
        TimestepGrid::for_steps(steps, self.net().config().few_step_grid)
    }

    fn stream_steered<'a>(
        &'a self,
        wave: &Waveform,
        options: SamplerOptions,
        seed: u64,
        steer: &Steer,
    ) -> Result<Box<dyn FeatureStream + 'a>> {
        let stream = GestureModel::stream_batch_steered(self, &[(wave, seed)], options, vec![steer.clone()])?;
        Ok(Box::new(SingleLine(stream)))
    }

    fn stream_batch_steered<'a>(
        &'a self,
        items: &[(&Waveform, u64)],
        options: SamplerOptions,
        steer: &[Steer],
    ) -> Option<Result<Box<dyn BatchStream + 'a>>> {
        Some(
            GestureModel::stream_batch_steered(self, items, options, steer.to_vec())
                .map(|s| Box::new(s) as Box<dyn BatchStream + 'a>),
        )
    }
}

/// Opens whichever family a weight file holds: the authors' released network (a `.ckpt`, or
/// safetensors with their key names) or one of ours (safetensors + `.json` config), run as
/// `options` say. `wavlm_dir` is the HF WavLM folder for models that need one and do not carry
/// it.
pub fn open_generator(
    weights: &Path,
    wavlm_dir: Option<&Path>,
    device: Device,
    options: &ModelOptions,
) -> Result<Box<dyn GestureGenerator>> {
    if !weights.exists() {
        return Err(ModelError::Io {
            path: weights.to_owned(),
            source: std::io::Error::from(std::io::ErrorKind::NotFound),
        });
    }
    if is_released(weights) {
        let mut model = ReleasedModel::open(weights, wavlm_dir, device)?;
        model.set_options(options);
        Ok(Box::new(model))
    } else {
        Ok(Box::new(GestureModel::load(weights, wavlm_dir, device)?.with_options(options)))
    }
}

/// Longest DDIM run (in steps) that [`WithStudent`] hands to a pair student by default: it is
/// trained for 1, 2 and 4 steps. A progressive student takes the one count it was trained
/// for instead (`student_steps` in its config).
pub const STUDENT_MAX_STEPS: usize = 4;

/// The distilled student's file beside a checkpoint: `<stem>.distilled.safetensors` (config
/// `<stem>.distilled.json`; it shares the checkpoint's motion pipeline).
pub fn student_path(weights: &Path) -> PathBuf {
    let stem = weights.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    weights.with_file_name(format!("{stem}.distilled.safetensors"))
}

/// A checkpoint with its distilled few-step student (`persona-gestor distill`): deterministic
/// DDIM runs (η = 0) of the steps the student was trained for go to it, on the grid it was
/// distilled on ([`PersonaGestorConfig::few_step_grid`](crate::net::PersonaGestorConfig::few_step_grid) of its config; a progressive student: its config's `student_steps`; a pair student: at most
/// `max_steps`), everything else to the teacher. Both make the same features for the same pipeline, so callers see one model.
#[derive(Debug)]
pub struct WithStudent {
    teacher: Box<dyn GestureGenerator>,
    student: GestureModel,
    max_steps: usize,
}

impl WithStudent {
    /// Pairs a teacher with a student (v-predicting from pair distillation, ε or v from
    /// progressive distillation) of the same feature layout.
    pub fn new(teacher: Box<dyn GestureGenerator>, student: GestureModel, max_steps: usize) -> Result<Self> {
        let cfg = student.net().config();
        if cfg.motion_channels != teacher.motion_channels() || (cfg.fps - teacher.fps()).abs() > 1e-9 {
            return Err(ModelError::InvalidConfig(format!(
                "student has {} channels at {} fps, the teacher {} at {}",
                cfg.motion_channels,
                cfg.fps,
                teacher.motion_channels(),
                teacher.fps()
            )));
        }
        Ok(Self { teacher, student, max_steps })
    }

    /// The student.
    pub fn student(&self) -> &GestureModel {
        &self.student
    }

    /// Whether `options` run on the student.
    pub fn uses_student(&self, options: &SamplerOptions) -> bool {
        matches!(options.kind, SamplerKind::Ddim { steps, eta, .. } if self.trained_for(steps) && eta == 0.0)
    }

    /// Whether the student was trained for `steps` steps.
    fn trained_for(&self, steps: usize) -> bool {
        self.student.net().config().student_steps.map_or(steps <= self.max_steps, |n| steps == n)
    }

    /// The generator for `options` and the options it runs with.
    fn pick(&self, options: SamplerOptions) -> (&dyn GestureGenerator, SamplerOptions) {
        match options.kind {
            SamplerKind::Ddim { steps, eta, .. } if self.uses_student(&options) => (
                &self.student,
                SamplerOptions {
                    kind: SamplerKind::Ddim { steps, eta, grid: self.student.net().config().few_step_grid },
                    ..options
                },
            ),
            _ => (self.teacher.as_ref(), options),
        }
    }
}

impl GestureGenerator for WithStudent {
    fn motion_channels(&self) -> usize {
        self.teacher.motion_channels()
    }
    fn set_weights(&mut self, precision: WeightPrecision) {
        self.teacher.set_weights(precision);
        self.student.set_weights(precision);
    }
    fn set_options(&mut self, options: &ModelOptions) {
        self.teacher.set_options(options);
        self.student.hold_options(options);
    }
    fn fps(&self) -> f64 {
        self.teacher.fps()
    }
    fn min_seconds(&self) -> f64 {
        self.teacher.min_seconds().max(self.student.min_seconds())
    }
    fn frames_for_wave(&self, wave: &Waveform) -> usize {
        self.teacher.frames_for_wave(wave)
    }
    fn default_smoothing(&self) -> Option<(usize, usize)> {
        self.teacher.default_smoothing()
    }
    /// The teacher's: a request that goes to the student runs on the student's own grid
    /// whatever it names, and one that does not (η ≠ 0, or another step count) is the
    /// teacher's, so this must be its grid even at the student's step count.
    fn grid_for_steps(&self, steps: usize) -> TimestepGrid {
        self.teacher.grid_for_steps(steps)
    }
    fn stream_steered<'a>(
        &'a self,
        wave: &Waveform,
        options: SamplerOptions,
        seed: u64,
        steer: &Steer,
    ) -> Result<Box<dyn FeatureStream + 'a>> {
        let (model, options) = self.pick(options);
        model.stream_steered(wave, options, seed, steer)
    }
    fn stream_batch_steered<'a>(
        &'a self,
        items: &[(&Waveform, u64)],
        options: SamplerOptions,
        steer: &[Steer],
    ) -> Option<Result<Box<dyn BatchStream + 'a>>> {
        let (model, options) = self.pick(options);
        model.stream_batch_steered(items, options, steer)
    }
}

/// [`open_generator`], paired with the distilled student beside the checkpoint
/// ([`student_path`]) when there is one and `options.student` is set.
pub fn open_generator_with_student(
    weights: &Path,
    wavlm_dir: Option<&Path>,
    device: Device,
    options: &ModelOptions,
) -> Result<Box<dyn GestureGenerator>> {
    let teacher = open_generator(weights, wavlm_dir, device.clone(), options)?;
    let path = student_path(weights);
    if !options.student || !path.exists() {
        return Ok(teacher);
    }
    let student = GestureModel::load(&path, wavlm_dir, device)?.with_options(options);
    Ok(Box::new(WithStudent::new(teacher, student, STUDENT_MAX_STEPS)?))
}
