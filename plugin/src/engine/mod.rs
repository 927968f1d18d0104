//! The engine that runs inside the worker threads, in three parts: what an engine is (the
//! [`GestureEngine`] trait and the types it speaks), the real one around the model
//! ([`ModelEngine`], with the bundled demo checkpoint), and where the engine comes from and how
//! far it has loaded ([`EngineSource`], [`EngineStatus`], [`EngineHandle`]). The plugin that
//! loads it is [`GestureEnginePlugin`](crate::GestureEnginePlugin).

pub(crate) mod model;
pub(crate) mod source;
pub(crate) mod traits;

pub use model::ModelEngine;
pub use source::{ComputeDevice, EngineHandle, EngineSource, EngineStatus, Generation, ModelSkeleton};
pub use traits::{BatchLines, EngineRequest, GestureEngine, JobProgress, LineChunk, LineStream};
