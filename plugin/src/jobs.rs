//! Generation jobs: a queue (a line waits for the engine, its audio asset and a slot under
//! the concurrency cap), handed to the worker threads, whose chunks are taken every frame
//! without blocking; cancelled between denoising steps by newer requests, stops or despawns.

use bevy::platform::time::Instant;
use std::collections::VecDeque;
use std::sync::Arc;

use bevy::ecs::lifecycle::HookContext;
use bevy::ecs::world::DeferredWorld;
use bevy::prelude::*;
use persona_gestor_model::schedule::TimestepGrid;
use persona_gestor_motion::MotionClip;

use crate::audio::{DialogueAudio, SoundId};
use crate::dialogue::{DialogueClip, DialogueLine, LineSource};
use crate::engine::source::{EngineHandle, EngineStatus, Generation, ModelSkeleton};
use crate::engine::traits::{JobProgress, LineChunk};
use crate::error::GestureError;
use crate::layer::{GestureLayer, JointMask};
use crate::library::{GestureLibraries, GestureLibrary};
use crate::messages::{GestureCancelled, GestureFailed, GestureReady, GestureStarted, PlaybackFinished};
use crate::sets::JobSteps;
use crate::settings::{GestureOverrides, GestureSettings, check_base};
use crate::speaker::{DialogueRequest, FadingLine, JobId, Playback, Speaker, SpeakerState, StopSpeaking};
use crate::workers::{LineAudio, LineEvent, LineJob, Mailbox, SlicedRunner, Workers};

/// Turns requests into lines: takes [`DialogueRequest`]s and [`StopSpeaking`], queues each
/// line until the engine, its audio asset (and any gesture library) are loaded and a slot
/// under [`GestureSettings::max_concurrent_jobs`] is free, hands it to the worker threads
/// that stream its motion chunk by chunk, and starts its playback the frame its first chunk
/// arrives. It keeps the [`GestureJobs`] resource, sends [`GestureStarted`], [`GestureReady`],
/// [`GestureFailed`] and [`GestureCancelled`], and cancels a speaker's line when its `Speaker`
/// is removed. Its systems run in [`GestureSystems::Jobs`](crate::GestureSystems::Jobs) (`Update`), after the engine's.
///
/// The workers start once an [`EngineHandle`] resource exists: the engine plugin inserts it
/// when the engine has loaded (a game that loads its engine itself can insert one, with the
/// [`ModelSkeleton`], instead). A game that inserts another `EngineHandle` later (a real
/// checkpoint after a stand-in, or a fallback when a remote engine fails) swaps the engine:
/// lines still generating on the old one end as cancelled, and the next lines run on the new
/// one, whose skeleton must be the old one's.
///
/// Disabled, requests are never read: nothing is generated or played (baked lines included),
/// and speakers stay idle. The engine still loads if its plugin is added.
#[derive(Debug, Clone, Copy, Default)]
pub struct GestureJobsPlugin;

impl Plugin for GestureJobsPlugin {
    fn build(&self, app: &mut App) {
        // Removing `Speaker` (or despawning it) cancels its line and stops its audio.
        app.world_mut().register_component_hooks::<Speaker>().on_remove(speaker_removed);
        app.init_resource::<GestureJobs>().init_resource::<GestureLibraries>().add_systems(
            Update,
            (start_workers, accept_requests, start_jobs, run_slices, poll_jobs).chain().in_set(JobSteps::Requests),
        );
    }

    fn finish(&self, app: &mut App) {
        check_base(app, "GestureJobsPlugin");
    }
}

/// Starts the workers on the loaded engine, on its thread pool (or, with
/// [`Generation::Sliced`], the main thread's runner).
fn start_workers(
    mut commands: Commands,
    handle: Option<Res<EngineHandle>>,
    workers: Option<Res<Workers>>,
    generation: Option<Res<Generation>>,
) {
    let Some(handle) = handle else { return };
    // A new handle over running workers is a new engine: the old workers go (their lines end
    // cancelled) and new ones start.
    if workers.is_some() && !handle.is_changed() {
        return;
    }
    match generation.map(|g| *g).unwrap_or_default() {
        Generation::Workers => {
            commands.insert_resource(Workers::start(handle.engine.clone(), handle.threads.as_deref()));
        }
        Generation::Sliced { budget } => {
            // Made where it is inserted: its streams are not `Send`.
            let engine = handle.engine.clone();
            commands.queue(move |world: &mut World| {
                let (workers, runner) = Workers::sliced(engine, budget);
                world.insert_resource(workers);
                world.insert_non_send(runner);
            });
        }
    }
}

