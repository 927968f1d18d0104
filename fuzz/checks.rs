//! What each fuzz target does with its input, shared by the libFuzzer targets and by the
//! stable replay of their regression inputs (`tests/fuzz_regressions.rs`): run the loader the
//! game runs, and on success the next stage, checking the invariants a caller relies on. Any
//! panic (or abort) is a finding.

use persona_gestor_model::audio::{AudioLimits, decode_wav_pcm_limited};
use persona_gestor_model::net::{PersonaGestorConfig, PersonaGestorNet};
use persona_gestor_model::weights::{parse_safetensors, read_torch};
use persona_gestor_motion::bake::BakeManifest;
use persona_gestor_motion::{Bvh, MotionClip, MotionPipeline};

/// WAV bytes → PCM (the plugin's `DialogueClip` and the CLI's input) → 16 kHz model input.
pub fn wav(data: &[u8]) {
    // Short caps keep every execution fast; the checks are the same at any cap.
    let limits = AudioLimits { max_seconds: 2.0, ..AudioLimits::default() };
    let Ok(pcm) = decode_wav_pcm_limited(std::io::Cursor::new(data), &limits) else { return };
    assert!(pcm.channels >= 1 && pcm.interleaved.len() % pcm.channels == 0 && !pcm.interleaved.is_empty());
    assert!(pcm.seconds() <= limits.max_seconds + 1e-9);
    if let Ok(wave) = pcm.to_waveform() {
        assert!(wave.samples().iter().all(|v| v.is_finite()));
    }
}

/// WAV bytes → the plugin's `DialogueClip` (what its asset loader makes: the caps, the
/// original samples, the model input) → the audio engine's frames.
pub fn dialogue_clip(data: &[u8]) {
    let limits = AudioLimits { max_seconds: 2.0, ..AudioLimits::default() };
    let Ok(clip) = bevy_persona_gestor::DialogueClip::from_wav_bytes_limited(data, &limits) else { return };
    assert!(clip.seconds() <= limits.max_seconds + 1e-9);
    let frames = clip.playable();
    assert_eq!(frames.len(), clip.pcm.interleaved.len() / clip.pcm.channels);
    assert!(frames.iter().all(|f| f.left.is_finite() && f.right.is_finite()));
}

/// BVH text → hierarchy and frames → poses → a playable clip, and an exact re-read.
pub fn bvh(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else { return };
    let Ok(bvh) = Bvh::parse(text) else { return };
    let poses = bvh.poses();
    assert_eq!(poses.len(), bvh.frames.len());
    let clip = MotionClip::from_poses(bvh.skeleton.clone(), &poses, bvh.fps());
    assert_eq!(clip.len(), poses.len());
    let again = Bvh::parse(&bvh.to_text()).expect("what we write reads back");
    assert_eq!((again.skeleton.len(), again.frames.len()), (bvh.skeleton.len(), bvh.frames.len()));
}

/// The config of the smallest network, for loading fuzzed weights against.
fn tiny_config() -> String {
    serde_json::to_string(&PersonaGestorConfig::preset("tiny", 6).expect("tiny preset")).expect("config json")
}

/// safetensors bytes → tensors → a network (every missing or mis-shaped tensor is an error).
pub fn safetensors(data: &[u8]) {
    let Ok((tensors, _)) = parse_safetensors(data) else { return };
    for t in tensors.values() {
        assert_eq!(t.shape.iter().product::<usize>(), t.data.len());
    }
    let device = burn::tensor::Device::flex();
    let _ = PersonaGestorNet::from_bytes(data.to_vec(), &tiny_config(), "fuzz", &device);
}

/// PyTorch checkpoint bytes (zip, legacy or TAR `torch.save`) → tensors.
pub fn torch(data: &[u8]) {
    let path = std::env::temp_dir().join(format!("pg-fuzz-{}.ckpt", std::process::id()));
    if std::fs::write(&path, data).is_err() {
        return;
    }
    if let Ok(tensors) = read_torch(&path) {
        for t in tensors.values() {
            assert_eq!(t.shape.iter().product::<usize>(), t.data.len());
        }
    }
}

/// JSON the game and the CLI read: a motion pipeline (then decoding a frame through it), a
/// network config, a bake manifest.
pub fn json(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else { return };
    if let Ok(p) = MotionPipeline::from_json(text)
        && p.validate().is_ok()
        && p.dim() > 0
        && p.dim() < 4096
    {
        let frame = vec![0.0f32; p.dim()];
        if let Ok(poses) = p.inverse(&frame, Default::default()) {
            assert_eq!(poses.len(), 1);
        }
    }
    if let Ok(cfg) = serde_json::from_str::<PersonaGestorConfig>(text) {
        let _ = cfg.validate();
    }
    let _ = BakeManifest::from_json(text);
}
