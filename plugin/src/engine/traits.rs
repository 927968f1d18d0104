//! What an engine is: [`GestureEngine`] turns a line into a stream of motion chunks
//! ([`LineStream`], or [`BatchLines`] for lines run together), from an [`EngineRequest`],
//! reporting to a [`JobProgress`] and checking it for cancellation.

use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::task::Poll;

use persona_gestor_model::schedule::TimestepGrid;
use persona_gestor_model::{CancelToken, ChunkPlan};
use persona_gestor_motion::cue::Cue;
use persona_gestor_motion::{ClipFrame, Skeleton};

use crate::dialogue::DialogueClip;
use crate::error::GestureError;

/// Everything a job needs, fixed when it starts.
#[derive(Debug, Clone)]
pub struct EngineRequest {
    /// The line's audio.
    pub audio: Arc<DialogueClip>,
    /// Noise seed.
    pub seed: u64,
    /// DDIM steps.
    pub steps: usize,
    /// The timesteps they visit (a distilled student keeps its own grid); `None`: the model's
    /// own grid for that many steps ([`GestureGenerator::grid_for_steps`](persona_gestor_model::GestureGenerator::grid_for_steps)).
    pub grid: Option<TimestepGrid>,
    /// DDIM η.
    pub eta: f64,
    /// Bake a foot lock into the clip (needs the whole line, so such a line starts playing
    /// only once it is complete).
    pub foot_lock: bool,
    /// How the line is cut into chunks.
    pub chunks: ChunkPlan,
    /// Script cues to blend into the motion (the clip's sidecar's, then the request's).
    pub cues: Arc<[Cue]>,
    /// Start times of the transcript's words, seconds, for cues on a word.
    pub word_times: Option<Arc<[f64]>>,
    /// Steer the arms to rest in the line's pauses
    /// ([`GestureSettings::settle_pauses`](crate::GestureSettings::settle_pauses)).
    pub settle_pauses: bool,
}

/// Progress shared between a task and the ECS (read by the debug panel).
#[derive(Debug, Default)]
pub struct JobProgress {
    /// Cancellation flag.
    pub cancel: CancelToken,
    /// Denoising updates done.
    pub steps_done: AtomicUsize,
    /// Frames of the line handed to playback.
    pub frames_done: AtomicUsize,
    /// Frames of the line.
    pub frames_total: AtomicUsize,
}

impl JobProgress {
    /// Records one finished denoising update; returns whether to go on.
    pub fn step(&self) -> bool {
        self.steps_done.fetch_add(1, Ordering::Relaxed);
        !self.cancel.is_cancelled()
    }

    /// Whether the job should stop.
    pub fn is_cancelled(&self) -> bool {
        self.cancel.is_cancelled()
    }
}

/// Frames of a line that became final, in order. The first chunk of a line starts its
/// playback.
#[derive(Debug, Clone, PartialEq)]
pub struct LineChunk {
    /// Frames of the whole line.
    pub total_frames: usize,
    /// Frame rate of the clip.
    pub fps: f64,
    /// The next frames.
    pub frames: Vec<ClipFrame>,
}