/// [`Generation::Sliced`]: this frame's share of generation, on the main thread, before the
/// chunks it makes are polled.
fn run_slices(runner: Option<NonSendMut<SlicedRunner>>) {
    if let Some(mut runner) = runner {
        runner.run_frame(Instant::now());
    }
}

struct Pending {
    id: JobId,
    entity: Entity,
    line: DialogueLine,
    /// Everything but the audio, which is resolved when the job starts.
    seed: u64,
    steps: usize,
    grid: Option<TimestepGrid>,
    eta: f64,
    foot_lock: bool,
    chunks: persona_gestor_model::ChunkPlan,
    settle_pauses: bool,
    requested: Instant,
    root_motion: bool,
}

struct Running {
    id: JobId,
    entity: Entity,
    mailbox: Arc<Mailbox>,
    progress: Arc<JobProgress>,
    requested: Instant,
    started: Instant,
    root_motion: bool,
    audio: Option<Arc<DialogueClip>>,
    /// Chunk frames received, and their rate.
    frames: usize,
    fps: f64,
    /// Request to first motion, seconds.
    first_motion: Option<f32>,
    /// Superseded, stopped or orphaned: its output is dropped, but it holds a slot until the
    /// worker notices the cancellation.
    cancelled: bool,
    /// Its script cues, for the playback (and the debug panel).
    cues: Arc<[persona_gestor_motion::cue::Cue]>,
}

/// One finished job, for the debug panel and the benchmark.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JobRecord {
    /// The line's job.
    pub id: JobId,
    /// Request to first motion, seconds.
    pub latency: f32,
    /// Seconds of motion produced.
    pub motion_seconds: f32,
    /// Worker time from start to the last chunk, seconds.
    pub compute: f32,
}

/// Queue, running tasks and recent history.
#[derive(Resource, Default)]
pub struct GestureJobs {
    queue: VecDeque<Pending>,
    running: Vec<Running>,
    /// Job ids given out so far.
    issued: u64,
    /// The last finished jobs, newest last (at most 32).
    pub history: VecDeque<JobRecord>,
}

impl std::fmt::Debug for GestureJobs {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GestureJobs").field("queued", &self.queue.len()).field("running", &self.running.len()).finish()
    }
}

impl GestureJobs {
    /// Jobs waiting for the engine, their audio or a worker.
    pub fn queued(&self) -> usize {
        self.queue.len()
    }
    /// Jobs holding a worker (including cancelled ones still winding down).
    pub fn running(&self) -> usize {
        self.running.len()
    }
    /// Running jobs whose worker has not yet handed back their end (it may have handed back
    /// every chunk). Zero: nothing is being computed for the app, so a test or tool that waits
    /// for it after each update runs the app in lockstep with the workers.
    pub fn in_flight(&self) -> usize {
        self.running.iter().filter(|r| !r.mailbox.ended()).count()
    }
    /// Of those, the cancelled ones (their worker has yet to notice and wind them down).
    pub fn winding_down(&self) -> usize {
        self.running.iter().filter(|r| r.cancelled && !r.mailbox.ended()).count()
    }
    /// Progress of each live running job: (id, entity, frames done, frames total).
    pub fn progress(&self) -> Vec<(JobId, Entity, usize, usize)> {
        use std::sync::atomic::Ordering::Relaxed;
        self.running
            .iter()
            .filter(|r| !r.cancelled)
            .map(|r| (r.id, r.entity, r.progress.frames_done.load(Relaxed), r.progress.frames_total.load(Relaxed)))
            .collect()
    }

    /// Cancels whatever `entity` has queued or generating; returns the jobs that had not yet
    /// reached playback.
    pub(crate) fn cancel_for(&mut self, entity: Entity) -> Vec<JobId> {
        let mut unplayed: Vec<JobId> = self.queue.iter().filter(|p| p.entity == entity).map(|p| p.id).collect();
        self.queue.retain(|p| p.entity != entity);
        for r in self.running.iter_mut().filter(|r| r.entity == entity && !r.cancelled) {
            r.cancelled = true;
            r.progress.cancel.cancel();
            if r.frames == 0 {
                unplayed.push(r.id);
            }
        }
        unplayed
    }
}

