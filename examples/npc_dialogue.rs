//! The NPC dialogue scene: three mannequin NPCs with their own voices and a player you walk
//! around with WASD / the arrow keys. Walk up to an NPC and it says its next line, gesturing
//! with Persona-Gestor, then returns to idle. F9 toggles the debug panel.
//!
//! ```sh
//! cargo run --release --example npc_dialogue
//! # headless smoke run (CI): every NPC speaks at once, a screenshot after N frames, then exit
//! xvfb-run -a cargo run --example npc_dialogue -- --frames 120 --screenshot shot.png
//! ```
//!
//! The engine is the demo checkpoint under `assets/demo/` when present (or `--checkpoint
//! PATH`); without one the plugin's stub engine animates, and a warning says so.

use std::path::PathBuf;
use std::sync::Arc;

use bevy::prelude::*;
use bevy::render::view::screenshot::{Screenshot, save_to_disk};
use bevy::world_serialization::WorldAssetRoot;
use bevy_egui::EguiPlugin;
use bevy_persona_gestor::engine::DialogueLine;
use bevy_persona_gestor::*;

const DEMO_CHECKPOINT: &str = "assets/demo/persona_gestor_demo.safetensors";
const TALK_DISTANCE: f32 = 1.8;

#[derive(Resource, Debug, Clone, Default)]
struct Options {
    frames: Option<u32>,
    screenshot: Option<PathBuf>,
    checkpoint: Option<PathBuf>,
}

fn parse_args() -> Options {
    let mut o = Options::default();
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        match a.as_str() {
            "--frames" => o.frames = args.next().and_then(|v| v.parse().ok()),
            "--screenshot" => o.screenshot = args.next().map(PathBuf::from),
            "--checkpoint" => o.checkpoint = args.next().map(PathBuf::from),
            other => eprintln!("ignoring unknown argument {other}"),
        }
    }
    o
}

#[derive(Component, Debug)]
struct Npc {
    lines: Vec<PathBuf>,
    next: usize,
    cooldown: f32,
}

#[derive(Component, Debug)]
struct Player;

fn main() -> AppExit {
    let options = parse_args();
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let ckpt = options.checkpoint.clone().unwrap_or_else(|| root.join(DEMO_CHECKPOINT));
    let engine = if ckpt.exists() {
        EngineSource::Checkpoint { weights: ckpt, wavlm: None }
    } else {
        log::warn!("no gesture checkpoint at {}: NPCs use the stub engine's placeholder beats", ckpt.display());
        EngineSource::Custom(Arc::new(StubEngine::default()))
    };
    let smoke = options.frames.is_some();
    let audio = if smoke { AudioBackendChoice::Mock } else { AudioBackendChoice::Auto };
    let mut app = App::new();
    if smoke {
        // A fixed 30 fps clock: the screenshot shows the same moment however slow the renderer.
        app.insert_resource(bevy::time::TimeUpdateStrategy::ManualDuration(std::time::Duration::from_secs_f32(1.0 / 30.0)));
    }
    app
        .add_plugins(
            DefaultPlugins
                .set(WindowPlugin {
                    primary_window: Some(Window { title: "Persona-Gestor: NPC dialogue".into(), resolution: (960, 540).into(), ..default() }),
                    ..default()
                })
                // The repository's assets, wherever the binary is started from.
                .set(AssetPlugin { file_path: root.join("assets").display().to_string(), ..default() }),
        )
        .add_plugins(EguiPlugin::default())
        .add_plugins(PersonaGestorPlugins::default().with_engine(engine).with_audio(audio))
        .insert_resource(options)
        .add_systems(Startup, setup)
        .add_systems(Update, (move_player, talk_on_approach, cool_down, smoke_run))
        .run()
}

