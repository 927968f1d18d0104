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

use bevy::prelude::*;
use bevy::render::view::screenshot::{Screenshot, save_to_disk};
use bevy_egui::EguiPlugin;
use bevy_persona_gestor::prelude::*;
use clap::Parser;

mod scene;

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

fn main() -> AppExit {
    let options = Options::parse();
    let engine = match &options.checkpoint {
        Some(weights) => EngineSource::Checkpoint { weights: weights.clone(), wavlm: None },
        None => EngineSource::default(),
    };
    let smoke = options.frames.is_some();
    let character = options.character.clone().unwrap_or_else(|| scene::NpcScene::default().character);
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
    .add_plugins(scene::NpcScene { rig: rig_map(&options.rig, &character), character, everyone_speaks: smoke })
    .insert_resource(options)
    .add_systems(Update, smoke_run)
    .run()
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