fn per_line_seed(entity: Entity, line: u64) -> u64 {
    // SplitMix64 of (entity bits, line): different per line, stable per session.
    persona_gestor_model::noise::mix64(entity.to_bits() ^ line.wrapping_mul(0x9E37_79B9_7F4A_7C15))
}

fn fail(
    commands: &mut Commands,
    failed: &mut MessageWriter<GestureFailed>,
    entity: Entity,
    job: Option<JobId>,
    error: GestureError,
) {
    match job {
        Some(job) => log::warn!("gesture job {job} for {entity} failed: {error}"),
        None => log::warn!("gesture request for {entity} failed: {error}"),
    }
    let ev = GestureFailed { entity, job, error };
    failed.write(ev.clone());
    if commands.get_entity(entity).is_ok() {
        commands.trigger(ev);
    }
}

fn cancelled(commands: &mut Commands, out: &mut MessageWriter<GestureCancelled>, entity: Entity, job: JobId) {
    let ev = GestureCancelled { entity, job };
    out.write(ev.clone());
    if commands.get_entity(entity).is_ok() {
        commands.trigger(ev);
    }
}

/// Ends a playing line now: its audio fades and its motion blends out as a [`FadingLine`].
fn interrupt(
    commands: &mut Commands,
    audio: Option<&DialogueAudio>,
    finished: &mut MessageWriter<PlaybackFinished>,
    entity: Entity,
    mut p: Playback,
    fade: f32,
) {
    if let (Some(id), Some(a)) = (p.audio.take(), audio) {
        a.with(|out| out.stop(id, fade));
    }
    p.stop_at = Some(p.time);
    let ev = PlaybackFinished { entity, job: p.job, interrupted: true };
    finished.write(ev.clone());
    commands.trigger(ev);
    commands.entity(entity).insert(FadingLine(p));
}

/// Cancels the speaker's job and stops its audio when `Speaker` goes away.
fn speaker_removed(mut world: DeferredWorld, ctx: HookContext) {
    let entity = ctx.entity;
    let mut sounds: Vec<SoundId> = Vec::new();
    let mut ended = None;
    if let Some(SpeakerState::Playing(p)) = world.get::<SpeakerState>(entity) {
        sounds.extend(p.audio);
        ended = Some(p.job);
    }
    if let Some(f) = world.get::<FadingLine>(entity) {
        sounds.extend(f.0.audio);
    }
    if let Some(audio) = world.get_resource::<DialogueAudio>() {
        audio.with(|out| sounds.iter().for_each(|&s| out.stop(s, 0.05)));
    }
    let cancelled = world.get_resource_mut::<GestureJobs>().map(|mut jobs| jobs.cancel_for(entity)).unwrap_or_default();
    for job in cancelled {
        world.write_message(GestureCancelled { entity, job });
    }
    // A line that was playing ends here too: every line that played gets its one
    // PlaybackFinished (as a message only: the entity's observers go with it).
    if let Some(job) = ended {
        world.write_message(PlaybackFinished { entity, job, interrupted: true });
    }
}

