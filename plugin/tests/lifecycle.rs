//! Headless tests of the plugin: MinimalPlugins, a manual clock, test engines and kira's mock
//! audio backend.

use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::Duration;

use bevy::app::AnimationSystems;
use bevy::prelude::*;
use bevy::time::TimeUpdateStrategy;
use bevy_persona_gestor::AudioEvent;
use bevy_persona_gestor::prelude::*;
use bevy_persona_gestor::{
    DialogueAudio, EngineRequest, GestureJobs, JobProgress, LineChunk, LineStream, Playback, StubEngine,
};
use persona_gestor_motion::{MotionClip, Skeleton};

const DT: Duration = Duration::from_millis(50);

#[derive(Resource, Default, Debug)]
struct Log(Vec<String>);

#[allow(clippy::too_many_arguments)]
fn record(
    mut log: ResMut<Log>,
    mut s: MessageReader<GestureStarted>,
    mut r: MessageReader<GestureReady>,
    mut f: MessageReader<GestureFailed>,
    mut c: MessageReader<GestureCancelled>,
    mut p: MessageReader<PlaybackFinished>,
    mut e: MessageReader<EngineStatusChanged>,
) {
    for e in e.read() {
        log.0.push(format!("engine {:?}", e.0));
    }
    for e in s.read() {
        log.0.push(format!("started {}", e.job));
    }
    for e in r.read() {
        log.0.push(format!("ready {}", e.job));
    }
    for e in f.read() {
        match e.job {
            Some(job) => log.0.push(format!("failed {job} {}", e.error)),
            None => log.0.push(format!("failed (no job) {}", e.error)),
        }
    }
    for e in c.read() {
        log.0.push(format!("cancelled {}", e.job));
    }
    for e in p.read() {
        log.0.push(format!("finished {}{}", e.job, if e.interrupted { " interrupted" } else { "" }));
    }
}

fn app_with(engine: EngineSource, settings: GestureSettings) -> App {
    let mut app = App::new();
    app.add_plugins((MinimalPlugins, TransformPlugin))
        .insert_resource(TimeUpdateStrategy::ManualDuration(DT))
        .add_plugins(
            PersonaGestorPlugins::default()
                .with_engine(engine)
                .with_audio(AudioBackendChoice::Mock)
                .with_settings(settings),
        )
        .init_resource::<Log>()
        .add_systems(Last, record);
    app
}

fn test_app(engine: StubEngine, settings: GestureSettings) -> App {
    app_with(EngineSource::Custom(Arc::new(engine)), settings)
}

/// A speaker with the canonical rig as child entities; returns (speaker, bones by joint).
fn spawn_speaker(app: &mut App) -> (Entity, Vec<Entity>) {
    let s = Skeleton::canonical_humanoid(false);
    let speaker = app.world_mut().spawn((Speaker::default(), Transform::default())).id();
    let mut bones: Vec<Entity> = Vec::new();
    for j in &s.joints {
        let parent = j.parent.map_or(speaker, |p| bones[p]);
        let t = Vec3::new(j.offset[0] as f32, j.offset[1] as f32, j.offset[2] as f32);
        bones.push(
            app.world_mut().spawn((Name::new(j.name.clone()), Transform::from_translation(t), ChildOf(parent))).id(),
        );
    }
    (speaker, bones)
}

fn silence(seconds: f32) -> DialogueLine {
    DialogueLine::mono(vec![0.0; (seconds * 16_000.0) as usize], 16_000)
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

fn has(prefix: &str) -> impl Fn(&[String]) -> bool + '_ {
    move |l: &[String]| l.iter().any(|e| e.starts_with(prefix))
}

fn no_blend() -> GestureSettings {
    GestureSettings { blend_in: 0.0, blend_out: 0.0, ..GestureSettings::default() }
}

fn playback(app: &App, speaker: Entity) -> Option<Playback> {
    match app.world().get::<SpeakerState>(speaker) {
        Some(SpeakerState::Playing(p)) => Some(p.clone()),
        _ => None,
    }
}

fn audio_events(app: &App) -> Vec<AudioEvent> {
    app.world().resource::<DialogueAudio>().events()
}

