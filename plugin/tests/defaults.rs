//! The plugin as a game meets it: the default plugin runs the bundled model, WAV lines load
//! through the `AssetServer` and play at their own rate, and a missing file fails its line.
// Tests print what they measured, for the log of a failing run.
#![allow(clippy::print_stdout, clippy::print_stderr)]

use std::sync::Arc;
use std::time::Duration;

use bevy::prelude::*;
use bevy::time::TimeUpdateStrategy;
use bevy_persona_gestor::AudioEvent;
use bevy_persona_gestor::prelude::*;
use bevy_persona_gestor::{DialogueAudio, GestureLibraries, GestureLibrary, StubEngine, WeightPrecision};
use persona_gestor_motion::Skeleton;
use wait::update_until;

#[path = "common/wait.rs"]
mod wait;

/// `max` that keeps a NaN (for folds: a NaN anywhere makes the result NaN, which fails every
/// bound; `f64::max` would drop it).
fn nan_max(a: f64, b: f64) -> f64 {
    if a.is_nan() || b.is_nan() { f64::NAN } else { a.max(b) }
}

fn spawn_rig(app: &mut App, skeleton: &Skeleton) -> (Entity, Vec<Entity>) {
    let speaker = app.world_mut().spawn((Speaker::default(), Transform::default())).id();
    let mut bones: Vec<Entity> = Vec::new();
    for j in &skeleton.joints {
        let parent = j.parent.map_or(speaker, |p| bones[p]);
        let t = Vec3::new(j.offset[0] as f32, j.offset[1] as f32, j.offset[2] as f32);
        bones.push(
            app.world_mut().spawn((Name::new(j.name.clone()), Transform::from_translation(t), ChildOf(parent))).id(),
        );
    }
    (speaker, bones)
}

