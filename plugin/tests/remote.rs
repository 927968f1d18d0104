//! Engines whose work runs elsewhere (a Web Worker, a server): their lines answer `Pending`
//! without asking for time while nothing has arrived. The plugin must then work on other lines
//! instead of waiting, poll the line again later rather than spin, and play its chunks once
//! they come, sliced on the main thread or on a worker thread.

use std::collections::HashMap;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::task::Poll;
use std::time::Duration;

use bevy::prelude::*;
use bevy_persona_gestor::prelude::*;
use bevy_persona_gestor::{EngineHandle, EngineRequest, JobProgress, LineChunk, LineStream, StubEngine};
use headless::{playback, speak, state};
use persona_gestor_motion::Skeleton;
use wait::update_until;

#[path = "common/headless.rs"]
mod headless;
#[path = "common/wait.rs"]
mod wait;

/// Lines whose chunks arrive when the test releases them: a line of `n` frames may hand out
/// `released[n]` chunks (the tests' lines differ in length). Every poll is counted.
#[derive(Clone, Default)]
struct Relay {
    stub: StubEngine,
    released: Arc<Mutex<HashMap<usize, usize>>>,
    started: Arc<AtomicUsize>,
    polls: Arc<AtomicUsize>,
}

impl Relay {
    fn release(&self, frames: usize, chunks: usize) {
        *self.released.lock().unwrap().entry(frames).or_default() += chunks;
    }
}

struct RelayLine<'a> {
    relay: &'a Relay,
    plan: persona_gestor_model::ChunkPlan,
    total: usize,
    done: usize,
    chunks: usize,
}

impl GestureEngine for Relay {
    fn start<'a>(&'a self, request: &EngineRequest) -> Result<Box<dyn LineStream + 'a>, GestureError> {
        self.started.fetch_add(1, Ordering::SeqCst);
        let total = (request.audio.model_input.seconds() * 20.0).round() as usize;
        Ok(Box::new(RelayLine { relay: self, plan: request.chunks, total, done: 0, chunks: 0 }))
    }

    fn skeleton(&self) -> &Skeleton {
        &self.stub.skeleton
    }
}

impl LineStream for RelayLine<'_> {
    fn total_frames(&self) -> usize {
        self.total
    }

    fn fps(&self) -> f64 {
        20.0
    }

    fn next_chunk(&mut self, _: &JobProgress) -> Result<Option<LineChunk>, GestureError> {
        Err(GestureError::Model("a relayed line is only polled".into()))
    }

    fn poll_chunk(
        &mut self,
        progress: &JobProgress,
        _go_on: &mut dyn FnMut() -> bool,
    ) -> Result<Poll<Option<LineChunk>>, GestureError> {
        self.relay.polls.fetch_add(1, Ordering::SeqCst);
        if progress.is_cancelled() {
            return Err(GestureError::Cancelled);
        }
        if self.done >= self.total {
            return Ok(Poll::Ready(None));
        }
        let released = self.relay.released.lock().unwrap().get(&self.total).copied().unwrap_or(0);
        if released <= self.chunks {
            return Ok(Poll::Pending);
        }
        let n = self.plan.chunk(self.chunks).min(self.total - self.done);
        let frames = (self.done..self.done + n).map(|t| self.relay.stub.frame(t, 0, 20.0)).collect();
        self.done += n;
        self.chunks += 1;
        Ok(Poll::Ready(Some(LineChunk { total_frames: self.total, fps: 20.0, frames })))
    }
}

fn app(relay: &Relay, generation: Generation) -> App {
    headless::app(relay.clone(), generation)
}

fn generating(app: &App, speaker: Entity) -> bool {
    matches!(state(app, speaker), SpeakerState::Generating { .. })
}

