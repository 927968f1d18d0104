//! Everything a game needs: `use bevy_persona_gestor::prelude::*;`.

pub use crate::audio::{AudioBackendChoice, DialogueListener};
pub use crate::dialogue::{DialogueClip, DialogueLine};
pub use crate::engine::{ComputeDevice, EngineSource, EngineStatus, EngineStatusChanged, GestureEngine};
pub use crate::error::GestureError;
pub use crate::layer::{GestureLayer, JointMask};
pub use crate::rig::{BonePreset, RigMap};
pub use crate::settings::{GestureOverrides, GestureSettings, SeedPolicy, StepGrid};
pub use crate::speaker::{
    DialogueRequest, FootSkate, GestureCancelled, GestureFailed, GestureReady, GestureStarted, PlaybackFinished,
    Speaker, SpeakerCommands, SpeakerState, StopSpeaking,
};
pub use crate::{GestureSystems, PersonaGestorPlugin, PersonaGestorPlugins};
