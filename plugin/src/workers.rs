//! The plugin's worker threads: a dedicated pool (its size set by the game; by default the
//! cores less one) that generates every line. Each worker interleaves the chunks of the lines
//! it holds, earliest deadline first: a line's deadline is when its playback will run out of
//! frames (a new line's is its request time, so first chunks go first). Chunks and the end of
//! each line go back to the ECS through a mailbox that `poll_jobs` drains every frame; no
//! frame ever waits on a worker. Panics in an engine are caught here and fail only their line.
//!
//! Threads, by design: the workers are the pool's threads (one each), each parked on a condvar
//! between lines, so a line's products run on its own worker's thread (rayon finds no idle
//! thread to split them across) and lines run side by side on different workers. That keeps a line's
//! chunk latency independent of the others' and leaves the game's cores alone; splitting one
//! line's small streamed products (8-40 rows) across threads costs more in dispatch than it
//! saves. The CPU kernels give a row the same bits whatever thread or batch computes it, so a
//! clip does not depend on the worker count: `tests/determinism.rs` plays four lines at once on
//! 1, 2 and 4 workers, and the same lines offline in rayon pools of 1, 2 and 4 threads, where the
//! products are split.
//!
//! Without threads ([`Generation::Sliced`](crate::Generation::Sliced): a web page, or one core)
//! the same scheduler runs on the main thread instead, a denoising update at a time within a
//! budget per frame ([`SlicedRunner`]), most urgent chunk first as on a worker.

use std::collections::VecDeque;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::task::Poll;
use std::time::Duration;

use bevy::platform::time::Instant;

use bevy::prelude::Resource;
use persona_gestor_model::ChunkPlan;
use persona_gestor_model::audio::Pcm;
use persona_gestor_model::schedule::TimestepGrid;

use crate::dialogue::DialogueClip;
use crate::engine::traits::{BatchLines, EngineRequest, GestureEngine, JobProgress, LineChunk, LineStream};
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

/// Where a worker leaves a line's events for the ECS, and whether it has left the last.
#[derive(Debug, Default)]
pub(crate) struct Mailbox(Mutex<VecDeque<LineEvent>>, std::sync::atomic::AtomicBool);

impl Mailbox {
    pub(crate) fn post(&self, e: LineEvent) {
        let end = matches!(e, LineEvent::Done(_));
        if let Ok(mut q) = self.0.lock() {
            q.push_back(e);
        }
        if end {
            self.1.store(true, std::sync::atomic::Ordering::Release);
        }
    }

