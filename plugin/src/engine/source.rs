//! Where the engine comes from ([`EngineSource`], on a [`ComputeDevice`]), whether it can take
//! lines yet ([`EngineStatus`]), and the loaded engine the jobs run ([`EngineHandle`], with
//! its skeleton in [`ModelSkeleton`]).

use std::path::PathBuf;
use std::sync::Arc;

use bevy::prelude::*;
use persona_gestor_model::ModelOptions;
use persona_gestor_motion::Skeleton;

use crate::engine::model::ModelEngine;
use crate::engine::traits::GestureEngine;
use crate::error::GestureError;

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
    /// Builds the engine, its model run as `options` say (slow for checkpoints: run it off
    /// the frame); a custom engine is as it was made.
    pub fn open(&self, device: ComputeDevice, options: &ModelOptions) -> Result<Arc<dyn GestureEngine>, GestureError> {
        match self {
            #[cfg(feature = "bundled-model")]
            Self::Bundled => Ok(Arc::new(ModelEngine::bundled(device.device(), options)?)),
            Self::Checkpoint { weights: path, wavlm } => {
                Ok(Arc::new(ModelEngine::load(path, wavlm.as_deref(), device.device(), options)?))
            }
            Self::Asset(path) => Err(GestureError::EngineUnavailable(format!(
                "{path}: a checkpoint asset loads through the AssetServer (add AssetPlugin and GestureAssetsPlugin)"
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

/// The engine's skeleton (what clips and rigs are mapped against).
#[derive(Resource, Debug, Clone)]
pub struct ModelSkeleton(pub Skeleton);

/// Where lines are generated: on worker threads, or on the main thread in slices between
/// frames. Set on [`GestureEnginePlugin::generation`](crate::GestureEnginePlugin::generation);
/// a game that inserts its own [`EngineHandle`] can insert this resource beside it.
#[derive(Resource, Debug, Clone, Copy, PartialEq, Eq)]
pub enum Generation {
    /// On the plugin's own worker threads
    /// ([`GestureEnginePlugin::worker_threads`](crate::GestureEnginePlugin::worker_threads)),
    /// never on a frame's time. The default where threads exist.
    Workers,
    /// On the main thread, a denoising update at a time, until `budget` of each frame is
    /// spent (the update that crosses it finishes, so a frame can run over by one update, and
    /// a line's start, its features and pauses, runs in one piece). Lines keep the same
    /// order of work as on a worker (the chunk whose playback runs out first goes first) and
    /// the same frames, bit for bit. For a web page, where Bevy's tasks share the main
    /// thread (the default on `wasm32`), and for one core. Without a worker pool the model's
    /// parallel maths runs on rayon's global pool.
    Sliced {
        /// Time spent generating per frame.
        budget: std::time::Duration,
    },
}

impl Generation {
    /// 8 ms a frame: half a 60 Hz frame.
    pub const DEFAULT_BUDGET: std::time::Duration = std::time::Duration::from_millis(8);
}

impl Default for Generation {
    fn default() -> Self {
        if cfg!(target_arch = "wasm32") { Self::Sliced { budget: Self::DEFAULT_BUDGET } } else { Self::Workers }
    }
}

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