/// Turns requests into queued jobs and stops into blend-outs, cancelling what each speaker
/// was doing.
#[allow(clippy::too_many_arguments)]
fn accept_requests(
    mut commands: Commands,
    mut requests: MessageReader<DialogueRequest>,
    mut stops: MessageReader<StopSpeaking>,
    mut speakers: Query<(&mut Speaker, &mut SpeakerState, Option<&GestureOverrides>, Option<&GestureLayer>)>,
    settings: Res<GestureSettings>,
    mut jobs: ResMut<GestureJobs>,
    audio: Option<Res<DialogueAudio>>,
    mut failed: MessageWriter<GestureFailed>,
    mut cancels: MessageWriter<GestureCancelled>,
    mut finished: MessageWriter<PlaybackFinished>,
) {
    for stop in stops.read() {
        let Ok((_, mut state, _, _)) = speakers.get_mut(stop.speaker) else { continue };
        for job in jobs.cancel_for(stop.speaker) {
            cancelled(&mut commands, &mut cancels, stop.speaker, job);
        }
        match &mut *state {
            SpeakerState::Playing(p) if p.stop_at.is_none() => {
                p.stop_at = Some(p.time);
                if let (Some(id), Some(a)) = (p.audio, &audio) {
                    a.with(|out| out.stop(id, settings.blend_out));
                }
                p.audio = None;
            }
            SpeakerState::Queued { .. } | SpeakerState::Generating { .. } => *state = SpeakerState::Idle,
            _ => {}
        }
    }
    for req in requests.read() {
        let Ok((mut speaker, mut state, overrides, layer)) = speakers.get_mut(req.speaker) else {
            fail(&mut commands, &mut failed, req.speaker, None, GestureError::NotASpeaker);
            continue;
        };
        for job in jobs.cancel_for(req.speaker) {
            cancelled(&mut commands, &mut cancels, req.speaker, job);
        }
        if let SpeakerState::Playing(p) = std::mem::take(&mut *state) {
            interrupt(&mut commands, audio.as_deref(), &mut finished, req.speaker, p, settings.blend_out);
        }
        let eff = settings.effective(overrides);
        let line_no = speaker.next_line();
        let seed = eff.seed.unwrap_or_else(|| per_line_seed(req.speaker, line_no));
        let id = JobId::after(jobs.issued);
        jobs.issued += 1;
        // Root motion moves the whole character: only for lines that drive the whole body.
        let full_body = layer.is_none_or(|l| l.mask == JointMask::FullBody);
        jobs.queue.push_back(Pending {
            id,
            entity: req.speaker,
            line: req.line.clone(),
            seed,
            steps: eff.ddim_steps,
            grid: eff.grid,
            eta: eff.eta,
            foot_lock: eff.foot_lock,
            chunks: settings.chunk_plan(),
            settle_pauses: settings.settle_pauses,
            requested: Instant::now(),
            root_motion: eff.root_motion && full_body,
        });
        *state = SpeakerState::Queued { job: id };
    }
}

/// What a queued line's audio is now.
enum Resolved {
    Ready(LineAudio),
    Waiting,
    Failed(GestureError),
}

fn resolve(line: &DialogueLine, clips: Option<&Assets<DialogueClip>>, server: Option<&AssetServer>) -> Resolved {
    match &line.source {
        LineSource::Ready(c) => Resolved::Ready(LineAudio::Clip(c.clone())),
        LineSource::Samples { samples, channels, sample_rate } => {
            Resolved::Ready(LineAudio::Raw { samples: samples.clone(), channels: *channels, sample_rate: *sample_rate })
        }
        LineSource::Clip(h) => match clips.and_then(|c| c.get(h)) {
            Some(c) => Resolved::Ready(LineAudio::Clip(Arc::new(c.clone()))),
            None => match server.map(|s| s.load_state(h)) {
                Some(bevy::asset::LoadState::Failed(e)) => {
                    Resolved::Failed(GestureError::AssetFailed(crate::error::one_line(&e)))
                }
                // No asset server: nothing will ever load it.
                None => Resolved::Failed(GestureError::AssetFailed(
                    "no AssetServer: add AssetPlugin to load dialogue clips".into(),
                )),
                _ => Resolved::Waiting,
            },
        },
    }
}

