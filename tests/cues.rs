//! Script cues on the bundled model: blended inside the sampler, frames before a cue's window
//! bit-identical to the uncued line, the constrained joints at the key pose at the apex,
//! streamed exactly, deterministic.

use std::ops::ControlFlow;
use std::path::Path;

use persona_gestor::model::audio::{Waveform, load_wav};
use persona_gestor::model::sampler::SamplerKind;
use persona_gestor::model::steering::{Steer, SteerMode};
use persona_gestor::model::{
    ChunkPlan, GestureGenerator, ModelOptions, SamplerOptions, SmoothedStream, open_generator_with_student,
};
use persona_gestor::motion::cue::{Cue, CueKind, Hand};
use persona_gestor::motion::filter::savgol_smooth;
use persona_gestor::motion::{MotionPipeline, Quat};

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

struct Demo {
    model: Box<dyn GestureGenerator>,
    pipeline: MotionPipeline,
    wave: Waveform,
}

fn demo() -> Demo {
    let weights = root().join("assets/demo/persona_gestor_demo.safetensors");
    let model = open_generator_with_student(&weights, None, burn::tensor::Device::flex(), &ModelOptions::default())
        .expect("bundled checkpoint");
    let pipeline =
        MotionPipeline::load(&root().join("assets/demo/persona_gestor_demo.pipeline.json")).expect("pipeline");
    // greeting.wav: 149 frames, past the 120-frame attention context.
    let wave = load_wav(root().join("assets/lines/greeting.wav")).expect("line");
    Demo { model, pipeline, wave }
}

/// The plugin's default: the checkpoint's 4 steps on its grid (its guidance), or 2 (the
/// distilled student).
fn options(model: &dyn GestureGenerator, steps: usize) -> SamplerOptions {
    SamplerOptions::new(SamplerKind::Ddim { steps, eta: 0.0, grid: model.grid_for_steps(steps) })
}

/// Raw features of the line, streamed in chunks of `chunk` frames.
fn raw(d: &Demo, options: SamplerOptions, steer: &Steer, chunk: usize) -> Vec<f32> {
    let mut s = d.model.stream_steered(&d.wave, options, 3, steer).expect("stream");
    let mut out = Vec::new();
    while !s.is_done() {
        out.extend(s.next_chunk(chunk, &mut |_| ControlFlow::Continue(())).expect("chunk").data);
    }
    out
}

fn frames(d: &Demo) -> usize {
    d.model.frames_for_wave(&d.wave)
}

#[test]
fn frames_before_a_cue_window_are_bit_identical_to_the_uncued_line() {
    let d = demo();
    let dim = d.model.motion_channels();
    let n = frames(&d);
    let cue = Cue::new(CueKind::Point, 5.0).with_hand(Hand::Right).with_target([0.3, 0.1, 1.0]);
    let steer = Steer::from_cues(&d.pipeline, &[cue], n, None).expect("cue");
    let first = steer.first_active().expect("active");
    for steps in [4, 2] {
        let o = options(d.model.as_ref(), steps);
        let plain = raw(&d, o, &Steer::default(), 400);
        let cued = raw(&d, o, &steer, 400);
        // ε̂ at frame f reads x_k up to f + 1 (the encoder's k = 3): S steps reach S frames back.
        let unchanged = first - steps;
        assert_eq!(plain[..unchanged * dim], cued[..unchanged * dim], "{steps} steps: frames before {unchanged}");
        assert_ne!(plain[first * dim..], cued[first * dim..], "{steps} steps: the cue changes its window");
        // After the post-filter (Savitzky–Golay, half a window more), as the plugin plays it.
        let (w, order) = d.model.default_smoothing().expect("post-filter");
        let (mut a, mut b) = (plain, cued);
        savgol_smooth(&mut a, dim, w, order);
        savgol_smooth(&mut b, dim, w, order);
        let unchanged = unchanged - w / 2;
        assert_eq!(a[..unchanged * dim], b[..unchanged * dim], "{steps} steps, smoothed: before {unchanged}");
    }
}

/// The local rotation of `joint` in a row of features.
fn joint_rotation(p: &MotionPipeline, row: &[f32], joint: &str) -> Quat {
    let j = p.skeleton.index(joint).expect("joint");
    let k = p.selected.iter().position(|&x| x == j).expect("a feature joint");
    p.decode_row(row).1[k - 1]
}

