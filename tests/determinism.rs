//! The same line, seed and settings give the same clip, byte for byte: whatever the number of
//! threads the maths runs on, streamed or not, and from `generate` or from `bake`.

use std::path::{Path, PathBuf};
use std::process::Command;

fn cli(args: &[&std::ffi::OsStr], threads: Option<usize>) {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_persona-gestor"));
    cmd.args(args);
    if let Some(n) = threads {
        cmd.env("RAYON_NUM_THREADS", n.to_string());
    }
    let out = cmd.output().expect("run the CLI");
    assert!(out.status.success(), "{args:?}: {}", String::from_utf8_lossy(&out.stderr));
}

#[test]
fn a_line_is_the_same_clip_across_threads_streaming_and_the_bake() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let dir = std::env::temp_dir().join(format!("pg-determinism-{}", std::process::id()));
    std::fs::create_dir_all(dir.join("lines")).expect("tmp");
    let wav = dir.join("lines/mira_2.wav");
    std::fs::copy(root.join("assets/lines/mira_2.wav"), &wav).expect("copy");
    let generate = |name: &str, threads: Option<usize>, extra: &[&str]| -> PathBuf {
        let out = dir.join(name);
        let mut args: Vec<&std::ffi::OsStr> = vec![
            "generate".as_ref(),
            wav.as_os_str(),
            "--steps".as_ref(),
            "6".as_ref(),
            "--eta".as_ref(),
            "0.5".as_ref(),
            "--seed".as_ref(),
            "11".as_ref(),
            "--out".as_ref(),
            out.as_os_str(),
        ];
        args.extend(extra.iter().map(std::ffi::OsStr::new));
        cli(&args, threads);
        out
    };
    let read = |p: &Path| std::fs::read(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    let one = read(&generate("t1.bvh", Some(1), &[]));
    for n in [2, 4] {
        assert!(read(&generate(&format!("t{n}.bvh"), Some(n), &[])) == one, "{n} threads give another clip than 1");
    }
    assert!(read(&generate("streamed.bvh", Some(2), &["--stream"])) == one, "the streamed clip differs");

    // The bake of the same line with the same seed and settings writes the same BVH.
    let list = dir.join("lines.json");
    std::fs::write(&list, r#"[{"path": "lines/mira_2.wav", "seed": 11, "steps": 6}]"#).expect("list");
    let out = dir.join("bake");
    cli(
        &["bake".as_ref(), list.as_os_str(), "--eta".as_ref(), "0.5".as_ref(), "--out".as_ref(), out.as_os_str()],
        None,
    );
    assert!(read(&out.join("lines/mira_2.bvh")) == one, "the bake's BVH differs from generate's");
    std::fs::remove_dir_all(&dir).ok();
}

/// The clips the plugin plays for `wavs`, all asked at once, on `threads` worker threads (or
/// sliced on the main thread), and the fewest frames a line spent generating before it played.
fn plugin_run(
    wavs: &[PathBuf],
    threads: usize,
    generation: bevy_persona_gestor::Generation,
) -> (Vec<persona_gestor::motion::MotionClip>, usize) {
    use bevy::prelude::*;
    use bevy::time::TimeUpdateStrategy;
    use bevy_persona_gestor::prelude::*;
    let settings = GestureSettings {
        ddim_steps: 6,
        eta: 0.5,
        seed_policy: SeedPolicy::Fixed(11),
        max_concurrent_jobs: wavs.len(),
        ..GestureSettings::default()
    };
    let mut app = App::new();
    app.add_plugins((MinimalPlugins, TransformPlugin))
        .insert_resource(TimeUpdateStrategy::ManualDuration(std::time::Duration::from_millis(1)))
        .add_plugins(
            PersonaGestorPlugins::default()
                .with_audio(AudioBackendChoice::Mock)
                .with_settings(settings)
                .with_worker_threads(threads)
                .with_generation(generation),
        );
    let skeleton = persona_gestor::motion::Skeleton::canonical_humanoid(true);
    let speakers: Vec<Entity> = wavs
        .iter()
        .map(|wav| {
            let speaker = app.world_mut().spawn((Speaker::default(), Transform::default())).id();
            let mut bones: Vec<Entity> = Vec::new();
            for j in &skeleton.joints {
                let parent = j.parent.map_or(speaker, |p| bones[p]);
                bones.push(
                    app.world_mut().spawn((Name::new(j.name.clone()), Transform::default(), ChildOf(parent))).id(),
                );
            }
            let clip = DialogueClip::from_wav_bytes(&std::fs::read(wav).expect("wav")).expect("clip");
            app.world_mut()
                .write_message(DialogueRequest::new(speaker, DialogueLine::ready(std::sync::Arc::new(clip))));
            speaker
        })
        .collect();
    let mut generating = vec![0usize; speakers.len()];
    // Bounded in wall time, not frames: the workers run on their own threads, so a bound in
    // frames would be a bet on the machine's speed (the lines take seconds; five minutes is a hang).
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(300);
    while std::time::Instant::now() < deadline {
        app.update();
        for (n, &s) in generating.iter_mut().zip(&speakers) {
            if let Some(SpeakerState::Generating { .. }) = app.world().get::<SpeakerState>(s) {
                *n += 1;
            }
        }
        let done: Vec<_> = speakers
            .iter()
            .filter_map(|&s| match app.world().get::<SpeakerState>(s) {
                Some(SpeakerState::Playing(p)) if p.is_complete() => Some(p.clip().clone()),
                _ => None,
            })
            .collect();
        if done.len() == speakers.len() {
            return (done, generating.into_iter().min().unwrap_or(0));
        }
        std::thread::sleep(std::time::Duration::from_millis(1));
    }
    panic!("the lines never finished generating with {threads} threads ({generation:?})");
}

fn plugin_clips(wavs: &[PathBuf], threads: usize) -> Vec<persona_gestor::motion::MotionClip> {
    plugin_run(wavs, threads, bevy_persona_gestor::Generation::Workers).0
}

/// Whether two clips have the same rotations and root velocities, bit for bit.
fn same_clip(a: &persona_gestor::motion::MotionClip, b: &persona_gestor::motion::MotionClip) -> bool {
    a.frames.len() == b.frames.len()
        && a.frames.iter().zip(&b.frames).all(|(a, b)| a.rotations == b.rotations && a.velocity == b.velocity)
}

#[test]
fn lines_sliced_on_the_main_thread_are_the_lines_its_workers_make() {
    use bevy_persona_gestor::Generation;
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let lines = four_lines(root);
    let workers = plugin_clips(&lines, 1);
    // No time at all: one denoising update a frame, so the first chunk (6 steps, the four
    // lines in one batch) takes at least 6 frames of generating. With a budget it is the same
    // work in however many frames the machine's speed gives.
    for budget in [std::time::Duration::ZERO, std::time::Duration::from_millis(8)] {
        let (sliced, frames) = plugin_run(&lines, 1, Generation::Sliced { budget });
        if budget.is_zero() {
            assert!(frames >= 6, "with no budget a line played after {frames} frames of generating");
        }
        for (i, (s, w)) in sliced.iter().zip(&workers).enumerate() {
            assert!(same_clip(s, w), "sliced with {budget:?}, {} is another clip", lines[i].display());
        }
    }
    // One line alone runs unbatched.
    let one = plugin_run(&lines[3..], 1, Generation::Sliced { budget: std::time::Duration::ZERO });
    assert!(one.1 >= 6, "alone, the line played after {} frames", one.1);
    assert!(same_clip(&one.0[0], &workers[3]), "the greeting alone, sliced, is another clip");
}

/// Four lines of different lengths (the greeting's 149 frames past the attention context).
fn four_lines(root: &Path) -> Vec<PathBuf> {
    ["mira_2", "bram_1", "odo_1", "greeting"].iter().map(|n| root.join(format!("assets/lines/{n}.wav"))).collect()
}

#[test]
fn offline_lines_are_the_same_bits_however_many_threads_split_their_products() {
    use persona_gestor::model::sampler::SamplerKind;
    use persona_gestor::model::{GestureGenerator, GestureModel, SamplerOptions};
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let model = GestureModel::load(
        &root.join("assets/demo/persona_gestor_demo.safetensors"),
        None,
        burn::tensor::Device::flex(),
    )
    .expect("demo");
    let options = SamplerOptions::new(SamplerKind::Ddim { steps: 4, eta: 0.5, grid: model.grid_for_steps(4) });
    // Offline, a line is one product per weight over all its frames: the greeting's MLP
    // products (149 × 160 × 640 multiply-adds) are past the 4M at which the CPU kernels split a
    // product across rayon's threads, so 2 and 4 threads take the parallel path.
    let run = |threads: usize| -> Vec<Vec<f32>> {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().expect("pool");
        pool.install(|| {
            assert_eq!(rayon::current_num_threads(), threads);
            four_lines(root)
                .iter()
                .map(|wav| {
                    let wave = persona_gestor::model::audio::load_wav(wav).expect("line");
                    model
                        .generate_with(&wave, options, 11, &mut |_| std::ops::ControlFlow::Continue(()))
                        .expect("line")
                        .data
                })
                .collect()
        })
    };
    let one = run(1);
    for n in [2, 4] {
        assert!(run(n) == one, "{n} threads give other bits than 1");
    }
}

#[test]
fn the_plugin_plays_the_same_clip_with_any_worker_threads_and_as_the_cli_writes_it() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    // Four lines at once: on 1 worker they share it, on 2 and 4 they run side by side on
    // different threads.
    let lines = four_lines(root);
    let all = plugin_clips(&lines, 1);
    for n in [2, 4] {
        for (i, (other, one)) in plugin_clips(&lines, n).iter().zip(&all).enumerate() {
            assert!(same_clip(other, one), "{n} worker threads play another clip of {} than 1", lines[i].display());
        }
    }
    let wav = lines[0].clone();
    let one = &all[0];
    // The CLI's BVH of the same line and settings: the same rotations, to the BVH's 6 decimals.
    let dir = std::env::temp_dir().join(format!("pg-determinism-plugin-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("tmp");
    let out = dir.join("cli.bvh");
    cli(
        &[
            "generate".as_ref(),
            wav.as_os_str(),
            "--steps".as_ref(),
            "6".as_ref(),
            "--eta".as_ref(),
            "0.5".as_ref(),
            "--seed".as_ref(),
            "11".as_ref(),
            "--out".as_ref(),
            out.as_os_str(),
        ],
        None,
    );
    let bvh = persona_gestor::motion::Bvh::parse(&std::fs::read_to_string(&out).expect("bvh")).expect("parses");
    let poses = bvh.poses();
    assert_eq!(poses.len(), one.frames.len());
    // A clip's root rotation is relative to its heading (the plugin turns the character's
    // `Transform` by the yaw rate); the BVH's is the whole rotation, so compare the clip's poses,
    // which put the heading back in.
    let played = one.to_poses(Default::default());
    let worst = poses
        .iter()
        .zip(&played)
        .flat_map(|(p, f)| p.rotations.iter().zip(&f.rotations).map(|(a, b)| a.angle_to(*b)))
        .fold(0.0f64, |m, d| if m.is_nan() || d.is_nan() { f64::NAN } else { m.max(d) });
    assert!(worst < 1e-5, "the plugin's clip is {worst} rad from the CLI's");
    std::fs::remove_dir_all(&dir).ok();
}