/// The gesture libraries: the registered ones, the baked assets and the model's skeleton.
type LibraryParams<'w> =
    (Res<'w, GestureLibraries>, Option<Res<'w, Assets<GestureLibrary>>>, Option<Res<'w, ModelSkeleton>>);

/// Hands queued lines whose audio is ready to the workers while fewer than
/// `max_concurrent_jobs` are generating; fails every waiting line when the engine could not
/// load.
#[allow(clippy::too_many_arguments)]
fn start_jobs(
    mut commands: Commands,
    workers: Option<Res<Workers>>,
    status: Option<Res<EngineStatus>>,
    settings: Res<GestureSettings>,
    clips: Option<Res<Assets<DialogueClip>>>,
    server: Option<Res<AssetServer>>,
    (libraries, baked, skeleton): LibraryParams,
    mut jobs: ResMut<GestureJobs>,
    mut states: Query<&mut SpeakerState>,
    mut started: MessageWriter<GestureStarted>,
    mut failed: MessageWriter<GestureFailed>,
) {
    // No status (no engine plugin): the engine is still to come.
    let engine_failed = match status.as_deref() {
        Some(EngineStatus::Failed(reason)) => Some(reason.clone()),
        _ => None,
    };
    if let (Some(reason), true) = (&engine_failed, libraries.0.is_empty()) {
        for p in std::mem::take(&mut jobs.queue) {
            if let Ok(mut s) = states.get_mut(p.entity) {
                *s = SpeakerState::Idle;
            }
            fail(&mut commands, &mut failed, p.entity, Some(p.id), GestureError::EngineUnavailable(reason.clone()));
        }
        return;
    }
    // A clip's line may be baked: it waits while a library is still loading.
    let libraries_loading = server.as_deref().is_some_and(|s| libraries.0.iter().any(|h| s.load_state(h).is_loading()));
    let mut batch = Vec::new();
    let mut i = 0;
    while i < jobs.queue.len() && jobs.running.len() < settings.max_concurrent_jobs.max(1) {
        if libraries_loading && jobs.queue[i].line.handle().is_some() {
            i += 1;
            continue;
        }
        let audio = match resolve(&jobs.queue[i].line, clips.as_deref(), server.as_deref()) {
            Resolved::Waiting => {
                i += 1;
                continue;
            }
            Resolved::Failed(e) => {
                let Some(p) = jobs.queue.remove(i) else { break };
                if let Ok(mut s) = states.get_mut(p.entity) {
                    *s = SpeakerState::Idle;
                }
                fail(&mut commands, &mut failed, p.entity, Some(p.id), e);
                continue;
            }
            Resolved::Ready(a) => a,
        };
        let baked_clip = baked_clip(&jobs.queue[i].line, &audio, &libraries, baked.as_deref(), skeleton.as_deref());
        if baked_clip.is_none() {
            if let Some(reason) = &engine_failed {
                let Some(p) = jobs.queue.remove(i) else { break };
                if let Ok(mut s) = states.get_mut(p.entity) {
                    *s = SpeakerState::Idle;
                }
                fail(&mut commands, &mut failed, p.entity, Some(p.id), GestureError::EngineUnavailable(reason.clone()));
                continue;
            }
            if workers.is_none() {
                // The engine is still loading.
                i += 1;
                continue;
            }
        }
        let Some(p) = jobs.queue.remove(i) else { break };
        let Ok(mut state) = states.get_mut(p.entity) else { continue };
        let (cues, word_times) = script_of(&p.line, &audio);
        let progress = Arc::new(JobProgress::default());
        let mailbox = Arc::new(Mailbox::default());
        // A baked line skips the workers: its whole clip goes through the same mailbox, so it
        // plays through the same path as a generated one, from the frame its task posts it.
        if let Some((c, clip)) = baked_clip {
            // Before the engine has loaded, the bake's skeleton (the model's) drives the rigs.
            if skeleton.is_none() {
                commands.insert_resource(ModelSkeleton(c.skeleton.clone()));
            }
            log::debug!("job {}: a baked clip of {} frames, no generation", p.id, c.len());
            post_baked(mailbox.clone(), c, clip);
        } else {
            batch.push(LineJob {
                audio,
                cues: cues.clone(),
                word_times,
                settle_pauses: p.settle_pauses,
                seed: p.seed,
                steps: p.steps,
                grid: p.grid,
                eta: p.eta,
                foot_lock: p.foot_lock,
                chunks: p.chunks,
                progress: progress.clone(),
                mailbox: mailbox.clone(),
                requested: p.requested,
            });
        }
        *state = SpeakerState::Generating { job: p.id };
        let ev = GestureStarted { entity: p.entity, job: p.id };
        started.write(ev.clone());
        commands.trigger(ev);
        jobs.running.push(Running {
            id: p.id,
            entity: p.entity,
            mailbox,
            progress,
            requested: p.requested,
            started: Instant::now(),
            root_motion: p.root_motion,
            audio: None,
            frames: 0,
            fps: 20.0,
            first_motion: None,
            cancelled: false,
            cues,
        });
    }
    // All lines of a frame go at once: the workers run those that came together as a batch.
    if let Some(workers) = workers {
        workers.submit(batch);
    }
}

/// Drops `value` on `AsyncComputeTaskPool` (inline without one): freeing a long line's buffers
/// takes time in proportion to them.
fn drop_off_frame<T: Send + 'static>(value: T) {
    match bevy::tasks::AsyncComputeTaskPool::try_get() {
        Some(pool) => pool.spawn(async move { drop(value) }).detach(),
        None => drop(value),
    }
}

