//! Generation jobs: a queue with a concurrency cap, tasks on `AsyncComputeTaskPool`, polled
//! without blocking, cancelled between denoising steps by newer requests or despawns.

use std::collections::VecDeque;
use std::sync::Arc;
use std::time::Instant;

use bevy::prelude::*;
use bevy::tasks::{AsyncComputeTaskPool, Task, block_on, poll_once};
use persona_gestor_motion::Skeleton;

use crate::audio::DialogueAudio;
use crate::engine::{EngineRequest, GeneratedLine, GestureEngine, GestureError, JobProgress};
use crate::settings::{GestureOverrides, GestureSettings};
use crate::speaker::{DialogueRequest, GestureFailed, GestureReady, GestureStarted, Playback, Speaker, SpeakerState};

/// The engine's skeleton (what clips and rigs are mapped against).
#[derive(Resource, Debug, Clone)]
pub struct ModelSkeleton(pub Skeleton);

/// The engine every job runs, and the thread pool its tensor maths runs on (the global rayon
/// pool when `None`).
#[derive(Resource, Clone)]
pub struct EngineHandle(pub Arc<dyn GestureEngine>, pub Option<Arc<rayon::ThreadPool>>);

impl std::fmt::Debug for EngineHandle {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("EngineHandle")
    }
}

struct Pending {
    id: u64,
    entity: Entity,
    request: EngineRequest,
    requested: Instant,
    root_motion: bool,
}

struct Running {
    id: u64,
    entity: Entity,
    task: Task<Result<(GeneratedLine, Option<crate::engine::FeetInfo>), GestureError>>,
    progress: Arc<JobProgress>,
    requested: Instant,
    root_motion: bool,
    /// Superseded or orphaned: its result is dropped, but it still holds a worker until it
    /// notices the cancellation.
    cancelled: bool,
}

/// One finished job, for the debug panel and the benchmark.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JobRecord {
    /// Job id.
    pub id: u64,
    /// Request to ready, seconds.
    pub latency: f32,
    /// Seconds of motion produced.
    pub motion_seconds: f32,
    /// Worker time, seconds.
    pub compute: f32,
}

/// Queue, running tasks and recent history.
#[derive(Resource, Default)]
pub struct GestureJobs {
    queue: VecDeque<Pending>,
    running: Vec<Running>,
    next_id: u64,
    /// The last finished jobs, newest last (at most 32).
    pub history: VecDeque<JobRecord>,
}

impl std::fmt::Debug for GestureJobs {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GestureJobs").field("queued", &self.queue.len()).field("running", &self.running.len()).finish()
    }
}

impl GestureJobs {
    /// Jobs waiting for a worker.
    pub fn queued(&self) -> usize {
        self.queue.len()
    }
    /// Jobs holding a worker (including cancelled ones still winding down).
    pub fn running(&self) -> usize {
        self.running.len()
    }
    /// Progress of each live running job: (id, entity, steps done, steps total).
    pub fn progress(&self) -> Vec<(u64, Entity, usize, usize)> {
        use std::sync::atomic::Ordering::Relaxed;
        self.running.iter().filter(|r| !r.cancelled).map(|r| (r.id, r.entity, r.progress.steps_done.load(Relaxed), r.progress.steps_total.load(Relaxed))).collect()
    }

    fn cancel_for(&mut self, entity: Entity) {
        self.queue.retain(|p| p.entity != entity);
        for r in self.running.iter_mut().filter(|r| r.entity == entity && !r.cancelled) {
            r.cancelled = true;
            r.progress.cancel.cancel();
        }
    }
}

