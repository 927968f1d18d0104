//! Streamed generation: the [`FeatureStream`] every model family hands out, how a line is
//! cut into chunks ([`ChunkPlan`]), and the post-filter applied as chunks arrive
//! ([`SmoothedStream`]), so that a streamed line is exactly the offline one.

use std::ops::ControlFlow;
use std::task::Poll;

use persona_gestor_motion::filter::SavgolStream;

use crate::error::Result;
use crate::output::GestureFeatures;
use crate::sampler::StepEvent;

/// A line being generated chunk by chunk. Chunks come in order and together hold exactly what
/// one whole generation would, whatever their sizes.
pub trait FeatureStream {
    /// Frames of the whole line.
    fn total_frames(&self) -> usize;
    /// Frames handed out so far.
    fn emitted(&self) -> usize;
    /// The next `frames` frames (at least one, at most what is left); `on_step` sees every
    /// denoising update and cancels by returning `Break`.
    fn next_chunk(
        &mut self,
        frames: usize,
        on_step: &mut dyn FnMut(&StepEvent<'_>) -> ControlFlow<()>,
    ) -> Result<GestureFeatures>;
    /// [`next_chunk`](Self::next_chunk) in slices: after each denoising update `go_on` says
    /// whether there is time for another; `Pending` when it said no before the chunk was final
    /// (call again with the same `frames` to go on). Sliced or not, the chunk is the same. A
    /// stream that cannot stop between updates runs its whole chunk (the default).
    fn poll_chunk(
        &mut self,
        frames: usize,
        on_step: &mut dyn FnMut(&StepEvent<'_>) -> ControlFlow<()>,
        go_on: &mut dyn FnMut() -> bool,
    ) -> Result<Poll<GestureFeatures>> {
        let _ = go_on;
        self.next_chunk(frames, on_step).map(Poll::Ready)
    }
    /// Whether every frame has been handed out.
    fn is_done(&self) -> bool {
        self.emitted() >= self.total_frames()
    }
}

/// What a `poll_chunk` given all the time it wants made (how a stream's `next_chunk` runs
/// through its own `poll_chunk`).
pub(crate) fn unsliced<T>(poll: Poll<T>) -> Result<T> {
    match poll {
        Poll::Ready(chunk) => Ok(chunk),
        Poll::Pending => Err(crate::error::ModelError::InvalidInput("an unbudgeted chunk paused".into())),
    }
}

/// How a streamed line is cut: a short first chunk for latency, then chunks that grow (each
/// costs about the same per frame, and fewer, larger ones waste less per-step overhead).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct ChunkPlan {
    /// Frames of the first chunk.
    pub first: usize,
    /// Largest chunk, in frames.
    pub max: usize,
}

impl Default for ChunkPlan {
    /// 0.5 s first (at 20 fps), doubling up to 4 s.
    fn default() -> Self {
        Self { first: 10, max: 80 }
    }
}

impl ChunkPlan {
    /// Frames of chunk `index` (0-based).
    pub fn chunk(&self, index: usize) -> usize {
        let first = self.first.max(1);
        first.saturating_mul(1usize << index.min(20)).min(self.max.max(first))
    }

    /// The whole line as one chunk (offline).
    pub fn whole() -> Self {
        Self { first: usize::MAX, max: usize::MAX }
    }
}

/// A streamed line through the post-filter its model wants: each call generates the next
/// chunk of the plan and returns the smoothed frames that are now final (the filter waits for
/// `window / 2` frames beyond each one, so generation runs that far ahead).
pub struct SmoothedStream<'a> {
    inner: Box<dyn FeatureStream + 'a>,
    filter: Option<SavgolStream>,
    plan: ChunkPlan,
    chunks: usize,
    planned: usize,
    emitted: usize,
    /// The chunk being made when a slice ran out of time.
    partial: Option<Partial>,
}

/// A smoothed chunk part-way: the frames of the inner stream it waits for, and the rows it has.
#[derive(Debug, Default)]
struct Partial {
    need: usize,
    rows: Vec<Vec<f32>>,
    channels: usize,
    fps: f64,
}

impl Partial {
    fn new(need: usize, lines: usize) -> Self {
        Self { need, rows: vec![Vec::new(); lines], channels: 0, fps: 0.0 }
    }

    /// Adds line `b`'s chunk of the inner stream, through its filter.
    fn push(&mut self, b: usize, filter: Option<&mut SavgolStream>, chunk: GestureFeatures) {
        (self.channels, self.fps) = (chunk.channels, chunk.fps);
        match filter {
            Some(f) => self.rows[b].extend(f.push(&chunk.data)),
            None => self.rows[b].extend(chunk.data),
        }
    }

    /// Line `b`'s rows as features.
    fn take(&mut self, b: usize) -> GestureFeatures {
        let data = std::mem::take(&mut self.rows[b]);
        let frames = data.len().checked_div(self.channels).unwrap_or(0);
        GestureFeatures { frames, channels: self.channels, fps: self.fps, data }
    }
}