    /// Whether the line's end has been posted.
    pub(crate) fn ended(&self) -> bool {
        self.1.load(std::sync::atomic::Ordering::Acquire)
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
    pub grid: Option<TimestepGrid>,
    pub eta: f64,
    pub foot_lock: bool,
    pub chunks: ChunkPlan,
    pub cues: Arc<[persona_gestor_motion::cue::Cue]>,
    pub word_times: Option<Arc<[f64]>>,
    pub settle_pauses: bool,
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
    /// Workers sharing the inbox (a burst of lines is split between them).
    workers: usize,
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
    /// Starts one worker on each thread of `pool` (the model's own parallel maths runs on the
    /// same pool) or, without a pool, one worker on a thread of its own.
    pub(crate) fn start(engine: Arc<dyn GestureEngine>, pool: Option<&rayon::ThreadPool>) -> Self {
        let workers = pool.map_or(1, rayon::ThreadPool::current_num_threads).max(1);
        let shared = Arc::new(Shared { inbox: Mutex::new(Inbox::default()), wake: Condvar::new(), workers });
        let s = shared.clone();
        match pool {
            // A broadcast, not `spawn`: a spawned job waits in the pool's shared queue, and a
            // thread waiting in a parallel product takes jobs from there. A worker's loop never
            // returns, so one taken that way would stall the line under it for ever (it did,
            // on a busy machine where a thread started late). A broadcast job is its own
            // thread's: no other thread can take it.
            Some(p) => p.spawn_broadcast(move |_| run(&s, &*engine)),
            None => {
                if let Err(err) =
                    std::thread::Builder::new().name("persona-gestor-0".into()).spawn(move || run(&s, &*engine))
                {
                    log::error!("could not start the gesture worker: {err}");
                }
            }
        }
        Self { shared }
    }

    /// No threads: the lines submitted are run on the main thread by the [`SlicedRunner`]
    /// returned beside, within `budget` a frame.
    pub(crate) fn sliced(engine: Arc<dyn GestureEngine>, budget: Duration) -> (Self, SlicedRunner) {
        let shared = Arc::new(Shared { inbox: Mutex::new(Inbox::default()), wake: Condvar::new(), workers: 1 });
        let lines = SlicedLines::new(engine, |e| Scheduler::new(&**e));
        (Self { shared: shared.clone() }, SlicedRunner { lines, shared, budget })
    }

    /// Hands lines to whichever worker is free first; lines handed over together (with the
    /// same settings) are started as one batch.
    pub(crate) fn submit(&self, jobs: Vec<LineJob>) {
        if jobs.is_empty() {
            return;
        }
        lock(&self.shared.inbox).lines.extend(jobs);
        self.shared.wake.notify_all();
    }
}

impl Drop for Workers {
    /// Stops the workers; lines no worker has taken yet end as cancelled (the lines a worker
    /// holds end so when it stops).
    fn drop(&mut self) {
        let waiting: Vec<LineJob> = {
            let mut inbox = lock(&self.shared.inbox);
            inbox.stop = true;
            inbox.lines.drain(..).collect()
        };
        self.shared.wake.notify_all();
        for job in waiting {
            job.mailbox.post(LineEvent::Done(Err(GestureError::Cancelled)));
        }
    }
}

/// What a worker holds: one line, or lines that arrived together run as one batch.
enum Unit<'e> {
    One(Active<'e>),
    Batch(BatchActive<'e>),
}

/// A line a worker holds.
struct Active<'e> {
    job: LineJob,
    stream: Box<dyn LineStream + 'e>,
    clock: Clock,
}

/// Lines a worker runs as one batch.
struct BatchActive<'e> {
    jobs: Vec<LineJob>,
    lines: Box<dyn BatchLines + 'e>,
    clocks: Vec<Clock>,
    totals: Vec<usize>,
    done: Vec<bool>,
}

/// Where a line's playback will be: it starts when the first chunk is out and runs in real
/// time, so the next chunk is due when the frames out so far have played.
#[derive(Debug, Clone, Copy)]
struct Clock {
    requested: Instant,
    first_at: Option<Instant>,
    emitted: usize,
    fps: f64,
}

impl Clock {
    fn new(requested: Instant, fps: f64) -> Self {
        Self { requested, first_at: None, emitted: 0, fps }
    }

    /// When playback will need the next chunk (a new line: its request time).
    fn deadline(&self) -> Instant {
        match self.first_at {
            None => self.requested,
            Some(t) => t + Duration::from_secs_f64(self.emitted as f64 / self.fps.max(1e-3)),
        }
    }
}

impl Unit<'_> {
    fn deadline(&self) -> Instant {
        match self {
            Self::One(a) => a.clock.deadline(),
            Self::Batch(b) => b
                .clocks
                .iter()
                .zip(&b.done)
                .filter(|(_, d)| !**d)
                .map(|(c, _)| c.deadline())
                .min()
                .unwrap_or_else(Instant::now),
        }
    }

    /// Ends lines whose progress was cancelled; whether anything is left.
    fn prune(&mut self) -> bool {
        match self {
            Self::One(a) => {
                let live = !a.job.progress.is_cancelled();
                if !live {
                    a.job.mailbox.post(LineEvent::Done(Err(GestureError::Cancelled)));
                }
                live
            }
            Self::Batch(b) => {
                for (job, done) in b.jobs.iter().zip(b.done.iter_mut()) {
                    if !*done && job.progress.is_cancelled() {
                        *done = true;
                        job.mailbox.post(LineEvent::Done(Err(GestureError::Cancelled)));
                    }
                }
                b.done.iter().any(|d| !d)
            }
        }
    }
}

fn guarded<T>(f: impl FnOnce() -> Result<T, GestureError>) -> Result<T, GestureError> {
    catch_unwind(AssertUnwindSafe(f)).unwrap_or_else(|p| Err(GestureError::Panicked(panic_message(&*p))))
}

