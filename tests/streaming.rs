//! Streaming with the bundled demo model: the chunks of a line are exactly the offline clip,
//! and `persona-gestor generate --stream` writes exactly what it writes without `--stream`.

use std::ops::ControlFlow;
use std::path::Path;

use persona_gestor::model::audio::load_wav;
use persona_gestor::model::sampler::SamplerKind;
use persona_gestor::model::schedule::TimestepGrid;
use persona_gestor::model::{ChunkPlan, GestureGenerator, GestureModel, SamplerOptions, SmoothedStream};

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

#[test]
fn demo_lines_stream_to_exactly_the_offline_clip() {
    let model = GestureModel::load(
        &root().join("assets/demo/persona_gestor_demo.safetensors"),
        None,
        burn::tensor::Device::flex(),
    )
    .expect("demo");
    let wave = load_wav(root().join("assets/lines/mira_2.wav")).expect("line");
    for steps in [10, 20] {
        let options = SamplerOptions::new(SamplerKind::Ddim { steps, eta: 0.0, grid: TimestepGrid::Trailing });
        let mut whole = model.generate_with(&wave, options, 5, &mut |_| ControlFlow::Continue(())).expect("offline");
        let (w, o) = model.default_smoothing().expect("the demo checkpoint names a post-filter");
        persona_gestor::motion::filter::savgol_smooth(&mut whole.data, whole.channels, w, o);
        let mut stream = SmoothedStream::new(
            model.stream(&wave, options, 5).expect("stream"),
            whole.channels,
            Some((w, o)),
            ChunkPlan::default(),
        );
        let (mut data, mut sizes) = (Vec::new(), Vec::new());
        while let Some(chunk) = stream.next_chunk(&mut |_| ControlFlow::Continue(())).expect("chunk") {
            sizes.push(chunk.frames);
            data.extend(chunk.data);
        }
        assert_eq!(&sizes[..3], &[10, 20, 40], "DDIM-{steps}: chunk sizes {sizes:?}");
        assert_eq!(sizes.iter().sum::<usize>(), whole.frames);
        // The CPU backend computes every frame with the same products either way: bit-identical.
        assert_eq!(data, whole.data, "DDIM-{steps}");
    }
}

#[test]
fn generate_stream_writes_the_same_file() {
    let dir = std::env::temp_dir().join(format!("pg-stream-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("tmp");
    let run = |stream: bool, out: &Path| {
        let mut cmd = std::process::Command::new(env!("CARGO_BIN_EXE_persona-gestor"));
        cmd.arg("generate")
            .arg(root().join("assets/lines/greeting.wav"))
            .args(["--steps", "10", "--seed", "3", "--out"])
            .arg(out);
        if stream {
            cmd.arg("--stream");
        }
        let res = cmd.output().expect("run the CLI");
        assert!(res.status.success(), "{}", String::from_utf8_lossy(&res.stderr));
        String::from_utf8_lossy(&res.stderr).into_owned()
    };
    for ext in ["bvh", "csv"] {
        let (a, b) = (dir.join(format!("whole.{ext}")), dir.join(format!("streamed.{ext}")));
        run(false, &a);
        let log = run(true, &b);
        assert_eq!(std::fs::read(&a).expect("whole"), std::fs::read(&b).expect("streamed"), "{ext}");
        assert!(log.contains("chunk 0: frames 0..10 after ") && log.contains("chunk 1: frames 10..30 after "), "{log}");
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn zero_steps_are_refused_before_any_work() {
    let wav = root().join("assets/lines/greeting.wav");
    for args in [
        vec!["generate".as_ref(), wav.as_os_str(), "--steps".as_ref(), "0".as_ref()],
        vec!["bake".as_ref(), wav.as_os_str(), "--steps".as_ref(), "0".as_ref()],
    ] {
        let res =
            std::process::Command::new(env!("CARGO_BIN_EXE_persona-gestor")).args(&args).output().expect("run the CLI");
        let err = String::from_utf8_lossy(&res.stderr);
        assert_eq!(res.status.code(), Some(2), "{args:?}: {err}");
        assert!(err.contains("at least 1"), "{err}");
        assert!(res.stdout.is_empty(), "{args:?} wrote output");
    }
}
