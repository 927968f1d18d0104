//! Script cues in the plugin: a request's cues reach the rig at their apex (and leave the
//! frames before their window as the uncued line's), a WAV asset's `.cues.json` sidecar cues
//! its line, and a cue that cannot be played fails its line with `GestureError::Cue`.

use std::sync::Arc;
use std::time::Duration;

use bevy::prelude::*;
use bevy::time::TimeUpdateStrategy;
use bevy_persona_gestor::prelude::*;
use bevy_persona_gestor::{Playback, StubEngine};
use persona_gestor_motion::ClipFrame;
use persona_gestor_motion::Skeleton;
use wait::update_until;

#[path = "common/wait.rs"]
mod wait;

fn repo() -> std::path::PathBuf {
    std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn spawn_speaker(app: &mut App) -> Entity {
    app.world_mut().spawn((Speaker::default(), Transform::default())).id()
}

#[derive(Resource, Default)]
struct Failures(Vec<GestureError>);

fn record(mut seen: ResMut<Failures>, mut failed: MessageReader<GestureFailed>) {
    seen.0.extend(failed.read().map(|e| e.error.clone()));
}

fn app_with(plugins: PersonaGestorPlugins, assets: Option<&std::path::Path>) -> App {
    let mut app = App::new();
    app.add_plugins((MinimalPlugins, TransformPlugin));
    if let Some(dir) = assets {
        app.add_plugins(AssetPlugin { file_path: dir.to_string_lossy().into_owned(), ..default() });
    }
    app.insert_resource(TimeUpdateStrategy::ManualDuration(Duration::from_millis(50)))
        .add_plugins(
            plugins
                .with_audio(AudioBackendChoice::None)
                .with_settings(GestureSettings { seed_policy: SeedPolicy::Fixed(3), ..GestureSettings::default() }),
        )
        .init_resource::<Failures>()
        .add_systems(Last, record);
    app
}

fn playing(app: &App, speaker: Entity) -> Option<&Playback> {
    match app.world().get::<SpeakerState>(speaker) {
        Some(SpeakerState::Playing(p)) => Some(p),
        _ => None,
    }
}

/// The clip the bundled model makes for greeting.wav with `cues`.
fn greeting_clip(cues: &[Cue]) -> Vec<ClipFrame> {
    let mut app = app_with(PersonaGestorPlugins::default(), None);
    let speaker = spawn_speaker(&mut app);
    let clip = DialogueClip::from_wav_bytes(&std::fs::read(repo().join("assets/lines/greeting.wav")).expect("line"))
        .expect("decodes");
    let line = DialogueLine::ready(clip).with_cues(cues.iter().cloned());
    app.world_mut().write_message(DialogueRequest::new(speaker, line));
    assert!(update_until(&mut app, |a| playing(a, speaker).is_some_and(|p| p.is_complete())), "not complete");
    let p = playing(&app, speaker).expect("playing");
    assert_eq!(p.cues(), cues, "the playback knows its cues");
    p.clip().frames.clone()
}

#[test]
fn a_requests_cue_reaches_the_rig_at_its_apex_and_leaves_the_frames_before_it() {
    let point = Cue::new(CueKind::Point, 4.0).with_hand(Hand::Right).with_target([-0.4, 0.2, 1.0]);
    let plain = greeting_clip(&[]);
    let cued = greeting_clip(std::slice::from_ref(&point));
    assert_eq!(plain.len(), cued.len());
    let skeleton = Skeleton::canonical_humanoid(true);
    let arm = skeleton.index("RightArm").expect("arm");
    let key = point.key_pose(0.0).into_iter().find(|(n, _)| n == "RightArm").expect("the arm is constrained").1;
    let apex = 80;
    let off = |frames: &[ClipFrame]| frames[apex].rotations[arm].angle_to(key);
    assert!(off(&cued) < 0.05, "the arm is {:.3} rad from the key pose at the apex", off(&cued));
    assert!(off(&plain) > 0.15, "the uncued line is already there: {:.3} rad", off(&plain));
    // Ease-in from 3.2 s: its first weighted frame is 65; 4 steps and the post-filter's 8 (its
    // half window) reach back to 53.
    let first_change = plain.iter().zip(&cued).position(|(a, b)| a != b).expect("the cue changes the clip");
    assert!((53..=65).contains(&first_change), "the first frame the cue changes is {first_change}");
}

#[test]
fn a_sidecar_beside_a_wav_asset_cues_its_line_and_a_bad_one_fails_it() {
    let dir = std::env::temp_dir().join(format!("pg-cues-sidecar-{}", std::process::id()));
    std::fs::create_dir_all(dir.join("lines")).expect("dir");
    for name in ["nod", "bad"] {
        std::fs::copy(repo().join("assets/lines/greeting.wav"), dir.join(format!("lines/{name}.wav"))).expect("wav");
    }
    std::fs::write(dir.join("lines/nod.cues.json"), r#"{ "cues": [ { "kind": "nod", "at": { "seconds": 1.5 } } ] }"#)
        .expect("sidecar");
    std::fs::write(dir.join("lines/bad.cues.json"), r#"{ "cues": [ { "kind": "salute", "at": { "seconds": 1 } } ] }"#)
        .expect("sidecar");
    let stub = PersonaGestorPlugins::default().with_engine(EngineSource::Custom(Arc::new(StubEngine::default())));
    let mut app = app_with(stub, Some(&dir));
    let (a, b) = (spawn_speaker(&mut app), spawn_speaker(&mut app));
    let server = app.world().resource::<AssetServer>().clone();
    let extra = Cue::new(CueKind::Wave, 3.0);
    app.world_mut().commands().entity(a).say(DialogueLine::clip(server.load("lines/nod.wav")).with_cue(extra.clone()));
    app.world_mut().commands().entity(b).say(server.load::<DialogueClip>("lines/bad.wav"));
    // The good line may have played out before the bad sidecar's load fails: its cues are
    // taken the first frame it plays.
    let mut cues: Option<Vec<Cue>> = None;
    assert!(update_until(&mut app, |app| {
        if let Some(p) = playing(app, a) {
            cues.get_or_insert_with(|| p.cues().to_vec());
        }
        cues.is_some() && !app.world().resource::<Failures>().0.is_empty()
    }));
    assert_eq!(cues.expect("played"), [Cue::new(CueKind::Nod, 1.5), extra], "sidecar, then request");
    let failures = &app.world().resource::<Failures>().0;
    assert!(
        matches!(&failures[..], [GestureError::AssetFailed(m)] if m.contains("salute")),
        "the bad sidecar fails its clip's load: {failures:?}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_cue_that_cannot_be_played_fails_its_line_with_a_cue_error() {
    let mut app = app_with(PersonaGestorPlugins::default(), None);
    let (past, word) = (spawn_speaker(&mut app), spawn_speaker(&mut app));
    let clip = Arc::new(
        DialogueClip::from_wav_bytes(&std::fs::read(repo().join("assets/lines/greeting.wav")).expect("line"))
            .expect("decodes"),
    );
    // Past the 7.4 s line's end; on a word of a line without word timings.
    app.world_mut().write_message(DialogueRequest::new(
        past,
        DialogueLine::ready(clip.clone()).with_cue(Cue::new(CueKind::Nod, 60.0)),
    ));
    app.world_mut().write_message(DialogueRequest::new(
        word,
        DialogueLine::ready(clip).with_cue(Cue::parse("nod@w2").expect("cue")),
    ));
    assert!(update_until(&mut app, |a| a.world().resource::<Failures>().0.len() == 2));
    for e in &app.world().resource::<Failures>().0 {
        assert!(matches!(e, GestureError::Cue(_)), "{e}");
    }
}
