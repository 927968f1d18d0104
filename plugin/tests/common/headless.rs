//! A headless app around one engine with a manual 50 ms clock, and the speaker helpers the
//! generation tests share (`sliced.rs`, `remote.rs`).

use std::sync::Arc;
use std::time::Duration;

use bevy::prelude::*;
use bevy::time::TimeUpdateStrategy;
use bevy_persona_gestor::Playback;
use bevy_persona_gestor::prelude::*;

/// The plugin group on `engine`, generating as `generation` says, with the mock audio backend.
pub fn app(engine: impl GestureEngine, generation: Generation) -> App {
    let mut app = App::new();
    app.add_plugins((MinimalPlugins, TransformPlugin))
        .insert_resource(TimeUpdateStrategy::ManualDuration(Duration::from_millis(50)))
        .add_plugins(
            PersonaGestorPlugins::default()
                .with_engine(EngineSource::Custom(Arc::new(engine)))
                .with_audio(AudioBackendChoice::Mock)
                .with_generation(generation),
        );
    app
}

/// A new speaker asked to say `seconds` of silence at 16 kHz.
pub fn speak(app: &mut App, seconds: f32) -> Entity {
    let speaker = app.world_mut().spawn((Speaker::default(), Transform::default())).id();
    let line = DialogueLine::mono(vec![0.0; (seconds * 16_000.0) as usize], 16_000);
    app.world_mut().write_message(DialogueRequest { speaker, line });
    speaker
}

pub fn state(app: &App, speaker: Entity) -> SpeakerState {
    app.world().get::<SpeakerState>(speaker).cloned().unwrap_or_default()
}

pub fn playback(app: &App, speaker: Entity) -> Option<Playback> {
    match state(app, speaker) {
        SpeakerState::Playing(p) => Some(p),
        _ => None,
    }
}