/// The line's audio as a clip (converting raw samples here, off the frame), posted first.
fn audio_of(job: &LineJob) -> Result<Arc<DialogueClip>, GestureError> {
    let audio = match &job.audio {
        LineAudio::Clip(c) => c.clone(),
        LineAudio::Raw { samples, channels, sample_rate } => Arc::new(DialogueClip::from_pcm(Pcm {
            interleaved: samples.to_vec(),
            channels: *channels,
            sample_rate: *sample_rate,
        })?),
    };
    // The sound's frames are made here, not on the frame that starts it.
    audio.playable();
    job.mailbox.post(LineEvent::Audio(audio.clone()));
    Ok(audio)
}

fn request_of(job: &LineJob, audio: Arc<DialogueClip>) -> EngineRequest {
    EngineRequest {
        audio,
        seed: job.seed,
        steps: job.steps,
        grid: job.grid,
        eta: job.eta,
        foot_lock: job.foot_lock,
        chunks: job.chunks,
        cues: job.cues.clone(),
        word_times: job.word_times.clone(),
        settle_pauses: job.settle_pauses,
    }
}

/// Starts one line from its request (or ends it with the error).
fn start_one<'e>(
    engine: &'e dyn GestureEngine,
    job: LineJob,
    request: Result<EngineRequest, GestureError>,
) -> Option<Unit<'e>> {
    match request.and_then(|r| guarded(|| engine.start(&r))) {
        Ok(stream) => {
            let clock = Clock::new(job.requested, stream.fps());
            Some(Unit::One(Active { job, stream, clock }))
        }
        Err(e) => {
            job.mailbox.post(LineEvent::Done(Err(e)));
            None
        }
    }
}

/// Starts one line.
fn begin<'e>(engine: &'e dyn GestureEngine, job: LineJob) -> Option<Unit<'e>> {
    let request = guarded(|| audio_of(&job)).map(|a| request_of(&job, a));
    start_one(engine, job, request)
}

/// Starts lines that arrived together: as one batch when the engine can, else one by one.
fn begin_all<'e>(engine: &'e dyn GestureEngine, jobs: Vec<LineJob>) -> Vec<Unit<'e>> {
    if jobs.len() < 2 {
        return jobs.into_iter().filter_map(|j| begin(engine, j)).collect();
    }
    let mut requests = Vec::with_capacity(jobs.len());
    let mut ok = Vec::with_capacity(jobs.len());
    for job in jobs {
        match guarded(|| audio_of(&job)) {
            Ok(a) => {
                requests.push(request_of(&job, a));
                ok.push(job);
            }
            Err(e) => job.mailbox.post(LineEvent::Done(Err(e))),
        }
    }
    match guarded(|| engine.start_batch(&requests).transpose()) {
        Ok(Some(lines)) => {
            let totals = lines.total_frames();
            let fps = lines.fps();
            let clocks = ok.iter().map(|j| Clock::new(j.requested, fps)).collect();
            let done = vec![false; ok.len()];
            vec![Unit::Batch(BatchActive { jobs: ok, lines, clocks, totals, done })]
        }
        // No batching: one by one (their audio is already posted).
        Ok(None) => {
            ok.into_iter().zip(requests).filter_map(|(job, request)| start_one(engine, job, Ok(request))).collect()
        }
        Err(e) => {
            for job in ok {
                job.mailbox.post(LineEvent::Done(Err(e.clone())));
            }
            Vec::new()
        }
    }
}

/// Checks a chunk against the skeleton and hands it to its line's mailbox.
fn deliver(job: &LineJob, clock: &mut Clock, skeleton_len: usize, chunk: LineChunk) -> Result<(), GestureError> {
    // Frames that do not fit the skeleton would break every pose after them.
    if !(chunk.fps > 0.0 && chunk.fps.is_finite()) || chunk.frames.iter().any(|f| f.rotations.len() != skeleton_len) {
        return Err(GestureError::Rig(format!(
            "the engine made frames that do not fit its skeleton of {skeleton_len} joints at {} fps",
            chunk.fps
        )));
    }
    // A NaN pose would spread through the bones' transforms: the line fails instead.
    let finite = |f: &persona_gestor_motion::ClipFrame| {
        f.root_height.is_finite()
            && f.yaw_rate.is_finite()
            && f.velocity.iter().all(|v| v.is_finite())
            && f.rotations.iter().all(|q| [q.w, q.x, q.y, q.z].iter().all(|v| v.is_finite()))
    };
    if let Some(i) = chunk.frames.iter().position(|f| !finite(f)) {
        return Err(GestureError::NonFinite { frame: clock.emitted + i });
    }
    use std::sync::atomic::Ordering::Relaxed;
    job.progress.frames_total.store(chunk.total_frames, Relaxed);
    job.progress.frames_done.fetch_add(chunk.frames.len(), Relaxed);
    clock.emitted += chunk.frames.len();
    clock.fps = chunk.fps;
    clock.first_at.get_or_insert_with(Instant::now);
    job.mailbox.post(LineEvent::Chunk(chunk));
    Ok(())
}

