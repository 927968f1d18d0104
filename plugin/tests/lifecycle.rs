//! Headless tests of the plugin: MinimalPlugins, a manual clock, the stub engine and kira's
//! mock audio backend.

use std::sync::Arc;
use std::time::Duration;

use bevy::app::AnimationSystems;
use bevy::prelude::*;
use bevy::time::TimeUpdateStrategy;
use bevy_persona_gestor::engine::DialogueLine;
use bevy_persona_gestor::*;
use persona_gestor_motion::Skeleton;

const DT: Duration = Duration::from_millis(50);

#[derive(Resource, Default, Debug)]
struct Log(Vec<String>);

fn record(
    mut log: ResMut<Log>,
    mut s: MessageReader<GestureStarted>,
    mut r: MessageReader<GestureReady>,
    mut f: MessageReader<GestureFailed>,
    mut p: MessageReader<PlaybackFinished>,
) {
    for e in s.read() {
        log.0.push(format!("started {}", e.job));
    }
    for e in r.read() {
        log.0.push(format!("ready {}", e.job));
    }
    for e in f.read() {
        log.0.push(format!("failed {} {}", e.job, e.error));
    }
    for e in p.read() {
        log.0.push(format!("finished {}", e.job));
    }
}

fn app(engine: StubEngine, settings: GestureSettings) -> App {
    let mut app = App::new();
    app.add_plugins((MinimalPlugins, TransformPlugin))
        .insert_resource(TimeUpdateStrategy::ManualDuration(DT))
        .add_plugins(PersonaGestorPlugins::default().with_engine(EngineSource::Custom(Arc::new(engine))).with_audio(AudioBackendChoice::Mock).with_settings(settings))
        .init_resource::<Log>()
        .add_systems(Last, record);
    app
}

/// A speaker with the canonical rig as child entities; returns (speaker, bones by joint).
fn spawn_speaker(app: &mut App) -> (Entity, Vec<Entity>) {
    let s = Skeleton::canonical_humanoid(false);
    let speaker = app.world_mut().spawn((Speaker::default(), Transform::default())).id();
    let mut bones: Vec<Entity> = Vec::new();
    for j in &s.joints {
        let parent = j.parent.map_or(speaker, |p| bones[p]);
        let t = Vec3::new(j.offset[0] as f32, j.offset[1] as f32, j.offset[2] as f32);
        bones.push(app.world_mut().spawn((Name::new(j.name.clone()), Transform::from_translation(t), ChildOf(parent))).id());
    }
    (speaker, bones)
}

fn silence(seconds: f32) -> DialogueLine {
    DialogueLine::Samples { samples: vec![0.0; (seconds * 16_000.0) as usize].into(), sample_rate: 16_000 }
}

fn request(app: &mut App, speaker: Entity, line: DialogueLine) {
    app.world_mut().write_message(DialogueRequest { speaker, line });
}

