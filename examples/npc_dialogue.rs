//! The NPC dialogue scene: three mannequin NPCs with their own voices and a player you walk
//! around with WASD / the arrow keys. Walk up to an NPC and it turns to you and says its next
//! line, gesturing with Persona-Gestor as soon as the first chunk is ready. Odo walks on the
//! spot (standing in for the game's own locomotion clip) and gestures with his upper body
//! only. F9 toggles the debug panel.
//!
//! ```sh
//! cargo run --release --example npc_dialogue
//! # headless smoke run (CI): every NPC speaks at once, a screenshot after N frames, then exit
//! xvfb-run -a cargo run --example npc_dialogue -- --frames 120 --screenshot shot.png
//! ```
//!
//! The engine is the bundled demo checkpoint unless `--checkpoint PATH` names another. Lines
//! baked into `assets/bake/` (`persona-gestor bake assets/lines --out assets/bake --asset-root
//! assets`) play from the bake; the rest, or all with `--live`, are generated as they are said.
// The example reports to the terminal that runs it.
#![allow(clippy::print_stdout, clippy::print_stderr)]

use std::path::PathBuf;

use bevy::app::AnimationSystems;
use bevy::prelude::*;
use bevy::render::view::screenshot::{Screenshot, save_to_disk};
use bevy::world_serialization::WorldAssetRoot;
use bevy_egui::EguiPlugin;
use bevy_persona_gestor::prelude::*;
use clap::Parser;

const TALK_DISTANCE: f32 = 1.9;

/// Command-line options.
#[derive(Parser, Resource, Debug, Clone)]
#[command(about = "Persona-Gestor NPC dialogue scene")]
struct Options {
    /// Headless smoke run: every NPC speaks at once, exit after this many frames (at a fixed
    /// 30 fps clock).
    #[arg(long)]
    frames: Option<u32>,
    /// Save a screenshot at the last frame of a smoke run.
    #[arg(long)]
    screenshot: Option<PathBuf>,
    /// Also save a screenshot every this many frames of a smoke run (`<screenshot>_<frame>.png`),
    /// for a frame strip.
    #[arg(long)]
    strip_every: Option<u32>,
    /// A gesture checkpoint instead of the bundled demo model (with `<name>.pipeline.json`).
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    /// Generate every line live even when `assets/bake/manifest.json` has it baked.
    #[arg(long)]
    live: bool,
    /// Another humanoid glTF for the NPCs, as an asset path (e.g. `characters/local/Xbot.glb`:
    /// `assets/characters/local/` is ignored by git, for characters you may not ship).
    #[arg(long)]
    character: Option<String>,
    /// The bone naming of `--character`: canonical, quaternius, mixamo, unreal or vrm (the
    /// humanoid table is read from the file; Bevy's loader takes a `.vrm` copied as `.glb`).
    #[arg(long, default_value = "canonical")]
    rig: String,
}

#[derive(Component, Debug)]
struct Npc {
    lines: Vec<Handle<DialogueClip>>,
    next: usize,
    cooldown: f32,
}

#[derive(Component, Debug)]
struct Player;

/// Stands in for a game's walk cycle on one NPC: hips and legs step on the spot, written where
/// an `AnimationPlayer` would write them (in `AnimationSystems`).
#[derive(Component, Debug, Default)]
struct StepInPlace {
    legs: Option<[Entity; 4]>,
}

