//! The bundled demo checkpoint loads and turns a bundled line into plausible motion: the
//! right length, finite, feet planted, beats near the speech.
// Tests print what they measured, for the log of a failing run.
#![allow(clippy::print_stdout, clippy::print_stderr)]

use persona_gestor::model::audio::load_wav;
use persona_gestor::model::{CancelToken, GestureGenerator, GestureModel, SamplerOptions};
use persona_gestor::motion::contact::{ContactConfig, find_legs, skate_report};
use persona_gestor::motion::filter::savgol_smooth;
use persona_gestor::motion::metrics::{beat_align, motion_beats};
use persona_gestor::motion::onset::{OnsetConfig, detect_onsets};
use persona_gestor::motion::{MotionClip, MotionPipeline};

/// The repository root, the demo model and its motion pipeline.
fn demo() -> (&'static std::path::Path, GestureModel, MotionPipeline) {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let weights = root.join("assets/demo/persona_gestor_demo.safetensors");
    let model = GestureModel::load(&weights, None, burn::tensor::Device::flex()).expect("demo checkpoint loads");
    let pipe = MotionPipeline::load(&weights.with_extension("pipeline.json")).expect("its pipeline loads");
    (root, model, pipe)
}

#[test]
fn demo_checkpoint_generates_plausible_motion() {
    let (root, model, pipe) = demo();
    let wave = load_wav(root.join("assets/lines/bram_1.wav")).expect("line");
    let mut out = model.generate(&wave, SamplerOptions::default(), 0, &CancelToken::new()).expect("generate");
    assert_eq!(out.frames, (wave.seconds() * 20.0).round() as usize);
    assert!(out.data.iter().all(|v| v.is_finite() && v.abs() <= 6.0 + 1e-3));
    // The checkpoint names its own post-filter; the plugin and `generate` apply it.
    assert_eq!(model.default_smoothing(), Some((17, 4)));
    // And its sampling: guided at 2.7 against its own persona without the audio (a v-network
    // trained with condition and audio dropout), few steps on the strided grid, which the
    // plugin's default of 4 steps takes.
    assert_eq!(model.net().config().guidance.map(|g| (g.weight, g.keep_style)), Some((2.7, true)));
    let steps = bevy_persona_gestor::prelude::GestureSettings::default().ddim_steps;
    assert_eq!((steps, model.grid_for_steps(steps)), (4, persona_gestor::model::schedule::TimestepGrid::Strided));
    let (w, o) = model.default_smoothing().expect("a post-filter");
    savgol_smooth(&mut out.data, out.channels, w, o);
    let clip = MotionClip::from_features(&pipe, &out.data).expect("decode");
    let poses = clip.to_poses(Default::default());
    let legs = find_legs(&pipe.skeleton).expect("legs");
    let skate = skate_report(&pipe.skeleton, &poses, &legs, 20.0, &ContactConfig::default());
    let pos: Vec<Vec<_>> = poses.iter().map(|p| pipe.skeleton.forward_kinematics(p).positions).collect();
    let ba =
        beat_align(&detect_onsets(wave.samples(), 16_000, &OnsetConfig::default()), &motion_beats(&pos, 20.0), 0.15);
    println!("skate ratio {:.3}, BeatAlign {ba:.3}", skate.ratio);
    assert!(skate.ratio < 0.2, "feet skate: {}", skate.ratio);
    assert!(ba > 0.3, "BeatAlign {ba}");
}

/// The paper's claim on the demo model: the persona is inferred from the voice alone. A
/// classifier fitted on the teacher's motion of three training sentences recognises the
/// persona of motion generated for a held-out sentence. Needs espeak-ng.
#[test]
fn demo_checkpoint_infers_the_persona_from_the_voice() {
    use persona_gestor::corpus::{CorpusSpec, TEXT_BANK, write_corpus};
    use persona_gestor::eval::{PersonaClassifier, style_vector};
    let (root, model, pipe) = demo();
    let dir = std::env::temp_dir().join(format!("pg-demo-persona-{}", std::process::id()));
    let features = |bvh: &std::path::Path| {
        pipe.transform(&persona_gestor::motion::Bvh::load(bvh).expect("bvh")).expect("features").remove(0).data
    };
    let train = write_corpus(&CorpusSpec {
        out: dir.join("train"),
        sentences: TEXT_BANK[..3].iter().map(|s| (*s).to_owned()).collect(),
        seed: 0,
        session: 0,
        voices: Vec::new(),
        pauses: None,
    })
    .expect("corpus");
    let classifier = PersonaClassifier::fit(
        &train.iter().map(|t| (style_vector(&features(&t.bvh), pipe.dim()), t.persona.clone())).collect::<Vec<_>>(),
    );
    let heldout = std::fs::read_to_string(root.join("assets/eval/heldout_sentences.txt")).expect("held-out sentences");
    let sentence = heldout.lines().next().expect("a sentence").to_owned();
    let lines = write_corpus(&CorpusSpec::new(dir.join("heldout"), vec![sentence], 9, 0)).expect("held-out corpus");
    let mut correct = Vec::new();
    for take in &lines {
        let wave = load_wav(&take.wav).expect("line");
        let mut out = model.generate(&wave, SamplerOptions::default(), 1, &CancelToken::new()).expect("generate");
        let (w, o) = model.default_smoothing().expect("a post-filter");
        savgol_smooth(&mut out.data, out.channels, w, o);
        let guess = classifier.predict(&style_vector(&out.data, out.channels));
        correct.push(guess == take.persona);
        println!("{} → {guess}", take.persona);
    }
    let _ = std::fs::remove_dir_all(&dir);
    assert_eq!(correct.len(), 6);
    assert!(correct.iter().filter(|&&c| c).count() >= 5, "personas recognised: {correct:?}");
}

