//! Loading the engine without blocking a frame: a task on `AsyncComputeTaskPool`, polled
//! every frame; when it ends the engine and its worker threads are installed, or
//! [`EngineStatus`] records why not.

use std::sync::Arc;
use std::time::Instant;

use bevy::prelude::*;
use bevy::tasks::{AsyncComputeTaskPool, Task, block_on, poll_once};

use crate::checkpoint::GestureCheckpoint;
use crate::engine::{
    ComputeDevice, EngineHandle, EngineSource, EngineStatus, EngineStatusChanged, GestureEngine, ModelEngine,
    ModelSkeleton,
};
use crate::error::GestureError;
use crate::workers::Workers;

/// What the plugin needs to build its engine (kept until the load task starts).
#[derive(Resource)]
pub(crate) struct EngineConfig {
    pub source: EngineSource,
    pub device: ComputeDevice,
    pub weights: Option<persona_gestor_model::WeightPrecision>,
    pub threads: Option<Arc<rayon::ThreadPool>>,
}

/// The load task in flight.
#[derive(Resource)]
pub(crate) struct EngineLoad {
    task: Task<Result<Arc<dyn GestureEngine>, GestureError>>,
    started: Instant,
    threads: Option<Arc<rayon::ThreadPool>>,
}

/// A checkpoint asset the engine waits for before its load task starts.
#[derive(Resource)]
pub(crate) struct EngineAsset {
    handle: Handle<GestureCheckpoint>,
    device: ComputeDevice,
    weights: Option<persona_gestor_model::WeightPrecision>,
    threads: Option<Arc<rayon::ThreadPool>>,
    started: Instant,
}

/// Builds the engine on `AsyncComputeTaskPool` (inside the worker pool, so its maths lands
/// there), catching a panic as an error.
fn spawn_load(
    open: impl FnOnce() -> Result<Arc<dyn GestureEngine>, GestureError> + Send + 'static,
    threads: Option<Arc<rayon::ThreadPool>>,
    started: Instant,
) -> EngineLoad {
    let pool = threads.clone();
    let task = AsyncComputeTaskPool::get().spawn(async move {
        let open = || {
            std::panic::catch_unwind(std::panic::AssertUnwindSafe(open))
                .unwrap_or_else(|p| Err(GestureError::Panicked(crate::error::panic_message(&*p))))
        };
        match pool {
            Some(tp) => tp.install(open),
            None => open(),
        }
    });
    EngineLoad { task, started, threads }
}

/// Starts loading the engine on `AsyncComputeTaskPool` (a custom engine is ready at once; a
/// checkpoint asset is asked of the `AssetServer` first).
pub(crate) fn start_engine_load(
    mut commands: Commands,
    config: Option<Res<EngineConfig>>,
    server: Option<Res<AssetServer>>,
) {
    let Some(config) = config else { return };
    let (source, device, weights, threads) =
        (config.source.clone(), config.device, config.weights, config.threads.clone());
    commands.remove_resource::<EngineConfig>();
    if let (EngineSource::Asset(path), Some(server)) = (&source, &server) {
        commands.insert_resource(EngineAsset {
            handle: server.load(path.clone()),
            device,
            weights,
            threads,
            started: Instant::now(),
        });
        return;
    }
    commands.insert_resource(spawn_load(move || source.open_with_weights(device, weights), threads, Instant::now()));
}

/// Starts the load task once the checkpoint asset is in, or fails the engine if it cannot load.
pub(crate) fn await_engine_asset(
    mut commands: Commands,
    wait: Option<Res<EngineAsset>>,
    checkpoints: Option<Res<Assets<GestureCheckpoint>>>,
    server: Option<Res<AssetServer>>,
    mut status: ResMut<EngineStatus>,
    mut changed: MessageWriter<EngineStatusChanged>,
) {
    let (Some(wait), Some(server)) = (wait, server) else { return };
    if let Some(checkpoint) = checkpoints.as_ref().and_then(|c| c.get(&wait.handle)) {
        let (checkpoint, device, weights) = (checkpoint.clone(), wait.device, wait.weights);
        commands.insert_resource(spawn_load(
            move || {
                Ok(Arc::new(ModelEngine::from_checkpoint(&checkpoint, device.device())?.holding(weights))
                    as Arc<dyn GestureEngine>)
            },
            wait.threads.clone(),
            wait.started,
        ));
        commands.remove_resource::<EngineAsset>();
    } else if let bevy::asset::LoadState::Failed(e) = server.load_state(&wait.handle) {
        commands.remove_resource::<EngineAsset>();
        log::error!("gesture checkpoint asset failed to load: {e}; every generated line will fail");
        *status = EngineStatus::Failed(e.to_string());
        changed.write(EngineStatusChanged(status.clone()));
    }
}

/// Polls the load task (never blocks); when it ends, installs the engine or records why not.
pub(crate) fn poll_engine_load(
    mut commands: Commands,
    load: Option<ResMut<EngineLoad>>,
    mut status: ResMut<EngineStatus>,
    mut changed: MessageWriter<EngineStatusChanged>,
) {
    let Some(mut load) = load else { return };
    let Some(result) = block_on(poll_once(&mut load.task)) else { return };
    commands.remove_resource::<EngineLoad>();
    match result {
        Ok(engine) => {
            log::info!("gesture engine ready after {:.2} s", load.started.elapsed().as_secs_f32());
            commands.insert_resource(ModelSkeleton(engine.skeleton().clone()));
            let threads = load.threads.take();
            let count = threads.as_ref().map_or(1, |t| t.current_num_threads());
            commands.insert_resource(Workers::start(engine.clone(), threads.as_deref(), count));
            commands.insert_resource(EngineHandle { engine, threads });
            *status = EngineStatus::Ready;
        }
        Err(e) => {
            log::error!("gesture engine failed to load: {e}; every dialogue request will fail");
            *status = EngineStatus::Failed(e.to_string());
        }
    }
    changed.write(EngineStatusChanged(status.clone()));
}