#[test]
fn request_started_ready_playing_finished() {
    let mut app = test_app(StubEngine::default(), GestureSettings::default());
    let (speaker, _) = spawn_speaker(&mut app);
    request(&mut app, speaker, silence(1.0));
    assert!(run_until(&mut app, 500, has("ready")), "{:?}", app.world().resource::<Log>());
    assert!(playback(&app, speaker).is_some());
    assert!(run_until(&mut app, 200, has("finished")));
    assert_eq!(app.world().resource::<Log>().0, ["engine Ready", "started 1", "ready 1", "finished 1"]);
    assert!(matches!(app.world().get::<SpeakerState>(speaker), Some(SpeakerState::Idle)));
    assert!(app.world().get::<bevy_persona_gestor::RigBinding>(speaker).is_some());
    // The mock backend played the line's audio at its own rate and stopped it at the end.
    let ev = audio_events(&app);
    assert!(
        matches!(ev.first(), Some(AudioEvent::Played { sample_rate: 16_000, channels: 1, frames: 16_000, .. })),
        "{ev:?}"
    );
    assert_eq!(app.world().resource::<DialogueAudio>().with(|o| o.active()), Some(0));
}

#[test]
fn the_first_chunk_plays_before_the_line_is_generated() {
    // 2 s = 40 frames in chunks of 10, 20, 10; 60 ms of work before each.
    let slow = StubEngine { steps: 12, step_time: Duration::from_millis(5), ..StubEngine::default() };
    let mut app = test_app(slow, GestureSettings::default());
    let (speaker, _) = spawn_speaker(&mut app);
    request(&mut app, speaker, silence(2.0));
    assert!(run_until(&mut app, 500, has("ready")));
    let p = playback(&app, speaker).expect("playing");
    assert!(p.frames().0 < p.frames().1, "playing with {:?} frames", p.frames());
    assert_eq!(p.frames().1, 40);
    assert!(run_until(&mut app, 1000, has("finished")));
    assert_eq!(app.world().resource::<Log>().0.iter().filter(|e| e.starts_with("ready")).count(), 1);
}

/// Produces the first chunk at once and the rest after `delay`.
struct LateEngine {
    stub: StubEngine,
    delay: Duration,
}

struct LateLine<'a> {
    engine: &'a LateEngine,
    seed: u64,
    total: usize,
    done: usize,
}

impl GestureEngine for LateEngine {
    fn start<'a>(&'a self, request: &EngineRequest) -> Result<Box<dyn LineStream + 'a>, GestureError> {
        let total = ((request.audio.model_input.seconds() * 20.0).round() as usize).max(1);
        Ok(Box::new(LateLine { engine: self, seed: request.seed, total, done: 0 }))
    }
    fn skeleton(&self) -> &Skeleton {
        &self.stub.skeleton
    }
}

impl LineStream for LateLine<'_> {
    fn total_frames(&self) -> usize {
        self.total
    }
    fn fps(&self) -> f64 {
        20.0
    }
    fn next_chunk(&mut self, progress: &JobProgress) -> Result<Option<LineChunk>, GestureError> {
        if self.done >= self.total {
            return Ok(None);
        }
        if self.done > 0 {
            let start = std::time::Instant::now();
            while start.elapsed() < self.engine.delay {
                if progress.is_cancelled() {
                    return Err(GestureError::Cancelled);
                }
                std::thread::sleep(Duration::from_millis(5));
            }
        }
        let end = if self.done == 0 { 10.min(self.total) } else { self.total };
        let frames = (self.done..end).map(|t| self.engine.stub.frame(t, self.seed, 20.0)).collect();
        self.done = end;
        Ok(Some(LineChunk { total_frames: self.total, fps: 20.0, frames }))
    }
}