#[test]
fn sliced_a_waiting_line_is_polled_once_a_frame_and_others_go_on() {
    let relay = Relay::default();
    // A budget far longer than a test frame: a scheduler that spun on a waiting line until
    // the budget ran out would poll it without end.
    let mut app = app(&relay, Generation::Sliced { budget: Duration::from_millis(300) });
    let first = speak(&mut app, 2.0);
    let second = speak(&mut app, 1.0);
    for _ in 0..100 {
        app.update();
        if generating(&app, first) && generating(&app, second) {
            break;
        }
    }
    assert!(generating(&app, first) && generating(&app, second), "{:?}", state(&app, first));
    assert_eq!(relay.started.load(Ordering::SeqCst), 2);

    // Nothing has arrived: each frame polls each line once and moves on.
    relay.polls.store(0, Ordering::SeqCst);
    for _ in 0..5 {
        app.update();
    }
    let polls = relay.polls.load(Ordering::SeqCst);
    assert_eq!(polls, 10, "polls in 5 frames of 2 waiting lines");
    assert!(generating(&app, first) && generating(&app, second));

    // The less urgent line's chunk arrives first: it plays while the first still waits.
    relay.release(20, 1);
    app.update();
    assert_eq!(playback(&app, second).map(|p| p.frames()), Some((10, 20)), "{:?}", state(&app, second));
    assert!(generating(&app, first), "{:?}", state(&app, first));

    // Everything arrives: the first line plays in full the next frame, the second too.
    relay.release(40, 10);
    relay.release(20, 10);
    app.update();
    assert_eq!(playback(&app, first).map(|p| p.frames()), Some((40, 40)));
    assert_eq!(playback(&app, second).map(|p| p.frames()), Some((20, 20)));
}

#[test]
fn sliced_a_waiting_line_can_be_stopped() {
    let relay = Relay::default();
    let mut app = app(&relay, Generation::Sliced { budget: Duration::from_millis(300) });
    let speaker = speak(&mut app, 2.0);
    for _ in 0..100 {
        app.update();
        if generating(&app, speaker) {
            break;
        }
    }
    assert!(generating(&app, speaker));
    app.world_mut().write_message(StopSpeaking { speaker });
    for _ in 0..5 {
        app.update();
    }
    assert!(matches!(state(&app, speaker), SpeakerState::Idle), "{:?}", state(&app, speaker));
    // The next line plays as soon as its chunks come.
    let next = speak(&mut app, 1.0);
    relay.release(20, 10);
    for _ in 0..10 {
        app.update();
    }
    assert_eq!(playback(&app, next).map(|p| p.frames()), Some((20, 20)), "{:?}", state(&app, next));
}

#[test]
fn on_a_worker_thread_a_waiting_line_plays_once_its_chunks_come() {
    let relay = Relay::default();
    let mut app = app(&relay, Generation::Workers);
    let first = speak(&mut app, 2.0);
    let second = speak(&mut app, 1.0);
    assert!(update_until(&mut app, |a| generating(a, first) && generating(a, second)));
    relay.release(20, 10);
    assert!(update_until(&mut app, |a| playback(a, second).is_some_and(|p| p.frames() == (20, 20))));
    assert!(generating(&app, first), "{:?}", state(&app, first));
    relay.release(40, 10);
    assert!(update_until(&mut app, |a| playback(a, first).is_some_and(|p| p.frames() == (40, 40))));
}

/// The web page's fallback: its remote engine failed, so it inserts an engine of its own. A
/// line waiting on the old engine ends, and the next line runs on the new one.
fn swap_after_a_remote(generation: Generation) {
    let relay = Relay::default();
    let mut app = app(&relay, generation);
    let waiting = speak(&mut app, 2.0);
    assert!(update_until(&mut app, |a| generating(a, waiting)));
    let local = StubEngine { step_time: Duration::ZERO, ..StubEngine::default() };
    app.world_mut().insert_resource(EngineHandle { engine: Arc::new(local.clone()), threads: None });
    assert!(update_until(&mut app, |a| matches!(state(a, waiting), SpeakerState::Idle)), "{:?}", state(&app, waiting));
    let next = speak(&mut app, 1.0);
    assert!(update_until(&mut app, |a| playback(a, next).is_some_and(|p| p.frames() == (20, 20))));
    assert_eq!(local.calls.load(Ordering::SeqCst), 1, "the new engine made the new line");
    assert_eq!(relay.started.load(Ordering::SeqCst), 1, "the old engine saw only the first");
}

#[test]
fn sliced_a_new_engine_handle_takes_over_from_a_waiting_remote() {
    swap_after_a_remote(Generation::Sliced { budget: Duration::from_millis(300) });
}

#[test]
fn on_worker_threads_a_new_engine_handle_takes_over_from_a_waiting_remote() {
    swap_after_a_remote(Generation::Workers);
}