/// Works on one chunk of a unit while `go_on` says there is time: `Ready(ended)` once the
/// chunk is out (or the unit ended), `Pending` when time ran out first.
fn step(unit: &mut Unit<'_>, skeleton_len: usize, go_on: &mut dyn FnMut() -> bool) -> Poll<bool> {
    match unit {
        Unit::One(a) => {
            let (stream, progress) = (&mut a.stream, &a.job.progress);
            let end = match guarded(|| stream.poll_chunk(progress, go_on)) {
                Ok(Poll::Ready(Some(chunk))) => deliver(&a.job, &mut a.clock, skeleton_len, chunk).err().map(Err),
                Ok(Poll::Ready(None)) => Some(Ok(())),
                Ok(Poll::Pending) => return Poll::Pending,
                Err(e) => Some(Err(e)),
            };
            Poll::Ready(match end {
                Some(result) => {
                    a.job.mailbox.post(LineEvent::Done(result));
                    true
                }
                None => false,
            })
        }
        Unit::Batch(b) => {
            let progress: Vec<&JobProgress> = b.jobs.iter().map(|j| &*j.progress).collect();
            let lines = &mut b.lines;
            match guarded(|| lines.poll_chunks(&progress, go_on)) {
                Ok(Poll::Pending) => return Poll::Pending,
                Ok(Poll::Ready(chunks)) => {
                    for (k, chunk) in chunks.into_iter().enumerate() {
                        if b.done.get(k).copied().unwrap_or(true) {
                            continue;
                        }
                        let result = match chunk {
                            Some(c) => deliver(&b.jobs[k], &mut b.clocks[k], skeleton_len, c),
                            None => Ok(()),
                        };
                        let complete = b.clocks[k].emitted >= b.totals[k];
                        if result.is_err() || complete {
                            b.done[k] = true;
                            b.jobs[k].mailbox.post(LineEvent::Done(result));
                        }
                    }
                    if b.lines.is_done() {
                        for (job, done) in b.jobs.iter().zip(b.done.iter_mut()).filter(|(_, d)| !**d) {
                            *done = true;
                            job.mailbox.post(LineEvent::Done(Ok(())));
                        }
                    }
                }
                Err(e) => {
                    for (job, done) in b.jobs.iter().zip(b.done.iter_mut()).filter(|(_, d)| !**d) {
                        *done = true;
                        job.mailbox.post(LineEvent::Done(Err(e.clone())));
                    }
                }
            }
            Poll::Ready(b.done.iter().all(|d| *d))
        }
    }
}

/// The lines one worker (or the main thread) holds, and what it does with them.
pub(crate) struct Scheduler<'e> {
    engine: &'e dyn GestureEngine,
    skeleton_len: usize,
    units: Vec<Unit<'e>>,
}

impl<'e> Scheduler<'e> {
    fn new(engine: &'e dyn GestureEngine) -> Self {
        Self { engine, skeleton_len: engine.skeleton().len(), units: Vec::new() }
    }

    fn is_idle(&self) -> bool {
        self.units.is_empty()
    }

    /// Starts lines that arrived together (as one batch where the engine can).
    fn take(&mut self, jobs: Vec<LineJob>) {
        if !jobs.is_empty() {
            self.units.extend(begin_all(self.engine, jobs));
        }
    }

    /// Works on the most urgent chunk until it is out or `go_on` says stop; whether a line
    /// moved on. A line whose work runs elsewhere (a Web Worker, a server) and has nothing
    /// ready yet answers `Pending` without asking `go_on`: the next most urgent goes instead.
    fn turn(&mut self, go_on: &mut dyn FnMut() -> bool) -> bool {
        self.units.retain_mut(Unit::prune);
        let mut order: Vec<usize> = (0..self.units.len()).collect();
        // Stable: of equal deadlines the earlier line goes first.
        order.sort_by_key(|&i| self.units[i].deadline());
        for i in order {
            let mut asked = false;
            let mut timed = || {
                asked = true;
                go_on()
            };
            match step(&mut self.units[i], self.skeleton_len, &mut timed) {
                Poll::Ready(ended) => {
                    if ended {
                        self.units.swap_remove(i);
                    }
                    return true;
                }
                Poll::Pending if asked => return true,
                Poll::Pending => {}
            }
        }
        false
    }