#[test]
fn a_late_chunk_holds_pose_and_audio_together() {
    let late = LateEngine { stub: StubEngine::default(), delay: Duration::from_millis(400) };
    let mut app = app_with(EngineSource::Custom(Arc::new(late)), GestureSettings::default());
    let (speaker, _) = spawn_speaker(&mut app);
    request(&mut app, speaker, silence(2.0));
    assert!(run_until(&mut app, 500, has("ready")));
    // 10 frames = 0.45 s playable; at 50 ms per frame the clock reaches it in 10 frames.
    for _ in 0..14 {
        app.update();
    }
    let p = playback(&app, speaker).expect("playing");
    assert!(p.is_holding() && p.late_chunks() == 1, "holding {} late {}", p.is_holding(), p.late_chunks());
    assert!((p.time() - 0.45).abs() < 1e-3, "clock {} held at the last playable frame", p.time());
    assert!(audio_events(&app).iter().any(|e| matches!(e, AudioEvent::Paused(_))));
    let mut resumed = false;
    for _ in 0..500 {
        app.update();
        if playback(&app, speaker).is_some_and(|p| !p.is_holding()) {
            resumed = true;
            break;
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    assert!(resumed, "the line never resumed");
    assert!(audio_events(&app).iter().any(|e| matches!(e, AudioEvent::Resumed(_))));
    assert!(run_until(&mut app, 500, has("finished")));
    assert_eq!(app.world().resource::<Log>().0.iter().filter(|e| e.starts_with("failed")).count(), 0);
}

#[test]
fn a_new_request_cancels_the_old_one() {
    let slow = StubEngine { steps: 200, step_time: Duration::from_millis(5), ..StubEngine::default() };
    let mut app = test_app(slow, GestureSettings::default());
    let (speaker, _) = spawn_speaker(&mut app);
    request(&mut app, speaker, silence(0.5));
    assert!(run_until(&mut app, 50, |l| l.contains(&"started 1".to_owned())));
    request(&mut app, speaker, silence(0.5));
    assert!(run_until(&mut app, 2000, |l| l.iter().any(|e| e == "ready 2")), "{:?}", app.world().resource::<Log>());
    let log = &app.world().resource::<Log>().0;
    assert!(!log.iter().any(|e| e == "ready 1"), "cancelled job reported ready: {log:?}");
    assert!(log.iter().any(|e| e == "cancelled 1"), "{log:?}");
}

#[test]
fn a_new_line_interrupts_a_playing_one_and_cross_fades() {
    let mut app = test_app(StubEngine::default(), GestureSettings::default());
    let (speaker, bones) = spawn_speaker(&mut app);
    let arm = bones[Skeleton::canonical_humanoid(false).index("RightArm").expect("arm")];
    request(&mut app, speaker, silence(3.0));
    assert!(run_until(&mut app, 500, has("ready 1")));
    for _ in 0..10 {
        app.update();
    }
    let before = app.world().get::<Transform>(arm).expect("arm").rotation;
    request(&mut app, speaker, silence(3.0));
    app.update();
    let log = &app.world().resource::<Log>().0;
    assert!(log.iter().any(|e| e == "finished 1 interrupted"), "{log:?}");
    assert!(audio_events(&app).iter().any(|e| matches!(e, AudioEvent::Stopped(bevy_persona_gestor::SoundId(1)))));
    // No snap: the arm moves only a little per frame across the switch.
    let mut last = before;
    let mut worst = app.world().get::<Transform>(arm).expect("arm").rotation.angle_between(before);
    let mut after_ready = 0;
    for _ in 0..500 {
        app.update();
        let now = app.world().get::<Transform>(arm).expect("arm").rotation;
        worst = worst.max(now.angle_between(last));
        last = now;
        if app.world().resource::<Log>().0.iter().any(|e| e == "ready 2") {
            after_ready += 1;
            if after_ready > 10 {
                break;
            }
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    assert!(after_ready > 10, "line 2 never played");
    assert!(worst < 0.25, "the arm jumped {worst} rad in one frame");
}

#[test]
fn stop_speaking_fades_audio_and_blends_out() {
    let mut app = test_app(StubEngine::default(), GestureSettings { blend_out: 0.5, ..GestureSettings::default() });
    let (speaker, _) = spawn_speaker(&mut app);
    request(&mut app, speaker, silence(4.0));
    assert!(run_until(&mut app, 500, has("ready")));
    for _ in 0..5 {
        app.update();
    }
    app.world_mut().commands().entity(speaker).stop_speaking();
    app.update();
    assert!(audio_events(&app).iter().any(|e| matches!(e, AudioEvent::Stopped(_))));
    // Still playing (blending out) for about blend_out, then finished.
    assert!(playback(&app, speaker).is_some());
    assert!(run_until(&mut app, 20, has("finished 1 interrupted")));
    let frames_after_stop = app.world().resource::<Log>().0.len();
    assert!(frames_after_stop > 0);
    assert!(matches!(app.world().get::<SpeakerState>(speaker), Some(SpeakerState::Idle)));
}

#[test]
fn despawning_cancels_stops_audio_and_a_slow_engine_never_stalls_update() {
    let slow = StubEngine { steps: 400, step_time: Duration::from_millis(5), ..StubEngine::default() };
    let mut app = test_app(slow, GestureSettings::default());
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
    for _ in 0..300 {
        app.update();
        if app.world().resource::<GestureJobs>().running() == 0 {
            freed = true;
            break;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    assert!(freed, "despawned speaker's job still running");
    assert!(!app.world().resource::<Log>().0.iter().any(|e| e.starts_with("ready")));
    assert!(app.world().resource::<Log>().0.iter().any(|e| e == "cancelled 1"));

    // Despawned mid-line: its audio stops and nothing is left playing.
    let mut live = test_app(StubEngine::default(), GestureSettings::default());
    let (speaker, _) = spawn_speaker(&mut live);
    request(&mut live, speaker, silence(3.0));
    assert!(run_until(&mut live, 500, has("ready")));
    live.world_mut().entity_mut(speaker).despawn();
    live.update();
    live.update();
    assert!(audio_events(&live).iter().any(|e| matches!(e, AudioEvent::Stopped(_))));
    assert_eq!(live.world().resource::<DialogueAudio>().with(|o| o.active()), Some(0));
}

#[test]
fn concurrency_cap_queues_the_rest() {
    let slow = StubEngine { steps: 40, step_time: Duration::from_millis(5), ..StubEngine::default() };
    let mut app = test_app(slow, GestureSettings { max_concurrent_jobs: 1, ..GestureSettings::default() });
    let speakers: Vec<Entity> = (0..3).map(|_| spawn_speaker(&mut app).0).collect();
    app.update();
    for &s in &speakers {
        request(&mut app, s, silence(0.3));
    }
    app.update();
    let jobs = app.world().resource::<GestureJobs>();
    assert_eq!((jobs.running(), jobs.queued()), (1, 2));
    assert!(run_until(&mut app, 3000, |l| l.iter().filter(|e| e.starts_with("ready")).count() == 3));
}

#[test]
fn bad_audio_fails_and_leaves_the_speaker_idle() {
    let mut app = test_app(StubEngine::default(), GestureSettings::default());
    let (speaker, _) = spawn_speaker(&mut app);
    request(&mut app, speaker, DialogueLine::mono(vec![f32::NAN; 8000], 16_000));
    assert!(run_until(&mut app, 500, has("failed")));
    let log = &app.world().resource::<Log>().0;
    assert!(log.iter().any(|e| e.starts_with("failed 1 audio")), "{log:?}");
    assert!(matches!(app.world().get::<SpeakerState>(speaker), Some(SpeakerState::Idle)));
    // A request to something that is not a speaker fails too, without a job.
    let stranger = app.world_mut().spawn(Transform::default()).id();
    request(&mut app, stranger, silence(0.5));
    app.update();
    assert!(app.world().resource::<Log>().0.iter().any(|e| e == "failed (no job) entity is not a speaker"));
}

#[test]
fn an_engine_that_fails_to_load_fails_every_request() {
    let missing = EngineSource::Checkpoint { weights: "/nonexistent/model.safetensors".into(), wavlm: None };
    let mut app = app_with(missing, GestureSettings::default());
    let (speaker, _) = spawn_speaker(&mut app);
    // Sent while the engine is still loading: it waits, then fails.
    request(&mut app, speaker, silence(1.0));
    assert!(run_until(&mut app, 500, has("failed 1")), "{:?}", app.world().resource::<Log>());
    assert!(matches!(app.world().resource::<EngineStatus>(), EngineStatus::Failed(_)));
    request(&mut app, speaker, silence(1.0));
    assert!(run_until(&mut app, 10, has("failed 2")));
    let log = &app.world().resource::<Log>().0;
    assert!(log.iter().any(|e| e.starts_with("engine Failed")), "{log:?}");
    assert!(
        log.iter().filter(|e| e.starts_with("failed")).all(|e| e.contains("gesture engine unavailable")),
        "{log:?}"
    );
}

/// Panics on every line.
struct Panicky(Skeleton);

impl GestureEngine for Panicky {
    fn start<'a>(&'a self, _: &EngineRequest) -> Result<Box<dyn LineStream + 'a>, GestureError> {
        panic!("the engine fell over")
    }
    fn skeleton(&self) -> &Skeleton {
        &self.0
    }
}

#[test]
fn a_panicking_engine_fails_the_line_and_the_app_keeps_running() {
    let mut app = app_with(
        EngineSource::Custom(Arc::new(Panicky(Skeleton::canonical_humanoid(false)))),
        GestureSettings::default(),
    );
    let (speaker, _) = spawn_speaker(&mut app);
    request(&mut app, speaker, silence(1.0));
    assert!(run_until(&mut app, 500, has("failed 1")));
    assert!(
        app.world().resource::<Log>().0.iter().any(|e| e == "failed 1 generation panicked: the engine fell over"),
        "{:?}",
        app.world().resource::<Log>()
    );
    request(&mut app, speaker, silence(1.0));
    assert!(run_until(&mut app, 500, has("failed 2")));
    assert_eq!(app.world().resource::<GestureJobs>().running(), 0);
}

/// Hands out frames with the wrong number of joints (or, with `true`, a NaN rotation).
struct Mismatched(StubEngine, bool);

struct OneBadFrame<'a>(&'a StubEngine, u64, bool, bool);

impl GestureEngine for Mismatched {
    fn start<'a>(&'a self, request: &EngineRequest) -> Result<Box<dyn LineStream + 'a>, GestureError> {
        Ok(Box::new(OneBadFrame(&self.0, request.seed, false, self.1)))
    }
    fn skeleton(&self) -> &Skeleton {
        &self.0.skeleton
    }
}

impl LineStream for OneBadFrame<'_> {
    fn total_frames(&self) -> usize {
        1
    }
    fn fps(&self) -> f64 {
        20.0
    }
    fn next_chunk(&mut self, _: &JobProgress) -> Result<Option<LineChunk>, GestureError> {
        if std::mem::replace(&mut self.2, true) {
            return Ok(None);
        }
        let mut f = self.0.frame(0, self.1, 20.0);
        if self.3 {
            f.rotations[2].x = f64::NAN;
        } else {
            f.rotations.truncate(3);
        }
        Ok(Some(LineChunk { total_frames: 1, fps: 20.0, frames: vec![f] }))
    }
}

