//! The workers on an engine's thread pool, where the model's parallel maths also runs. A
//! thread waiting in a parallel product runs whatever jobs it can find in its pool; the
//! workers' loops must never be among them, or the line under such a loop stalls for ever.
//! This happened on a busy CI machine where one pool thread started late; the test below
//! makes that order of events happen on purpose.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::task::Poll;
use std::time::{Duration, Instant};

use bevy_persona_gestor::prelude::*;
use bevy_persona_gestor::{EngineHandle, EngineRequest, EngineStatus, JobProgress, LineChunk, LineStream, StubEngine};
use headless::{app, playback, speak};
use persona_gestor_motion::Skeleton;
use wait::update_until;

#[path = "common/headless.rs"]
mod headless;
#[path = "common/wait.rs"]
mod wait;

/// A door a pool thread waits at until the test opens it.
#[derive(Default)]
struct Gate {
    open: Mutex<bool>,
    opened: Condvar,
}

impl Gate {
    fn wait(&self) {
        let mut open = self.open.lock().unwrap();
        while !*open {
            open = self.opened.wait(open).unwrap();
        }
    }

    fn open(&self) {
        *self.open.lock().unwrap() = true;
        self.opened.notify_all();
    }
}

/// The stub's lines, but the first chunk starts with a parallel split whose second half is
/// left for another thread to take: the first half lets that thread go and waits a while for
/// it to take the half, which then outlasts the first (so the first thread waits on it).
#[derive(Clone)]
struct Splitting {
    stub: StubEngine,
    second_thread: Arc<Gate>,
}

struct SplittingLine<'a> {
    inner: Box<dyn LineStream + 'a>,
    second_thread: &'a Gate,
    split: bool,
}

impl GestureEngine for Splitting {
    fn start<'a>(&'a self, request: &EngineRequest) -> Result<Box<dyn LineStream + 'a>, GestureError> {
        Ok(Box::new(SplittingLine {
            inner: self.stub.start(request)?,
            second_thread: &self.second_thread,
            split: false,
        }))
    }

    fn skeleton(&self) -> &Skeleton {
        &self.stub.skeleton
    }
}

impl SplittingLine<'_> {
    fn split_once(&mut self) {
        if std::mem::replace(&mut self.split, true) {
            return;
        }
        let taken = AtomicBool::new(false);
        rayon::join(
            || {
                self.second_thread.open();
                let until = Instant::now() + Duration::from_millis(500);
                while !taken.load(Ordering::SeqCst) && Instant::now() < until {
                    std::thread::sleep(Duration::from_millis(1));
                }
            },
            || {
                taken.store(true, Ordering::SeqCst);
                // Long enough that the first half is waiting on this one when it ends.
                std::thread::sleep(Duration::from_millis(100));
            },
        );
    }
}

impl LineStream for SplittingLine<'_> {
    fn total_frames(&self) -> usize {
        self.inner.total_frames()
    }

    fn fps(&self) -> f64 {
        self.inner.fps()
    }

    fn next_chunk(&mut self, progress: &JobProgress) -> Result<Option<LineChunk>, GestureError> {
        self.split_once();
        self.inner.next_chunk(progress)
    }

    fn poll_chunk(
        &mut self,
        progress: &JobProgress,
        go_on: &mut dyn FnMut() -> bool,
    ) -> Result<Poll<Option<LineChunk>>, GestureError> {
        self.split_once();
        self.inner.poll_chunk(progress, go_on)
    }
}

#[test]
fn a_pool_thread_that_starts_late_never_runs_a_worker_inside_a_line() {
    let engine = Splitting {
        stub: StubEngine { step_time: Duration::ZERO, ..StubEngine::default() },
        second_thread: Arc::new(Gate::default()),
    };
    let mut app = app(engine.clone(), Generation::Workers);
    assert!(update_until(&mut app, |a| a.world().resource::<EngineStatus>() == &EngineStatus::Ready));
    // A pool of two threads, each held at its gate before the workers start on them.
    let gates: Arc<[Gate; 2]> = Arc::new([Gate::default(), Gate::default()]);
    let pool = Arc::new(rayon::ThreadPoolBuilder::new().num_threads(2).build().expect("pool"));
    let held = gates.clone();
    pool.spawn_broadcast(move |ctx| held[ctx.index()].wait());
    app.world_mut().insert_resource(EngineHandle { engine: Arc::new(engine.clone()), threads: Some(pool) });
    app.update();
    // Thread 0 goes first and takes the line; the line's split lets thread 1 go.
    let (second, late) = (engine.second_thread.clone(), gates.clone());
    std::thread::spawn(move || {
        second.wait();
        late[1].open();
    });
    let speaker = speak(&mut app, 1.0);
    gates[0].open();
    assert!(
        update_until(&mut app, |a| playback(a, speaker).is_some_and(|p| p.frames() == (20, 20))),
        "the line never finished: a worker's loop ran inside it"
    );
}
