//! The bundled demo checkpoint loads and turns a bundled line into plausible motion: the
//! right length, finite, feet planted, beats near the speech.

use persona_gestor::model::audio::load_wav;
use persona_gestor::model::{CancelToken, GestureModel, SamplerOptions};
use persona_gestor::motion::contact::{ContactConfig, find_legs, skate_report};
use persona_gestor::motion::filter::savgol_smooth;
use persona_gestor::motion::metrics::{beat_align, motion_beats};
use persona_gestor::motion::onset::{OnsetConfig, detect_onsets};
use persona_gestor::motion::{MotionClip, MotionPipeline};

#[test]
fn demo_checkpoint_generates_plausible_motion() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let weights = root.join("assets/demo/persona_gestor_demo.safetensors");
    let model = GestureModel::load(&weights, None, burn::tensor::Device::flex()).expect("demo checkpoint loads");
    let pipe = MotionPipeline::load(&weights.with_extension("pipeline.json")).expect("its pipeline loads");
    let wave = load_wav(&root.join("assets/lines/bram_1.wav")).expect("line");
    let mut out = model.generate(&wave, SamplerOptions::default(), 0, &CancelToken::new()).expect("generate");
    assert_eq!(out.frames, (wave.seconds() * 20.0).round() as usize);
    assert!(out.data.iter().all(|v| v.is_finite() && v.abs() <= 6.0 + 1e-3));
    savgol_smooth(&mut out.data, out.channels, 21, 4);
    let clip = MotionClip::from_features(&pipe, &out.data).expect("decode");
    let poses = clip.to_poses(Default::default());
    let legs = find_legs(&pipe.skeleton).expect("legs");
    let skate = skate_report(&pipe.skeleton, &poses, &legs, 20.0, &ContactConfig::default());
    let pos: Vec<Vec<_>> = poses.iter().map(|p| pipe.skeleton.forward_kinematics(p).positions).collect();
    let ba = beat_align(&detect_onsets(wave.samples(), 16_000, &OnsetConfig::default()), &motion_beats(&pos, 20.0), 0.15);
    println!("skate ratio {:.3}, BeatAlign {ba:.3}", skate.ratio);
    assert!(skate.ratio < 0.2, "feet skate: {}", skate.ratio);
    assert!(ba > 0.3, "BeatAlign {ba}");
}
