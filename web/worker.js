// The page's model, off the page's thread: this module worker starts the same wasm as the
// page (its `main` returns at once outside a window), loads the bundled model, and generates
// the lines the page sends, a slice at a time (src/host.rs), going back to its event loop
// between slices so that new lines and cancels come in.

// Milliseconds of generation per slice: a new line or a cancel waits at most about this long.
const SLICE_MS = 15;

// Messages that come while the wasm loads wait for it.
const early = [];
let loaded = false;
let pumping = false;
// A zero-delay turn of the event loop (setTimeout's would be clamped to 4 ms).
const turn = new MessageChannel();

function fail(e) {
  // The wasm trapped (a panic): it cannot be trusted with more lines.
  loaded = false;
  postMessage([JSON.stringify({ kind: "unavailable", error: "the model's worker stopped: " + e })]);
}

function pump() {
  try {
    if (host_pump(SLICE_MS)) turn.port2.postMessage(0); else pumping = false;
  } catch (e) {
    pumping = false;
    fail(e);
  }
}
turn.port1.onmessage = pump;

function take([header, samples]) {
  try {
    host_message(header, samples);
  } catch (e) {
    return fail(e);
  }
  if (!pumping) {
    pumping = true;
    turn.port2.postMessage(0);
  }
}

// Set before anything is awaited, so that no message is missed.
onmessage = (e) => (loaded ? take(e.data) : early.push(e.data));

let host_init, host_message, host_pump;

try {
  // Imported here, after the handler is set (a static import would run first).
  let init;
  ({ default: init, host_init, host_message, host_pump } = await import("./persona_gestor_web.js"));
  await init();
  host_init();
  loaded = true;
  for (const m of early.splice(0)) take(m);
} catch (e) {
  fail(e);
}
