//! Loading the engine without blocking a frame: a task on `AsyncComputeTaskPool`, polled
//! every frame; when it ends the engine and its worker threads are installed, or
//! [`EngineStatus`] records why not.

use std::sync::Arc;
use std::time::Instant;

use bevy::prelude::*;
use bevy::tasks::{AsyncComputeTaskPool, Task, block_on, poll_once};

use crate::engine::{ComputeDevice, EngineHandle, EngineSource, EngineStatus, EngineStatusChanged, GestureEngine, ModelSkeleton};
use crate::error::GestureError;
use crate::workers::Workers;

/// What the plugin needs to build its engine (kept until the load task starts).
#[derive(Resource)]
pub(crate) struct EngineConfig {
    pub source: EngineSource,
    pub device: ComputeDevice,
    pub threads: Option<Arc<rayon::ThreadPool>>,
}

/// The load task in flight.
#[derive(Resource)]
pub(crate) struct EngineLoad {
    task: Task<Result<Arc<dyn GestureEngine>, GestureError>>,
    started: Instant,
    threads: Option<Arc<rayon::ThreadPool>>,
}

/// Starts loading the engine on `AsyncComputeTaskPool` (a custom engine is ready at once).
pub(crate) fn start_engine_load(mut commands: Commands, config: Option<Res<EngineConfig>>) {
    let Some(config) = config else { return };
    let (source, device, threads) = (config.source.clone(), config.device, config.threads.clone());
    commands.remove_resource::<EngineConfig>();
    let pool = threads.clone();
    let task = AsyncComputeTaskPool::get().spawn(async move {
        let open = || std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| source.open(device))).unwrap_or_else(|p| Err(GestureError::Panicked(crate::error::panic_message(&*p))));
        match pool {
            Some(tp) => tp.install(open),
            None => open(),
        }
    });
    commands.insert_resource(EngineLoad { task, started: Instant::now(), threads });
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
