#![doc = include_str!("../README.md")]

pub mod audio;
pub mod engine;
pub mod jobs;
#[cfg(feature = "debug-panel")]
pub mod panel;
pub mod playback;
pub mod rig;
pub mod settings;
pub mod speaker;

use std::sync::Arc;

use bevy::app::{AnimationSystems, PluginGroupBuilder};
use bevy::diagnostic::{Diagnostic, RegisterDiagnostic};
use bevy::prelude::*;
use bevy::transform::TransformSystems;

pub use audio::{AudioBackendChoice, DialogueAudio};
pub use engine::{DialogueLine, EngineRequest, GeneratedLine, GestureEngine, GestureError, JobProgress, ModelEngine, StubEngine};
pub use jobs::{GestureJobs, JobRecord};
pub use rig::{BonePreset, RigBinding, RigMap};
pub use settings::{GestureOverrides, GestureSettings, SeedPolicy};
pub use speaker::{DialogueRequest, FootSkate, GestureFailed, GestureReady, GestureStarted, PlaybackFinished, Speaker, SpeakerState};

/// The plugin's systems, in the order they run. Order your own systems against these.
///
/// - [`Jobs`](Self::Jobs), in `Update`: dialogue requests become jobs, jobs start on
///   `AsyncComputeTaskPool` up to the concurrency cap, finished tasks are polled (never
///   awaited) and their lines start playing; rigs that appeared are bound. Send
///   [`DialogueRequest`]s before this set to have them picked up the same frame.
/// - [`Playback`](Self::Playback), in `PostUpdate` after Bevy's `AnimationSystems`: line
///   clocks advance (following the audio), root motion moves the speaker's `Transform`, lines
///   that ended go back to idle.
/// - [`Pose`](Self::Pose): bone `Transform`s are written, overriding whatever animation ran
///   before, and before `TransformSystems::Propagate` so the frame renders the new pose.
/// - [`FootCheck`](Self::FootCheck): foot contact and skating are measured.
#[derive(SystemSet, Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum GestureSystems {
    /// Requests, job start, polling, rig binding (`Update`).
    Jobs,
    /// Clocks, root motion, line ends (`PostUpdate`).
    Playback,
    /// Bone transforms (`PostUpdate`).
    Pose,
    /// Foot-skate check (`PostUpdate`).
    FootCheck,
}

/// Where the engine comes from.
#[derive(Clone)]
pub enum EngineSource {
    /// A checkpoint with `<weights>.pipeline.json` beside it: one of ours (`<weights>` with its
    /// `.json` config) or the authors' released model (their `.ckpt`, or the safetensors that
    /// `tools/export_released.py` writes); the kind is told from the file.
    Checkpoint {
        /// The weights file.
        weights: std::path::PathBuf,
        /// HF WavLM folder, for checkpoints that use WavLM.
        wavlm: Option<std::path::PathBuf>,
    },
    /// Any engine (a stub, a remote service, a custom model).
    Custom(Arc<dyn GestureEngine>),
}

impl std::fmt::Debug for EngineSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Checkpoint { weights, .. } => write!(f, "Checkpoint({})", weights.display()),
            Self::Custom(_) => f.write_str("Custom"),
        }
    }
}

/// The core plugin: settings, jobs, playback, retargeting, root motion, foot check, audio.
#[derive(Debug, Clone)]
pub struct PersonaGestorPlugin {
    /// The engine.
    pub engine: EngineSource,
    /// Backend device name for checkpoints (`flex`, or `wgpu` with that feature).
    pub device: String,
    /// Audio output.
    pub audio: AudioBackendChoice,
    /// Initial settings.
    pub settings: GestureSettings,
    /// Worker threads for the model's CPU maths (a dedicated pool); `None` shares rayon's
    /// global pool (all cores). On small machines leave a core to the game.
    pub worker_threads: Option<usize>,
}

