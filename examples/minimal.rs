//! The smallest game with Persona-Gestor: one character says one line with gestures, using the
//! default plugin (the bundled model, the sound card).
//!
//! ```sh
//! cargo run --release --example minimal
//! ```

use bevy::prelude::*;
use bevy::world_serialization::WorldAssetRoot;
use bevy_persona_gestor::prelude::*;

fn main() -> AppExit {
    App::new()
        .add_plugins((DefaultPlugins, PersonaGestorPlugins::default()))
        .add_systems(Startup, setup)
        .add_observer(|ready: On<GestureReady>| info!("first motion {:.0} ms after the request", 1e3 * ready.latency))
        .run()
}

fn setup(mut commands: Commands, assets: Res<AssetServer>) {
    // The line is heard from the camera.
    commands.spawn((
        Camera3d::default(),
        DialogueListener,
        Transform::from_xyz(0.0, 1.4, 2.8).looking_at(Vec3::new(0.0, 1.1, 0.0), Vec3::Y),
    ));
    commands.spawn((DirectionalLight::default(), Transform::from_xyz(2.0, 4.0, 3.0).looking_at(Vec3::ZERO, Vec3::Y)));
    // Any humanoid glTF works; the bundled mannequin uses the model's own bone names.
    let character = assets.load(GltfAssetLabel::Scene(0).from_asset("characters/mannequin.glb"));
    let npc = commands.spawn((Name::new("npc"), Speaker::default(), WorldAssetRoot(character))).id();
    // Requests wait for the engine and the audio asset to load, then play from the first chunk.
    commands.entity(npc).say(assets.load::<DialogueClip>("lines/greeting.wav"));
}
