//! What the page and the app hand each other: the page's query string, the WAV files a user
//! picks or drops (the page's script calls [`speak_wav`]), and the page's clock. Natively the
//! same calls read the command line and dropped files, so the app runs the same way in a
//! window.

use std::sync::Mutex;

/// WAV files waiting to be spoken: (file name, bytes).
static SPOKEN: Mutex<Vec<(String, Vec<u8>)>> = Mutex::new(Vec::new());

/// Queues a WAV file to be spoken by the NPC chosen in the panel (the page's file picker and
/// drop zone call it with the file's bytes).
#[cfg_attr(target_arch = "wasm32", wasm_bindgen::prelude::wasm_bindgen)]
pub fn speak_wav(name: String, bytes: Vec<u8>) {
    if let Ok(mut queue) = SPOKEN.lock() {
        queue.push((name, bytes));
    }
}

/// The files queued since the last call.
pub fn take_spoken() -> Vec<(String, Vec<u8>)> {
    SPOKEN.lock().map(|mut q| std::mem::take(&mut *q)).unwrap_or_default()
}

/// Whether the page was opened as a smoke run (`index.html?smoke=1`; natively `--smoke`):
/// an NPC speaks as soon as the engine is ready.
pub fn smoke() -> bool {
    #[cfg(target_arch = "wasm32")]
    {
        web_sys::window()
            .and_then(|w| w.location().search().ok())
            .is_some_and(|q| q.trim_start_matches('?').split('&').any(|kv| kv == "smoke=1"))
    }
    #[cfg(not(target_arch = "wasm32"))]
    {
        std::env::args().any(|a| a == "--smoke")
    }
}

/// Milliseconds since the page started loading (natively: since the first call).
pub fn now_ms() -> f64 {
    #[cfg(target_arch = "wasm32")]
    {
        web_sys::window().and_then(|w| w.performance()).map_or(0.0, |p| p.now())
    }
    #[cfg(not(target_arch = "wasm32"))]
    {
        static START: std::sync::OnceLock<std::time::Instant> = std::sync::OnceLock::new();
        START.get_or_init(std::time::Instant::now).elapsed().as_secs_f64() * 1e3
    }
}