/// Hands a baked line to its mailbox off the frame: copying a long clip's frames and making its
/// sound's frames take time in proportion to the line (a 10-minute line's, tens of
/// milliseconds), so they run on `AsyncComputeTaskPool` (inline without one).
fn post_baked(mailbox: Arc<Mailbox>, c: Arc<MotionClip>, audio: Arc<DialogueClip>) {
    let post = move || {
        // The sound's frames are made here, not on the frame that starts it.
        audio.playable();
        mailbox.post(LineEvent::Audio(audio));
        mailbox.post(LineEvent::Chunk(LineChunk { total_frames: c.len(), fps: c.fps, frames: c.frames.clone() }));
        mailbox.post(LineEvent::Done(Ok(())));
    };
    match bevy::tasks::AsyncComputeTaskPool::try_get() {
        Some(pool) => pool.spawn(async move { post() }).detach(),
        None => post(),
    }
}

/// A line's cues (its clip's sidecar's, then its own) and word timings (its own, else the
/// sidecar's).
fn script_of(line: &DialogueLine, audio: &LineAudio) -> (Arc<[persona_gestor_motion::cue::Cue]>, Option<Arc<[f64]>>) {
    let sidecar = match audio {
        LineAudio::Clip(c) => Some(c.script.clone()),
        LineAudio::Raw { .. } => None,
    };
    let cues: Vec<_> = sidecar.iter().flat_map(|s| s.cues.iter().cloned()).chain(line.cues.iter().cloned()).collect();
    let words = line.word_times.clone().or_else(|| sidecar.and_then(|s| s.words.as_ref().map(|w| Arc::from(&w[..]))));
    (cues.into(), words)
}

/// The baked clip of a clip's line, with its audio, if a loaded library has one on the rig's
/// skeleton.
fn baked_clip(
    line: &DialogueLine,
    audio: &LineAudio,
    libraries: &GestureLibraries,
    baked: Option<&Assets<GestureLibrary>>,
    skeleton: Option<&ModelSkeleton>,
) -> Option<(Arc<persona_gestor_motion::MotionClip>, Arc<DialogueClip>)> {
    // Cues of the request's own were not baked (a bake reads the clip's sidecar only).
    if !line.cues.is_empty() || line.word_times.is_some() {
        return None;
    }
    let (Some(h), Some(baked), LineAudio::Clip(clip)) = (line.handle(), baked, audio) else { return None };
    let path = h.path()?.path().to_string_lossy().replace('\\', "/");
    let c = libraries.find(baked, &path)?;
    let fits = skeleton.is_none_or(|s| s.0.len() == c.skeleton.len());
    if !fits {
        log::warn!(
            "{path}: the baked clip's skeleton ({} joints) is not the engine's; generating it",
            c.skeleton.len()
        );
    }
    (fits && !c.is_empty()).then(|| (c, clip.clone()))
}

