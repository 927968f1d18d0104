//! Persona-Gestor model: audio front end, WavLM and log-mel extractors, the fuzzy feature
//! extractor and AdaLN transformer, diffusion schedules and samplers. No Bevy.
//!
//! The way in is [`open_generator_with_student`]: a checkpoint of either family (ours, or the
//! authors' released network) as a [`GestureGenerator`], run as [`ModelOptions`] say. It turns a
//! [`Waveform`](audio::Waveform) (16 kHz mono) into [`GestureFeatures`], standardised motion
//! features at the model's frame rate, all at once ([`GestureGenerator::generate_cancellable`])
//! or chunk by chunk as a [`FeatureStream`] whose chunks are exactly the offline run's frames.
//! The motion crate's `MotionPipeline` (the checkpoint's `<stem>.pipeline.json`) turns the
//! features into poses.
//!
//! ```no_run
//! use std::path::Path;
//!
//! use burn::tensor::Device;
//! use persona_gestor_model::audio::load_wav;
//! use persona_gestor_model::sampler::SamplerKind;
//! use persona_gestor_model::{ModelOptions, SamplerOptions, open_generator_with_student};
//!
//! let checkpoint = Path::new("assets/demo/persona_gestor_demo.safetensors");
//! let model = open_generator_with_student(checkpoint, None, Device::flex(), &ModelOptions::default())?;
//! let wave = load_wav("assets/lines/bram_1.wav")?;
//! // 4 deterministic DDIM steps on the model's own grid, the shipped x̂₀ clamp.
//! let options = SamplerOptions::new(SamplerKind::Ddim { steps: 4, eta: 0.0, grid: model.grid_for_steps(4) });
//!
//! // Streamed: the first 10 frames (0.5 s) come after one short pass, the rest after.
//! let mut stream = model.stream(&wave, options, 7)?;
//! let total = stream.total_frames();
//! let first = stream.next_chunk(10, &mut |_| std::ops::ControlFlow::Continue(()))?;
//! let rest = stream.next_chunk(total - first.frames, &mut |_| std::ops::ControlFlow::Continue(()))?;
//! assert_eq!(first.frames + rest.frames, total);
//! # Ok::<(), persona_gestor_model::ModelError>(())
//! ```

pub mod audio;
pub mod backend;
pub mod ema;
pub mod error;
pub mod extractor;
pub mod fgd;
pub mod gemm;
pub mod generator;
pub mod gesture_generator;
pub mod gesture_model;
pub mod kernels;
pub mod mel;
pub mod net;
pub mod noise;
pub mod options;
pub mod output;
pub mod pauses;
pub mod prosody;
pub mod released;
pub mod sampler;
pub mod schedule;
pub mod steering;
pub mod stream;
pub mod tokens;
pub mod wavlm;
pub mod weights;

pub use error::{ModelError, Result};
pub use gemm::WeightPrecision;
pub use generator::{
    DEFAULT_SMOOTHING, STUDENT_MAX_STEPS, WithStudent, open_generator, open_generator_with_student, student_path,
};
pub use gesture_generator::{GestureGenerator, OFFLINE_CHUNK};
pub use gesture_model::{GestureModel, SamplerOptions};
pub use options::ModelOptions;
pub use output::{CancelToken, GestureFeatures};
pub use stream::{BatchStream, ChunkPlan, FeatureStream, SmoothedBatch, SmoothedStream};

/// Helpers of the unit tests.
#[cfg(test)]
pub(crate) mod testing {
    /// Max |a − b|; NaN when either holds a NaN, so no tolerance passes it (`f32::max` would
    /// drop the NaN).
    pub(crate) fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
        assert_eq!(a.len(), b.len(), "length mismatch");
        worst(a.iter().zip(b).map(|(x, y)| (x - y).abs()))
    }

    /// The largest of `values`, NaN if any is NaN, 0 for none.
    pub(crate) fn worst(values: impl IntoIterator<Item = f32>) -> f32 {
        values.into_iter().fold(0.0, |m, v| if m.is_nan() || v.is_nan() { f32::NAN } else { m.max(v) })
    }

    #[test]
    fn a_nan_fails_every_comparison() {
        assert_eq!(max_abs_diff(&[1.0, 2.0], &[1.25, 2.0]), 0.25);
        let d = max_abs_diff(&[1.0, f32::NAN], &[1.0, 2.0]);
        assert!(!(d <= 1.0) && !(d > 1.0));
        assert!(worst([f32::NAN, 1.0]).is_nan() && worst([1.0, f32::NAN]).is_nan());
        assert_eq!(worst(Vec::new()), 0.0);
    }
}