#[test]
fn frames_that_do_not_fit_the_skeleton_fail_instead_of_panicking() {
    let mut app =
        app_with(EngineSource::Custom(Arc::new(Mismatched(StubEngine::default(), false))), GestureSettings::default());
    let (speaker, _) = spawn_speaker(&mut app);
    request(&mut app, speaker, silence(1.0));
    assert!(run_until(&mut app, 500, has("failed 1")));
    assert!(app.world().resource::<Log>().0.iter().any(|e| e.contains("rig:")), "{:?}", app.world().resource::<Log>());
    for _ in 0..5 {
        app.update();
    }
}

#[test]
fn a_nan_pose_fails_the_line_and_never_reaches_the_bones() {
    let mut app =
        app_with(EngineSource::Custom(Arc::new(Mismatched(StubEngine::default(), true))), GestureSettings::default());
    let (speaker, bones) = spawn_speaker(&mut app);
    request(&mut app, speaker, silence(1.0));
    assert!(run_until(&mut app, 500, has("failed 1")));
    assert!(
        app.world().resource::<Log>().0.iter().any(|e| e.contains("non-finite value at frame 0")),
        "{:?}",
        app.world().resource::<Log>()
    );
    assert!(!app.world().resource::<Log>().0.iter().any(|e| e.starts_with("ready")));
    for _ in 0..5 {
        app.update();
    }
    assert!(bones.iter().all(|&b| {
        app.world().get::<Transform>(b).is_some_and(|t| t.rotation.is_finite() && t.translation.is_finite())
    }));
}

