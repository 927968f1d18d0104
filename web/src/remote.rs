//! The page's engine: the bundled model runs in a Web Worker (`worker.js`, which starts this
//! same wasm there and drives [`crate::host`]), so generation never takes a frame's time on
//! the page's thread. Lines go to the worker as messages and their chunks come back the same
//! way; the plugin polls them between frames like any engine's (a line with nothing new
//! answers `Pending` without taking time, and the plugin moves on).

use std::cell::{Cell, RefCell};
use std::collections::{HashMap, VecDeque};
use std::rc::Rc;
use std::task::Poll;

use bevy_persona_gestor::{EngineRequest, GestureEngine, GestureError, JobProgress, LineChunk, LineStream};
use persona_gestor_motion::{MotionPipeline, Skeleton};
use send_wrapper::SendWrapper;
use wasm_bindgen::JsCast;
use wasm_bindgen::prelude::*;

use crate::wire::{self, FromWorker, StartLine, ToWorker};

/// The bundled checkpoint's motion pipeline: the skeleton and frame rate of the worker's clips
/// (the weights stay in the worker).
const PIPELINE: &str = include_str!("../../assets/demo/persona_gestor_demo.pipeline.json");

/// Where the worker's model is.
#[derive(Debug, Clone, PartialEq)]
pub enum WorkerState {
    /// Loading; lines asked now wait in the worker.
    Loading,
    /// Loaded, in `load_ms` inside the worker.
    Ready {
        /// Milliseconds.
        load_ms: f64,
    },
    /// It could not start or load: every line fails with this.
    Unavailable(String),
}

/// What has come back about one line and not yet been polled.
enum Event {
    Chunk { chunk: LineChunk, steps_done: usize, made_ms: f64 },
    Done,
    Failed(GestureError),
}

/// The page's side of the worker.
struct Shared {
    worker: web_sys::Worker,
    state: RefCell<WorkerState>,
    lines: RefCell<HashMap<u32, VecDeque<Event>>>,
    next_id: Cell<u32>,
    joints: usize,
}

impl Shared {
    fn post(&self, message: &ToWorker, samples: Option<&[f32]>) -> Result<(), GestureError> {
        let header = serde_json::to_string(message).map_err(|e| GestureError::Model(e.to_string()))?;
        let parts = js_sys::Array::of1(&JsValue::from_str(&header));
        let transfer = js_sys::Array::new();
        if let Some(samples) = samples {
            let array = js_sys::Float32Array::from(samples);
            transfer.push(&array.buffer());
            parts.push(&array);
        }
        self.worker
            .post_message_with_transfer(&parts, &transfer)
            .map_err(|e| GestureError::EngineUnavailable(format!("the model's worker: {e:?}")))
    }

    /// Files a message from the worker under its line.
    fn receive(&self, data: &JsValue) {
        let parts = js_sys::Array::from(data);
        let Some(header) = parts.get(0).as_string() else {
            log::error!("a message from the model's worker without a header");
            return;
        };
        let message = match serde_json::from_str::<FromWorker>(&header) {
            Ok(m) => m,
            Err(e) => {
                log::error!("{}", wire::WireError::from(e));
                return;
            }
        };
        let (id, event) = match message {
            FromWorker::Ready { load_ms } => {
                *self.state.borrow_mut() = WorkerState::Ready { load_ms };
                return;
            }
            FromWorker::Unavailable { error } => {
                self.fail_all(&error);
                return;
            }
            FromWorker::Chunk { id, total_frames, fps, frames, steps_done, made_ms } => {
                let data = parts.get(1).dyn_into::<js_sys::Float64Array>().map(|a| a.to_vec()).unwrap_or_default();
                match wire::chunk_of(total_frames, fps, frames, self.joints, &data) {
                    Ok(chunk) => (id, Event::Chunk { chunk, steps_done, made_ms }),
                    Err(e) => (id, Event::Failed(GestureError::Model(e.to_string()))),
                }
            }
            FromWorker::Done { id } => (id, Event::Done),
            FromWorker::Failed { id, error, cancelled } => {
                (id, Event::Failed(if cancelled { GestureError::Cancelled } else { GestureError::Model(error) }))
            }
        };
        // A line dropped since has nobody to hear about it.
        if let Some(events) = self.lines.borrow_mut().get_mut(&id) {
            events.push_back(event);
        }
    }

    /// The worker is gone or has no model: every line fails.
    fn fail_all(&self, error: &str) {
        log::error!("the model's worker: {error}");
        *self.state.borrow_mut() = WorkerState::Unavailable(error.to_string());
        for events in self.lines.borrow_mut().values_mut() {
            events.push_back(Event::Failed(GestureError::EngineUnavailable(error.to_string())));
        }
    }
}

/// The worker's message and error handlers, kept alive as long as the engine.
type Handlers = (Closure<dyn FnMut(web_sys::MessageEvent)>, Closure<dyn FnMut(JsValue)>);

/// The bundled model in a Web Worker, as a [`GestureEngine`] for
/// [`EngineSource::Custom`](bevy_persona_gestor::EngineSource::Custom).
pub struct RemoteEngine {
    skeleton: Skeleton,
    fps: f64,
    // The page has one thread (no wasm atomics in this build): these never leave it.
    shared: SendWrapper<Rc<Shared>>,
    _handlers: SendWrapper<Handlers>,
}