fn repo() -> std::path::PathBuf {
    std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

#[derive(Resource, Default)]
struct Seen(Vec<String>);

fn watch(
    mut seen: ResMut<Seen>,
    mut ready: MessageReader<GestureReady>,
    mut failed: MessageReader<GestureFailed>,
    mut done: MessageReader<PlaybackFinished>,
) {
    seen.0.extend(ready.read().map(|e| format!("ready {}", e.job)));
    seen.0.extend(failed.read().map(|e| match e.job {
        Some(job) => format!("failed {job}: {}", e.error),
        None => format!("failed (no job): {}", e.error),
    }));
    seen.0.extend(done.read().map(|e| format!("finished {}", e.job)));
}

#[test]
fn the_default_plugin_generates_real_motion_with_the_bundled_model() {
    assert!(matches!(EngineSource::default(), EngineSource::Bundled), "the default engine is the bundled checkpoint");
    let mut app = App::new();
    app.add_plugins((MinimalPlugins, TransformPlugin))
        .insert_resource(TimeUpdateStrategy::ManualDuration(Duration::from_millis(50)))
        .add_plugins(PersonaGestorPlugins::default().with_audio(AudioBackendChoice::Mock))
        .init_resource::<Seen>()
        .add_systems(Last, watch);
    assert_eq!(*app.world().resource::<EngineStatus>(), EngineStatus::Loading);
    // The demo model's skeleton: the canonical humanoid with fingers.
    let skeleton = Skeleton::canonical_humanoid(true);
    let (speaker, bones) = spawn_rig(&mut app, &skeleton);
    let clip = DialogueClip::from_wav_bytes(&std::fs::read(repo().join("assets/lines/greeting.wav")).expect("line"))
        .expect("decodes");
    let native_rate = clip.pcm.sample_rate;
    app.world_mut().write_message(DialogueRequest::new(speaker, DialogueLine::ready(Arc::new(clip))));
    assert!(update_until(&mut app, |a| !a.world().resource::<Seen>().0.is_empty()), "no line became ready");
    assert_eq!(app.world().resource::<Seen>().0, ["ready 1"]);
    assert_eq!(*app.world().resource::<EngineStatus>(), EngineStatus::Ready);
    // Real motion: over two seconds the arms and head move by more than the idle sway.
    let watched: Vec<Entity> = ["RightArm", "LeftForeArm", "Head", "RightHand"]
        .iter()
        .map(|n| bones[skeleton.index(n).expect("joint")])
        .collect();
    let start: Vec<Quat> = watched.iter().map(|&b| app.world().get::<Transform>(b).expect("bone").rotation).collect();
    let mut travel = vec![0.0f32; watched.len()];
    for _ in 0..40 {
        app.update();
        std::thread::sleep(Duration::from_millis(5));
        for (k, &b) in watched.iter().enumerate() {
            travel[k] = travel[k].max(app.world().get::<Transform>(b).expect("bone").rotation.angle_between(start[k]));
        }
    }
    assert!(travel.iter().sum::<f32>() > 0.2, "joints barely moved: {travel:?}");
    let SpeakerState::Playing(p) = app.world().get::<SpeakerState>(speaker).expect("state") else {
        panic!("not playing")
    };
    assert_eq!(p.frames().1, 149, "7.45 s at 20 fps");
    assert!(p.clip().frames.iter().all(|f| f.rotations.iter().all(|q| q.w.is_finite())));
    // Its audio plays from the file's own samples (espeak's 22.05 kHz), not the 16 kHz model input.
    let played = app.world().resource::<DialogueAudio>().events();
    assert!(
        matches!(played.first(), Some(AudioEvent::Played { sample_rate, channels: 1, .. }) if *sample_rate == native_rate),
        "{played:?}"
    );
    assert_eq!(native_rate, 22_050);
}

fn write_wav(path: &std::path::Path, rate: u32, channels: u16, seconds: f32) {
    let spec =
        hound::WavSpec { channels, sample_rate: rate, bits_per_sample: 16, sample_format: hound::SampleFormat::Int };
    let mut w = hound::WavWriter::create(path, spec).expect("wav");
    for i in 0..(seconds * rate as f32) as usize {
        for c in 0..channels {
            let v = (0.3 * (i as f32 * 0.05 * (c + 1) as f32).sin() * 32767.0) as i16;
            w.write_sample(v).expect("sample");
        }
    }
    w.finalize().expect("finalize");
}

#[test]
fn wav_lines_load_through_the_asset_server_and_play_at_their_own_rate() {
    let dir = std::env::temp_dir().join(format!("pg-assets-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("tmp");
    write_wav(&dir.join("stereo.wav"), 44_100, 2, 1.5);
    let mut app = stub_app(&dir);
    let (speaker, _) = spawn_rig(&mut app, &Skeleton::canonical_humanoid(false));
    let handle: Handle<DialogueClip> = app.world().resource::<AssetServer>().load("stereo.wav");
    app.world_mut().commands().entity(speaker).say(handle.clone());
    assert!(update_until(&mut app, |a| !a.world().resource::<Seen>().0.is_empty()), "the asset line never played");
    assert_eq!(app.world().resource::<Seen>().0, ["ready 1"]);
    let clip = app.world().resource::<Assets<DialogueClip>>().get(&handle).expect("loaded");
    assert_eq!((clip.pcm.sample_rate, clip.pcm.channels), (44_100, 2));
    assert!((clip.model_input.seconds() - 1.5).abs() < 1e-3, "the model input is 16 kHz mono of the same length");
    let played = app.world().resource::<DialogueAudio>().events();
    assert!(
        matches!(played.first(), Some(AudioEvent::Played { sample_rate: 44_100, channels: 2, frames: 66_150, .. })),
        "{played:?}"
    );
    // A file that is not there fails its line with the asset's error.
    let missing: Handle<DialogueClip> = app.world().resource::<AssetServer>().load("missing.wav");
    app.world_mut().commands().entity(speaker).say(missing);
    assert!(
        update_until(&mut app, |a| a.world().resource::<Seen>().0.iter().any(|e| e.starts_with("failed 2"))),
        "{:?}",
        app.world().resource::<Seen>().0
    );
    assert!(app.world().resource::<Seen>().0.iter().any(|e| e.starts_with("failed 2: dialogue asset did not load")));
    std::fs::remove_dir_all(&dir).ok();
}

/// The clip each speaker played, with the bundled model and a fixed seed.
fn clips_of(lines: &[&str]) -> Vec<Vec<persona_gestor_motion::ClipFrame>> {
    clips_with(lines, PersonaGestorPlugins::default())
}

/// [`clips_of`] with the given plugins (audio and settings set here).
fn clips_with(lines: &[&str], plugins: PersonaGestorPlugins) -> Vec<Vec<persona_gestor_motion::ClipFrame>> {
    let mut app = App::new();
    app.add_plugins((MinimalPlugins, TransformPlugin))
        .insert_resource(TimeUpdateStrategy::ManualDuration(Duration::from_millis(50)))
        .add_plugins(plugins.with_audio(AudioBackendChoice::None).with_settings(GestureSettings {
            seed_policy: SeedPolicy::Fixed(3),
            ddim_steps: 6,
            ..GestureSettings::default()
        }));
    let skeleton = Skeleton::canonical_humanoid(true);
    let speakers: Vec<Entity> = lines.iter().map(|_| spawn_rig(&mut app, &skeleton).0).collect();
    for (&s, name) in speakers.iter().zip(lines) {
        let clip = DialogueClip::from_wav_bytes(&std::fs::read(repo().join("assets/lines").join(name)).expect("line"))
            .expect("decodes");
        app.world_mut().write_message(DialogueRequest::new(s, DialogueLine::ready(Arc::new(clip))));
    }
    let complete = |a: &App| {
        speakers
            .iter()
            .all(|&s| matches!(a.world().get::<SpeakerState>(s), Some(SpeakerState::Playing(p)) if p.is_complete()))
    };
    assert!(update_until(&mut app, complete), "lines did not complete");
    speakers
        .iter()
        .map(|&s| match app.world().get::<SpeakerState>(s) {
            Some(SpeakerState::Playing(p)) => p.clip().frames.clone(),
            _ => unreachable!("checked above"),
        })
        .collect()
}

#[test]
fn lines_generated_as_one_batch_are_the_lines_generated_alone() {
    let together = clips_of(&["mira_1.wav", "bram_2.wav", "odo_1.wav"]);
    let alone = clips_of(&["bram_2.wav"]);
    assert_eq!(together[1].len(), alone[0].len());
    let worst = together[1]
        .iter()
        .zip(&alone[0])
        .flat_map(|(a, b)| a.rotations.iter().zip(&b.rotations).map(|(p, q)| p.angle_to(*q)))
        .fold(0.0f64, nan_max);
    assert!(worst < 1e-4, "a batched line differs from its solo run by {worst} rad");
}

#[test]
fn bf16_weights_reach_the_bundled_engine() {
    let worst = |a: &[persona_gestor_motion::ClipFrame], b: &[persona_gestor_motion::ClipFrame]| {
        a.iter()
            .zip(b)
            .flat_map(|(a, b)| a.rotations.iter().zip(&b.rotations).map(|(p, q)| p.angle_to(*q)))
            .fold(0.0f64, nan_max)
    };
    let plain = clips_of(&["bram_2.wav"]);
    let f32 = clips_with(&["bram_2.wav"], PersonaGestorPlugins::default().with_weights(WeightPrecision::F32));
    let bf16 = clips_with(&["bram_2.wav"], PersonaGestorPlugins::default().with_weights(WeightPrecision::Bf16));
    assert!(plain[0] == f32[0], "f32 is the default, frame for frame");
    assert_eq!(bf16[0].len(), plain[0].len());
    // The setting reaches the model (the clip moves) and moves it by rounding only.
    let off = worst(&plain[0], &bf16[0]);
    eprintln!("bf16 clip off the f32 one by {off} rad");
    assert!(plain[0] != bf16[0] && off < 0.1, "bf16 clip off the f32 one by {off} rad");
}

/// An asset folder with two lines, and a bake (BVH + manifest, as `persona-gestor bake`
/// writes them) of the first only: a 40-frame clip raising the right arm.
fn baked_assets(name: &str) -> (std::path::PathBuf, Skeleton) {
    use persona_gestor_motion::bake::{BakeInfo, BakeManifest, BakedLine, LineFiles, SCHEMA_VERSION};
    let dir = std::env::temp_dir().join(format!("pg-library-{name}-{}", std::process::id()));
    std::fs::create_dir_all(dir.join("lines")).expect("tmp");
    std::fs::create_dir_all(dir.join("bake")).expect("tmp");
    write_wav(&dir.join("lines/hello.wav"), 22_050, 1, 2.0);
    write_wav(&dir.join("lines/live.wav"), 22_050, 1, 1.0);
    let skeleton = Skeleton::canonical_humanoid(false);
    let poses: Vec<_> = (0..40)
        .map(|t| {
            let mut p = skeleton.rest_pose();
            p.rotations[skeleton.index("RightArm").expect("arm")] =
                persona_gestor_motion::Quat::about(2, 0.5 + 0.01 * t as f64);
            p
        })
        .collect();
    std::fs::write(
        dir.join("bake/hello.bvh"),
        persona_gestor_motion::Bvh::from_poses(skeleton.clone(), &poses, 0.05).to_text(),
    )
    .expect("bvh");
    let info = BakeInfo {
        checkpoint: "test".into(),
        checkpoint_hash: "0".into(),
        pipeline_hash: "0".into(),
        eta: 0.0,
        smoothing: None,
    };
    let line = BakedLine {
        id: "lines/hello".into(),
        source: "lines/hello.wav".into(),
        speaker: None,
        persona: None,
        seed: 0,
        steps: 20,
        frames: 40,
        fps: 20.0,
        duration: 2.0,
        key: "k".into(),
        files: LineFiles { glb: "hello.glb".into(), bvh: "hello.bvh".into(), csv: None },
    };
    let manifest = BakeManifest {
        schema: SCHEMA_VERSION,
        bake: info,
        shard: None,
        expected: vec![line.id.clone()],
        lines: vec![line],
    };
    std::fs::write(dir.join("bake/manifest.json"), manifest.to_json()).expect("manifest");
    (dir, skeleton)
}

/// A headless app whose assets are `dir`, with `plugins` on the mock audio backend.
fn asset_app(dir: &std::path::Path, plugins: PersonaGestorPlugins) -> App {
    let mut app = App::new();
    app.add_plugins((
        MinimalPlugins,
        TransformPlugin,
        AssetPlugin { file_path: dir.to_string_lossy().into_owned(), ..default() },
    ))
    .insert_resource(TimeUpdateStrategy::ManualDuration(Duration::from_millis(50)))
    .add_plugins(plugins.with_audio(AudioBackendChoice::Mock))
    .init_resource::<Seen>()
    .add_systems(Last, watch);
    app
}

fn library_app(dir: &std::path::Path, engine: EngineSource) -> App {
    asset_app(dir, PersonaGestorPlugins::default().with_engine(engine).with_library("bake/manifest.json"))
}

fn stub_app(dir: &std::path::Path) -> App {
    asset_app(dir, PersonaGestorPlugins::default().with_engine(EngineSource::Custom(Arc::new(StubEngine::default()))))
}

#[test]
fn a_baked_line_plays_at_once_without_calling_the_engine() {
    let (dir, skeleton) = baked_assets("counting");
    let stub = StubEngine::default();
    let calls = stub.calls.clone();
    let mut app = library_app(&dir, EngineSource::Custom(Arc::new(stub)));
    let (speaker, bones) = spawn_rig(&mut app, &skeleton);
    // Asked on the first frame, while the library is still loading: the line waits for it.
    let hello: Handle<DialogueClip> = app.world().resource::<AssetServer>().load("lines/hello.wav");
    app.world_mut().commands().entity(speaker).say(hello);
    assert!(update_until(&mut app, |a| !a.world().resource::<Seen>().0.is_empty()));
    assert_eq!(app.world().resource::<Seen>().0, ["ready 1"]);
    assert_eq!(calls.load(std::sync::atomic::Ordering::Relaxed), 0, "a baked line does not call the engine");
    let SpeakerState::Playing(p) = app.world().get::<SpeakerState>(speaker).expect("state") else {
        panic!("not playing")
    };
    assert_eq!(p.frames(), (40, 40));
    assert!(p.is_complete());
    // Its audio plays like any line's, and the rig takes the baked pose (the arm raised by
    // about 0.5-0.9 rad about z; the idle sway alone stays far below).
    assert!(matches!(
        app.world().resource::<DialogueAudio>().events().first(),
        Some(AudioEvent::Played { sample_rate: 22_050, .. })
    ));
    let arm = bones[skeleton.index("RightArm").expect("arm")];
    let mut lift = 0.0f32;
    for _ in 0..20 {
        app.update();
        lift = lift.max(app.world().get::<Transform>(arm).expect("bone").rotation.angle_between(Quat::IDENTITY));
    }
    assert!(lift > 0.4 && lift < 1.0, "the arm turned {lift} rad");
    // A line the bake does not have is generated live.
    let live: Handle<DialogueClip> = app.world().resource::<AssetServer>().load("lines/live.wav");
    app.world_mut().commands().entity(speaker).say(live);
    assert!(update_until(&mut app, |a| a.world().resource::<Seen>().0.iter().any(|e| e == "ready 2")));
    assert_eq!(calls.load(std::sync::atomic::Ordering::Relaxed), 1);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn baked_lines_play_when_the_engine_cannot_load_and_live_lines_fail() {
    let (dir, skeleton) = baked_assets("no-engine");
    let missing = EngineSource::Checkpoint { weights: dir.join("no-such-model.safetensors"), wavlm: None };
    let mut app = library_app(&dir, missing);
    let (speaker, _) = spawn_rig(&mut app, &skeleton);
    let server = app.world().resource::<AssetServer>().clone();
    app.world_mut().commands().entity(speaker).say(server.load::<DialogueClip>("lines/hello.wav"));
    assert!(update_until(&mut app, |a| !a.world().resource::<Seen>().0.is_empty()));
    assert_eq!(app.world().resource::<Seen>().0, ["ready 1"]);
    // The engine's load runs as a task of its own: the baked line can be ready before it has
    // failed (seen once under a loaded test run), so wait for the failure instead of racing it.
    assert!(
        update_until(&mut app, |a| matches!(a.world().resource::<EngineStatus>(), EngineStatus::Failed(_))),
        "the missing engine is reported as failed"
    );
    app.world_mut().commands().entity(speaker).say(server.load::<DialogueClip>("lines/live.wav"));
    assert!(update_until(&mut app, |a| a.world().resource::<Seen>().0.iter().any(|e| e.starts_with("failed"))));
    let seen = &app.world().resource::<Seen>().0;
    assert!(seen.iter().any(|e| e.starts_with("failed 2") && e.contains("engine")), "{seen:?}");
    assert!(!seen.iter().any(|e| e == "ready 2"), "{seen:?}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_checkpoint_asset_loads_through_the_asset_server_and_generates() {
    let dir = std::env::temp_dir().join(format!("pg-ckpt-asset-{}", std::process::id()));
    std::fs::create_dir_all(dir.join("models")).expect("tmp");
    for ext in ["safetensors", "json", "pipeline.json"] {
        std::fs::copy(
            repo().join(format!("assets/demo/persona_gestor_demo.{ext}")),
            dir.join(format!("models/demo.{ext}")),
        )
        .expect("copy checkpoint");
    }
    std::fs::copy(repo().join("assets/demo/persona_gestor_demo.json"), dir.join("models/broken.json")).expect("config");
    std::fs::copy(
        repo().join("assets/demo/persona_gestor_demo.pipeline.json"),
        dir.join("models/broken.pipeline.json"),
    )
    .expect("pipeline");
    std::fs::write(dir.join("models/broken.safetensors"), b"\x08\x00\x00\x00\x00\x00\x00\x00{\"a\":1}")
        .expect("broken weights");
    let skeleton = Skeleton::canonical_humanoid(true);
    let app_with =
        |path: &str| asset_app(&dir, PersonaGestorPlugins::default().with_engine(EngineSource::Asset(path.into())));
    let clip = || {
        DialogueClip::from_wav_bytes(&std::fs::read(repo().join("assets/lines/greeting.wav")).expect("line"))
            .expect("decodes")
    };

    let mut app = app_with("models/demo.safetensors");
    let (speaker, _) = spawn_rig(&mut app, &skeleton);
    app.world_mut().write_message(DialogueRequest::new(speaker, DialogueLine::ready(Arc::new(clip()))));
    assert!(update_until(&mut app, |a| !a.world().resource::<Seen>().0.is_empty()), "no line became ready");
    assert_eq!(app.world().resource::<Seen>().0, ["ready 1"]);
    assert_eq!(*app.world().resource::<EngineStatus>(), EngineStatus::Ready);

    // Broken weights and a missing file fail the engine with a reason, and the line with it.
    for (path, why) in [("models/broken.safetensors", "broken"), ("models/none.safetensors", "none")] {
        let mut app = app_with(path);
        let (speaker, _) = spawn_rig(&mut app, &skeleton);
        app.world_mut().write_message(DialogueRequest::new(speaker, DialogueLine::ready(Arc::new(clip()))));
        assert!(update_until(&mut app, |a| !a.world().resource::<Seen>().0.is_empty()), "{path}: the line never ended");
        let EngineStatus::Failed(reason) = app.world().resource::<EngineStatus>().clone() else {
            panic!("{path}: the engine did not fail")
        };
        assert!(reason.contains(why), "{path}: {reason}");
        let seen = &app.world().resource::<Seen>().0;
        assert!(seen.len() == 1 && seen[0].starts_with("failed 1"), "{seen:?}");
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_reloaded_wav_is_what_the_next_request_says() {
    let dir = std::env::temp_dir().join(format!("pg-reload-{}", std::process::id()));
    std::fs::create_dir_all(dir.join("lines")).expect("tmp");
    write_wav(&dir.join("lines/line.wav"), 22_050, 1, 1.0);
    write_wav(&dir.join("longer.wav"), 44_100, 2, 3.0);
    let mut app = stub_app(&dir);
    let (speaker, _) = spawn_rig(&mut app, &Skeleton::canonical_humanoid(false));
    let handle: Handle<DialogueClip> = app.world().resource::<AssetServer>().load("lines/line.wav");
    app.world_mut().commands().entity(speaker).say(handle.clone());
    assert!(update_until(&mut app, |a| !a.world().resource::<Seen>().0.is_empty()));
    let frames = |app: &App| match app.world().get::<SpeakerState>(speaker) {
        Some(SpeakerState::Playing(p)) => p.frames().1,
        _ => 0,
    };
    assert!(update_until(&mut app, |a| frames(a) == 20), "1 s at 20 fps: {}", frames(&app));
    // What a hot reload does: the asset behind the handle is replaced.
    let longer = DialogueClip::from_wav_bytes(&std::fs::read(dir.join("longer.wav")).expect("wav")).expect("decodes");
    app.world_mut().resource_mut::<Assets<DialogueClip>>().insert(&handle, longer).expect("replace");
    app.world_mut().commands().entity(speaker).say(handle);
    assert!(update_until(&mut app, |a| a.world().resource::<Seen>().0.iter().any(|e| e == "ready 2")));
    assert!(update_until(&mut app, |a| frames(a) == 60), "the new 3 s audio: {} frames", frames(&app));
    let played: Vec<u32> = app
        .world()
        .resource::<DialogueAudio>()
        .events()
        .iter()
        .filter_map(|e| if let AudioEvent::Played { sample_rate, .. } = e { Some(*sample_rate) } else { None })
        .collect();
    assert_eq!(played, [22_050, 44_100], "the second line plays the new file");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_wav_over_its_length_cap_fails_its_line_with_the_cap_named() {
    let dir = std::env::temp_dir().join(format!("pg-cap-{}", std::process::id()));
    std::fs::create_dir_all(dir.join("lines")).expect("tmp");
    write_wav(&dir.join("lines/long.wav"), 16_000, 1, 2.0);
    let mut app = stub_app(&dir);
    let (speaker, _) = spawn_rig(&mut app, &Skeleton::canonical_humanoid(false));
    let capped: Handle<DialogueClip> = app
        .world()
        .resource::<AssetServer>()
        .load_builder()
        .with_settings(|s: &mut bevy_persona_gestor::DialogueClipSettings| s.max_seconds = 1.0)
        .load("lines/long.wav");
    app.world_mut().commands().entity(speaker).say(capped);
    assert!(update_until(&mut app, |a| !a.world().resource::<Seen>().0.is_empty()));
    let seen = &app.world().resource::<Seen>().0;
    assert!(seen.len() == 1 && seen[0].starts_with("failed 1") && seen[0].contains("over 1 s"), "{seen:?}");
    // One line for a player's log: Bevy's asset error ends its cause with a newline and, where
    // it captured one, a backtrace.
    assert!(!seen[0].contains('\n') && seen[0].contains("lines/long.wav"), "{seen:?}");
    std::fs::remove_dir_all(&dir).ok();
}

/// A game's own JSON asset, with its own loader for every `.json`.
#[derive(Asset, TypePath, Debug)]
struct GameJson(#[allow(dead_code, reason = "read by the game, not the test")] String);

#[derive(Default, TypePath)]
struct GameJsonLoader;

impl bevy::asset::AssetLoader for GameJsonLoader {
    type Asset = GameJson;
    type Settings = ();
    type Error = std::io::Error;
    async fn load(
        &self,
        reader: &mut dyn bevy::asset::io::Reader,
        _settings: &(),
        _context: &mut bevy::asset::LoadContext<'_>,
    ) -> Result<GameJson, std::io::Error> {
        let mut bytes = Vec::new();
        reader.read_to_end(&mut bytes).await?;
        Ok(GameJson(String::from_utf8_lossy(&bytes).into_owned()))
    }
    fn extensions(&self) -> &[&str] {
        &["json"]
    }
}

#[test]
fn a_games_own_json_loader_keeps_its_files_beside_a_bake() {
    let (dir, _) = baked_assets("own-json");
    std::fs::write(dir.join("level.json"), r#"{"level": 1}"#).expect("level");
    // Either order of registration: Bevy's last loader for an extension wins untyped loads.
    for game_first in [true, false] {
        let mut app = App::new();
        app.add_plugins((MinimalPlugins, AssetPlugin { file_path: dir.to_string_lossy().into_owned(), ..default() }));
        let game = |app: &mut App| {
            app.init_asset::<GameJson>().register_asset_loader(GameJsonLoader);
        };
        if game_first {
            game(&mut app);
        }
        app.add_plugins(
            PersonaGestorPlugins::default()
                .with_engine(EngineSource::Custom(Arc::new(StubEngine::default())))
                .with_library("bake/manifest.json")
                .with_audio(AudioBackendChoice::Mock),
        );
        if !game_first {
            game(&mut app);
        }
        let level = app.world().resource::<AssetServer>().load_builder().load_untyped("level.json");
        let loaded = |a: &App| {
            let untyped = a.world().resource::<Assets<bevy::asset::LoadedUntypedAsset>>().get(&level);
            let library = a.world().resource::<GestureLibraries>().0.first().cloned();
            let lines = library.and_then(|h| a.world().resource::<Assets<GestureLibrary>>().get(&h).map(|l| l.len()));
            (untyped.map(|u| u.handle.type_id()), lines)
        };
        assert!(
            update_until(&mut app, |a| { matches!(loaded(a), (Some(_), Some(_))) }),
            "game first: {game_first}; {:?}",
            app.world().resource::<AssetServer>().load_state(&level)
        );
        let (kind, lines) = loaded(&app);
        assert_eq!(kind, Some(std::any::TypeId::of::<GameJson>()), "game first: {game_first}");
        assert_eq!(lines, Some(1), "the bake's manifest.json still loads as a library");
    }
    std::fs::remove_dir_all(&dir).ok();
}
