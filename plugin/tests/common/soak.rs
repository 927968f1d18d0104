//! The soak driver, shared by `plugin/tests/soak.rs` (a fast engine, checked on every CI run)
//! and `benches/soak.rs` (the bundled model, with memory figures): many requests to many
//! speakers over minutes of simulated time, with interrupts, stops, despawns and bad audio
//! mixed in, then a check that every request ended exactly once and nothing is left held.

use std::collections::BTreeMap;
use std::time::Duration;

use bevy::prelude::*;
use bevy::time::TimeUpdateStrategy;
use bevy_persona_gestor::prelude::*;
use bevy_persona_gestor::{DialogueAudio, GestureJobs};
use persona_gestor_motion::Skeleton;

/// Simulated frame time.
pub const FRAME: Duration = Duration::from_millis(33);

/// What a soak run saw.
#[derive(Debug, Default, Clone)]
pub struct SoakReport {
    /// Requests sent.
    pub requests: usize,
    /// Outcomes by kind.
    pub ready: usize,
    /// Lines that failed (bad audio, mostly).
    pub failed: usize,
    /// Lines cancelled before they played (interrupted while generating, stopped, despawned).
    pub cancelled: usize,
    /// Jobs with more than one outcome (must be empty).
    pub doubled: Vec<JobId>,
    /// Jobs started that never got an outcome (must be empty).
    pub unanswered: Vec<JobId>,
    /// Jobs still queued or running at the end.
    pub jobs_left: usize,
    /// Sounds still held by the audio output at the end.
    pub sounds_left: usize,
    /// Frames run.
    pub frames: usize,
    /// Simulated seconds.
    pub simulated_seconds: f64,
}

#[derive(Resource, Default)]
struct Outcomes {
    started: BTreeMap<JobId, Entity>,
    ends: BTreeMap<JobId, Vec<&'static str>>,
    failed_requests: usize,
}

fn collect(
    mut o: ResMut<Outcomes>,
    mut s: MessageReader<GestureStarted>,
    mut r: MessageReader<GestureReady>,
    mut f: MessageReader<GestureFailed>,
    mut c: MessageReader<GestureCancelled>,
) {
    for e in s.read() {
        o.started.insert(e.job, e.entity);
    }
    for e in r.read() {
        o.ends.entry(e.job).or_default().push("ready");
    }
    for e in f.read() {
        // A request can fail before it is a job (its speaker is gone): no job then.
        match e.job {
            Some(job) => o.ends.entry(job).or_default().push("failed"),
            None => o.failed_requests += 1,
        }
    }
    for e in c.read() {
        o.ends.entry(e.job).or_default().push("cancelled");
    }
}

/// A small deterministic generator (the soak must replay exactly).
struct Lcg(u64);

impl Lcg {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1_442_695_040_888_963_407);
        self.0 >> 33
    }
    fn below(&mut self, n: u64) -> u64 {
        self.next() % n.max(1)
    }
}

fn spawn_speaker(world: &mut World, skeleton: &Skeleton, slot: usize) -> Entity {
    let at = Transform::from_xyz((slot % 4) as f32 * 2.0, 0.0, (slot / 4) as f32 * 2.0);
    let speaker = world.spawn((Speaker::default(), at)).id();
    let mut bones: Vec<Entity> = Vec::new();
    for j in &skeleton.joints {
        let parent = j.parent.map_or(speaker, |p| bones[p]);
        let t = Vec3::new(j.offset[0] as f32, j.offset[1] as f32, j.offset[2] as f32);
        bones.push(world.spawn((Name::new(j.name.clone()), Transform::from_translation(t), ChildOf(parent))).id());
    }
    speaker
}

/// A voice-like line: a few seconds of a tone with a syllable envelope at 22.05 kHz.
fn voice(rng: &mut Lcg) -> DialogueLine {
    let rate = 22_050;
    let seconds = 0.4 + rng.below(2_600) as f32 / 1000.0;
    let pitch = 110.0 + rng.below(120) as f32;
    let samples: Vec<f32> = (0..(seconds * rate as f32) as usize)
        .map(|i| {
            let t = i as f32 / rate as f32;
            0.3 * (std::f32::consts::TAU * pitch * t).sin() * (std::f32::consts::TAU * 4.0 * t).sin().abs()
        })
        .collect();
    DialogueLine::mono(samples, rate)
}