fn main() -> AppExit {
    let options = Options::parse();
    let engine = match &options.checkpoint {
        Some(weights) => EngineSource::Checkpoint { weights: weights.clone(), wavlm: None },
        None => EngineSource::default(),
    };
    let smoke = options.frames.is_some();
    // Lines baked ahead of time (see the README: `persona-gestor bake assets/lines --out
    // assets/bake --asset-root assets`) play without generating; without a bake they are
    // generated live.
    let bake = concat!(env!("CARGO_MANIFEST_DIR"), "/assets/bake/manifest.json");
    // PERSONA_GESTOR_CPU_KERNELS, _WEIGHTS and _STUDENT (see docs/testing.md) are read here, at
    // the game's edge: the plugin itself reads no environment.
    let mut gestures = PersonaGestorPlugins::default().with_engine(engine).with_model_options(ModelOptions::from_env());
    if !options.live && std::path::Path::new(bake).exists() {
        println!("playing baked lines from {bake}");
        gestures = gestures.with_library("bake/manifest.json");
    }
    // Headless runs have no sound card; a game run opens the real device.
    let audio = if smoke { AudioBackendChoice::Mock } else { AudioBackendChoice::Auto };
    let mut app = App::new();
    if smoke {
        // A fixed 30 fps clock: the screenshot shows the same moment however slow the renderer.
        app.insert_resource(bevy::time::TimeUpdateStrategy::ManualDuration(std::time::Duration::from_secs_f32(
            1.0 / 30.0,
        )));
    }
    app.add_plugins(
        DefaultPlugins
            .set(WindowPlugin {
                primary_window: Some(Window {
                    title: "Persona-Gestor: NPC dialogue".into(),
                    resolution: (1280, 720).into(),
                    ..default()
                }),
                ..default()
            })
            // The repository's assets, wherever the binary is started from.
            .set(AssetPlugin { file_path: concat!(env!("CARGO_MANIFEST_DIR"), "/assets").into(), ..default() }),
    )
    .add_plugins(EguiPlugin::default())
    .add_plugins(gestures.with_audio(audio))
    .insert_resource(options)
    .add_systems(Startup, setup)
    .add_systems(Update, (move_player, talk_on_approach, face_the_player, cool_down, smoke_run))
    .add_systems(PostUpdate, step_in_place.in_set(AnimationSystems))
    .run()
}

fn setup(
    mut commands: Commands,
    assets: Res<AssetServer>,
    mut meshes: ResMut<Assets<Mesh>>,
    mut materials: ResMut<Assets<StandardMaterial>>,
    options: Res<Options>,
) {
    // Framed so that all three NPCs and the player are in view, the panel docked top left.
    commands.spawn((
        Camera3d::default(),
        DialogueListener,
        Transform::from_xyz(0.9, 2.3, 6.6).looking_at(Vec3::new(0.5, 0.95, 0.0), Vec3::Y),
    ));
    commands.spawn((
        DirectionalLight { illuminance: 9_000.0, shadow_maps_enabled: true, ..default() },
        Transform::from_xyz(3.0, 6.0, 4.0).looking_at(Vec3::ZERO, Vec3::Y),
    ));
    commands.insert_resource(GlobalAmbientLight { brightness: 450.0, ..default() });
    commands.spawn((
        Mesh3d(meshes.add(Plane3d::default().mesh().size(16.0, 16.0))),
        MeshMaterial3d(materials.add(Color::srgb(0.35, 0.45, 0.32))),
    ));
    commands.spawn((
        Player,
        Name::new("Player"),
        Mesh3d(meshes.add(Capsule3d::new(0.25, 1.1))),
        MeshMaterial3d(materials.add(Color::srgb(0.25, 0.35, 0.75))),
        Transform::from_xyz(2.4, 0.8, 2.3),
    ));
    let character = options.character.clone().unwrap_or_else(|| "characters/mannequin.glb".to_owned());
    let rig = rig_map(&options.rig, &character);
    let mannequin = assets.load(GltfAssetLabel::Scene(0).from_asset(character));
    for (i, name) in ["mira", "bram", "odo"].into_iter().enumerate() {
        let x = (i as f32 - 1.0) * 2.0;
        let lines: Vec<Handle<DialogueClip>> = (1..=2).map(|k| assets.load(format!("lines/{name}_{k}.wav"))).collect();
        let mut npc = commands.spawn((
            Name::new(name),
            Speaker::default(),
            rig.clone(),
            WorldAssetRoot(mannequin.clone()),
            // Facing the camera a little, turned toward the middle.
            Transform::from_xyz(x, 0.0, 0.0).with_rotation(Quat::from_rotation_y(-0.25 * (i as f32 - 1.0))),
            Npc { lines: lines.clone(), next: 0, cooldown: 0.0 },
        ));
        if name == "odo" {
            // The game's own walk cycle drives his legs; the line drives his upper body.
            npc.insert((StepInPlace::default(), GestureLayer::upper_body()));
        }
        if options.frames.is_some() {
            // Smoke run: everyone talks at once so the screenshot shows gestures (and cues).
            let at = GlobalTransform::from(Transform::from_xyz(x, 0.0, 0.0));
            npc.say(with_cues(name, lines[0].clone(), &at, Vec3::new(2.4, 0.8, 2.3)));
        }
    }
}

