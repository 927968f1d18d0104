//! The bundled checkpoint on a real recording it never heard, as the plugin and the command
//! line run it by default (4 steps, the checkpoint's guidance and post-filter, pause settling):
//! it gestures while the speaker talks and settles in the pauses.

use std::path::PathBuf;

use persona_gestor::model::audio::{Waveform, load_wav};
use persona_gestor::model::{GestureGenerator, ModelOptions, SamplerOptions, open_generator_with_student};
use persona_gestor::motion::activity::{ActivityConfig, relative_hand_speeds, responsiveness, speech_activity};
use persona_gestor::motion::cue::LineScript;

/// John F. Kennedy's inaugural address (public domain; `../shared/assets/audio`, or
/// `PERSONA_GESTOR_REAL_SPEECH`): 11 s of oratory in a hall, with 3 s of its own room tone
/// either side, as a game line between two others would have.
fn padded_recording() -> Waveform {
    let path = std::env::var_os("PERSONA_GESTOR_REAL_SPEECH")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/assets/audio/jfk.wav"));
    let speech = load_wav(&path).unwrap_or_else(|e| panic!("{}: {e} (set PERSONA_GESTOR_REAL_SPEECH)", path.display()));
    let x = speech.samples();
    let tone = persona_gestor::voices::build::room_tone(x, 3 * 16_000);
    Waveform::from_samples_16k(tone.iter().chain(x).chain(&tone).copied().collect()).expect("wave")
}

/// Talking / silence ratio and mean hand speed in the settled pauses (m/s).
fn hands(model: &dyn GestureGenerator, wave: &Waveform, settle: bool) -> (f64, f64, usize) {
    let checkpoint = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("assets/demo/persona_gestor_demo.safetensors");
    let pipe =
        persona_gestor::motion::MotionPipeline::load(&checkpoint.with_extension("pipeline.json")).expect("pipeline");
    let steer =
        persona_gestor::line_cues::line_steer(model, Some(&pipe), wave, &LineScript::default(), settle).expect("steer");
    let kind = persona_gestor::eval::ddim(4, model.grid_for_steps(4));
    let mut g = model
        .generate_steered(wave, SamplerOptions::new(kind), 0, &steer, &mut |_| std::ops::ControlFlow::Continue(()))
        .expect("generate");
    let (w, o) = model.default_smoothing().expect("the checkpoint names its post-filter");
    persona_gestor::motion::filter::savgol_smooth(&mut g.data, pipe.dim(), w, o);
    let clip = persona_gestor::motion::MotionClip::from_features(&pipe, &g.data).expect("clip");
    let s = &pipe.skeleton;
    let pos: Vec<_> = clip.to_poses(Default::default()).iter().map(|p| s.forward_kinematics(p).positions).collect();
    let hands = [s.index("LeftHand").expect("left"), s.index("RightHand").expect("right")];
    let v = relative_hand_speeds(&pos, &hands, s.index("Hips").unwrap_or(0), 20.0);
    let activity = speech_activity(wave.samples(), 16_000, 20.0, v.len(), &ActivityConfig::default());
    let r = responsiveness(&v, &activity, 20.0);
    (r.ratio(), r.silence, r.silent_frames)
}

#[test]
fn the_bundled_checkpoint_follows_a_real_recording() {
    let checkpoint = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("assets/demo/persona_gestor_demo.safetensors");
    let model = open_generator_with_student(&checkpoint, None, burn::tensor::Device::flex(), &ModelOptions::default())
        .expect("bundled checkpoint");
    let wave = padded_recording();
    let (ratio, silence, silent) = hands(model.as_ref(), &wave, true);
    assert!(silent >= 60, "the room tone reads as silence: {silent} frames");
    // Measured: ratio 2.16, 0.057 m/s in the pauses; without settling 0.90 and 0.135 m/s.
    assert!(
        ratio >= 1.6 && silence <= 0.075,
        "the hands must follow the speech: ratio {ratio:.2}, silence {silence:.3} m/s"
    );
    // The test can fail: the same network left alone in the pauses keeps moving its hands.
    let (ratio, silence, _) = hands(model.as_ref(), &wave, false);
    assert!(ratio < 1.6 && silence > 0.075, "unsettled: ratio {ratio:.2}, silence {silence:.3} m/s");
}