/// Audio a modder might drop in: NaN samples, no samples, no channels, a 1 Hz rate.
fn bad(rng: &mut Lcg) -> DialogueLine {
    match rng.below(4) {
        0 => DialogueLine::mono(vec![0.1, f32::NAN, 0.2], 16_000),
        1 => DialogueLine::mono(Vec::<f32>::new(), 16_000),
        2 => DialogueLine::Samples { samples: vec![0.0; 64].into(), channels: 0, sample_rate: 16_000 },
        _ => DialogueLine::mono(vec![0.1; 16], 1),
    }
}

/// Runs the soak: `requests` requests over `speakers` speakers, each frame [`FRAME`] of game
/// time and `pace` of wall time (generation runs in wall time, so the pace sets how fast the
/// game asks relative to what the engine can do). `checkpoint` runs when 20, then every 50,
/// requests have ended (memory figures), with the count.
#[allow(clippy::too_many_arguments)]
pub fn soak(
    engine: EngineSource,
    skeleton: &Skeleton,
    settings: GestureSettings,
    requests: usize,
    speakers: usize,
    seed: u64,
    pace: Duration,
    mut checkpoint: impl FnMut(usize),
) -> SoakReport {
    let mut app = App::new();
    app.add_plugins((MinimalPlugins, TransformPlugin))
        .insert_resource(TimeUpdateStrategy::ManualDuration(FRAME))
        .add_plugins(
            PersonaGestorPlugins::default()
                .with_engine(engine)
                .with_audio(AudioBackendChoice::Mock)
                .with_settings(settings),
        )
        .init_resource::<Outcomes>()
        .add_systems(Last, collect);
    let mut slots: Vec<Entity> = (0..speakers).map(|i| spawn_speaker(app.world_mut(), skeleton, i)).collect();
    let mut rng = Lcg(seed);
    let mut report = SoakReport::default();
    let mut next_mark = 20;
    let ended = |app: &App| {
        let o = app.world().resource::<Outcomes>();
        o.ends.len() + o.failed_requests
    };
    while report.requests < requests {
        // One action every 1-30 frames: about one a second over all speakers.
        for _ in 0..1 + rng.below(30) {
            app.update();
            report.frames += 1;
            std::thread::sleep(pace);
        }
        let slot = rng.below(speakers as u64) as usize;
        let speaker = slots[slot];
        match rng.below(100) {
            0..=69 => {
                let line = if rng.below(10) == 0 { bad(&mut rng) } else { voice(&mut rng) };
                app.world_mut().write_message(DialogueRequest::new(speaker, line));
                report.requests += 1;
            }
            70..=84 => {
                app.world_mut().commands().entity(speaker).stop_speaking();
            }
            85..=92 => {
                app.world_mut().entity_mut(speaker).despawn();
                slots[slot] = spawn_speaker(app.world_mut(), skeleton, slot);
            }
            _ => {}
        }
        if ended(&app) >= next_mark {
            checkpoint(next_mark);
            next_mark = if next_mark == 20 { 50 } else { next_mark + 50 };
        }
    }
    // Let everything finish: generation, playback, fades.
    for _ in 0..20_000 {
        app.update();
        report.frames += 1;
        let jobs = app.world().resource::<GestureJobs>();
        let busy = jobs.queued() + jobs.running();
        let sounds = app.world().resource::<DialogueAudio>().with(|a| a.active()).unwrap_or(0);
        if busy == 0 && sounds == 0 && ended(&app) >= report.requests {
            break;
        }
        std::thread::sleep(pace);
    }
    checkpoint(ended(&app));
    let o = app.world().resource::<Outcomes>();
    for (job, ends) in &o.ends {
        match ends.first().copied() {
            Some("ready") => report.ready += 1,
            Some("failed") => report.failed += 1,
            Some(_) => report.cancelled += 1,
            None => {}
        }
        if ends.len() != 1 {
            report.doubled.push(*job);
        }
    }
    report.failed += o.failed_requests;
    report.unanswered = o.started.keys().filter(|j| !o.ends.contains_key(j)).copied().collect();
    let jobs = app.world().resource::<GestureJobs>();
    report.jobs_left = jobs.queued() + jobs.running();
    report.sounds_left = app.world().resource::<DialogueAudio>().with(|a| a.active()).unwrap_or(0);
    report.simulated_seconds = report.frames as f64 * FRAME.as_secs_f64();
    report
}