impl Default for PersonaGestorPlugin {
    fn default() -> Self {
        Self {
            engine: EngineSource::Custom(Arc::new(StubEngine::default())),
            device: "flex".into(),
            audio: AudioBackendChoice::Auto,
            settings: GestureSettings::default(),
            worker_threads: None,
        }
    }
}

impl Plugin for PersonaGestorPlugin {
    fn finish(&self, app: &mut App) {
        // Say what is missing instead of adding it behind the user's back.
        if !app.is_plugin_added::<TaskPoolPlugin>() {
            log::error!("PersonaGestorPlugin needs TaskPoolPlugin (in DefaultPlugins and MinimalPlugins): without it no line is generated");
        }
        if !app.is_plugin_added::<bevy::time::TimePlugin>() {
            log::error!("PersonaGestorPlugin needs TimePlugin (in DefaultPlugins and MinimalPlugins): lines cannot advance");
        }
        if !app.is_plugin_added::<TransformPlugin>() {
            log::warn!("PersonaGestorPlugin: TransformPlugin is missing, so bone poses are written but never propagated to GlobalTransform");
        }
        if !app.is_plugin_added::<AssetPlugin>() {
            log::info!("PersonaGestorPlugin: no AssetPlugin, so glTF characters cannot load; rigs built from entities still work");
        }
    }

    fn build(&self, app: &mut App) {
        let engine: Option<Arc<dyn GestureEngine>> = match &self.engine {
            EngineSource::Custom(e) => Some(e.clone()),
            EngineSource::Checkpoint { weights, wavlm } => match persona_gestor_model::backend::device_by_name(&self.device)
                .map_err(|e| e.to_string())
                .and_then(|d| ModelEngine::load(weights, wavlm.as_deref(), d).map_err(|e| e.to_string()))
            {
                Ok(e) => Some(Arc::new(e)),
                Err(e) => {
                    log::error!("gesture checkpoint {} did not load: {e}; speakers will stay idle", weights.display());
                    None
                }
            },
        };
        let threads = self.worker_threads.and_then(|n| match rayon::ThreadPoolBuilder::new().num_threads(n.max(1)).thread_name(|i| format!("persona-gestor-{i}")).build() {
            Ok(p) => Some(Arc::new(p)),
            Err(e) => {
                log::warn!("could not start {n} gesture worker threads ({e}); using the global pool");
                None
            }
        });
        if let Some(engine) = engine {
            app.insert_resource(jobs::ModelSkeleton(engine.skeleton().clone())).insert_resource(jobs::EngineHandle(engine, threads));
        }
        if let Some(audio) = audio::make_audio(self.audio) {
            app.insert_resource(audio);
        }
        app.insert_resource(self.settings.clone())
            .init_resource::<GestureJobs>()
            .add_message::<DialogueRequest>()
            .add_message::<GestureStarted>()
            .add_message::<GestureReady>()
            .add_message::<GestureFailed>()
            .add_message::<PlaybackFinished>()
            .register_diagnostic(Diagnostic::new(playback::SKATE_SPEED))
            .configure_sets(PostUpdate, (GestureSystems::Playback, GestureSystems::Pose, GestureSystems::FootCheck).chain().after(AnimationSystems).before(TransformSystems::Propagate))
            .add_systems(
                Update,
                (jobs::accept_requests, jobs::start_jobs.run_if(resource_exists::<jobs::EngineHandle>), jobs::poll_jobs, rig::bind_rigs)
                    .chain()
                    .in_set(GestureSystems::Jobs),
            )
            .add_systems(PostUpdate, ((audio::advance_audio, playback::advance_playback).chain().in_set(GestureSystems::Playback), playback::write_poses.in_set(GestureSystems::Pose), playback::check_feet.in_set(GestureSystems::FootCheck)));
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
    /// With a dedicated pool of `n` threads for the model's CPU maths.
    pub fn with_worker_threads(mut self, n: usize) -> Self {
        self.core.worker_threads = Some(n);
        self
    }
    /// With a backend device name.
    pub fn with_device(mut self, device: impl Into<String>) -> Self {
        self.core.device = device.into();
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