/// The bone map `--rig` names for the character at `asset` (under `assets/`).
fn rig_map(rig: &str, asset: &str) -> RigMap {
    let preset = match rig {
        "quaternius" => BonePreset::Quaternius,
        "mixamo" => BonePreset::Mixamo,
        "unreal" => BonePreset::Unreal,
        "vrm" => {
            let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("assets").join(asset);
            match std::fs::read(&path)
                .map_err(|e| e.to_string())
                .and_then(|b| RigMap::from_vrm(&b).map_err(|e| e.to_string()))
            {
                Ok(map) => return map,
                Err(e) => {
                    warn!("{}: {e}; falling back to the VRM names", path.display());
                    BonePreset::Vrm
                }
            }
        }
        _ => BonePreset::Canonical,
    };
    RigMap::preset(preset)
}

fn move_player(keys: Res<ButtonInput<KeyCode>>, time: Res<Time>, mut player: Query<&mut Transform, With<Player>>) {
    let mut d = Vec3::ZERO;
    for (k, v) in [
        (KeyCode::KeyW, -Vec3::Z),
        (KeyCode::ArrowUp, -Vec3::Z),
        (KeyCode::KeyS, Vec3::Z),
        (KeyCode::ArrowDown, Vec3::Z),
        (KeyCode::KeyA, -Vec3::X),
        (KeyCode::ArrowLeft, -Vec3::X),
        (KeyCode::KeyD, Vec3::X),
        (KeyCode::ArrowRight, Vec3::X),
    ] {
        if keys.pressed(k) {
            d += v;
        }
    }
    for mut t in &mut player {
        t.translation += d.normalize_or_zero() * 2.5 * time.delta_secs();
    }
}

fn talk_on_approach(
    mut commands: Commands,
    player: Query<&Transform, With<Player>>,
    mut npcs: Query<(Entity, &GlobalTransform, &SpeakerState, &Name, &mut Npc)>,
) {
    let Ok(p) = player.single() else { return };
    for (e, at, state, name, mut npc) in &mut npcs {
        let near = at.translation().with_y(0.0).distance(p.translation.with_y(0.0)) < TALK_DISTANCE;
        if near && !state.is_busy() && npc.cooldown <= 0.0 && !npc.lines.is_empty() {
            let line = npc.lines[npc.next % npc.lines.len()].clone();
            npc.next += 1;
            npc.cooldown = 2.0;
            commands.entity(e).say(with_cues(name, line, at, p.translation));
        }
    }
}