fn setup(mut commands: Commands, assets: Res<AssetServer>, mut meshes: ResMut<Assets<Mesh>>, mut materials: ResMut<Assets<StandardMaterial>>, options: Res<Options>) {
    commands.spawn((Camera3d::default(), Transform::from_xyz(0.0, 2.4, 6.5).looking_at(Vec3::new(0.0, 1.0, 0.0), Vec3::Y)));
    commands.spawn((DirectionalLight { illuminance: 9_000.0, shadow_maps_enabled: true, ..default() }, Transform::from_xyz(3.0, 6.0, 4.0).looking_at(Vec3::ZERO, Vec3::Y)));
    commands.insert_resource(GlobalAmbientLight { brightness: 400.0, ..default() });
    commands.spawn((Mesh3d(meshes.add(Plane3d::default().mesh().size(14.0, 14.0))), MeshMaterial3d(materials.add(Color::srgb(0.35, 0.45, 0.32)))));
    commands.spawn((
        Player,
        Name::new("Player"),
        Mesh3d(meshes.add(Capsule3d::new(0.25, 1.1))),
        MeshMaterial3d(materials.add(Color::srgb(0.25, 0.35, 0.75))),
        Transform::from_xyz(0.0, 0.8, 3.0),
    ));
    let lines = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("assets/lines");
    let mannequin = assets.load(GltfAssetLabel::Scene(0).from_asset("characters/mannequin.glb"));
    for (i, name) in ["mira", "bram", "odo"].into_iter().enumerate() {
        let x = (i as f32 - 1.0) * 2.2;
        let entity = commands
            .spawn((
                Name::new(name),
                Speaker::default(),
                WorldAssetRoot(mannequin.clone()),
                Transform::from_xyz(x, 0.0, 0.0),
                Npc { lines: (1..=2).map(|k| lines.join(format!("{name}_{k}.wav"))).collect(), next: 0, cooldown: 0.0 },
            ))
            .id();
        if options.frames.is_some() {
            // Smoke run: everyone talks at once so the screenshot shows gestures.
            commands.write_message(DialogueRequest { speaker: entity, line: DialogueLine::File(lines.join(format!("{name}_1.wav"))) });
        }
    }
}

fn move_player(keys: Res<ButtonInput<KeyCode>>, time: Res<Time>, mut player: Query<&mut Transform, With<Player>>) {
    let mut d = Vec3::ZERO;
    for (k, v) in [(KeyCode::KeyW, -Vec3::Z), (KeyCode::ArrowUp, -Vec3::Z), (KeyCode::KeyS, Vec3::Z), (KeyCode::ArrowDown, Vec3::Z), (KeyCode::KeyA, -Vec3::X), (KeyCode::ArrowLeft, -Vec3::X), (KeyCode::KeyD, Vec3::X), (KeyCode::ArrowRight, Vec3::X)] {
        if keys.pressed(k) {
            d += v;
        }
    }
    for mut t in &mut player {
        t.translation += d.normalize_or_zero() * 2.5 * time.delta_secs();
    }
}

fn talk_on_approach(
    player: Query<&Transform, With<Player>>,
    mut npcs: Query<(Entity, &GlobalTransform, &SpeakerState, &mut Npc)>,
    mut requests: MessageWriter<DialogueRequest>,
) {
    let Ok(p) = player.single() else { return };
    for (e, at, state, mut npc) in &mut npcs {
        let near = at.translation().with_y(0.0).distance(p.translation.with_y(0.0)) < TALK_DISTANCE;
        if near && !state.is_busy() && npc.cooldown <= 0.0 && !npc.lines.is_empty() {
            let line = npc.lines[npc.next % npc.lines.len()].clone();
            npc.next += 1;
            npc.cooldown = 2.0;
            requests.write(DialogueRequest { speaker: e, line: DialogueLine::File(line) });
        }
    }
}

fn cool_down(time: Res<Time>, mut npcs: Query<(&SpeakerState, &mut Npc)>) {
    for (state, mut npc) in &mut npcs {
        if !state.is_busy() {
            npc.cooldown -= time.delta_secs();
        }
    }
}

fn smoke_run(mut commands: Commands, options: Res<Options>, mut frame: Local<u32>, mut exit: MessageWriter<AppExit>) {
    let Some(frames) = options.frames else { return };
    *frame += 1;
    if *frame == frames {
        if let Some(path) = &options.screenshot {
            commands.spawn(Screenshot::primary_window()).observe(save_to_disk(path.clone()));
        }
    }
    // A few frames for the screenshot to be written.
    if *frame >= frames + 10 {
        exit.write(AppExit::Success);
    }
}
