//! The soak driver, shared by `plugin/tests/soak.rs` (a fast engine, checked on every CI run)
//! and `benches/soak.rs` (the bundled model, with memory figures): many requests to many
//! speakers over minutes of simulated time, with interrupts, stops, despawns and bad audio
//! mixed in, then a check that every request ended exactly once and nothing is left held.

use std::collections::BTreeMap;
use std::sync::{Arc, Condvar, Mutex};
use std::time::Duration;

use bevy::prelude::*;
use bevy::time::TimeUpdateStrategy;
use bevy_persona_gestor::prelude::*;
use bevy_persona_gestor::{DialogueAudio, EngineRequest, GestureJobs, JobProgress, LineChunk, LineStream, StubEngine};
use persona_gestor_motion::Skeleton;

/// Simulated frame time.
pub const FRAME: Duration = Duration::from_millis(33);

/// The app's frames as a clock for a [`ClockedEngine`]'s lines: what frame it is, and the
/// frame each line the engine holds waits for.
#[derive(Default)]
pub struct Gate {
    state: Mutex<GateState>,
    wake: Condvar,
}

#[derive(Default)]
struct GateState {
    frame: u64,
    /// Line → the frame its next chunk (or, after its last, its end) is due.
    due: BTreeMap<u64, u64>,
    next_line: u64,
}

impl Gate {
    fn lock(&self) -> std::sync::MutexGuard<'_, GateState> {
        self.state.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    /// The next frame: lines due at it go on.
    fn advance(&self) {
        self.lock().frame += 1;
        self.wake.notify_all();
    }

    /// Whether the engine's lines all wait for a later frame and they are the `in_flight`
    /// jobs (none started but not yet registered, none ended but not yet dropped).
    fn settled(&self, in_flight: usize) -> bool {
        let s = self.lock();
        s.due.len() == in_flight && s.due.values().all(|&d| d > s.frame)
    }
}

/// A [`StubEngine`] whose lines take simulated frames instead of wall time: the first chunk is
/// due `first_chunk_frames` app frames after the line starts, each later one
/// `frames_per_chunk` after the one before, so a
/// line generates across frames, where stops, interrupts and despawns meet it, the same way
/// on any machine. Give the plugin a worker per line (a worker blocked on one line's frame
/// holds up the others it holds).
pub struct ClockedEngine {
    /// The frames' content.
    pub stub: StubEngine,
    /// The clock.
    pub gate: Arc<Gate>,
    /// App frames to a line's first chunk.
    pub first_chunk_frames: u64,
    /// App frames per later chunk.
    pub frames_per_chunk: u64,
}

struct ClockedLine<'a> {
    inner: Box<dyn LineStream + 'a>,
    gate: Arc<Gate>,
    id: u64,
    due: u64,
    step: u64,
    emitted: usize,
}

impl GestureEngine for ClockedEngine {
    fn start<'a>(&'a self, request: &EngineRequest) -> Result<Box<dyn LineStream + 'a>, GestureError> {
        let inner = self.stub.start(request)?;
        let mut s = self.gate.lock();
        let (id, due) = (s.next_line, s.frame + self.first_chunk_frames);
        s.next_line += 1;
        s.due.insert(id, due);
        drop(s);
        Ok(Box::new(ClockedLine { inner, gate: self.gate.clone(), id, due, step: self.frames_per_chunk, emitted: 0 }))
    }

    fn skeleton(&self) -> &Skeleton {
        self.stub.skeleton()
    }
}

impl LineStream for ClockedLine<'_> {
    fn total_frames(&self) -> usize {
        self.inner.total_frames()
    }
    fn fps(&self) -> f64 {
        self.inner.fps()
    }
    fn next_chunk(&mut self, progress: &JobProgress) -> Result<Option<LineChunk>, GestureError> {
        if self.emitted >= self.inner.total_frames() {
            return Ok(None);
        }
        let mut s = self.gate.lock();
        while s.frame < self.due {
            if progress.is_cancelled() {
                return Err(GestureError::Cancelled);
            }
            s = self.gate.wake.wait_timeout(s, Duration::from_millis(1)).map_or_else(|e| e.into_inner().0, |(g, _)| g);
        }
        drop(s);
        let chunk = self.inner.next_chunk(progress)?;
        self.emitted += chunk.as_ref().map_or(0, |c| c.frames.len());
        // The next chunk's frame; after the last, the line's end is due at once.
        let mut s = self.gate.lock();
        self.due = if self.emitted >= self.inner.total_frames() { s.frame } else { self.due + self.step };
        s.due.insert(self.id, self.due);
        Ok(chunk)
    }
}

