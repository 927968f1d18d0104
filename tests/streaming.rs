//! Streaming with the bundled demo model: the chunks of a line are exactly the offline clip,
//! and `persona-gestor generate --stream` writes exactly what it writes without `--stream`.

use std::ops::ControlFlow;
use std::path::Path;

use persona_gestor::model::audio::load_wav;
use persona_gestor::model::sampler::SamplerKind;
use persona_gestor::model::schedule::TimestepGrid;
use persona_gestor::model::{
    ChunkPlan, GestureGenerator, GestureModel, ModelOptions, SamplerOptions, SmoothedStream,
    open_generator_with_student,
};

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

/// The line's smoothed clip offline and in the chunks of `plan`.
fn offline_and_streamed(
    model: &dyn GestureGenerator,
    wave: &persona_gestor::model::audio::Waveform,
    options: SamplerOptions,
    plan: ChunkPlan,
) -> (Vec<f32>, Vec<f32>, Vec<usize>) {
    let smoothing = model.default_smoothing();
    let mut whole = model.generate_with(wave, options, 11, &mut |_| ControlFlow::Continue(())).expect("offline");
    if let Some((w, o)) = smoothing {
        persona_gestor::motion::filter::savgol_smooth(&mut whole.data, whole.channels, w, o);
    }
    let mut stream =
        SmoothedStream::new(model.stream(wave, options, 11).expect("stream"), whole.channels, smoothing, plan);
    let (mut data, mut sizes) = (Vec::new(), Vec::new());
    while let Some(chunk) = stream.next_chunk(&mut |_| ControlFlow::Continue(())).expect("chunk") {
        sizes.push(chunk.frames);
        data.extend(chunk.data);
    }
    (whole.data, data, sizes)
}

/// What the plugin runs by default (the checkpoint's 4 guided steps on its own grid) and its
/// 2-step student, on a line longer than the 120-frame attention context (greeting: 149
/// frames), deterministic and not: every chunking gives the offline clip's bits.
#[test]
fn the_shipped_configurations_stream_bit_exactly_past_the_attention_context() {
    let demo = root().join("assets/demo/persona_gestor_demo.safetensors");
    let device = burn::tensor::Device::flex();
    let model = open_generator_with_student(&demo, None, device.clone(), &ModelOptions::default()).expect("demo");
    let wave = load_wav(root().join("assets/lines/greeting.wav")).expect("line");
    let plans = [ChunkPlan::default(), ChunkPlan { first: 1, max: 7 }, ChunkPlan { first: 37, max: 200 }];
    let mut four = None;
    for (steps, eta) in [(4, 0.0), (4, 0.7), (2, 0.0)] {
        let options = SamplerOptions::new(SamplerKind::Ddim { steps, eta, grid: model.grid_for_steps(steps) });
        for plan in plans {
            let (whole, streamed, sizes) = offline_and_streamed(model.as_ref(), &wave, options, plan);
            assert_eq!(whole.len(), 149 * model.motion_channels(), "the line outlasts the context");
            assert!(sizes.len() > 1 || plan.first >= 149, "{plan:?} streamed in {sizes:?}");
            assert!(whole.iter().all(|v| v.is_finite()));
            assert_eq!(streamed, whole, "DDIM-{steps}, η {eta}, {plan:?}: chunks {sizes:?}");
            if (steps, eta, plan.first) == (4, 0.0, 1) {
                four = Some(streamed);
            }
        }
    }
    // An independent path: burn's operations instead of the CPU kernels, offline, against the
    // CPU path streamed a frame, then 2, 4, 7 at a time. They differ by rounding only; a chunk
    // that started from the wrong frame, or a cache that kept the wrong keys, moves frames by
    // the motion's own scale.
    let four = four.expect("DDIM-4 ran");
    let reference = open_generator_with_student(
        &demo,
        None,
        device,
        &ModelOptions { cpu_kernels: false, ..ModelOptions::default() },
    )
    .expect("demo on burn's operations");
    let options = SamplerOptions::new(SamplerKind::Ddim { steps: 4, eta: 0.0, grid: reference.grid_for_steps(4) });
    let (burn, streamed, _) = offline_and_streamed(reference.as_ref(), &wave, options, ChunkPlan::default());
    assert_eq!(streamed, burn, "burn's path streams exactly too");
    let scale = four.iter().fold(0.0f32, |m, v| m.max(v.abs()));
    let diff = four
        .iter()
        .zip(&burn)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, |m, d| if d.is_nan() || m.is_nan() { f32::NAN } else { m.max(d) });
    assert!(diff <= BURN_BOUND * scale, "the CPU path is {diff} from burn's (scale {scale})");
}

/// How far the CPU kernels' DDIM-4 clip of the greeting may lie from burn's, relative to the
/// clip's largest value: 1.3e-6 measured (4.5e-6 of 3.38), so 1e-4 leaves 75× for rounding
/// elsewhere and still sees a 0.03 % error.
const BURN_BOUND: f32 = 1e-4;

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
