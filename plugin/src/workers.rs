//! The plugin's worker threads: a dedicated pool (its size set by the game; by default the
//! cores less one) that generates every line. Each worker interleaves the chunks of the lines
//! it holds, earliest deadline first: a line's deadline is when its playback will run out of
//! frames (a new line's is its request time, so first chunks go first). Chunks and the end of
//! each line go back to the ECS through a mailbox that `poll_jobs` drains every frame; no
//! frame ever waits on a worker. Panics in an engine are caught here and fail only their line.

use std::collections::VecDeque;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use bevy::prelude::Resource;
use persona_gestor_model::ChunkPlan;
use persona_gestor_model::audio::Pcm;

use crate::dialogue::DialogueClip;
use crate::engine::{EngineRequest, GestureEngine, JobProgress, LineChunk, LineStream};
use crate::error::{GestureError, panic_message};

/// What a worker hands back about one line.
#[derive(Debug)]
pub(crate) enum LineEvent {
    /// The line's decoded audio (first).
    Audio(Arc<DialogueClip>),
    /// Final frames, in order.
    Chunk(LineChunk),
    /// The line ended: complete, failed or cancelled (last).
    Done(Result<(), GestureError>),
}

/// Where a worker leaves a line's events for the ECS.
#[derive(Debug, Default)]
pub(crate) struct Mailbox(Mutex<VecDeque<LineEvent>>);

impl Mailbox {
    fn post(&self, e: LineEvent) {
        if let Ok(mut q) = self.0.lock() {
            q.push_back(e);
        }
    }

    /// Everything posted so far.
    pub(crate) fn take(&self) -> Vec<LineEvent> {
        self.0.lock().map(|mut q| q.drain(..).collect()).unwrap_or_default()
    }
}

/// The audio of a line as the ECS hands it over: decoded, or raw samples to convert here.
#[derive(Debug, Clone)]
pub(crate) enum LineAudio {
    Clip(Arc<DialogueClip>),
    Raw { samples: Arc<[f32]>, channels: usize, sample_rate: u32 },
}

/// One line for the workers.
#[derive(Debug)]
pub(crate) struct LineJob {
    pub audio: LineAudio,
    pub seed: u64,
    pub steps: usize,
    pub eta: f64,
    pub foot_lock: bool,
    pub chunks: ChunkPlan,
    pub progress: Arc<JobProgress>,
    pub mailbox: Arc<Mailbox>,
    pub requested: Instant,
}

#[derive(Default)]
struct Inbox {
    lines: VecDeque<LineJob>,
    stop: bool,
}

struct Shared {
    inbox: Mutex<Inbox>,
    wake: Condvar,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// The running workers (stopped when the resource is dropped, e.g. when the app exits).
#[derive(Resource)]
pub(crate) struct Workers {
    shared: Arc<Shared>,
}

impl std::fmt::Debug for Workers {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Workers").finish_non_exhaustive()
    }
}

impl Workers {
    /// Starts `count` workers on `pool` (each holds one of its threads; the model's own
    /// parallel maths runs on the same pool) or, without a pool, on threads of their own.
    pub(crate) fn start(engine: Arc<dyn GestureEngine>, pool: Option<&rayon::ThreadPool>, count: usize) -> Self {
        let shared = Arc::new(Shared { inbox: Mutex::new(Inbox::default()), wake: Condvar::new() });
        for i in 0..count.max(1) {
            let (s, e) = (shared.clone(), engine.clone());
            match pool {
                Some(p) => p.spawn(move || run(&s, &*e)),
                None => {
                    if let Err(err) = std::thread::Builder::new().name(format!("persona-gestor-{i}")).spawn(move || run(&s, &*e)) {
                        log::error!("could not start gesture worker {i}: {err}");
                    }
                }
            }
        }
        Self { shared }
    }

    /// Hands a line to whichever worker is free first.
    pub(crate) fn submit(&self, job: LineJob) {
        lock(&self.shared.inbox).lines.push_back(job);
        self.shared.wake.notify_one();
    }
}

impl Drop for Workers {
    fn drop(&mut self) {
        lock(&self.shared.inbox).stop = true;
        self.shared.wake.notify_all();
    }
}

/// A line a worker holds.
struct Active<'e> {
    job: LineJob,
    stream: Box<dyn LineStream + 'e>,
    skeleton_len: usize,
    first_at: Option<Instant>,
    emitted: usize,
    fps: f64,
}