impl Drop for ClockedLine<'_> {
    fn drop(&mut self) {
        self.gate.lock().due.remove(&self.id);
        self.gate.wake.notify_all();
    }
}

/// What a soak run saw.
#[derive(Debug, Default, Clone, PartialEq)]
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
    /// Lines that played and then ended ([`PlaybackFinished`]).
    pub finished: usize,
    /// Jobs with more than one [`PlaybackFinished`] (must be empty).
    pub finished_twice: Vec<JobId>,
    /// Jobs that played but never got a [`PlaybackFinished`] (must be empty).
    pub never_finished: Vec<JobId>,
    /// Entities at the end less those at the start (speakers are replaced one for one: must
    /// be 0).
    pub entities_gained: i64,
    /// Dialogue clip assets at the end less those loaded before the soak (must be 0).
    pub clip_assets_gained: i64,
    /// Frames run.
    pub frames: usize,
    /// Simulated seconds.
    pub simulated_seconds: f64,
}

#[derive(Resource, Default)]
struct Outcomes {
    started: BTreeMap<JobId, Entity>,
    ends: BTreeMap<JobId, Vec<&'static str>>,
    finished: BTreeMap<JobId, usize>,
    failed_requests: usize,
}

fn collect(
    mut o: ResMut<Outcomes>,
    mut s: MessageReader<GestureStarted>,
    mut r: MessageReader<GestureReady>,
    mut f: MessageReader<GestureFailed>,
    mut c: MessageReader<GestureCancelled>,
    mut done: MessageReader<PlaybackFinished>,
) {
    for e in done.read() {
        *o.finished.entry(e.job).or_default() += 1;
    }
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
        2 => DialogueLine::samples(vec![0.0; 64], 0, 16_000),
        _ => DialogueLine::mono(vec![0.1; 16], 1),
    }
}

