#![doc = "Persona-Gestor model: audio front end, WavLM and log-mel extractors, the fuzzy feature\nextractor and AdaLN transformer, diffusion schedules and samplers."]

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
pub mod output;
pub mod prosody;
pub mod released;
pub mod sampler;
pub mod schedule;
pub mod stream;
pub mod tokens;
pub mod wavlm;
pub mod weights;

pub use error::{ModelError, Result};
pub use gemm::WeightPrecision;
pub use generator::{
    DEFAULT_SMOOTHING, STUDENT_MAX_STEPS, WithStudent, open_generator, open_generator_with_student, student_path,
    students_enabled,
};
pub use gesture_generator::{GestureGenerator, OFFLINE_CHUNK};
pub use gesture_model::{GestureModel, SamplerOptions};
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
