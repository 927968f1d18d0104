//! Loading the engine without blocking a frame: a task on `AsyncComputeTaskPool`, polled
//! every frame; when it ends the engine and its thread pool are installed, or
//! [`EngineStatus`] records why not.

use bevy::platform::time::Instant;
use std::sync::Arc;

use bevy::prelude::*;
use bevy::tasks::{AsyncComputeTaskPool, Task, block_on, poll_once};
use persona_gestor_model::ModelOptions;

use crate::checkpoint::GestureCheckpoint;
use crate::engine::model::ModelEngine;
use crate::engine::source::{ComputeDevice, EngineHandle, EngineSource, EngineStatus, Generation, ModelSkeleton};
use crate::engine::traits::GestureEngine;
use crate::error::GestureError;
use crate::messages::EngineStatusChanged;
use crate::sets::JobSteps;
use crate::settings::check_base;

/// Loads the engine at start-up, on a task that never blocks a frame, on the plugin's own
/// thread pool (which the workers then run on). Keeps the [`EngineStatus`] resource, sends
/// [`EngineStatusChanged`] when loading ends, and then inserts the [`EngineHandle`] (the engine
/// and the pool) and the [`ModelSkeleton`] rigs are bound to. A checkpoint asset
/// ([`EngineSource::Asset`]) is first loaded through the `AssetServer`. Its systems run first in
/// [`GestureSystems::Jobs`](crate::GestureSystems::Jobs) (`Update`).
///
/// Disabled, no engine loads and no thread pool is made: baked lines still play (on the
/// skeleton of their bake), generated lines wait, unless the game inserts an [`EngineHandle`]
/// and a [`ModelSkeleton`] itself.
#[derive(Debug, Clone, Default)]
pub struct GestureEnginePlugin {
    /// The engine (default: the bundled demo checkpoint).
    pub source: EngineSource,
    /// Where checkpoints run.
    pub device: ComputeDevice,
    /// How the model runs: its CPU kernels (on by default), their step weights
    /// (`WeightPrecision::Bf16` halves the bytes each denoising step streams: an opt-in, see
    /// docs/performance.md) and the distilled student (on). The example reads
    /// `PERSONA_GESTOR_*` into it with [`ModelOptions::from_env`]; the plugin reads no
    /// environment itself.
    pub model: ModelOptions,
    /// Threads of the dedicated pool the model's CPU maths and the workers run on; `None`:
    /// [`default_worker_threads`], so generation never takes the game's core. Unused with
    /// [`Generation::Sliced`].
    pub worker_threads: Option<usize>,
    /// Where lines are generated: worker threads (the default natively) or slices of the
    /// main thread's frames (the default on the web).
    pub generation: Generation,
}

/// Default size of the worker pool: the cores less one for the game, at least one.
pub fn default_worker_threads() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get().saturating_sub(1)).max(1)
}

impl Plugin for GestureEnginePlugin {
    fn build(&self, app: &mut App) {
        let n = self.worker_threads.unwrap_or_else(default_worker_threads).max(1);
        let threads = match self.generation {
            // No pool to make: the main thread generates.
            Generation::Sliced { .. } => None,
            Generation::Workers => match rayon::ThreadPoolBuilder::new()
                .num_threads(n)
                .thread_name(|i| format!("persona-gestor-{i}"))
                .build()
            {
                Ok(p) => Some(Arc::new(p)),
                Err(e) => {
                    log::warn!("could not start {n} gesture worker threads ({e}); using the global pool");
                    None
                }
            },
        };
        app.insert_resource(self.generation);
        app.insert_resource(EngineConfig {
            source: self.source.clone(),
            device: self.device,
            model: self.model,
            threads,
        })
        .init_resource::<EngineStatus>()
        .add_systems(PreStartup, start_engine_load)
        .add_systems(Update, (await_engine_asset, poll_engine_load).chain().in_set(JobSteps::Engine));
    }