/// Writes the WAVs a soak asks for through the `AssetServer` into `dir/lines` (good ones, two
/// of them baked into a library; corrupt, empty and truncated ones; a name with no file; one
/// replaced on disk after it loaded), loads them all before the soak starts (so what a frame
/// sees does not depend on the IO threads' speed), and returns their handles.
fn on_disk(
    app: &mut App,
    dir: &std::path::Path,
    skeleton: &Skeleton,
    tick: &dyn Fn(&mut App),
) -> Vec<Handle<DialogueClip>> {
    let lines = dir.join("lines");
    std::fs::create_dir_all(&lines).expect("lines folder");
    let wav = |name: &str, seconds: f32| {
        let spec = hound::WavSpec {
            channels: 1,
            sample_rate: 22_050,
            bits_per_sample: 16,
            sample_format: hound::SampleFormat::Int,
        };
        let mut w = hound::WavWriter::create(lines.join(name), spec).expect("wav");
        for i in 0..(seconds * 22_050.0) as usize {
            w.write_sample((8000.0 * (i as f32 * 0.06).sin() * (i as f32 * 0.0006).sin().abs()) as i16)
                .expect("sample");
        }
        w.finalize().expect("wav");
    };
    for (i, s) in [0.6, 1.4, 2.2, 3.0].iter().enumerate() {
        wav(&format!("ok_{i}.wav"), *s);
    }
    wav("baked_0.wav", 1.5);
    wav("baked_1.wav", 2.5);
    wav("replaced.wav", 1.0);
    std::fs::write(lines.join("corrupt.wav"), b"RIFF\x10\0\0\0WAVEjunkjunkjunk").expect("corrupt");
    std::fs::write(lines.join("empty.wav"), b"").expect("empty");
    let mut cut = std::fs::read(lines.join("ok_3.wav")).expect("ok_3");
    cut.truncate(30);
    std::fs::write(lines.join("truncated.wav"), cut).expect("truncated");
    let names =
        ["ok_0", "ok_1", "ok_2", "ok_3", "baked_0", "baked_1", "replaced", "corrupt", "empty", "truncated", "missing"];
    let server = app.world().resource::<AssetServer>().clone();
    let handles: Vec<Handle<DialogueClip>> = names.iter().map(|n| server.load(format!("lines/{n}.wav"))).collect();
    // The bake: the stub's motion for the two baked lines.
    let stub = StubEngine { skeleton: skeleton.clone(), ..StubEngine::default() };
    let clip = |seconds: f64| persona_gestor_motion::MotionClip {
        skeleton: skeleton.clone(),
        fps: 20.0,
        frames: (0..(seconds * 20.0) as usize).map(|t| stub.frame(t, 3, 20.0)).collect(),
    };
    let library = app.world_mut().resource_mut::<Assets<bevy_persona_gestor::GestureLibrary>>().add(
        bevy_persona_gestor::GestureLibrary::from_clips([
            ("lines/baked_0.wav".to_owned(), clip(1.5)),
            ("lines/baked_1.wav".to_owned(), clip(2.5)),
        ]),
    );
    app.world_mut().resource_mut::<bevy_persona_gestor::GestureLibraries>().0.push(library);
    let settled = |app: &App| {
        handles.iter().all(|h| {
            use bevy::asset::LoadState;
            matches!(app.world().resource::<AssetServer>().load_state(h), LoadState::Loaded | LoadState::Failed(_))
        })
    };
    let since = std::time::Instant::now();
    while !settled(app) {
        assert!(since.elapsed() < Duration::from_secs(60), "the soak's WAVs never loaded");
        tick(app);
        std::thread::sleep(Duration::from_millis(1));
    }
    // Replaced on disk after it loaded: the loaded clip stays what it was (no hot reload).
    std::fs::write(lines.join("replaced.wav"), b"not a wav any more").expect("replace");
    handles
}