#[derive(Resource)]
struct Probe(Vec<Entity>);

fn scribble(probe: Res<Probe>, mut q: Query<&mut Transform>) {
    // Stands in for Bevy's animation player writing these bones every frame.
    for &e in &probe.0 {
        if let Ok(mut t) = q.get_mut(e) {
            t.rotation = Quat::from_rotation_x(2.5);
        }
    }
}

#[test]
fn poses_are_written_after_animation_and_before_propagation() {
    let mut app = test_app(StubEngine::default(), no_blend());
    app.add_systems(PostUpdate, scribble.in_set(AnimationSystems));
    let (speaker, bones) = spawn_speaker(&mut app);
    let s = Skeleton::canonical_humanoid(false);
    let arm = bones[s.index("RightArm").expect("arm")];
    app.insert_resource(Probe(vec![arm]));
    request(&mut app, speaker, silence(2.0));
    assert!(run_until(&mut app, 500, has("ready")));
    app.update();
    let rot = app.world().get::<Transform>(arm).expect("arm").rotation;
    assert!(rot.angle_between(Quat::from_rotation_x(2.5)) > 0.1, "the animation system's write survived");
    // The propagated forearm position reflects this frame's arm rotation.
    let world = |e: Entity| app.world().get::<GlobalTransform>(e).expect("global").compute_transform();
    let fore = bones[s.index("RightForeArm").expect("forearm")];
    let expected = world(arm).rotation * app.world().get::<Transform>(fore).expect("t").translation;
    let got = world(fore).translation - world(arm).translation;
    assert!((expected - got).length() < 1e-4, "{expected} vs {got}");
}

#[test]
fn an_upper_body_layer_leaves_the_legs_to_the_game() {
    let mut app = test_app(StubEngine::default(), no_blend());
    app.add_systems(PostUpdate, scribble.in_set(AnimationSystems));
    let (speaker, bones) = spawn_speaker(&mut app);
    app.world_mut().entity_mut(speaker).insert(GestureLayer::upper_body());
    let s = Skeleton::canonical_humanoid(false);
    let (leg, arm) = (bones[s.index("LeftUpLeg").expect("leg")], bones[s.index("RightArm").expect("arm")]);
    app.insert_resource(Probe(vec![leg, arm]));
    request(&mut app, speaker, silence(2.0));
    assert!(run_until(&mut app, 500, has("ready")));
    for _ in 0..3 {
        app.update();
        let leg_rot = app.world().get::<Transform>(leg).expect("leg").rotation;
        assert!(leg_rot.angle_between(Quat::from_rotation_x(2.5)) < 1e-5, "the masked leg keeps the game's pose");
        let arm_rot = app.world().get::<Transform>(arm).expect("arm").rotation;
        assert!(arm_rot.angle_between(Quat::from_rotation_x(2.5)) > 0.1, "the arm follows the line");
    }
    // Root motion is the game's too under an upper-body layer.
    assert!(!playback(&app, speaker).expect("playing").clip().is_empty());
}