/// Turns dialogue lines into motion, chunk by chunk. The plugin's worker threads call it: one
/// [`LineStream`] per line, and they interleave the lines' chunks so that every line's next
/// chunk is ready before its playback needs it.
///
/// A custom engine (a motion-capture library, another model, a stand-in while a checkpoint
/// downloads) goes in with [`EngineSource::Custom`](crate::EngineSource::Custom). This one holds
/// the skeleton's rest pose for as long as each line lasts:
///
/// ```
/// use std::sync::Arc;
/// use bevy_persona_gestor::prelude::*;
/// use bevy_persona_gestor::{EngineRequest, JobProgress, LineChunk, LineStream};
/// use persona_gestor_motion::{ClipFrame, Quat, Skeleton};
///
/// struct RestPose(Skeleton);
///
/// struct RestLine { frame: ClipFrame, total: usize, done: usize, first: usize, max: usize }
///
/// impl GestureEngine for RestPose {
///     fn start<'a>(&'a self, request: &EngineRequest) -> Result<Box<dyn LineStream + 'a>, GestureError> {
///         let frame = ClipFrame {
///             rotations: vec![Quat::IDENTITY; self.0.len()],
///             root_height: self.0.rest_height(),
///             velocity: [0.0, 0.0],
///             yaw_rate: 0.0,
///         };
///         let total = (request.audio.seconds() * 20.0).ceil() as usize;
///         let (first, max) = (request.chunks.first, request.chunks.max);
///         Ok(Box::new(RestLine { frame, total, done: 0, first, max }))
///     }
///     fn skeleton(&self) -> &Skeleton {
///         &self.0
///     }
/// }
///
/// impl LineStream for RestLine {
///     fn total_frames(&self) -> usize {
///         self.total
///     }
///     fn fps(&self) -> f64 {
///         20.0
///     }
///     fn next_chunk(&mut self, progress: &JobProgress) -> Result<Option<LineChunk>, GestureError> {
///         if progress.is_cancelled() {
///             return Err(GestureError::Cancelled);
///         }
///         // The first chunk short, so the line starts playing at once; the rest larger.
///         let n = if self.done == 0 { self.first } else { self.max }.min(self.total - self.done);
///         if n == 0 {
///             return Ok(None);
///         }
///         self.done += n;
///         Ok(Some(LineChunk { total_frames: self.total, fps: 20.0, frames: vec![self.frame.clone(); n] }))
///     }
/// }
///
/// let engine = Arc::new(RestPose(Skeleton::canonical_humanoid(false)));
/// let plugins = PersonaGestorPlugins::default().with_engine(EngineSource::Custom(engine.clone()));
/// # let pcm = persona_gestor_model::audio::Pcm { interleaved: vec![0.0; 24_000], channels: 1, sample_rate: 16_000 };
/// # let request = EngineRequest {
/// #     audio: Arc::new(DialogueClip::from_pcm(pcm).unwrap()),
/// #     seed: 0,
/// #     steps: 4,
/// #     grid: None,
/// #     eta: 0.0,
/// #     foot_lock: false,
/// #     chunks: persona_gestor_model::ChunkPlan { first: 10, max: 40 },
/// #     cues: Arc::new([]),
/// #     word_times: None,
/// #     settle_pauses: true,
/// # };
/// # let mut line = engine.start(&request).unwrap();
/// # let progress = JobProgress::default();
/// # let mut sizes = Vec::new();
/// # while let Some(chunk) = line.next_chunk(&progress).unwrap() { sizes.push(chunk.frames.len()); }
/// # assert_eq!(sizes, [10, 20], "1.5 s at 20 fps: a short first chunk, then the rest");
/// # drop(plugins);
/// ```
pub trait GestureEngine: Send + Sync + 'static {
    /// Starts a line (cheap work only: the chunks do the generating).
    fn start<'a>(&'a self, request: &EngineRequest) -> Result<Box<dyn LineStream + 'a>, GestureError>;
    /// Starts lines that arrived together as one batch, if the engine can run them through
    /// its network at once (the workers only batch requests with the same steps, η and chunk
    /// plan). `None`: they are started one by one.
    fn start_batch<'a>(
        &'a self,
        _requests: &[EngineRequest],
    ) -> Option<Result<Box<dyn BatchLines + 'a>, GestureError>> {
        None
    }
    /// The skeleton its clips use.
    fn skeleton(&self) -> &Skeleton;
}

/// Several lines generated together, each getting exactly what it would get alone.
pub trait BatchLines {
    /// Frames of each line.
    fn total_frames(&self) -> Vec<usize>;
    /// Frame rate of the clips.
    fn fps(&self) -> f64;
    /// Generates the next chunk of every line (`None` for a line with no new frame). Stops
    /// early with [`GestureError::Cancelled`] when every line's progress is cancelled.
    fn next_chunks(&mut self, progress: &[&JobProgress]) -> Result<Vec<Option<LineChunk>>, GestureError>;
    /// [`next_chunks`](Self::next_chunks) in slices, as [`LineStream::poll_chunk`] (an engine
    /// working elsewhere answers `Pending` without asking `go_on` while nothing has arrived).
    fn poll_chunks(
        &mut self,
        progress: &[&JobProgress],
        go_on: &mut dyn FnMut() -> bool,
    ) -> Result<Poll<Vec<Option<LineChunk>>>, GestureError> {
        let _ = go_on;
        self.next_chunks(progress).map(Poll::Ready)
    }
    /// Whether every line is complete.
    fn is_done(&self) -> bool;
}

/// One line being generated. Chunks come in order and hold `total_frames` frames in all.
pub trait LineStream {
    /// Frames of the whole line.
    fn total_frames(&self) -> usize;
    /// Frame rate of the clip.
    fn fps(&self) -> f64;
    /// Generates the next chunk, `None` once the line is complete. Must check `progress`
    /// between expensive steps and return [`GestureError::Cancelled`] when asked.
    fn next_chunk(&mut self, progress: &JobProgress) -> Result<Option<LineChunk>, GestureError>;
    /// [`next_chunk`](Self::next_chunk) in slices, for generation on a thread that must not
    /// block ([`Generation::Sliced`](crate::Generation::Sliced)): after each piece of work
    /// (a denoising update) `go_on` says whether there is time for another; `Pending` when it
    /// said no before the chunk was ready, and the next call goes on where this one stopped.
    /// The chunk must be the one `next_chunk` would make. By default the whole chunk is made
    /// in one call.
    ///
    /// An engine whose work runs elsewhere (a Web Worker, a server) returns `Pending` without
    /// asking `go_on` while nothing has arrived: the plugin then works on other lines and
    /// polls it again (the next frame when sliced, a millisecond later on a worker thread).
    fn poll_chunk(
        &mut self,
        progress: &JobProgress,
        go_on: &mut dyn FnMut() -> bool,
    ) -> Result<Poll<Option<LineChunk>>, GestureError> {
        let _ = go_on;
        self.next_chunk(progress).map(Poll::Ready)
    }
}

/// The chunk of a `poll` that was given all the time it wanted (what an engine's `next_chunk`
/// returns when it slices through its own `poll_chunk`).
pub(crate) fn unsliced<T>(poll: Poll<T>) -> Result<T, GestureError> {
    match poll {
        Poll::Ready(chunk) => Ok(chunk),
        Poll::Pending => Err(GestureError::Model("an unbudgeted chunk paused".into())),
    }
}