#[test]
fn the_constrained_joints_reach_the_key_pose_at_the_apex() {
    let d = demo();
    let dim = d.model.motion_channels();
    let n = frames(&d);
    let fps = d.model.fps();
    let (w, order) = d.model.default_smoothing().expect("post-filter");
    for mode in [SteerMode::Estimate, SteerMode::Replace] {
        for cue in [
            Cue::new(CueKind::Point, 3.0).with_hand(Hand::Right).with_target([-0.4, 0.2, 1.0]),
            Cue::new(CueKind::Point, 4.0).with_hand(Hand::Left).with_target([0.6, 0.0, 1.0]),
            Cue::new(CueKind::OpenPalms, 2.5),
            Cue::new(CueKind::Shrug, 5.0),
        ] {
            let mut steer = Steer::from_cues(&d.pipeline, std::slice::from_ref(&cue), n, None).expect("cue");
            steer.mode = mode;
            let mut data = raw(&d, options(d.model.as_ref(), 4), &steer, 400);
            savgol_smooth(&mut data, dim, w, order);
            let apex = (cue.seconds(None).expect("seconds") * fps).round() as usize;
            let row = &data[apex * dim..(apex + 1) * dim];
            let plain = raw(&d, options(d.model.as_ref(), 4), &Steer::default(), 400);
            let plain_row = &plain[apex * dim..(apex + 1) * dim];
            for (name, key) in cue.key_pose(0.0) {
                if !name.contains("Arm") {
                    continue;
                }
                let got = joint_rotation(&d.pipeline, row, &name).angle_to(key);
                let before = joint_rotation(&d.pipeline, plain_row, &name).angle_to(key);
                // Within 3° of the key pose through the post-filter, from tens of degrees away.
                assert!(
                    got < 0.05,
                    "{mode:?} {:?} {name}: {got:.3} rad from the key pose (uncued {before:.3})",
                    cue.kind
                );
                assert!(
                    before > 0.15,
                    "{mode:?} {:?} {name}: the uncued line is already there ({before:.3})",
                    cue.kind
                );
            }
        }
    }
}

#[test]
fn cued_lines_stream_exactly_and_deterministically() {
    let d = demo();
    let n = frames(&d);
    let cues = [Cue::new(CueKind::Wave, 1.5), Cue::new(CueKind::Nod, 4.0), Cue::new(CueKind::HeadShake, 4.5)];
    let steer = Steer::from_cues(&d.pipeline, &cues, n, None).expect("cues");
    let o = options(d.model.as_ref(), 4);
    let whole = raw(&d, o, &steer, 400);
    assert_eq!(raw(&d, o, &steer, 7), whole, "7-frame chunks");
    assert_eq!(raw(&d, o, &steer, 400), whole, "a second run");
    // Through the plugin's smoothed stream and its chunk plan: the offline clip, smoothed.
    let dim = d.model.motion_channels();
    let smoothing = d.model.default_smoothing();
    let mut stream = SmoothedStream::new(
        d.model.stream_steered(&d.wave, o, 3, &steer).expect("stream"),
        dim,
        smoothing,
        ChunkPlan::default(),
    );
    let mut streamed = Vec::new();
    while let Some(chunk) = stream.next_chunk(&mut |_| ControlFlow::Continue(())).expect("chunk") {
        streamed.extend(chunk.data);
    }
    let mut offline = whole;
    if let Some((w, order)) = smoothing {
        savgol_smooth(&mut offline, dim, w, order);
    }
    assert_eq!(streamed, offline);
    // Every value finite.
    assert!(streamed.iter().all(|v| v.is_finite()));
}

#[test]
fn steering_that_does_not_fit_the_line_is_refused() {
    let d = demo();
    let n = frames(&d);
    let o = options(d.model.as_ref(), 4);
    let mut steer = Steer::from_cues(&d.pipeline, &[Cue::new(CueKind::Nod, 1.0)], n, None).expect("cue");
    steer.spans[0].start = n;
    assert!(d.model.stream_steered(&d.wave, o, 3, &steer).is_err(), "a span past the line");
    let mut steer = Steer::from_cues(&d.pipeline, &[Cue::new(CueKind::Nod, 1.0)], n, None).expect("cue");
    if let Some(last) = steer.spans[0].channels.last_mut() {
        *last = d.model.motion_channels();
    }
    assert!(d.model.stream_steered(&d.wave, o, 3, &steer).is_err(), "a channel past the features");
    assert!(Steer::from_cues(&d.pipeline, &[Cue::new(CueKind::Nod, 60.0)], n, None).is_err(), "past the end");
}