/// Takes what the workers handed back (never blocks): a line's first chunk starts its
/// playback and audio, later chunks extend it, its last event completes or fails it.
#[allow(clippy::too_many_arguments)]
fn poll_jobs(
    mut commands: Commands,
    mut jobs: ResMut<GestureJobs>,
    settings: Res<GestureSettings>,
    skeleton: Option<Res<ModelSkeleton>>,
    mut speakers: Query<(&mut SpeakerState, &GlobalTransform)>,
    audio: Option<Res<DialogueAudio>>,
    mut ready: MessageWriter<GestureReady>,
    mut failed: MessageWriter<GestureFailed>,
    mut cancels: MessageWriter<GestureCancelled>,
) {
    let mut i = 0;
    while i < jobs.running.len() {
        let job = &mut jobs.running[i];
        if !job.cancelled && speakers.get(job.entity).is_err() {
            job.cancelled = true;
            job.progress.cancel.cancel();
        }
        let mut end = None;
        for event in job.mailbox.take() {
            match event {
                LineEvent::Done(result) => end = Some(result),
                _ if job.cancelled => {}
                LineEvent::Audio(a) => job.audio = Some(a),
                LineEvent::Chunk(chunk) => {
                    let Ok((mut state, at)) = speakers.get_mut(job.entity) else { continue };
                    job.frames += chunk.frames.len();
                    job.fps = chunk.fps;
                    match &mut *state {
                        SpeakerState::Playing(p) if p.job == job.id => p.clip.frames.extend(chunk.frames),
                        _ => {
                            let sound = match (&audio, &job.audio) {
                                (Some(a), Some(clip)) => a
                                    .with(|out| out.play(clip, Some(at.translation()), settings.volume))
                                    .and_then(|r| r.map_err(|e| log::warn!("dialogue audio did not start: {e}")).ok()),
                                _ => None,
                            };
                            let skel = skeleton.as_ref().map_or_else(
                                || persona_gestor_motion::Skeleton::canonical_humanoid(false),
                                |s| s.0.clone(),
                            );
                            let first_chunk = chunk.frames.len();
                            let clip = MotionClip { skeleton: skel, fps: chunk.fps, frames: chunk.frames };
                            let latency = job.requested.elapsed().as_secs_f32();
                            job.first_motion = Some(latency);
                            let duration = (chunk.total_frames as f64 / chunk.fps) as f32;
                            *state = SpeakerState::Playing(Playback {
                                job: job.id,
                                clip,
                                first_chunk,
                                total_frames: chunk.total_frames,
                                complete: false,
                                time: 0.0,
                                audio: sound,
                                root_motion: job.root_motion,
                                pose: None,
                                stop_at: None,
                                holding: false,
                                late_chunks: 0,
                                from_pose: None,
                                cues: job.cues.clone(),
                            });
                            let ev = GestureReady { entity: job.entity, job: job.id, latency, duration };
                            ready.write(ev.clone());
                            commands.trigger(ev);
                        }
                    }
                }
            }
        }
        let Some(result) = end else {
            i += 1;
            continue;
        };
        let mut job = jobs.running.swap_remove(i);
        // The job may hold the last reference to its line's samples (a long line's are hundreds
        // of megabytes, whose freeing took 12 ms of a frame): they go on a task.
        if let Some(audio) = job.audio.take() {
            drop_off_frame(audio);
        }
        if job.cancelled {
            continue;
        }
        let Ok((mut state, _)) = speakers.get_mut(job.entity) else { continue };
        let playing = matches!(&*state, SpeakerState::Playing(p) if p.job == job.id);
        match result {
            Ok(()) if playing => {
                if let SpeakerState::Playing(p) = &mut *state {
                    p.complete = true;
                    p.total_frames = p.clip.len();
                }
                let record = JobRecord {
                    id: job.id,
                    latency: job.first_motion.unwrap_or_default(),
                    motion_seconds: (job.frames as f64 / job.fps) as f32,
                    compute: job.started.elapsed().as_secs_f32(),
                };
                jobs.history.push_back(record);
                while jobs.history.len() > 32 {
                    jobs.history.pop_front();
                }
            }
            Ok(()) => {
                *state = SpeakerState::Idle;
                fail(
                    &mut commands,
                    &mut failed,
                    job.entity,
                    Some(job.id),
                    GestureError::Model("the engine produced no frame".into()),
                );
            }
            Err(GestureError::Cancelled) if !playing => {
                *state = SpeakerState::Idle;
                cancelled(&mut commands, &mut cancels, job.entity, job.id);
            }
            Err(error) => {
                if let SpeakerState::Playing(p) = &mut *state {
                    // A failure mid-line: what played blends out.
                    p.complete = true;
                    p.total_frames = p.clip.len();
                    p.stop_at.get_or_insert(p.time);
                    if let (Some(id), Some(a)) = (p.audio.take(), &audio) {
                        a.with(|out| out.stop(id, settings.blend_out));
                    }
                } else {
                    *state = SpeakerState::Idle;
                }
                fail(&mut commands, &mut failed, job.entity, Some(job.id), error);
            }
        }
    }
}
