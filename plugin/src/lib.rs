#![doc = include_str!("../README.md")]

mod assets;
mod audio;
mod base;
mod binding;
mod checkpoint;
mod dialogue;
mod engine;
mod error;
mod foot;
mod jobs;
mod layer;
mod library;
mod loading;
mod messages;
#[cfg(feature = "debug-panel")]
mod panel;
mod playback;
pub mod prelude;
mod rig;
mod sets;
mod settings;
mod speaker;
mod stub;
mod workers;

use bevy::app::PluginGroupBuilder;
use bevy::prelude::*;

pub use assets::GestureAssetsPlugin;
pub use audio::{
    AudioBackendChoice, AudioBackendKind, AudioEvent, AudioOut, DialogueAudio, DialogueListener, GestureAudioPlugin,
    SoundId,
};
pub use base::PersonaGestorPlugin;
pub use checkpoint::{GestureCheckpoint, GestureCheckpointLoader};
pub use dialogue::{DialogueClip, DialogueClipLoader, DialogueClipSettings, DialogueLine, LineSource};
pub use engine::{
    BatchLines, ComputeDevice, EngineHandle, EngineRequest, EngineSource, EngineStatus, Generation, GestureEngine,
    JobProgress, LineChunk, LineStream, ModelEngine, ModelSkeleton,
};
pub use error::GestureError;
pub use foot::{FootSkate, GestureFootCheckPlugin, SKATE_SPEED};
pub use jobs::{GestureJobs, GestureJobsPlugin, JobRecord};
pub use layer::{GestureLayer, JointMask};
pub use library::{GestureLibraries, GestureLibrary, GestureLibraryLoader};
pub use loading::{GestureEnginePlugin, default_worker_threads};
pub use messages::{
    EngineStatusChanged, GestureCancelled, GestureFailed, GestureReady, GestureStarted, PlaybackFinished,
};
#[cfg(feature = "debug-panel")]
pub use panel::{GesturePanel, GesturePanelPlugin};
/// How the model runs ([`PersonaGestorPlugins::with_model_options`]).
pub use persona_gestor_model::ModelOptions;
/// How the model's CPU step weights are held ([`PersonaGestorPlugins::with_weights`]).
pub use persona_gestor_model::WeightPrecision;
pub use persona_gestor_motion::cue::{Cue, CueKind, CueTime, Hand, LineScript};
pub use playback::GesturePlaybackPlugin;
pub use rig::{BoneMapping, BonePreset, BoundBone, RigBinding, RigBone, RigMap, bind, facing_fix, map_bones};
pub use sets::GestureSystems;
pub use settings::{EffectiveSettings, GestureOverrides, GestureSettings, SeedPolicy, StepGrid};
pub use speaker::{DialogueRequest, JobId, Playback, Speaker, SpeakerCommands, SpeakerState, StopSpeaking};
pub use stub::StubEngine;

/// All of Persona-Gestor, as a group of plugins that each do one job (added in this order):
///
/// | plugin | what it does |
/// | --- | --- |
/// | [`PersonaGestorPlugin`] | the base: settings, messages, the order of [`GestureSystems`] |
/// | [`GestureAssetsPlugin`] | the WAV, checkpoint and bake asset loaders; the bakes of [`with_library`](Self::with_library) |
/// | [`GestureEnginePlugin`] | loads the engine and its thread pool; [`EngineStatus`] |
/// | [`GestureJobsPlugin`] | requests, the worker threads, streamed generation; [`GestureJobs`] |
/// | [`GesturePlaybackPlugin`] | rig binding, line clocks, blending, root motion, bone poses |
/// | [`GestureAudioPlugin`] | each line's audio through kira, at the speaker |
/// | [`GestureFootCheckPlugin`] | foot contact and skating ([`FootSkate`]) |
/// | `GesturePanelPlugin` | the egui debug panel (the `debug-panel` feature; needs `EguiPlugin`) |
///
/// Each plugin's page says what a game loses by disabling it. The builder methods configure
/// the plugins before the group is added; to leave one out, or to replace one, go through
/// Bevy's `PluginGroupBuilder`:
///
/// ```no_run
/// use bevy::prelude::*;
/// use bevy_persona_gestor::prelude::*;
///
/// App::new().add_plugins((
///     DefaultPlugins,
///     PersonaGestorPlugins::default()
///         .with_library("bake/manifest.json")
///         .build()
///         // The game plays the dialogue audio itself.
///         .disable::<GestureAudioPlugin>()
///         .disable::<GestureFootCheckPlugin>(),
/// ));
/// ```
///
/// Every plugin but the base and the panel can be disabled on its own; the others keep
/// working with what is left (the base must stay while any other is added).
#[derive(Debug, Clone, Default)]
pub struct PersonaGestorPlugins {
    /// The base plugin's options (the initial settings).
    pub core: PersonaGestorPlugin,
    /// The asset plugin's options (the bakes to load).
    pub assets: GestureAssetsPlugin,
    /// The engine plugin's options (the engine, its device, weights and threads).
    pub engine: GestureEnginePlugin,
    /// The audio plugin's options (the backend).
    pub audio: GestureAudioPlugin,
}

impl PersonaGestorPlugins {
    /// With an engine.
    pub fn with_engine(mut self, engine: EngineSource) -> Self {
        self.engine.source = engine;
        self
    }
    /// With an audio backend.
    pub fn with_audio(mut self, audio: AudioBackendChoice) -> Self {
        self.audio.backend = audio;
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
        self.engine.model.weights = precision;
        self
    }
    /// With the model run as `options` say (CPU kernels, step weights, the student; e.g.
    /// [`ModelOptions::from_env`] in a game's `main`).
    pub fn with_model_options(mut self, options: ModelOptions) -> Self {
        self.engine.model = options;
        self
    }
    /// With a dedicated pool of `n` threads for the model's CPU maths.
    pub fn with_worker_threads(mut self, n: usize) -> Self {
        self.engine.worker_threads = Some(n);
        self
    }
    /// Where lines are generated (worker threads, or slices of the main thread's frames).
    pub fn with_generation(mut self, generation: Generation) -> Self {
        self.engine.generation = generation;
        self
    }
    /// With a compute device.
    pub fn with_device(mut self, device: ComputeDevice) -> Self {
        self.engine.device = device;
        self
    }
    /// With a bake manifest (an asset path) whose clips play instead of generating their lines.
    pub fn with_library(mut self, manifest: impl Into<String>) -> Self {
        self.assets.libraries.push(manifest.into());
        self
    }
}

impl PluginGroup for PersonaGestorPlugins {
    fn build(self) -> PluginGroupBuilder {
        let g = PluginGroupBuilder::start::<Self>()
            .add(self.core)
            .add(self.assets)
            .add(self.engine)
            .add(GestureJobsPlugin)
            .add(GesturePlaybackPlugin)
            .add(self.audio)
            .add(GestureFootCheckPlugin);
        #[cfg(feature = "debug-panel")]
        let g = g.add(panel::GesturePanelPlugin);
        g
    }
}