#[test]
fn intensity_zero_holds_the_rest_pose_and_two_exaggerates() {
    let settings = GestureSettings { idle_pose: false, ..no_blend() };
    let angle = |intensity: f32| {
        let mut app = test_app(StubEngine::default(), settings.clone());
        let (speaker, bones) = spawn_speaker(&mut app);
        app.world_mut().entity_mut(speaker).insert(GestureLayer::default().with_intensity(intensity));
        let arm = bones[Skeleton::canonical_humanoid(false).index("RightArm").expect("arm")];
        request(&mut app, speaker, silence(2.0));
        assert!(run_until(&mut app, 500, has("ready")));
        app.update();
        app.world().get::<Transform>(arm).expect("arm").rotation.angle_between(Quat::IDENTITY)
    };
    let (still, plain, double) = (angle(0.0), angle(1.0), angle(2.0));
    assert!(still < 1e-5, "intensity 0 leaves the arm at rest ({still} rad)");
    assert!(plain > 0.5, "the stub lifts the arm about 0.9 rad ({plain})");
    assert!((double - 2.0 * plain).abs() < 1e-3, "intensity 2 doubles the swing: {double} vs {plain}");
}

#[test]
fn root_motion_matches_the_motion_crates_integration() {
    let walker = StubEngine { walk_speed: 1.2, turn_rate: 0.4, ..StubEngine::default() };
    let mut app = test_app(walker.clone(), no_blend());
    let (speaker, _) = spawn_speaker(&mut app);
    request(&mut app, speaker, silence(3.0));
    assert!(run_until(&mut app, 500, has("ready")));
    let start_tf = *app.world().get::<Transform>(speaker).expect("tf");
    let frames = 30;
    for _ in 0..frames {
        app.update();
        std::thread::sleep(Duration::from_millis(2));
    }
    assert_eq!(playback(&app, speaker).expect("playing").late_chunks(), 0, "the stub keeps ahead");
    // Reference: the clip's channels integrated frame by frame by the motion crate.
    let clip = MotionClip {
        skeleton: walker.skeleton.clone(),
        fps: 20.0,
        frames: (0..60).map(|t| walker.frame(t, 0, 20.0)).collect(),
    };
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

/// Records the thread each line started on, then defers to the stub.
struct ThreadSpy(StubEngine, std::sync::Mutex<Vec<String>>);

impl GestureEngine for ThreadSpy {
    fn start<'a>(&'a self, request: &EngineRequest) -> Result<Box<dyn LineStream + 'a>, GestureError> {
        if let Ok(mut v) = self.1.lock() {
            v.push(std::thread::current().name().unwrap_or("").to_owned());
        }
        self.0.start(request)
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
        .add_plugins(
            PersonaGestorPlugins::default()
                .with_engine(EngineSource::Custom(spy.clone()))
                .with_audio(AudioBackendChoice::None)
                .with_worker_threads(1),
        )
        .init_resource::<Log>()
        .add_systems(Last, record);
    let (speaker, _) = spawn_speaker(&mut app);
    request(&mut app, speaker, silence(0.5));
    assert!(run_until(&mut app, 500, has("ready")));
    let names = spy.1.lock().map(|v| v.clone()).unwrap_or_default();
    assert_eq!(names, ["persona-gestor-0"]);
}

#[test]
fn a_stub_engine_counts_its_calls() {
    let stub = StubEngine::default();
    let calls = stub.calls.clone();
    let mut app = test_app(stub, GestureSettings::default());
    let (speaker, _) = spawn_speaker(&mut app);
    request(&mut app, speaker, silence(0.5));
    assert!(run_until(&mut app, 500, has("ready")));
    assert_eq!(calls.load(Ordering::Relaxed), 1);
}

