#![doc = "Persona-Gestor model: audio front end, WavLM and log-mel extractors, the fuzzy feature\nextractor and AdaLN transformer, diffusion schedules and samplers."]

pub mod audio;
pub mod backend;
pub mod ema;
pub mod error;
pub mod extractor;
pub mod fgd;
pub mod gemm;
pub mod generator;
pub mod kernels;
pub mod mel;
pub mod net;
pub mod noise;
pub mod pipeline;
pub mod prosody;
pub mod released;
pub mod sampler;
pub mod schedule;
pub mod stream;
pub mod wavlm;
pub mod weights;

pub use error::{ModelError, Result};
pub use gemm::WeightPrecision;
pub use generator::{
    DEFAULT_SMOOTHING, GestureGenerator, OFFLINE_CHUNK, STUDENT_MAX_STEPS, WithStudent, open_generator,
    open_generator_with_student, student_path, students_enabled,
};
pub use pipeline::{CancelToken, GestureFeatures, GestureModel, SamplerOptions};
pub use stream::{BatchStream, ChunkPlan, FeatureStream, SmoothedBatch, SmoothedStream};