    fn finish(&self, app: &mut App) {
        // Say what is missing instead of adding it behind the user's back.
        if !app.is_plugin_added::<TaskPoolPlugin>() {
            log::error!(
                "GestureEnginePlugin needs TaskPoolPlugin (in DefaultPlugins and MinimalPlugins): without it no line is generated"
            );
        }
        check_base(app, "GestureEnginePlugin");
    }
}

/// What the plugin needs to build its engine (kept until the load task starts).
#[derive(Resource)]
struct EngineConfig {
    source: EngineSource,
    device: ComputeDevice,
    model: ModelOptions,
    threads: Option<Arc<rayon::ThreadPool>>,
}

/// The load task in flight.
#[derive(Resource)]
struct EngineLoad {
    task: Task<Result<Arc<dyn GestureEngine>, GestureError>>,
    started: Instant,
    threads: Option<Arc<rayon::ThreadPool>>,
}

/// A checkpoint asset the engine waits for before its load task starts.
#[derive(Resource)]
struct EngineAsset {
    handle: Handle<GestureCheckpoint>,
    device: ComputeDevice,
    model: ModelOptions,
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
fn start_engine_load(
    mut commands: Commands,
    config: Option<Res<EngineConfig>>,
    server: Option<Res<AssetServer>>,
    checkpoints: Option<Res<Assets<GestureCheckpoint>>>,
) {
    let Some(config) = config else { return };
    let (source, device, model, threads) = (config.source.clone(), config.device, config.model, config.threads.clone());
    commands.remove_resource::<EngineConfig>();
    // Without the asset type (no AssetPlugin, or the assets plugin disabled) the load below
    // fails with the reason.
    if let (EngineSource::Asset(path), Some(server), true) = (&source, &server, checkpoints.is_some()) {
        commands.insert_resource(EngineAsset {
            handle: server.load(path.clone()),
            device,
            model,
            threads,
            started: Instant::now(),
        });
        return;
    }
    commands.insert_resource(spawn_load(move || source.open(device, &model), threads, Instant::now()));
}

/// Starts the load task once the checkpoint asset is in, or fails the engine if it cannot load.
fn await_engine_asset(
    mut commands: Commands,
    wait: Option<Res<EngineAsset>>,
    checkpoints: Option<Res<Assets<GestureCheckpoint>>>,
    server: Option<Res<AssetServer>>,
    mut status: ResMut<EngineStatus>,
    mut changed: MessageWriter<EngineStatusChanged>,
) {
    let (Some(wait), Some(server)) = (wait, server) else { return };
    if let Some(checkpoint) = checkpoints.as_ref().and_then(|c| c.get(&wait.handle)) {
        let (checkpoint, device, model) = (checkpoint.clone(), wait.device, wait.model);
        commands.insert_resource(spawn_load(
            move || {
                Ok(Arc::new(ModelEngine::from_checkpoint(&checkpoint, device.device())?.with_options(&model))
                    as Arc<dyn GestureEngine>)
            },
            wait.threads.clone(),
            wait.started,
        ));
        commands.remove_resource::<EngineAsset>();
    } else if let bevy::asset::LoadState::Failed(e) = server.load_state(&wait.handle) {
        commands.remove_resource::<EngineAsset>();
        let e = crate::error::one_line(&e);
        log::error!("gesture checkpoint asset failed to load: {e}; every generated line will fail");
        *status = EngineStatus::Failed(e);
        changed.write(EngineStatusChanged(status.clone()));
    }
}

/// Polls the load task (never blocks); when it ends, installs the engine or records why not.
fn poll_engine_load(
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
            // The jobs plugin starts its workers on it.
            commands.insert_resource(EngineHandle { engine, threads: load.threads.take() });
            *status = EngineStatus::Ready;
        }
        Err(e) => {
            log::error!("gesture engine failed to load: {e}; every dialogue request will fail");
            *status = EngineStatus::Failed(e.to_string());
        }
    }
    changed.write(EngineStatusChanged(status.clone()));
}
