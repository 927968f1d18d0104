//! What an engine is: [`GestureEngine`] turns a line into a stream of motion chunks
//! ([`LineStream`], or [`BatchLines`] for lines run together), from an [`EngineRequest`],
//! reporting to a [`JobProgress`] and checking it for cancellation.

use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};

use persona_gestor_model::schedule::TimestepGrid;
use persona_gestor_model::{CancelToken, ChunkPlan};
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
}