impl std::fmt::Debug for SmoothedStream<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SmoothedStream")
            .field("chunks", &self.chunks)
            .field("emitted", &self.emitted)
            .finish_non_exhaustive()
    }
}

impl<'a> SmoothedStream<'a> {
    /// `smoothing` is the Savitzky–Golay (window, order) to apply, `None` for raw output.
    pub fn new(
        inner: Box<dyn FeatureStream + 'a>,
        channels: usize,
        smoothing: Option<(usize, usize)>,
        plan: ChunkPlan,
    ) -> Self {
        let frames = inner.total_frames();
        let filter = smoothing.map(|(w, o)| SavgolStream::new(channels, frames, w, o));
        Self { inner, filter, plan, chunks: 0, planned: 0, emitted: 0, partial: None }
    }

    /// Frames of the whole line.
    pub fn total_frames(&self) -> usize {
        self.inner.total_frames()
    }

    /// Final frames handed out so far.
    pub fn emitted(&self) -> usize {
        self.emitted
    }

    /// Whether the whole line has been handed out.
    pub fn is_done(&self) -> bool {
        self.emitted >= self.inner.total_frames()
    }

    /// Generates the next chunk and returns the frames that became final: at least one
    /// (unless the line is done), exactly the offline result at those frames.
    pub fn next_chunk(
        &mut self,
        on_step: &mut dyn FnMut(&StepEvent<'_>) -> ControlFlow<()>,
    ) -> Result<Option<GestureFeatures>> {
        unsliced(self.poll_chunk(on_step, &mut || true)?)
    }

    /// [`next_chunk`](Self::next_chunk) in slices of a denoising update while `go_on` says
    /// there is time ([`FeatureStream::poll_chunk`]): `Pending` when it ran out first; the next
    /// call goes on with the same chunk. `Ready(None)` once the line is done.
    pub fn poll_chunk(
        &mut self,
        on_step: &mut dyn FnMut(&StepEvent<'_>) -> ControlFlow<()>,
        go_on: &mut dyn FnMut() -> bool,
    ) -> Result<Poll<Option<GestureFeatures>>> {
        let total = self.inner.total_frames();
        if self.is_done() {
            return Ok(Poll::Ready(None));
        }
        let partial = match &mut self.partial {
            Some(p) => p,
            None => {
                self.planned = self.planned.saturating_add(self.plan.chunk(self.chunks)).min(total);
                self.chunks += 1;
                let delay = self.filter.as_ref().map_or(0, SavgolStream::delay);
                self.partial.insert(Partial::new(self.planned.saturating_add(delay).min(total), 1))
            }
        };
        while self.inner.emitted() < partial.need {
            match self.inner.poll_chunk(partial.need - self.inner.emitted(), on_step, go_on)? {
                Poll::Ready(chunk) => partial.push(0, self.filter.as_mut(), chunk),
                Poll::Pending => return Ok(Poll::Pending),
            }
        }
        let out = partial.take(0);
        self.partial = None;
        self.emitted += out.frames;
        Ok(Poll::Ready(Some(out)))
    }
}

/// Several lines generated together: one pass of the network computes a chunk of every line
/// (far cheaper than one pass per line when the chunks are short). Chunks are in lockstep over
/// the longest line; each line gets the frames it has in the range.
pub trait BatchStream {
    /// Frames of each line.
    fn lengths(&self) -> &[usize];
    /// Frames handed out so far (the same for every line).
    fn emitted(&self) -> usize;
    /// The next `frames` frames of every line (empty for a line that has ended).
    fn next_chunk(
        &mut self,
        frames: usize,
        on_step: &mut dyn FnMut(&StepEvent<'_>) -> ControlFlow<()>,
    ) -> Result<Vec<GestureFeatures>>;
    /// [`next_chunk`](Self::next_chunk) in slices, as [`FeatureStream::poll_chunk`].
    fn poll_chunk(
        &mut self,
        frames: usize,
        on_step: &mut dyn FnMut(&StepEvent<'_>) -> ControlFlow<()>,
        go_on: &mut dyn FnMut() -> bool,
    ) -> Result<Poll<Vec<GestureFeatures>>> {
        let _ = go_on;
        self.next_chunk(frames, on_step).map(Poll::Ready)
    }
}

/// A [`BatchStream`] through each line's post-filter, cut by a [`ChunkPlan`]: every call hands
/// out, per line, the frames that became final (exactly what each line would get alone).
pub struct SmoothedBatch<'a> {
    inner: Box<dyn BatchStream + 'a>,
    filters: Vec<Option<SavgolStream>>,
    plan: ChunkPlan,
    chunks: usize,
    planned: usize,
    emitted: Vec<usize>,
    delay: usize,
    /// The chunk being made when a slice ran out of time.
    partial: Option<Partial>,
}

impl std::fmt::Debug for SmoothedBatch<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SmoothedBatch")
            .field("lines", &self.emitted.len())
            .field("chunks", &self.chunks)
            .finish_non_exhaustive()
    }
}

impl<'a> SmoothedBatch<'a> {
    /// `smoothing` as in [`SmoothedStream::new`].
    pub fn new(
        inner: Box<dyn BatchStream + 'a>,
        channels: usize,
        smoothing: Option<(usize, usize)>,
        plan: ChunkPlan,
    ) -> Self {
        let filters: Vec<Option<SavgolStream>> =
            inner.lengths().iter().map(|&n| smoothing.map(|(w, o)| SavgolStream::new(channels, n, w, o))).collect();
        let delay = filters.iter().flatten().map(SavgolStream::delay).max().unwrap_or(0);
        let emitted = vec![0; filters.len()];
        Self { inner, filters, plan, chunks: 0, planned: 0, emitted, delay, partial: None }
    }

