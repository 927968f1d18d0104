//! A model-free engine for tests, tools and benchmarks. It is never a default: the plugin's
//! default engine is the bundled model.

use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::task::Poll;
use std::time::Duration;

use persona_gestor_motion::{ClipFrame, Quat, Skeleton};

use crate::engine::traits::{EngineRequest, GestureEngine, JobProgress, LineChunk, LineStream, unsliced};
use crate::error::GestureError;

/// Arm and head beats at 2 Hz on the canonical skeleton, the length of the audio, streamed in
/// the request's chunk plan. Before each chunk it sleeps `steps` × `step_time` (so tests can
/// make it slow), checking cancellation between sleeps like the real engine.
#[derive(Debug, Clone)]
pub struct StubEngine {
    /// The skeleton its clips use (the canonical humanoid without fingers by default).
    pub skeleton: Skeleton,
    /// Simulated denoising steps per chunk.
    pub steps: usize,
    /// Time per simulated step.
    pub step_time: Duration,
    /// Forward velocity of the root, metres per second (for root-motion tests).
    pub walk_speed: f64,
    /// Yaw rate, radians per second.
    pub turn_rate: f64,
    /// Lines generated so far (shared by clones).
    pub calls: Arc<AtomicUsize>,
}

impl Default for StubEngine {
    fn default() -> Self {
        Self {
            skeleton: Skeleton::canonical_humanoid(false),
            steps: 4,
            step_time: Duration::from_millis(1),
            walk_speed: 0.0,
            turn_rate: 0.0,
            calls: Arc::default(),
        }
    }
}

impl StubEngine {
    /// The clip frame at index `t` of a line generated with `seed`.
    pub fn frame(&self, t: usize, seed: u64, fps: f64) -> ClipFrame {
        let s = &self.skeleton;
        let phase = 2.0 * std::f64::consts::PI * 2.0 * t as f64 / fps + seed as f64;
        let rest = s.rest_pose();
        let mut rotations = rest.rotations.clone();
        if let Some(a) = s.index("RightArm") {
            rotations[a] = Quat::about(2, 0.9 + 0.3 * phase.sin());
        }
        if let Some(l) = s.index("LeftArm") {
            rotations[l] = Quat::about(2, -1.2);
        }
        if let Some(h) = s.index("Head") {
            rotations[h] = Quat::about(0, 0.1 * phase.cos());
        }
        ClipFrame {
            rotations,
            root_height: rest.translations.first().map_or(0.0, |t| t[1]),
            velocity: [0.0, self.walk_speed / fps],
            yaw_rate: self.turn_rate / fps,
        }
    }
}

impl GestureEngine for StubEngine {
    fn start<'a>(&'a self, request: &EngineRequest) -> Result<Box<dyn LineStream + 'a>, GestureError> {
        self.calls.fetch_add(1, Ordering::Relaxed);
        let total = ((request.audio.model_input.seconds() * STUB_FPS).round() as usize).max(1);
        Ok(Box::new(StubLine {
            stub: self,
            seed: request.seed,
            plan: request.chunks,
            total,
            done: 0,
            index: 0,
            stepped: 0,
        }))
    }

    fn skeleton(&self) -> &Skeleton {
        &self.skeleton
    }
}

const STUB_FPS: f64 = 20.0;

struct StubLine<'a> {
    stub: &'a StubEngine,
    seed: u64,
    plan: persona_gestor_model::ChunkPlan,
    total: usize,
    done: usize,
    index: usize,
    /// Simulated steps of the chunk being made.
    stepped: usize,
}

impl LineStream for StubLine<'_> {
    fn total_frames(&self) -> usize {
        self.total
    }

    fn fps(&self) -> f64 {
        STUB_FPS
    }

    fn next_chunk(&mut self, progress: &JobProgress) -> Result<Option<LineChunk>, GestureError> {
        unsliced(self.poll_chunk(progress, &mut || true)?)
    }

    /// A simulated step at a time while `go_on` says there is time.
    fn poll_chunk(
        &mut self,
        progress: &JobProgress,
        go_on: &mut dyn FnMut() -> bool,
    ) -> Result<Poll<Option<LineChunk>>, GestureError> {
        if self.done >= self.total {
            return Ok(Poll::Ready(None));
        }
        while self.stepped < self.stub.steps {
            std::thread::sleep(self.stub.step_time);
            if !progress.step() {
                return Err(GestureError::Cancelled);
            }
            self.stepped += 1;
            if self.stepped < self.stub.steps && !go_on() {
                return Ok(Poll::Pending);
            }
        }
        self.stepped = 0;
        let n = self.plan.chunk(self.index).min(self.total - self.done);
        let frames = (self.done..self.done + n).map(|t| self.stub.frame(t, self.seed, STUB_FPS)).collect();
        self.done += n;
        self.index += 1;
        Ok(Poll::Ready(Some(LineChunk { total_frames: self.total, fps: STUB_FPS, frames })))
    }
}
