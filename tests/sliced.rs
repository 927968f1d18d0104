//! Generation in slices of a denoising step (what a page's main thread, or one core, runs
//! between frames): every chunk is bit for bit the unsliced one, and a chunk takes exactly
//! one slice per step.

use std::ops::ControlFlow;
use std::path::Path;

use persona_gestor::model::audio::load_wav;
use persona_gestor::model::sampler::SamplerKind;
use persona_gestor::model::{GestureGenerator, GestureModel, SamplerOptions};

#[test]
fn a_line_generated_a_step_at_a_time_is_the_line_generated_in_chunks() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let model = GestureModel::load(
        &root.join("assets/demo/persona_gestor_demo.safetensors"),
        None,
        burn::tensor::Device::flex(),
    )
    .expect("bundled checkpoint");
    let wave = load_wav(root.join("assets/lines/greeting.wav")).expect("line");
    let steps = 4;
    let options = SamplerOptions::new(SamplerKind::Ddim { steps, eta: 0.7, grid: model.grid_for_steps(steps) });
    let mut go = |_: &persona_gestor::model::sampler::StepEvent<'_>| ControlFlow::Continue(());
    let mut whole = model.stream_batch(&[(&wave, 9)], options).expect("stream");
    let mut sliced = model.stream_batch(&[(&wave, 9)], options).expect("stream");
    let (mut a, mut b) = (Vec::new(), Vec::new());
    for chunk in [10, 37, 80, 400] {
        if whole.emitted() >= whole.frames() {
            break;
        }
        a.extend(whole.next_chunk(chunk, &mut go).expect("chunk").remove(0).data);
        // Out of time after every update: one step per call.
        let mut calls = 0;
        let out = loop {
            calls += 1;
            if let Some(out) = sliced.next_chunk_sliced(chunk, &mut go, &mut || false).expect("slice") {
                break out;
            }
        };
        assert_eq!(calls, steps, "a {chunk}-frame chunk in one slice per step");
        b.extend(out.into_iter().next().expect("one line").data);
    }
    assert_eq!(sliced.emitted(), whole.emitted());
    assert!(!a.is_empty() && a == b, "sliced and whole chunks differ");
}
