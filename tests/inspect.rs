//! `persona-gestor inspect`: what good assets are, and the loader's typed error for bad ones,
//! with a non-zero exit when any file fails.

use std::path::Path;
use std::process::Command;

fn inspect(files: &[&Path]) -> (bool, String) {
    let out =
        Command::new(env!("CARGO_BIN_EXE_persona-gestor")).arg("inspect").args(files).output().expect("run the CLI");
    (out.status.success(), String::from_utf8_lossy(&out.stdout).into_owned())
}

#[test]
fn inspect_describes_good_assets_and_names_what_is_wrong_with_bad_ones() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let line = root.join("assets/lines/greeting.wav");
    let ckpt = root.join("assets/demo/persona_gestor_demo.safetensors");
    let pipe = root.join("assets/demo/persona_gestor_demo.pipeline.json");
    let (ok, text) = inspect(&[&line, &ckpt, &pipe]);
    assert!(ok, "{text}");
    assert!(text.contains("sample rate: 22050 Hz") && text.contains("duration: 7.448 s"), "{text}");
    assert!(
        text.contains("parameters: 4096471")
            && text.contains("loads: yes: 71 features at 20 fps")
            && text.contains("53 joints, matches"),
        "{text}"
    );
    assert!(text.contains("kind: motion pipeline") && text.contains("features: 71"), "{text}");

    let dir = std::env::temp_dir().join(format!("pg-inspect-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("tmp");
    // 16 samples that claim to be at 1 Hz.
    let spec =
        hound::WavSpec { channels: 1, sample_rate: 1, bits_per_sample: 16, sample_format: hound::SampleFormat::Int };
    let slow = dir.join("one_hz.wav");
    let mut w = hound::WavWriter::create(&slow, spec).expect("wav");
    (0..16).for_each(|_| w.write_sample(1000i16).expect("sample"));
    w.finalize().expect("finalize");
    // A BVH nested deeper than any skeleton.
    let deep = dir.join("deep.bvh");
    let mut t = String::from("HIERARCHY\nROOT J0\n{\nOFFSET 0 0 0\nCHANNELS 0\n");
    (1..5000).for_each(|i| t.push_str(&format!("JOINT J{i}\n{{\nOFFSET 0 1 0\nCHANNELS 0\n")));
    t.push_str(&"}\n".repeat(5000));
    t.push_str("MOTION\nFrames: 1\nFrame Time: 0.05\n\n");
    std::fs::write(&deep, t).expect("bvh");
    // Weights that are not a checkpoint.
    let junk = dir.join("junk.safetensors");
    std::fs::write(&junk, b"\xff\xff\xff\xff\xff\xff\xff\x7fjunk").expect("junk");
    let (ok, text) = inspect(&[&line, &slow, &deep, &junk]);
    assert!(!ok, "a failing file makes the exit status non-zero");
    assert!(text.contains("greeting.wav: ok"), "{text}");
    assert!(
        text.contains("one_hz.wav: FAILED") && text.contains("sample rate 1 Hz is outside 4000..=384000 Hz"),
        "{text}"
    );
    assert!(
        text.contains("deep.bvh: FAILED") && text.contains("nesting depth: 257 is over the limit of 256"),
        "{text}"
    );
    assert!(text.contains("junk.safetensors: FAILED"), "{text}");
    std::fs::remove_dir_all(&dir).ok();
}