fn per_line_seed(entity: Entity, line: u64) -> u64 {
    // SplitMix64 of (entity bits, line): different per line, stable per session.
    let mut z = entity.to_bits() ^ line.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Turns requests into queued jobs, cancelling what each speaker was doing.
pub(crate) fn accept_requests(
    mut commands: Commands,
    mut requests: MessageReader<DialogueRequest>,
    mut speakers: Query<(&mut Speaker, &mut SpeakerState, Option<&GestureOverrides>)>,
    settings: Res<GestureSettings>,
    mut jobs: ResMut<GestureJobs>,
    audio: Option<Res<DialogueAudio>>,
    mut failed: MessageWriter<GestureFailed>,
) {
    for req in requests.read() {
        let Ok((mut speaker, mut state, overrides)) = speakers.get_mut(req.speaker) else {
            let ev = GestureFailed { entity: req.speaker, job: 0, error: GestureError::NotASpeaker };
            failed.write(ev.clone());
            if commands.get_entity(req.speaker).is_ok() {
                commands.trigger(ev);
            }
            continue;
        };
        jobs.cancel_for(req.speaker);
        if let (SpeakerState::Playing(p), Some(a)) = (&*state, &audio) {
            if let Some(id) = p.audio {
                a.with(|out| out.stop(id));
            }
        }
        let eff = settings.effective(overrides);
        speaker.lines_requested += 1;
        let seed = eff.seed.unwrap_or_else(|| per_line_seed(req.speaker, speaker.lines_requested));
        jobs.next_id += 1;
        let id = jobs.next_id;
        let request = EngineRequest { line: req.line.clone(), seed, steps: eff.ddim_steps, eta: eff.eta, foot_lock: eff.foot_lock };
        jobs.queue.push_back(Pending { id, entity: req.speaker, request, requested: Instant::now(), root_motion: eff.root_motion });
        *state = SpeakerState::Queued { job: id };
    }
}

/// Starts queued jobs while fewer than `max_concurrent_jobs` hold a worker.
pub(crate) fn start_jobs(
    mut commands: Commands,
    engine: Res<EngineHandle>,
    settings: Res<GestureSettings>,
    mut jobs: ResMut<GestureJobs>,
    mut states: Query<&mut SpeakerState>,
    mut started: MessageWriter<GestureStarted>,
) {
    let pool = AsyncComputeTaskPool::get();
    while jobs.running.len() < settings.max_concurrent_jobs.max(1) {
        let Some(p) = jobs.queue.pop_front() else { break };
        let Ok(mut state) = states.get_mut(p.entity) else { continue };
        let progress = Arc::new(JobProgress::default());
        let (engine, threads, prog, request) = (engine.0.clone(), engine.1.clone(), progress.clone(), p.request.clone());
        let task = pool.spawn(async move {
            let line = match threads {
                // The CPU backend parallelises with rayon; inside `install` it uses only this
                // pool's threads, leaving the rest of the machine to the game.
                Some(tp) => tp.install(|| engine.generate(&request, &prog)),
                None => engine.generate(&request, &prog),
            }?;
            let feet = crate::engine::analyse_feet(&line.clip);
            Ok((line, feet))
        });
        *state = SpeakerState::Generating { job: p.id };
        let ev = GestureStarted { entity: p.entity, job: p.id };
        started.write(ev.clone());
        commands.trigger(ev);
        jobs.running.push(Running { id: p.id, entity: p.entity, task, progress, requested: p.requested, root_motion: p.root_motion, cancelled: false });
    }
}

/// Polls running tasks once each (never blocks); finished lines start playing.
#[allow(clippy::too_many_arguments)]
pub(crate) fn poll_jobs(
    mut commands: Commands,
    mut jobs: ResMut<GestureJobs>,
    mut states: Query<(&mut SpeakerState, &mut crate::speaker::FootSkate)>,
    audio: Option<Res<DialogueAudio>>,
    mut ready: MessageWriter<GestureReady>,
    mut failed: MessageWriter<GestureFailed>,
) {
    let mut i = 0;
    while i < jobs.running.len() {
        let orphaned = states.get(jobs.running[i].entity).is_err();
        if orphaned && !jobs.running[i].cancelled {
            jobs.running[i].cancelled = true;
            jobs.running[i].progress.cancel.cancel();
        }
        let Some(result) = block_on(poll_once(&mut jobs.running[i].task)) else {
            i += 1;
            continue;
        };
        let job = jobs.running.swap_remove(i);
        if job.cancelled {
            continue;
        }
        let Ok((mut state, mut skate)) = states.get_mut(job.entity) else { continue };
        match result {
            Ok((line, feet)) => {
                let sound = audio.as_ref().and_then(|a| {
                    a.with(|out| out.play(line.audio.clone(), persona_gestor_model::audio::MODEL_SAMPLE_RATE))
                        .and_then(|r| r.map_err(|e| log::warn!("dialogue audio did not start: {e}")).ok())
                });
                let latency = job.requested.elapsed().as_secs_f32();
                let duration = line.clip.duration() as f32;
                jobs.history.push_back(JobRecord { id: job.id, latency, motion_seconds: duration, compute: line.compute.as_secs_f32() });
                while jobs.history.len() > 32 {
                    jobs.history.pop_front();
                }
                *skate = crate::speaker::FootSkate::default();
                *state = SpeakerState::Playing(Playback { job: job.id, clip: Arc::new(line.clip), time: 0.0, audio: sound, root_motion: job.root_motion, feet, pose: None });
                let ev = GestureReady { entity: job.entity, job: job.id, latency, duration };
                ready.write(ev.clone());
                commands.trigger(ev);
            }
            Err(error) => {
                log::warn!("gesture job {} for {} failed: {error}", job.id, job.entity);
                *state = SpeakerState::Idle;
                let ev = GestureFailed { entity: job.entity, job: job.id, error };
                failed.write(ev.clone());
                commands.trigger(ev);
            }
        }
    }
}
