#![doc = include_str!("../README.md")]

pub mod audio;
mod binding;
pub mod checkpoint;
pub mod dialogue;
pub mod engine;
pub mod error;
pub mod jobs;
pub mod layer;
pub mod library;
mod loading;
#[cfg(feature = "debug-panel")]
pub mod panel;
pub mod playback;
pub mod prelude;
pub mod rig;
pub mod settings;
pub mod speaker;
pub mod stub;
mod workers;

use std::sync::Arc;

use bevy::app::{AnimationSystems, PluginGroupBuilder};
use bevy::diagnostic::{Diagnostic, RegisterDiagnostic};
use bevy::prelude::*;
use bevy::transform::TransformSystems;

pub use audio::{AudioBackendChoice, AudioEvent, DialogueAudio, DialogueListener};
pub use checkpoint::{GestureCheckpoint, GestureCheckpointLoader};
pub use dialogue::{DialogueClip, DialogueClipLoader, DialogueClipSettings, DialogueLine};
pub use engine::{
    BatchLines, ComputeDevice, EngineRequest, EngineSource, EngineStatus, EngineStatusChanged, GestureEngine,
    JobProgress, LineChunk, LineStream, ModelEngine,
};
pub use error::GestureError;
pub use jobs::{GestureJobs, JobRecord};
pub use layer::{GestureLayer, JointMask};
pub use library::{GestureLibraries, GestureLibrary, GestureLibraryLoader};
/// How the model's CPU step weights are held ([`PersonaGestorPlugins::with_weights`]).
pub use persona_gestor_model::WeightPrecision;
pub use rig::{BonePreset, RigBinding, RigMap};
pub use settings::{GestureOverrides, GestureSettings, SeedPolicy, StepGrid};
pub use speaker::{
    DialogueRequest, FootSkate, GestureCancelled, GestureFailed, GestureReady, GestureStarted, Playback,
    PlaybackFinished, Speaker, SpeakerCommands, SpeakerState, StopSpeaking,
};
pub use stub::StubEngine;

/// The plugin's systems, in the order they run. Order your own systems against these.
///
/// - [`Jobs`](Self::Jobs), in `Update`: the engine's load is polled, dialogue requests and
///   stops are taken, jobs start on `AsyncComputeTaskPool` up to the concurrency cap once
///   their audio asset is loaded, running tasks are polled (never awaited) and a line starts
///   playing the frame its first chunk arrives; rigs that appeared are bound. Send
///   [`DialogueRequest`]s before this set to have them picked up the same frame.
/// - [`Playback`](Self::Playback), in `PostUpdate` after Bevy's `AnimationSystems`: line
///   clocks advance (following the audio; held when a chunk is late), root motion moves the
///   speaker's `Transform`, lines that ended go back to idle.
/// - [`Pose`](Self::Pose): bone `Transform`s are written over whatever the game's animation
///   wrote this frame (layered by [`GestureLayer`]), before `TransformSystems::Propagate` so
///   the frame renders the new pose.
/// - [`FootCheck`](Self::FootCheck): foot contact and skating are measured.
#[derive(SystemSet, Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum GestureSystems {
    /// Engine load, requests, job start, polling, rig binding (`Update`).
    Jobs,
    /// Clocks, root motion, line ends (`PostUpdate`).
    Playback,
    /// Bone transforms (`PostUpdate`).
    Pose,
    /// Foot-skate check (`PostUpdate`).
    FootCheck,
}

/// The core plugin: engine, settings, jobs, playback, retargeting, root motion, foot check,
/// audio and the WAV asset loader.
#[derive(Debug, Clone)]
pub struct PersonaGestorPlugin {
    /// The engine (default: the bundled demo checkpoint).
    pub engine: EngineSource,
    /// Where checkpoints run.
    pub device: ComputeDevice,
    /// Audio output.
    pub audio: AudioBackendChoice,
    /// Initial settings.
    pub settings: GestureSettings,
    /// Threads of the dedicated pool the model's CPU maths runs on; `None`: the machine's
    /// cores less one (at least one), so generation never takes the game's core.
    pub worker_threads: Option<usize>,
    /// Bake manifests (asset paths) whose clips play instead of generating their lines.
    pub libraries: Vec<String>,
    /// The model's CPU step weights: `Some(WeightPrecision::Bf16)` halves the bytes each
    /// denoising step streams (an opt-in; see docs/performance.md). `None`: f32, or
    /// what `PERSONA_GESTOR_WEIGHTS` says.
    pub weights: Option<WeightPrecision>,
}

impl Default for PersonaGestorPlugin {
    fn default() -> Self {
        Self {
            engine: EngineSource::default(),
            device: ComputeDevice::default(),
            audio: AudioBackendChoice::Auto,
            settings: GestureSettings::default(),
            worker_threads: None,
            libraries: Vec::new(),
            weights: None,
        }
    }
}

/// Default size of the worker pool: the cores less one for the game, at least one.
pub fn default_worker_threads() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get().saturating_sub(1)).max(1)
}

impl Plugin for PersonaGestorPlugin {
    fn finish(&self, app: &mut App) {
        // Say what is missing instead of adding it behind the user's back.
        if !app.is_plugin_added::<TaskPoolPlugin>() {
            log::error!(
                "PersonaGestorPlugin needs TaskPoolPlugin (in DefaultPlugins and MinimalPlugins): without it no line is generated"
            );
        }
        if !app.is_plugin_added::<bevy::time::TimePlugin>() {
            log::error!(
                "PersonaGestorPlugin needs TimePlugin (in DefaultPlugins and MinimalPlugins): lines cannot advance"
            );
        }
        if !app.is_plugin_added::<TransformPlugin>() {
            log::warn!(
                "PersonaGestorPlugin: TransformPlugin is missing, so bone poses are written but never propagated to GlobalTransform"
            );
        }
        if !app.is_plugin_added::<AssetPlugin>() {
            log::info!(
                "PersonaGestorPlugin: no AssetPlugin, so dialogue clips and glTF characters cannot load; send DialogueLine::Ready or Samples"
            );
        }
    }