#[test]
fn one_worker_gives_every_line_its_first_chunk_before_finishing_any() {
    let slow = StubEngine { steps: 8, step_time: Duration::from_millis(5), ..StubEngine::default() };
    let mut app = App::new();
    app.add_plugins((MinimalPlugins, TransformPlugin))
        .insert_resource(TimeUpdateStrategy::ManualDuration(DT))
        .add_plugins(
            PersonaGestorPlugins::default()
                .with_engine(EngineSource::Custom(Arc::new(slow)))
                .with_audio(AudioBackendChoice::Mock)
                .with_worker_threads(1),
        )
        .init_resource::<Log>()
        .add_systems(Last, record);
    let speakers: Vec<Entity> = (0..4).map(|_| spawn_speaker(&mut app).0).collect();
    app.update();
    for &s in &speakers {
        request(&mut app, s, silence(4.0));
    }
    assert!(run_until(&mut app, 2000, |l| l.iter().filter(|e| e.starts_with("ready")).count() == 4));
    // When the last line starts, no line has all its 80 frames yet: first chunks went first.
    let complete = speakers.iter().filter(|&&s| playback(&app, s).is_some_and(|p| p.is_complete())).count();
    assert_eq!(complete, 0, "a line was finished before every line had started");
    assert!(run_until(&mut app, 4000, |l| l.iter().filter(|e| e.starts_with("finished")).count() == 4));
}

#[test]
fn stopping_mid_stream_frees_the_worker_and_the_audio() {
    // 4 s in chunks of 10, 20, 40, 10 frames, 50 ms of work before each.
    let slow = StubEngine { steps: 10, step_time: Duration::from_millis(5), ..StubEngine::default() };
    let mut app = test_app(slow, GestureSettings { blend_out: 0.2, ..GestureSettings::default() });
    let (speaker, _) = spawn_speaker(&mut app);
    request(&mut app, speaker, silence(4.0));
    assert!(run_until(&mut app, 500, has("ready")));
    let p = playback(&app, speaker).expect("playing");
    assert!(!p.is_complete(), "still generating: {:?}", p.frames());
    app.world_mut().commands().entity(speaker).stop_speaking();
    let mut freed = false;
    for _ in 0..300 {
        app.update();
        let jobs = app.world().resource::<GestureJobs>();
        let sounds = app.world().resource::<DialogueAudio>().with(|o| o.active());
        if jobs.running() == 0
            && jobs.queued() == 0
            && sounds == Some(0)
            && !app.world().get::<SpeakerState>(speaker).is_some_and(SpeakerState::is_busy)
        {
            freed = true;
            break;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    assert!(freed, "a stopped line kept its worker slot, its audio or its state");
    let log = &app.world().resource::<Log>().0;
    assert!(log.iter().any(|e| e == "finished 1 interrupted"), "{log:?}");
    assert!(!log.iter().any(|e| e.starts_with("failed")), "{log:?}");
}

/// Records the size of every batch the workers ask for, then declines to batch.
struct BatchSpy(StubEngine, std::sync::Mutex<Vec<usize>>);

impl GestureEngine for BatchSpy {
    fn start<'a>(&'a self, request: &EngineRequest) -> Result<Box<dyn LineStream + 'a>, GestureError> {
        self.0.start(request)
    }
    fn start_batch<'a>(
        &'a self,
        requests: &[EngineRequest],
    ) -> Option<Result<Box<dyn bevy_persona_gestor::BatchLines + 'a>, GestureError>> {
        if let Ok(mut v) = self.1.lock() {
            v.push(requests.len());
        }
        None
    }
    fn skeleton(&self) -> &Skeleton {
        self.0.skeleton()
    }
}

#[test]
fn lines_requested_together_are_offered_as_one_batch() {
    let spy = Arc::new(BatchSpy(StubEngine::default(), std::sync::Mutex::new(Vec::new())));
    let mut app = App::new();
    app.add_plugins((MinimalPlugins, TransformPlugin))
        .insert_resource(TimeUpdateStrategy::ManualDuration(DT))
        .add_plugins(
            PersonaGestorPlugins::default()
                .with_engine(EngineSource::Custom(spy.clone()))
                .with_audio(AudioBackendChoice::Mock)
                .with_worker_threads(1),
        )
        .init_resource::<Log>()
        .add_systems(Last, record);
    let speakers: Vec<Entity> = (0..3).map(|_| spawn_speaker(&mut app).0).collect();
    app.update();
    for &s in &speakers {
        request(&mut app, s, silence(1.0));
    }
    // Declined, they still run one by one.
    assert!(run_until(&mut app, 1000, |l| l.iter().filter(|e| e.starts_with("finished")).count() == 3));
    assert_eq!(spy.1.lock().map(|v| v.clone()).unwrap_or_default(), [3]);
}