/// Runs the soak: `requests` requests over `speakers` speakers, each frame [`FRAME`] of game
/// time and `pace` of wall time (generation runs in wall time, so the pace sets how fast the
/// game asks relative to what the engine can do). With `lockstep`, every update waits for the
/// workers to hand back everything they hold ([`GestureJobs::in_flight`]), so the run is the
/// same on any machine whatever the engine's speed (an engine whose lines end at once: a line
/// then lasts on the ECS side, through its playback). `checkpoint` runs when 20, then every
/// 50, requests have ended (memory figures), with the count.
#[allow(clippy::too_many_arguments)]
pub fn soak(
    engine: EngineSource,
    skeleton: &Skeleton,
    settings: GestureSettings,
    requests: usize,
    speakers: usize,
    seed: u64,
    pace: Duration,
    lockstep: Option<Arc<Gate>>,
    assets: Option<&std::path::Path>,
    mut checkpoint: impl FnMut(usize),
) -> SoakReport {
    let mut app = App::new();
    app.add_plugins((MinimalPlugins, TransformPlugin));
    if let Some(dir) = assets {
        app.add_plugins(AssetPlugin { file_path: dir.to_string_lossy().into_owned(), ..default() });
    }
    app.insert_resource(TimeUpdateStrategy::ManualDuration(FRAME))
        .add_plugins(
            PersonaGestorPlugins::default()
                .with_engine(engine)
                .with_audio(AudioBackendChoice::Mock)
                .with_settings(settings)
                // In lockstep a worker per line (a worker waiting on one line's frame would
                // hold up the others it held): more than the speakers' lines and their fades.
                .with_worker_threads(if lockstep.is_some() {
                    64
                } else {
                    bevy_persona_gestor::default_worker_threads()
                }),
        )
        .init_resource::<Outcomes>()
        .add_systems(Last, collect);
    let mut slots: Vec<Entity> = (0..speakers).map(|i| spawn_speaker(app.world_mut(), skeleton, i)).collect();
    // Once the engine is up (its load is a task of its own), count the world's entities.
    // In lockstep, a frame is: the clock moves on, the lines due at it hand their chunks back,
    // then the app updates, and the lines it started or cancelled settle.
    let settle = |app: &App, gate: &Gate| {
        let since = std::time::Instant::now();
        loop {
            let jobs = app.world().resource::<GestureJobs>();
            if jobs.winding_down() == 0 && gate.settled(jobs.in_flight()) {
                return;
            }
            assert!(since.elapsed() < Duration::from_secs(60), "the workers never settled");
            std::thread::sleep(Duration::from_micros(50));
        }
    };
    let tick = |app: &mut App| {
        if let Some(gate) = &lockstep {
            gate.advance();
            settle(app, gate);
        }
        app.update();
        if let Some(gate) = &lockstep {
            settle(app, gate);
        }
        std::thread::sleep(pace);
    };
    // Waits are bounded in wall time, not frames: a slow machine takes more frames to load.
    let since = std::time::Instant::now();
    while *app.world().resource::<EngineStatus>() == EngineStatus::Loading {
        assert!(since.elapsed() < Duration::from_secs(120), "the engine never loaded");
        tick(&mut app);
    }
    let files = assets.map(|dir| on_disk(&mut app, dir, skeleton, &tick)).unwrap_or_default();
    let entities_at_start = app.world_mut().query::<Entity>().iter(app.world()).count();
    let clips = |app: &App| app.world().get_resource::<Assets<DialogueClip>>().map_or(0, Assets::len) as i64;
    let clips_at_start = clips(&app);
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
            tick(&mut app);
            report.frames += 1;
        }
        let slot = rng.below(speakers as u64) as usize;
        let speaker = slots[slot];
        match rng.below(100) {
            0..=69 => {
                let line = match rng.below(10) {
                    0 => bad(&mut rng),
                    1..=3 if !files.is_empty() => {
                        DialogueLine::clip(files[rng.below(files.len() as u64) as usize].clone())
                    }
                    _ => voice(&mut rng),
                };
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
            93..=96 => {
                // A scene starts: four speakers asked in one frame. (In lockstep each goes to
                // a worker of its own; batches have their own tests, in defaults.rs and
                // lifecycle.rs.)
                for k in 0..4 {
                    if report.requests < requests {
                        let who = slots[(slot + 3 * k) % speakers];
                        app.world_mut().write_message(DialogueRequest::new(who, voice(&mut rng)));
                        report.requests += 1;
                    }
                }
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
        tick(&mut app);
        report.frames += 1;
        let jobs = app.world().resource::<GestureJobs>();
        let busy = jobs.queued() + jobs.running();
        let sounds = app.world().resource::<DialogueAudio>().with(|a| a.active()).unwrap_or(0);
        let playing =
            app.world_mut().query::<&SpeakerState>().iter(app.world()).any(|s| !matches!(s, SpeakerState::Idle));
        if busy == 0 && sounds == 0 && !playing && ended(&app) >= report.requests {
            break;
        }
    }
    // Fades end a few frames after their line.
    for _ in 0..120 {
        tick(&mut app);
        report.frames += 1;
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
    let played: Vec<JobId> = o.ends.iter().filter(|(_, e)| e.first() == Some(&"ready")).map(|(j, _)| *j).collect();
    report.finished = o.finished.values().sum();
    report.finished_twice = o.finished.iter().filter(|(_, n)| **n > 1).map(|(j, _)| *j).collect();
    report.never_finished = played.iter().filter(|j| !o.finished.contains_key(j)).copied().collect();
    report.unanswered = o.started.keys().filter(|j| !o.ends.contains_key(j)).copied().collect();
    let jobs = app.world().resource::<GestureJobs>();
    report.jobs_left = jobs.queued() + jobs.running();
    report.sounds_left = app.world().resource::<DialogueAudio>().with(|a| a.active()).unwrap_or(0);
    report.simulated_seconds = report.frames as f64 * FRAME.as_secs_f64();
    report.entities_gained =
        app.world_mut().query::<Entity>().iter(app.world()).count() as i64 - entities_at_start as i64;
    report.clip_assets_gained = clips(&app) - clips_at_start;
    report
}