/// Updates until `pred` holds on the log (at most `max` frames, sleeping a little so worker
/// threads can run).
fn run_until(app: &mut App, max: usize, pred: impl Fn(&[String]) -> bool) -> bool {
    for _ in 0..max {
        app.update();
        if pred(&app.world().resource::<Log>().0) {
            return true;
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    false
}

fn no_blend() -> GestureSettings {
    GestureSettings { blend_in: 0.0, blend_out: 0.0, ..GestureSettings::default() }
}

#[test]
fn request_started_ready_playing_finished() {
    let mut app = app(StubEngine::default(), GestureSettings::default());
    let (speaker, _) = spawn_speaker(&mut app);
    request(&mut app, speaker, silence(1.0));
    assert!(run_until(&mut app, 500, |l| l.iter().any(|e| e.starts_with("ready"))), "{:?}", app.world().resource::<Log>());
    assert!(matches!(app.world().get::<SpeakerState>(speaker), Some(SpeakerState::Playing(_))));
    assert!(run_until(&mut app, 200, |l| l.iter().any(|e| e.starts_with("finished"))));
    assert_eq!(app.world().resource::<Log>().0, ["started 1", "ready 1", "finished 1"]);
    assert!(matches!(app.world().get::<SpeakerState>(speaker), Some(SpeakerState::Idle)));
    assert!(app.world().get::<RigBinding>(speaker).is_some());
}

#[test]
fn a_new_request_cancels_the_old_one() {
    let slow = StubEngine { steps: 200, step_time: Duration::from_millis(5), ..StubEngine::default() };
    let mut app = app(slow, GestureSettings::default());
    let (speaker, _) = spawn_speaker(&mut app);
    request(&mut app, speaker, silence(0.5));
    assert!(run_until(&mut app, 50, |l| l.contains(&"started 1".to_owned())));
    request(&mut app, speaker, silence(0.5));
    assert!(run_until(&mut app, 2000, |l| l.iter().any(|e| e == "ready 2")), "{:?}", app.world().resource::<Log>());
    let log = &app.world().resource::<Log>().0;
    assert!(!log.iter().any(|e| e == "ready 1"), "cancelled job reported ready: {log:?}");
}

#[test]
fn despawning_cancels_and_a_slow_engine_never_stalls_update() {
    let slow = StubEngine { steps: 400, step_time: Duration::from_millis(5), ..StubEngine::default() };
    let mut app = app(slow, GestureSettings::default());
    let (speaker, _) = spawn_speaker(&mut app);
    request(&mut app, speaker, silence(0.5));
    // The job needs ≥ 2 s; ten frames later it is still generating, so update() did not wait.
    for _ in 0..10 {
        app.update();
    }
    assert!(matches!(app.world().get::<SpeakerState>(speaker), Some(SpeakerState::Generating { .. })));
    assert_eq!(app.world().resource::<GestureJobs>().running(), 1);
    app.world_mut().entity_mut(speaker).despawn();
    // The worker notices the cancellation at its next step and frees its slot.
    let mut freed = false;
    for _ in 0..200 {
        app.update();
        if app.world().resource::<GestureJobs>().running() == 0 {
            freed = true;
            break;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    assert!(freed, "despawned speaker's job still running");
    assert!(!app.world().resource::<Log>().0.iter().any(|e| e.starts_with("ready")));
}

#[test]
fn concurrency_cap_queues_the_rest() {
    let slow = StubEngine { steps: 40, step_time: Duration::from_millis(5), ..StubEngine::default() };
    let mut app = app(slow, GestureSettings { max_concurrent_jobs: 1, ..GestureSettings::default() });
    let speakers: Vec<Entity> = (0..3).map(|_| spawn_speaker(&mut app).0).collect();
    for &s in &speakers {
        request(&mut app, s, silence(0.3));
    }
    app.update();
    let jobs = app.world().resource::<GestureJobs>();
    assert_eq!((jobs.running(), jobs.queued()), (1, 2));
    assert!(run_until(&mut app, 3000, |l| l.iter().filter(|e| e.starts_with("ready")).count() == 3));
}

#[test]
fn corrupt_audio_fails_and_leaves_the_speaker_idle() {
    let mut app = app(StubEngine::default(), GestureSettings::default());
    let (speaker, _) = spawn_speaker(&mut app);
    request(&mut app, speaker, DialogueLine::WavBytes(b"RIFF\x04\x00\x00\x00WAVEjunk".to_vec().into()));
    assert!(run_until(&mut app, 500, |l| l.iter().any(|e| e.starts_with("failed"))));
    let log = &app.world().resource::<Log>().0;
    assert!(log.iter().any(|e| e.starts_with("failed 1 audio")), "{log:?}");
    assert!(matches!(app.world().get::<SpeakerState>(speaker), Some(SpeakerState::Idle)));
    // A request to something that is not a speaker fails too, without a job.
    let stranger = app.world_mut().spawn(Transform::default()).id();
    request(&mut app, stranger, silence(0.5));
    app.update();
    assert!(app.world().resource::<Log>().0.iter().any(|e| e == "failed 0 entity is not a speaker"));
}

#[derive(Resource)]
struct Probe(Entity);

fn scribble(probe: Res<Probe>, mut q: Query<&mut Transform>) {
    // Stands in for Bevy's animation player writing the same bone.
    if let Ok(mut t) = q.get_mut(probe.0) {
        t.rotation = Quat::from_rotation_x(2.5);
    }
}

#[test]
fn poses_are_written_after_animation_and_before_propagation() {
    let mut app = app(StubEngine::default(), no_blend());
    app.add_systems(PostUpdate, scribble.in_set(AnimationSystems));
    let (speaker, bones) = spawn_speaker(&mut app);
    let s = Skeleton::canonical_humanoid(false);
    let arm = bones[s.index("RightArm").expect("arm")];
    let hand = bones[s.index("RightHand").expect("hand")];
    app.insert_resource(Probe(arm));
    request(&mut app, speaker, silence(2.0));
    assert!(run_until(&mut app, 500, |l| l.iter().any(|e| e.starts_with("ready"))));
    app.update();
    let rot = app.world().get::<Transform>(arm).expect("arm").rotation;
    assert!(rot.angle_between(Quat::from_rotation_x(2.5)) > 0.1, "the animation system's write survived");
    // The propagated hand position reflects this frame's arm rotation.
    let world = |e: Entity| app.world().get::<GlobalTransform>(e).expect("global").compute_transform();
    let fore = bones[s.index("RightForeArm").expect("forearm")];
    let expected = world(arm).rotation * app.world().get::<Transform>(fore).expect("t").translation;
    let got = world(fore).translation - world(arm).translation;
    assert!((expected - got).length() < 1e-4, "{expected} vs {got}");
    let _ = hand;
}

#[test]
fn root_motion_matches_the_motion_crates_integration() {
    let walker = StubEngine { walk_speed: 1.2, turn_rate: 0.4, ..StubEngine::default() };
    let mut app = app(walker.clone(), no_blend());
    let (speaker, _) = spawn_speaker(&mut app);
    request(&mut app, speaker, silence(3.0));
    assert!(run_until(&mut app, 500, |l| l.iter().any(|e| e.starts_with("ready"))));
    // Reference: the clip's channels integrated frame by frame by the motion crate.
    let clip = match app.world().get::<SpeakerState>(speaker) {
        Some(SpeakerState::Playing(p)) => p.clip.clone(),
        other => panic!("not playing: {other:?}"),
    };
    let start_tf = *app.world().get::<Transform>(speaker).expect("tf");
    let frames = 30;
    for _ in 0..frames {
        app.update();
    }
    let poses = clip.to_poses(Default::default());
    // The frame the line became ready already took step 1 (frame 0 → 1); the loop took the
    // next `frames` steps of 1/fps, so compare with the motion crate's frames 1 → frames + 1.
    let (p0, pn) = (poses[1].root_position(), poses[frames + 1].root_position());
    let tf = *app.world().get::<Transform>(speaker).expect("tf");
    let moved = tf.translation - start_tf.translation;
    let want = Vec3::new((pn[0] - p0[0]) as f32, 0.0, (pn[2] - p0[2]) as f32);
    assert!((moved - want).length() < 2e-3, "moved {moved}, motion crate {want}");
    let yaw = tf.rotation.to_euler(EulerRot::YXZ).0 - start_tf.rotation.to_euler(EulerRot::YXZ).0;
    assert!((yaw - 0.4 * frames as f32 / 20.0).abs() < 1e-3, "yaw {yaw}");
}

/// Records the thread each generation ran on, then defers to the stub.
struct ThreadSpy(StubEngine, std::sync::Mutex<Vec<String>>);

impl GestureEngine for ThreadSpy {
    fn generate(&self, request: &EngineRequest, progress: &JobProgress) -> Result<GeneratedLine, GestureError> {
        if let Ok(mut v) = self.1.lock() {
            v.push(std::thread::current().name().unwrap_or("").to_owned());
        }
        self.0.generate(request, progress)
    }
    fn skeleton(&self) -> &Skeleton {
        self.0.skeleton()
    }
}

#[test]
fn worker_threads_run_the_model_maths() {
    let spy = Arc::new(ThreadSpy(StubEngine::default(), std::sync::Mutex::new(Vec::new())));
    let mut app = App::new();
    app.add_plugins((MinimalPlugins, TransformPlugin))
        .insert_resource(TimeUpdateStrategy::ManualDuration(DT))
        .add_plugins(PersonaGestorPlugins::default().with_engine(EngineSource::Custom(spy.clone())).with_audio(AudioBackendChoice::None).with_worker_threads(1))
        .init_resource::<Log>()
        .add_systems(Last, record);
    let (speaker, _) = spawn_speaker(&mut app);
    request(&mut app, speaker, silence(0.5));
    assert!(run_until(&mut app, 500, |l| l.iter().any(|e| e.starts_with("ready"))));
    let names = spy.1.lock().map(|v| v.clone()).unwrap_or_default();
    assert_eq!(names, ["persona-gestor-0"]);
}