    /// Ends every line it holds as cancelled.
    fn cancel_all(&mut self) {
        for u in self.units.drain(..) {
            let jobs = match u {
                Unit::One(a) => vec![a.job],
                Unit::Batch(b) => b.jobs.into_iter().zip(b.done).filter(|(_, d)| !d).map(|(j, _)| j).collect(),
            };
            jobs.iter().for_each(|j| j.mailbox.post(LineEvent::Done(Err(GestureError::Cancelled))));
        }
    }
}

/// Lines a worker batches at most.
const MAX_BATCH: usize = 8;

/// The next lines to start from the inbox: the first waiting, with those waiting with the same
/// settings (a burst split evenly between `workers`), at most [`MAX_BATCH`].
fn next_batch(inbox: &mut Inbox, workers: usize) -> Vec<LineJob> {
    let mut take = Vec::new();
    let share = inbox.lines.len().div_ceil(workers.max(1)).clamp(1, MAX_BATCH);
    if let Some(first) = inbox.lines.pop_front() {
        let same = |j: &LineJob| {
            j.steps == first.steps
                && j.grid == first.grid
                && j.eta == first.eta
                && j.chunks == first.chunks
                && !j.foot_lock
                && !first.foot_lock
        };
        let mut i = 0;
        while i < inbox.lines.len() && take.len() + 1 < share {
            if same(&inbox.lines[i]) {
                take.extend(inbox.lines.remove(i));
            } else {
                i += 1;
            }
        }
        take.insert(0, first);
    }
    take
}

/// A worker: takes new lines as they come (those that arrived together as one batch), always
/// works on the most urgent chunk.
fn run(shared: &Shared, engine: &dyn GestureEngine) {
    let mut lines = Scheduler::new(engine);
    loop {
        let jobs = {
            let mut inbox = lock(&shared.inbox);
            while lines.is_idle() && inbox.lines.is_empty() && !inbox.stop {
                inbox = shared
                    .wake
                    .wait_timeout(inbox, Duration::from_millis(200))
                    .map_or_else(|e| e.into_inner().0, |(g, _)| g);
            }
            if inbox.stop {
                drop(inbox);
                lines.cancel_all();
                return;
            }
            next_batch(&mut inbox, shared.workers)
        };
        lines.take(jobs);
        if !lines.turn(&mut || true) && !lines.is_idle() {
            // Every line waits on work done elsewhere: look again shortly.
            std::thread::sleep(Duration::from_millis(1));
        }
    }
}

self_cell::self_cell!(
    /// The main thread's scheduler, borrowing the engine it owns.
    struct SlicedLines {
        owner: Arc<dyn GestureEngine>,
        #[not_covariant]
        dependent: Scheduler,
    }
);

/// Generation on the main thread ([`Generation::Sliced`](crate::Generation::Sliced)): every
/// frame, [`run_frame`](Self::run_frame) starts the lines handed to [`Workers::submit`] and
/// works on the most urgent chunks until the frame's budget is spent. Not `Send`: its streams
/// stay on the thread that made them.
pub(crate) struct SlicedRunner {
    lines: SlicedLines,
    shared: Arc<Shared>,
    budget: Duration,
}

impl SlicedRunner {
    /// Runs one frame's share of generation: new lines start (one batch at least, more while
    /// there is time), then chunks a denoising update at a time until `budget` has passed
    /// since `start` (the last update may end past it).
    pub(crate) fn run_frame(&mut self, start: Instant) {
        let (budget, shared) = (self.budget, &self.shared);
        let mut go_on = move || start.elapsed() < budget;
        self.lines.with_dependent_mut(|_, lines| {
            loop {
                let jobs = next_batch(&mut lock(&shared.inbox), 1);
                if jobs.is_empty() {
                    break;
                }
                lines.take(jobs);
                if !go_on() {
                    return;
                }
            }
            while lines.turn(&mut go_on) && go_on() {}
        });
    }
}

impl Drop for SlicedRunner {
    fn drop(&mut self) {
        self.lines.with_dependent_mut(|_, lines| lines.cancel_all());
    }
}
