//! Everything a game needs: `use bevy_persona_gestor::prelude::*;`.

pub use crate::audio::{AudioBackendChoice, DialogueListener, GestureAudioPlugin};
pub use crate::dialogue::{DialogueClip, DialogueLine, LineSource};
pub use crate::engine::{ComputeDevice, EngineSource, EngineStatus, Generation, GestureEngine};
pub use crate::error::GestureError;
pub use crate::foot::{FootSkate, GestureFootCheckPlugin};
pub use crate::jobs::GestureJobsPlugin;
pub use crate::layer::{GestureLayer, JointMask};
pub use crate::messages::{
    EngineStatusChanged, GestureCancelled, GestureFailed, GestureReady, GestureStarted, PlaybackFinished,
};
pub use crate::playback::GesturePlaybackPlugin;
pub use crate::rig::{BonePreset, RigMap};
pub use crate::settings::{GestureOverrides, GestureSettings, SeedPolicy, StepGrid};
pub use crate::speaker::{DialogueRequest, JobId, Speaker, SpeakerCommands, SpeakerState, StopSpeaking};
pub use crate::{
    GestureAssetsPlugin, GestureEnginePlugin, GestureSystems, ModelOptions, PersonaGestorPlugin, PersonaGestorPlugins,
};
pub use persona_gestor_motion::cue::{Cue, CueKind, Hand};