    fn build(&self, app: &mut App) {
        let n = self.worker_threads.unwrap_or_else(default_worker_threads).max(1);
        let threads =
            match rayon::ThreadPoolBuilder::new().num_threads(n).thread_name(|i| format!("persona-gestor-{i}")).build()
            {
                Ok(p) => Some(Arc::new(p)),
                Err(e) => {
                    log::warn!("could not start {n} gesture worker threads ({e}); using the global pool");
                    None
                }
            };
        if let Some(audio) = audio::make_audio(self.audio) {
            app.insert_resource(audio);
        }
        // Without AssetPlugin (tests, servers) lines come as DialogueLine::Ready or Samples.
        if app.world().contains_resource::<AssetServer>() {
            app.init_asset::<DialogueClip>()
                .register_asset_loader(DialogueClipLoader)
                .init_asset::<checkpoint::GestureCheckpoint>()
                .register_asset_loader(checkpoint::GestureCheckpointLoader)
                .init_asset::<GestureLibrary>()
                .register_asset_loader(GestureLibraryLoader)
                .insert_resource(library::LibraryPaths(self.libraries.clone()))
                .add_systems(Startup, library::load_libraries);
        }
        // Removing `Speaker` (or despawning it) cancels its line and stops its audio.
        app.world_mut().register_component_hooks::<Speaker>().on_remove(jobs::speaker_removed);
        app.insert_resource(self.settings.clone())
            .insert_resource(loading::EngineConfig {
                source: self.engine.clone(),
                device: self.device,
                weights: self.weights,
                threads,
            })
            .init_resource::<EngineStatus>()
            .init_resource::<GestureLibraries>()
            .init_resource::<GestureJobs>()
            .register_type::<GestureSettings>()
            .register_type::<GestureLayer>()
            .add_message::<DialogueRequest>()
            .add_message::<StopSpeaking>()
            .add_message::<GestureStarted>()
            .add_message::<GestureReady>()
            .add_message::<GestureFailed>()
            .add_message::<GestureCancelled>()
            .add_message::<PlaybackFinished>()
            .add_message::<EngineStatusChanged>()
            .register_diagnostic(Diagnostic::new(playback::SKATE_SPEED))
            .configure_sets(
                PostUpdate,
                (GestureSystems::Playback, GestureSystems::Pose, GestureSystems::FootCheck)
                    .chain()
                    .after(AnimationSystems)
                    .before(TransformSystems::Propagate),
            )
            .add_systems(PreStartup, loading::start_engine_load)
            .add_systems(
                Update,
                (
                    loading::await_engine_asset,
                    loading::poll_engine_load,
                    jobs::accept_requests,
                    jobs::start_jobs,
                    jobs::poll_jobs,
                    binding::bind_rigs,
                )
                    .chain()
                    .in_set(GestureSystems::Jobs),
            )
            .add_systems(
                PostUpdate,
                (
                    (audio::advance_audio, playback::advance_playback).chain().in_set(GestureSystems::Playback),
                    playback::write_poses.in_set(GestureSystems::Pose),
                    playback::check_feet.in_set(GestureSystems::FootCheck),
                ),
            );
    }
}

/// All of Persona-Gestor: the core plugin and, with the `debug-panel` feature, the egui panel
/// (which needs `EguiPlugin` added by the game).
#[derive(Debug, Clone, Default)]
pub struct PersonaGestorPlugins {
    /// The core plugin's options.
    pub core: PersonaGestorPlugin,
}

impl PersonaGestorPlugins {
    /// With an engine.
    pub fn with_engine(mut self, engine: EngineSource) -> Self {
        self.core.engine = engine;
        self
    }
    /// With an audio backend.
    pub fn with_audio(mut self, audio: AudioBackendChoice) -> Self {
        self.core.audio = audio;
        self
    }
    /// With initial settings.
    pub fn with_settings(mut self, settings: GestureSettings) -> Self {
        self.core.settings = settings;
        self
    }
    /// With the model's CPU step weights in `precision` (bf16: an opt-in for large networks
    /// and streamed steps; the default is f32).
    pub fn with_weights(mut self, precision: WeightPrecision) -> Self {
        self.core.weights = Some(precision);
        self
    }
    /// With a dedicated pool of `n` threads for the model's CPU maths.
    pub fn with_worker_threads(mut self, n: usize) -> Self {
        self.core.worker_threads = Some(n);
        self
    }
    /// With a compute device.
    pub fn with_device(mut self, device: ComputeDevice) -> Self {
        self.core.device = device;
        self
    }
    /// With a bake manifest (an asset path) whose clips play instead of generating their lines.
    pub fn with_library(mut self, manifest: impl Into<String>) -> Self {
        self.core.libraries.push(manifest.into());
        self
    }
}

impl PluginGroup for PersonaGestorPlugins {
    fn build(self) -> PluginGroupBuilder {
        let g = PluginGroupBuilder::start::<Self>().add(self.core);
        #[cfg(feature = "debug-panel")]
        let g = g.add(panel::GesturePanelPlugin);
        g
    }
}
