//! The base of the group, [`PersonaGestorPlugin`]: what the other plugins share.

use bevy::app::AnimationSystems;
use bevy::prelude::*;
use bevy::transform::TransformSystems;

use crate::messages::{
    EngineStatusChanged, GestureCancelled, GestureFailed, GestureReady, GestureStarted, PlaybackFinished,
};
use crate::sets::{GestureSystems, JobSteps, PlaybackSteps};
use crate::settings::GestureSettings;
use crate::speaker::{DialogueRequest, StopSpeaking};

/// The base every other plugin of [`PersonaGestorPlugins`](crate::PersonaGestorPlugins)
/// builds on: the [`GestureSettings`] resource (with these initial settings), every message
/// the plugins read or write (requests, and the results: [`GestureStarted`](crate::GestureStarted), [`GestureReady`](crate::GestureReady), [`GestureFailed`](crate::GestureFailed), …), and
/// the order of the [`GestureSystems`] sets (after Bevy's `AnimationSystems`, before transform
/// propagation). It runs no system of its own.
///
/// Do not disable it while any other plugin of the group is added: they read its settings and
/// write its messages (each says so at start-up when it is missing).
#[derive(Debug, Clone, Default)]
pub struct PersonaGestorPlugin {
    /// Initial settings.
    pub settings: GestureSettings,
}

impl Plugin for PersonaGestorPlugin {
    fn build(&self, app: &mut App) {
        app.insert_resource(self.settings.clone())
            .register_type::<GestureSettings>()
            .add_message::<DialogueRequest>()
            .add_message::<StopSpeaking>()
            .add_message::<GestureStarted>()
            .add_message::<GestureReady>()
            .add_message::<GestureFailed>()
            .add_message::<GestureCancelled>()
            .add_message::<PlaybackFinished>()
            .add_message::<EngineStatusChanged>()
            .configure_sets(
                Update,
                (JobSteps::Engine, JobSteps::Requests, JobSteps::Bind).chain().in_set(GestureSystems::Jobs),
            )
            .configure_sets(
                PostUpdate,
                (GestureSystems::Playback, GestureSystems::Pose, GestureSystems::FootCheck)
                    .chain()
                    .after(AnimationSystems)
                    .before(TransformSystems::Propagate),
            )
            .configure_sets(
                PostUpdate,
                (PlaybackSteps::Audio, PlaybackSteps::Clock).chain().in_set(GestureSystems::Playback),
            );
    }
}