impl RemoteEngine {
    /// Starts the worker script at `url` (a module worker) and has it load the model.
    pub fn spawn(url: &str) -> Result<Self, GestureError> {
        let pipeline = MotionPipeline::from_json(PIPELINE)?;
        let options = web_sys::WorkerOptions::new();
        options.set_type(web_sys::WorkerType::Module);
        let worker = web_sys::Worker::new_with_options(url, &options)
            .map_err(|e| GestureError::EngineUnavailable(format!("could not start {url}: {e:?}")))?;
        let shared = Rc::new(Shared {
            worker,
            state: RefCell::new(WorkerState::Loading),
            lines: RefCell::default(),
            next_id: Cell::new(0),
            joints: pipeline.skeleton.len(),
        });
        let weak = Rc::downgrade(&shared);
        let on_message = Closure::<dyn FnMut(web_sys::MessageEvent)>::new(move |e: web_sys::MessageEvent| {
            if let Some(s) = weak.upgrade() {
                s.receive(&e.data());
            }
        });
        let (weak, url) = (Rc::downgrade(&shared), url.to_string());
        // A script that fails to load or throws outside the model: the worker is gone.
        let on_error = Closure::<dyn FnMut(JsValue)>::new(move |e: JsValue| {
            if let Some(s) = weak.upgrade() {
                let what = js_sys::Reflect::get(&e, &"message".into()).ok().and_then(|m| m.as_string());
                s.fail_all(&what.unwrap_or_else(|| format!("{url} failed to start")));
            }
        });
        shared.worker.set_onmessage(Some(on_message.as_ref().unchecked_ref()));
        shared.worker.set_onerror(Some(on_error.as_ref().unchecked_ref()));
        Ok(Self {
            fps: pipeline.config.fps,
            skeleton: pipeline.skeleton,
            shared: SendWrapper::new(shared),
            _handlers: SendWrapper::new((on_message, on_error)),
        })
    }

    /// Whether the worker's model is loaded.
    pub fn state(&self) -> WorkerState {
        self.shared.state.borrow().clone()
    }
}

impl Drop for RemoteEngine {
    fn drop(&mut self) {
        self.shared.worker.terminate();
    }
}

impl GestureEngine for RemoteEngine {
    fn start<'a>(&'a self, request: &EngineRequest) -> Result<Box<dyn LineStream + 'a>, GestureError> {
        if let WorkerState::Unavailable(e) = &*self.shared.state.borrow() {
            return Err(GestureError::EngineUnavailable(e.clone()));
        }
        let id = self.shared.next_id.get();
        self.shared.next_id.set(id.wrapping_add(1));
        self.shared.lines.borrow_mut().insert(id, VecDeque::new());
        let line = RemoteLine { shared: Rc::clone(&self.shared), id, total: 0, fps: self.fps, finished: false };
        // On failure the line is dropped, which forgets it.
        self.shared.post(&ToWorker::Start(StartLine::of(id, request)), Some(StartLine::samples(request)))?;
        Ok(Box::new(line))
    }

    fn skeleton(&self) -> &Skeleton {
        &self.skeleton
    }
}

/// A line generating in the worker.
struct RemoteLine {
    shared: Rc<Shared>,
    id: u32,
    /// Frames of the line: known from its first chunk on.
    total: usize,
    fps: f64,
    finished: bool,
}

impl LineStream for RemoteLine {
    /// 0 until the first chunk has come (the worker's model counts the frames).
    fn total_frames(&self) -> usize {
        self.total
    }

    fn fps(&self) -> f64 {
        self.fps
    }

    /// The page cannot wait for the worker: only [`poll_chunk`](Self::poll_chunk) works.
    fn next_chunk(&mut self, progress: &JobProgress) -> Result<Option<LineChunk>, GestureError> {
        match self.poll_chunk(progress, &mut || true)? {
            Poll::Ready(chunk) => Ok(chunk),
            Poll::Pending => Err(GestureError::Model("the worker's chunk has not come yet".into())),
        }
    }

    fn poll_chunk(
        &mut self,
        progress: &JobProgress,
        _go_on: &mut dyn FnMut() -> bool,
    ) -> Result<Poll<Option<LineChunk>>, GestureError> {
        if progress.is_cancelled() {
            return Err(GestureError::Cancelled);
        }
        let event = self.shared.lines.borrow_mut().get_mut(&self.id).and_then(VecDeque::pop_front);
        match event {
            None => Ok(Poll::Pending),
            Some(Event::Chunk { chunk, steps_done, made_ms }) => {
                if self.total == 0 {
                    log::info!("first chunk made in the model's worker {made_ms:.0} ms after it took the line");
                }
                progress.steps_done.store(steps_done, std::sync::atomic::Ordering::Relaxed);
                self.total = chunk.total_frames;
                Ok(Poll::Ready(Some(chunk)))
            }
            Some(Event::Done) => {
                self.finished = true;
                Ok(Poll::Ready(None))
            }
            Some(Event::Failed(e)) => {
                self.finished = true;
                Err(e)
            }
        }
    }
}

impl Drop for RemoteLine {
    /// A line stopped before its end stops in the worker too.
    fn drop(&mut self) {
        self.shared.lines.borrow_mut().remove(&self.id);
        if !self.finished
            && let Err(e) = self.shared.post(&ToWorker::Cancel { id: self.id }, None)
        {
            log::warn!("{e}");
        }
    }
}