impl Active<'_> {
    /// When playback will need the next chunk.
    fn deadline(&self) -> Instant {
        match self.first_at {
            None => self.job.requested,
            Some(t) => t + Duration::from_secs_f64(self.emitted as f64 / self.fps.max(1e-3)),
        }
    }
}

fn guarded<T>(f: impl FnOnce() -> Result<T, GestureError>) -> Result<T, GestureError> {
    catch_unwind(AssertUnwindSafe(f)).unwrap_or_else(|p| Err(GestureError::Panicked(panic_message(&*p))))
}

/// Decodes the audio, then starts the engine's stream for it.
fn begin<'e>(engine: &'e dyn GestureEngine, job: LineJob) -> Option<Active<'e>> {
    let started = guarded(|| {
        let audio = match &job.audio {
            LineAudio::Clip(c) => c.clone(),
            LineAudio::Raw { samples, channels, sample_rate } => Arc::new(DialogueClip::from_pcm(Pcm { interleaved: samples.to_vec(), channels: *channels, sample_rate: *sample_rate })?),
        };
        job.mailbox.post(LineEvent::Audio(audio.clone()));
        let request = EngineRequest { audio, seed: job.seed, steps: job.steps, eta: job.eta, foot_lock: job.foot_lock, chunks: job.chunks };
        engine.start(&request)
    });
    match started {
        Ok(stream) => {
            let fps = stream.fps();
            Some(Active { job, stream, skeleton_len: engine.skeleton().len(), first_at: None, emitted: 0, fps })
        }
        Err(e) => {
            job.mailbox.post(LineEvent::Done(Err(e)));
            None
        }
    }
}

/// One chunk of a line; `Some(result)` when the line has ended.
fn step(a: &mut Active<'_>) -> Option<Result<(), GestureError>> {
    let (stream, progress) = (&mut a.stream, &a.job.progress);
    match guarded(|| stream.next_chunk(progress)) {
        Ok(Some(chunk)) => {
            // Frames that do not fit the skeleton would break every pose after them.
            if !(chunk.fps > 0.0 && chunk.fps.is_finite()) || chunk.frames.iter().any(|f| f.rotations.len() != a.skeleton_len) {
                return Some(Err(GestureError::Rig(format!("the engine made frames that do not fit its skeleton of {} joints at {} fps", a.skeleton_len, chunk.fps))));
            }
            use std::sync::atomic::Ordering::Relaxed;
            a.job.progress.frames_total.store(chunk.total_frames, Relaxed);
            a.job.progress.frames_done.fetch_add(chunk.frames.len(), Relaxed);
            a.emitted += chunk.frames.len();
            a.fps = chunk.fps;
            a.first_at.get_or_insert_with(Instant::now);
            a.job.mailbox.post(LineEvent::Chunk(chunk));
            None
        }
        Ok(None) => Some(Ok(())),
        Err(e) => Some(Err(e)),
    }
}

/// A worker: takes new lines as they come, always works on the most urgent chunk.
fn run(shared: &Shared, engine: &dyn GestureEngine) {
    let mut active: Vec<Active<'_>> = Vec::new();
    loop {
        let job = {
            let mut inbox = lock(&shared.inbox);
            while active.is_empty() && inbox.lines.is_empty() && !inbox.stop {
                inbox = shared.wake.wait_timeout(inbox, Duration::from_millis(200)).map_or_else(|e| e.into_inner().0, |(g, _)| g);
            }
            if inbox.stop {
                for a in active.drain(..) {
                    a.job.mailbox.post(LineEvent::Done(Err(GestureError::Cancelled)));
                }
                return;
            }
            inbox.lines.pop_front()
        };
        if let Some(job) = job {
            active.extend(begin(engine, job));
        }
        active.retain(|a| {
            let keep = !a.job.progress.is_cancelled();
            if !keep {
                a.job.mailbox.post(LineEvent::Done(Err(GestureError::Cancelled)));
            }
            keep
        });
        let Some(i) = (0..active.len()).min_by_key(|&i| active[i].deadline()) else { continue };
        if let Some(end) = step(&mut active[i]) {
            let a = active.swap_remove(i);
            a.job.mailbox.post(LineEvent::Done(end));
        }
    }
}