#[test]
fn with_a_listener_lines_play_at_the_speaker() {
    let mut app = test_app(StubEngine::default(), GestureSettings { volume: 0.5, ..GestureSettings::default() });
    app.world_mut().spawn((DialogueListener, Transform::from_xyz(0.0, 1.6, 4.0)));
    let (speaker, _) = spawn_speaker(&mut app);
    app.update();
    request(&mut app, speaker, silence(1.0));
    assert!(run_until(&mut app, 500, has("ready")));
    assert!(
        matches!(audio_events(&app).first(), Some(AudioEvent::Played { spatial: true, .. })),
        "{:?}",
        audio_events(&app)
    );
    // Without a listener the same line plays without position.
    let mut flat = test_app(StubEngine::default(), GestureSettings::default());
    let (speaker, _) = spawn_speaker(&mut flat);
    request(&mut flat, speaker, silence(1.0));
    assert!(run_until(&mut flat, 500, has("ready")));
    assert!(matches!(audio_events(&flat).first(), Some(AudioEvent::Played { spatial: false, .. })));
}

/// Each line's seed, steps and grid, as the engine saw them.
type Seen = Arc<std::sync::Mutex<Vec<(u64, usize, Option<persona_gestor_model::schedule::TimestepGrid>)>>>;

/// Records each line's steps and grid, then runs the stub.
struct RecordingEngine {
    stub: StubEngine,
    seen: Seen,
}

impl GestureEngine for RecordingEngine {
    fn start<'a>(&'a self, request: &EngineRequest) -> Result<Box<dyn LineStream + 'a>, GestureError> {
        self.seen.lock().expect("lock").push((request.seed, request.steps, request.grid));
        self.stub.start(request)
    }
    fn skeleton(&self) -> &Skeleton {
        &self.stub.skeleton
    }
}

#[test]
fn lines_leave_the_grid_to_the_model_unless_told_otherwise() {
    use persona_gestor_model::schedule::TimestepGrid;
    let seen = Arc::new(std::sync::Mutex::new(Vec::new()));
    let engine = RecordingEngine { stub: StubEngine::default(), seen: seen.clone() };
    let mut app = app_with(EngineSource::Custom(Arc::new(engine)), GestureSettings::default());
    // (overrides, the steps and grid the engine must be asked for: `None` leaves it to the
    // engine's model); the seed names the speaker.
    let steps = GestureSettings::default().ddim_steps;
    let cases = [
        (GestureOverrides::default(), steps, None),
        (GestureOverrides { ddim_steps: Some(9), ..default() }, 9, None),
        (GestureOverrides { ddim_steps: Some(20), ..default() }, 20, None),
        (
            GestureOverrides { ddim_steps: Some(4), grid: Some(StepGrid::Strided), ..default() },
            4,
            Some(TimestepGrid::Strided),
        ),
        (
            GestureOverrides { ddim_steps: Some(20), grid: Some(StepGrid::Truncated), ..default() },
            20,
            Some(TimestepGrid::Truncated),
        ),
        (GestureOverrides { grid: Some(StepGrid::Auto), ..default() }, steps, None),
    ];
    for (i, (o, ..)) in cases.iter().enumerate() {
        let (speaker, _) = spawn_speaker(&mut app);
        app.world_mut().entity_mut(speaker).insert(GestureOverrides { seed: Some(i as u64), ..o.clone() });
        request(&mut app, speaker, silence(0.3));
    }
    assert!(run_until(&mut app, 500, |l| l.iter().filter(|e| e.starts_with("ready")).count() == cases.len()));
    let mut got = seen.lock().expect("lock").clone();
    got.sort_by_key(|s| s.0);
    let want: Vec<_> = cases.iter().enumerate().map(|(i, (_, s, g))| (i as u64, *s, *g)).collect();
    assert_eq!(got, want);
}

#[test]
fn the_plugins_schedules_have_no_redundant_set_edges() {
    use bevy::ecs::schedule::{LogLevel, ScheduleBuildSettings, ScheduleLabel};
    // A system placed in a step set and again in the step's parent set makes Bevy warn at start
    // (what a game's log would show); as errors here, the schedules refuse to build.
    let mut app = App::new();
    app.add_plugins((MinimalPlugins, TransformPlugin)).add_plugins(
        PersonaGestorPlugins::default()
            .with_engine(EngineSource::Custom(Arc::new(StubEngine::default())))
            .with_audio(AudioBackendChoice::Mock),
    );
    for label in [Update.intern(), PostUpdate.intern()] {
        app.edit_schedule(label, |s| {
            s.set_build_settings(ScheduleBuildSettings { hierarchy_detection: LogLevel::Error, ..Default::default() });
        });
    }
    // Building the schedules (the first update) panics on an error.
    app.update();
}