/// Mira's script: she points at the player two seconds into her line (and holds it a second).
/// A talking NPC turns to face the player (`face_the_player`), so the direction is taken, from
/// where the player stands when she is asked, in the frame she turns to: ahead of her, up or
/// down to the player from her shoulder. Bram's nod and Odo's shrug come with their WAVs
/// (`assets/lines/*.cues.json`), so a bake picks them up and their lines still play baked.
fn with_cues(name: &str, line: Handle<DialogueClip>, at: &GlobalTransform, player: Vec3) -> DialogueLine {
    let line = DialogueLine::clip(line);
    match name {
        "mira" => {
            let to = player - (at.translation() + Vec3::Y * 1.4);
            // The mannequin faces +Z: once she faces the player, the player is at +Z.
            let ahead = Vec3::new(0.0, to.y, to.with_y(0.0).length()).normalize_or(Vec3::Z);
            line.with_cue(
                Cue::new(CueKind::Point, 2.0)
                    .with_hand(Hand::Right)
                    .with_target(ahead.as_dvec3().to_array())
                    .with_hold(1.0),
            )
        }
        _ => line,
    }
}

/// A talking NPC turns to face the player (the line's own root motion adds to this).
fn face_the_player(
    time: Res<Time>,
    player: Query<&Transform, (With<Player>, Without<Npc>)>,
    mut npcs: Query<(&mut Transform, &SpeakerState), With<Npc>>,
) {
    let Ok(p) = player.single() else { return };
    for (mut t, state) in &mut npcs {
        if !state.is_busy() {
            continue;
        }
        let to = (p.translation - t.translation).with_y(0.0);
        if to.length() < 1e-3 {
            continue;
        }
        // The mannequin faces +Z.
        let want = Quat::from_rotation_y(to.x.atan2(to.z));
        t.rotation = t.rotation.slerp(want, (3.0 * time.delta_secs()).min(1.0));
    }
}

fn cool_down(time: Res<Time>, mut npcs: Query<(&SpeakerState, &mut Npc)>) {
    for (state, mut npc) in &mut npcs {
        if !state.is_busy() {
            npc.cooldown -= time.delta_secs();
        }
    }
}

fn step_in_place(
    time: Res<Time>,
    mut walkers: Query<(Entity, &mut StepInPlace)>,
    children: Query<&Children>,
    names: Query<&Name>,
    mut bones: Query<&mut Transform>,
) {
    let t = time.elapsed_secs();
    for (root, mut walk) in &mut walkers {
        if walk.legs.is_none() {
            let find =
                |want: &str| children.iter_descendants(root).find(|&e| names.get(e).is_ok_and(|n| n.as_str() == want));
            if let (Some(a), Some(b), Some(c), Some(d)) =
                (find("LeftUpLeg"), find("LeftLeg"), find("RightUpLeg"), find("RightLeg"))
            {
                walk.legs = Some([a, b, c, d]);
            }
        }
        let Some([lu, ll, ru, rl]) = walk.legs else { continue };
        let phase = 2.0 * std::f32::consts::PI * 0.9 * t;
        for (up, low, sign) in [(lu, ll, 1.0), (ru, rl, -1.0)] {
            let lift = (sign * phase.sin()).max(0.0);
            if let Ok(mut u) = bones.get_mut(up) {
                u.rotation = Quat::from_rotation_x(-0.55 * lift);
            }
            if let Ok(mut l) = bones.get_mut(low) {
                l.rotation = Quat::from_rotation_x(1.0 * lift);
            }
        }
    }
}

fn smoke_run(mut commands: Commands, options: Res<Options>, mut frame: Local<u32>, mut exit: MessageWriter<AppExit>) {
    let Some(frames) = options.frames else { return };
    *frame += 1;
    if let Some(path) = &options.screenshot {
        let strip = options.strip_every.is_some_and(|k| k > 0 && (*frame).is_multiple_of(k) && *frame < frames);
        if strip {
            let stem = path.with_extension("");
            commands.spawn(Screenshot::primary_window()).observe(save_to_disk(PathBuf::from(format!(
                "{}_{:04}.png",
                stem.display(),
                *frame
            ))));
        }
        if *frame == frames {
            commands.spawn(Screenshot::primary_window()).observe(save_to_disk(path.clone()));
        }
    }
    // A few frames for the screenshot to be written.
    if *frame >= frames + 10 {
        exit.write(AppExit::Success);
    }
}
