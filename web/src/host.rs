//! The worker's side: this wasm started a second time, in the page's Web Worker
//! (`worker.js`), holding the bundled model and generating the lines the page sends
//! ([`crate::remote`]). `worker.js` hands each message to [`host_message`] and calls
//! [`host_pump`] for a slice of generation at a time, returning to its event loop between
//! slices so that new lines and cancels come in. Of the lines it holds it works on the one
//! whose playback runs out first (a new line's deadline is when it was asked), as the
//! plugin's scheduler does.

use std::cell::RefCell;
use std::task::Poll;

use bevy_persona_gestor::{
    ComputeDevice, GestureEngine, GestureError, JobProgress, LineStream, ModelEngine, ModelOptions,
};
use wasm_bindgen::JsCast;
use wasm_bindgen::prelude::*;

use crate::wire::{self, FromWorker, ToWorker};

/// One line the worker holds.
struct HostLine {
    id: u32,
    stream: Box<dyn LineStream>,
    progress: JobProgress,
    /// When it was asked, and its first chunk went out (ms, the worker's clock).
    requested: f64,
    first_at: Option<f64>,
    emitted: usize,
    fps: f64,
}

impl HostLine {
    /// When the page's playback will need this line's next chunk.
    fn deadline(&self) -> f64 {
        match self.first_at {
            None => self.requested,
            Some(t) => t + 1e3 * self.emitted as f64 / self.fps.max(1e-3),
        }
    }
}

struct Host {
    engine: &'static ModelEngine,
    lines: Vec<HostLine>,
}

thread_local! {
    static HOST: RefCell<Option<Host>> = const { RefCell::new(None) };
}

fn now() -> f64 {
    js_sys::global().unchecked_into::<web_sys::WorkerGlobalScope>().performance().map_or(0.0, |p| p.now())
}

/// The worker has no logger (Bevy's is the page's): what goes wrong here goes to the console.
fn console(message: &str) {
    web_sys::console::error_1(&message.into());
}

/// Sends a message to the page, with frames beside it.
fn post(message: &FromWorker, frames: Option<Vec<f64>>) {
    let scope = js_sys::global().unchecked_into::<web_sys::DedicatedWorkerGlobalScope>();
    let header = match serde_json::to_string(message) {
        Ok(h) => h,
        Err(e) => return console(&e.to_string()),
    };
    let parts = js_sys::Array::of1(&JsValue::from_str(&header));
    let transfer = js_sys::Array::new();
    if let Some(frames) = frames {
        let array = js_sys::Float64Array::from(&frames[..]);
        transfer.push(&array.buffer());
        parts.push(&array);
    }
    if let Err(e) = scope.post_message_with_transfer(&parts, &transfer) {
        console(&format!("could not post to the page: {e:?}"));
    }
}

/// Loads the bundled model (the page's engine) and tells the page.
#[wasm_bindgen]
pub fn host_init() {
    let t0 = now();
    match ModelEngine::bundled(ComputeDevice::Cpu.device(), &ModelOptions::default()) {
        Ok(engine) => {
            // It lives as long as the worker.
            let engine: &'static ModelEngine = Box::leak(Box::new(engine));
            HOST.with_borrow_mut(|h| *h = Some(Host { engine, lines: Vec::new() }));
            post(&FromWorker::Ready { load_ms: now() - t0 }, None);
        }
        Err(e) => post(&FromWorker::Unavailable { error: e.to_string() }, None),
    }
}

/// A message from the page: its JSON header and the samples beside it, if any.
#[wasm_bindgen]
pub fn host_message(header: String, samples: Option<js_sys::Float32Array>) {
    let message = match serde_json::from_str::<ToWorker>(&header) {
        Ok(m) => m,
        Err(e) => return console(&wire::WireError::from(e).to_string()),
    };
    HOST.with_borrow_mut(|host| {
        let Some(host) = host else {
            if let ToWorker::Start(line) = message {
                post(&FromWorker::failed(line.id, &GestureError::EngineUnavailable("no model".into())), None);
            }
            return;
        };
        match message {
            ToWorker::Start(line) => {
                let id = line.id;
                let samples = samples.map(|s| s.to_vec()).unwrap_or_default();
                let engine = host.engine;
                match line.request(samples).and_then(|r| engine.start(&r)) {
                    Ok(stream) => host.lines.push(HostLine {
                        id,
                        fps: stream.fps(),
                        stream,
                        progress: JobProgress::default(),
                        requested: now(),
                        first_at: None,
                        emitted: 0,
                    }),
                    Err(e) => post(&FromWorker::failed(id, &e), None),
                }
            }
            // The page has forgotten the line: nothing more goes back about it.
            ToWorker::Cancel { id } => host.lines.retain(|l| l.id != id),
        }
    });
}

/// Generates for about `budget_ms` (the update that crosses it finishes), most urgent line
/// first; whether lines are left.
#[wasm_bindgen]
pub fn host_pump(budget_ms: f64) -> bool {
    let start = now();
    HOST.with_borrow_mut(|host| {
        let Some(host) = host else { return false };
        let mut go_on = || now() - start < budget_ms;
        while let Some(i) =
            (0..host.lines.len()).min_by(|&a, &b| host.lines[a].deadline().total_cmp(&host.lines[b].deadline()))
        {
            let line = &mut host.lines[i];
            match line.stream.poll_chunk(&line.progress, &mut go_on) {
                Ok(Poll::Ready(Some(chunk))) => {
                    line.first_at.get_or_insert_with(now);
                    line.emitted += chunk.frames.len();
                    line.fps = chunk.fps;
                    let message = FromWorker::Chunk {
                        id: line.id,
                        total_frames: chunk.total_frames,
                        fps: chunk.fps,
                        frames: chunk.frames.len(),
                        steps_done: line.progress.steps_done.load(std::sync::atomic::Ordering::Relaxed),
                        made_ms: now() - line.requested,
                    };
                    post(&message, Some(wire::encode_frames(&chunk.frames)));
                }
                Ok(Poll::Ready(None)) => {
                    post(&FromWorker::Done { id: line.id }, None);
                    host.lines.swap_remove(i);
                }
                Ok(Poll::Pending) => break,
                Err(e) => {
                    post(&FromWorker::failed(line.id, &e), None);
                    host.lines.swap_remove(i);
                }
            }
            if !go_on() {
                break;
            }
        }
        !host.lines.is_empty()
    })
}