    /// Frames of each line.
    pub fn lengths(&self) -> &[usize] {
        self.inner.lengths()
    }

    /// Final frames handed out so far, per line.
    pub fn emitted(&self) -> &[usize] {
        &self.emitted
    }

    /// Whether every line has been handed out whole.
    pub fn is_done(&self) -> bool {
        self.emitted.iter().zip(self.inner.lengths()).all(|(e, n)| e >= n)
    }

    /// Generates the next chunk of the plan; per line, the frames that became final.
    pub fn next_chunk(
        &mut self,
        on_step: &mut dyn FnMut(&StepEvent<'_>) -> ControlFlow<()>,
    ) -> Result<Vec<GestureFeatures>> {
        unsliced(self.poll_chunk(on_step, &mut || true)?)
    }

    /// [`next_chunk`](Self::next_chunk) in slices, as [`SmoothedStream::poll_chunk`].
    pub fn poll_chunk(
        &mut self,
        on_step: &mut dyn FnMut(&StepEvent<'_>) -> ControlFlow<()>,
        go_on: &mut dyn FnMut() -> bool,
    ) -> Result<Poll<Vec<GestureFeatures>>> {
        let lines = self.emitted.len();
        let partial = match &mut self.partial {
            Some(p) => p,
            None => {
                let longest = self.inner.lengths().iter().copied().max().unwrap_or(0);
                self.planned = self.planned.saturating_add(self.plan.chunk(self.chunks)).min(longest);
                self.chunks += 1;
                self.partial.insert(Partial::new(self.planned.saturating_add(self.delay).min(longest), lines))
            }
        };
        while self.inner.emitted() < partial.need {
            match self.inner.poll_chunk(partial.need - self.inner.emitted(), on_step, go_on)? {
                Poll::Ready(chunk) => {
                    for (b, c) in chunk.into_iter().enumerate().take(lines) {
                        partial.push(b, self.filters.get_mut(b).and_then(Option::as_mut), c);
                    }
                }
                Poll::Pending => return Ok(Poll::Pending),
            }
        }
        let out: Vec<GestureFeatures> = (0..lines).map(|b| partial.take(b)).collect();
        self.partial = None;
        for (e, o) in self.emitted.iter_mut().zip(&out) {
            *e += o.frames;
        }
        Ok(Poll::Ready(out))
    }
}

/// A batch stream of one line, read as that line's [`FeatureStream`] (how a family that
/// batches serves single lines through the same core).
pub(crate) struct SingleLine<B>(pub(crate) B);

impl<B: BatchStream> FeatureStream for SingleLine<B> {
    fn total_frames(&self) -> usize {
        self.0.lengths().first().copied().unwrap_or(0)
    }
    fn emitted(&self) -> usize {
        self.0.emitted()
    }
    fn next_chunk(
        &mut self,
        frames: usize,
        on_step: &mut dyn FnMut(&StepEvent<'_>) -> ControlFlow<()>,
    ) -> Result<GestureFeatures> {
        unsliced(self.poll_chunk(frames, on_step, &mut || true)?)
    }
    fn poll_chunk(
        &mut self,
        frames: usize,
        on_step: &mut dyn FnMut(&StepEvent<'_>) -> ControlFlow<()>,
        go_on: &mut dyn FnMut() -> bool,
    ) -> Result<Poll<GestureFeatures>> {
        if self.is_done() {
            return Err(crate::error::ModelError::InvalidInput("the line is complete".into()));
        }
        match self.0.poll_chunk(frames, on_step, go_on)? {
            Poll::Ready(mut out) => {
                out.pop().map(Poll::Ready).ok_or_else(|| crate::error::ModelError::InvalidInput("empty result".into()))
            }
            Poll::Pending => Ok(Poll::Pending),
        }
    }
}