/// `distilled-N` rows of a checkpoint with no student beside it are refused with a typed
/// error that says what to do, before anything is generated.
#[test]
fn distilled_rows_without_a_student_are_refused() {
    use persona_gestor::eval::{EvalPlan, PostFilter, evaluate};
    let (root, ..) = demo();
    let dir = std::env::temp_dir().join(format!("pg-demo-nostudent-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    for ext in ["safetensors", "json", "pipeline.json"] {
        std::fs::copy(root.join(format!("assets/demo/persona_gestor_demo.{ext}")), dir.join(format!("alone.{ext}")))
            .expect("copy");
    }
    let weights = dir.join("alone.safetensors");
    let plan = EvalPlan { distilled: vec![4], ..EvalPlan::default() };
    let nowhere = root.join("no-such-folder");
    let err = evaluate(&weights, &nowhere, &nowhere, &plan, PostFilter::Checkpoint, 0, &burn::tensor::Device::flex())
        .expect_err("refused");
    let _ = std::fs::remove_dir_all(&dir);
    assert!(
        matches!(err, persona_gestor::model::ModelError::InvalidInput(_))
            && err.to_string().contains("need a student")
            && err.to_string().contains("--student"),
        "{err}"
    );
}

/// The bundled checkpoint's distilled student: two guided steps (its config keeps the
/// teacher's guidance, two passes a step), found beside the checkpoint, and what a 2-step
/// request gets, deterministically; other step counts stay the checkpoint's. Its clip moves
/// about as much as the checkpoint's own 4 steps (a student that collapsed to the mean pose,
/// or one that jitters, would not).
#[test]
fn the_bundled_student_takes_two_step_requests() {
    use persona_gestor::model::sampler::SamplerKind;
    use persona_gestor::model::schedule::TimestepGrid;
    let (root, teacher, _) = demo();
    let weights = root.join("assets/demo/persona_gestor_demo.safetensors");
    let student =
        GestureModel::load(&persona_gestor::model::student_path(&weights), None, burn::tensor::Device::flex())
            .expect("the student loads");
    let cfg = student.net().config();
    assert_eq!((cfg.student_steps, cfg.few_step_grid), (Some(2), TimestepGrid::Strided));
    assert_eq!(cfg.guidance, teacher.net().config().guidance, "the teacher's guidance");
    let both = persona_gestor::model::open_generator_with_student(
        &weights,
        None,
        burn::tensor::Device::flex(),
        &persona_gestor::model::ModelOptions::default(),
    )
    .expect("checkpoint and student");
    let wave = load_wav(root.join("assets/lines/bram_1.wav")).expect("line");
    let run = |model: &dyn GestureGenerator, steps: usize| {
        let options = SamplerOptions::new(SamplerKind::Ddim { steps, eta: 0.0, grid: TimestepGrid::Strided });
        model.generate_cancellable(&wave, options, 5, &CancelToken::new()).expect("generate").data
    };
    let two = run(both.as_ref(), 2);
    assert_eq!(two, run(&student, 2), "2 steps: the student");
    assert_eq!(two, run(both.as_ref(), 2), "deterministic");
    assert_ne!(two, run(&teacher, 2), "not the checkpoint's own 2 steps");
    let four = run(&teacher, 4);
    assert_eq!(run(both.as_ref(), 4), four, "4 steps: the checkpoint");
    assert!(two.iter().all(|v| v.is_finite() && v.abs() <= 6.0 + 1e-3));
    // Spread of every channel about its mean, over the line, against the checkpoint's DDIM-4.
    let spread = |data: &[f32]| {
        let d = teacher.motion_channels();
        let frames = data.len() / d;
        (0..d)
            .map(|c| {
                let mean = (0..frames).map(|f| data[f * d + c]).sum::<f32>() / frames as f32;
                ((0..frames).map(|f| (data[f * d + c] - mean).powi(2)).sum::<f32>() / frames as f32).sqrt()
            })
            .sum::<f32>()
    };
    let ratio = spread(&two) / spread(&four);
    assert!((0.8..1.25).contains(&ratio), "spread against the checkpoint's 4 steps: {ratio}");
}
