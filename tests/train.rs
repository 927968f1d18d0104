//! Training end to end on a tiny corpus: the loss falls, checkpoints carry config, pipeline
//! and optimiser state, resume continues, and the result generates BVH; then distillation of
//! that network into a v-predicting student, with resume, that runs the steps asked for and
//! takes the checkpoint's few-step requests; then progressive distillation. Needs espeak-ng.

use persona_gestor::corpus::{CorpusSpec, write_corpus};
use persona_gestor::denoise::denoise_levels;
use persona_gestor::distill::{DistillOptions, distill, distill_progressive, student_path};
use persona_gestor::model::audio::load_wav;
use persona_gestor::model::sampler::{Guidance, Prediction, SamplerKind};
use persona_gestor::model::schedule::TimestepGrid;
use persona_gestor::model::{
    CancelToken, GestureFeatures, GestureGenerator, GestureModel, ModelOptions, SamplerOptions, WithStudent,
    open_generator_with_student,
};
use persona_gestor::motion::{Bvh, MotionClip, MotionPipeline};
use persona_gestor::train::{Smoothing, TrainOptions, ema_path, parse_smoothing, train};

/// DDIM-`steps` (η = 0, the default grid) with `model`, and how many denoising steps it took.
fn counted(
    model: &dyn GestureGenerator,
    wave: &persona_gestor::model::audio::Waveform,
    steps: usize,
    seed: u64,
) -> (GestureFeatures, usize) {
    counted_on(model, wave, steps, TimestepGrid::default(), seed)
}

/// [`counted`] on `grid`.
fn counted_on(
    model: &dyn GestureGenerator,
    wave: &persona_gestor::model::audio::Waveform,
    steps: usize,
    grid: TimestepGrid,
    seed: u64,
) -> (GestureFeatures, usize) {
    let mut seen = std::collections::BTreeSet::new();
    let options = SamplerOptions::new(SamplerKind::Ddim { steps, eta: 0.0, grid });
    let out = model
        .generate_with(wave, options, seed, &mut |e| {
            seen.insert(e.index);
            std::ops::ControlFlow::Continue(())
        })
        .expect("generate");
    (out, seen.len())
}

#[test]
fn tiny_training_learns_resumes_and_generates() {
    let root = std::env::temp_dir().join(format!("pg-train-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let data = root.join("corpus");
    let takes = write_corpus(&CorpusSpec {
        out: data.clone(),
        sentences: vec!["I have been waiting all morning. What took you so long?".into()],
        seed: 1,
        session: 0,
        voices: Vec::new(),
        pauses: None,
    })
    .expect("corpus");
    let out = root.join("ckpt/tiny.safetensors");
    let mut opts = TrainOptions {
        data,
        out: out.clone(),
        preset: "tiny".into(),
        wavlm: None,
        window: 3.0,
        batch: 4,
        lr: 2e-3,
        warmup: 5,
        clip: 0.5,
        steps: 60,
        minutes: None,
        save_every: 30,
        mirror: false,
        resume: false,
        final_lr: Some(5e-4),
        min_snr_gamma: Some(5.0),
        snr_floor: None,
        prediction: None,
        focus: 0.5,
        velocity: 1.0,
        ema: Some(0.9),
        drop_condition: 0.0,
        drop_audio: 0.0,
        seed: 3,
        smoothing: None,
        augment: 0.0,
        audio_context: 0.0,
        init: None,
        front_end: None,
    };
    let device = burn::tensor::Device::flex();
    for bad in [-1.0, f32::NAN] {
        let err = train(&TrainOptions { velocity: bad, ..opts.clone() }, &device)
            .expect_err("a bad velocity weight is refused");
        assert!(err.to_string().contains("--velocity-loss"), "{err}");
        assert!(!out.exists(), "refused before anything is written");
    }
    for bad in [1.0, -0.5, f64::NAN] {
        let err =
            train(&TrainOptions { ema: Some(bad), ..opts.clone() }, &device).expect_err("a bad EMA decay is refused");
        assert!(err.to_string().contains("--ema"), "{err}");
        assert!(!out.exists(), "refused before anything is written");
    }
    let first = train(&opts, &device).expect("train");
    assert_eq!(first.step, 60);
    let (l0, l1) = (first.losses[0].1, first.losses.last().expect("losses").1);
    assert!(l1 < 0.9 * l0, "loss {l0} → {l1}");
    for ext in
        ["json", "pipeline.json", "optim", "state.json", "loss.svg", "ema.safetensors", "ema.json", "ema.pipeline.json"]
    {
        assert!(out.with_extension(ext).exists(), "{ext} written");
    }
    assert_eq!(first.ema_updates, 60, "one average update per optimiser step");
    // The last step's learning rate is kept: step 59 of a cosine from 2e-3 (after 5 warm-up
    // steps) to 5e-4 at step 60.
    let cosine = |step: f64, steps: f64| {
        5e-4 + (2e-3 - 5e-4) * 0.5 * (1.0 + (std::f64::consts::PI * (step - 5.0) / (steps - 5.0)).cos())
    };
    let kept: persona_gestor::train::TrainState =
        serde_json::from_str(&std::fs::read_to_string(out.with_extension("state.json")).expect("state"))
            .expect("state JSON");
    assert!((kept.lr.expect("lr kept") - cosine(59.0, 60.0)).abs() < 1e-12, "{:?}", kept.lr);
    let averaged = std::fs::read(ema_path(&out)).expect("EMA weights");
    assert_ne!(averaged, std::fs::read(&out).expect("weights"), "the average is not the last step's weights");
    // Dropping the whole condition for some items changes what is learnt; bad shares are refused.
    for bad in [1.0, -0.1, f64::NAN] {
        let err = train(
            &TrainOptions { out: root.join("ckpt/drop.safetensors"), drop_condition: bad, ..opts.clone() },
            &device,
        )
        .expect_err("a bad share is refused");
        assert!(err.to_string().contains("--drop-condition"), "{bad}: {err}");
    }
    let short = |name: &str, drop: f64| {
        train(
            &TrainOptions {
                out: root.join(name),
                drop_condition: drop,
                steps: 10,
                save_every: 10,
                ema: None,
                ..opts.clone()
            },
            &device,
        )
        .expect("a short run")
    };
    let (kept, dropped) = (short("ckpt/kept.safetensors", 0.0), short("ckpt/drop.safetensors", 0.5));
    assert!(dropped.losses[0].1.is_finite());
    // The coin has its own stream: same windows, steps and noise, so only the zeroed audio
    // can make the losses differ.
    assert_ne!(kept.losses[0].1, dropped.losses[0].1, "half the items lost their audio");
    assert_eq!(
        kept.losses[0].1,
        short("ckpt/kept2.safetensors", 0.0).losses[0].1,
        "a run is repeatable, so the difference is the dropped audio"
    );
    // Dropping the audio but keeping the style token is a third loss; shares that leave no
    // item its audio are refused.
    for (audio, whole) in [(1.0, 0.0), (-0.1, 0.0), (f64::NAN, 0.0), (0.5, 0.5)] {
        let err = train(
            &TrainOptions {
                out: root.join("ckpt/drop_audio.safetensors"),
                drop_audio: audio,
                drop_condition: whole,
                ..opts.clone()
            },
            &device,
        )
        .expect_err("a bad share is refused");
        assert!(err.to_string().contains("--drop-audio"), "{audio}, {whole}: {err}");
    }
    let styled = train(
        &TrainOptions {
            out: root.join("ckpt/styled.safetensors"),
            drop_audio: 0.5,
            steps: 10,
            save_every: 10,
            ema: None,
            ..opts.clone()
        },
        &device,
    )
    .expect("a short run");
    assert!(styled.losses[0].1.is_finite());
    assert_ne!(styled.losses[0].1, kept.losses[0].1, "half the items lost their audio");
    assert_ne!(styled.losses[0].1, dropped.losses[0].1, "but kept their style token");
    assert_eq!(parse_smoothing("17,4"), Ok(Smoothing(Some((17, 4)))));
    assert_eq!(parse_smoothing("none"), Ok(Smoothing(None)));
    for bad in ["checkpoint", "10,4", "5,5", "x"] {
        assert!(parse_smoothing(bad).is_err(), "{bad}");
    }
    // The post-filter a new network names: the preset's (the spec's 21/4) unless told; the
    // filter does not change training; a resume keeps the network's own.
    let filtered = root.join("ckpt/filtered.safetensors");
    let light = train(
        &TrainOptions {
            out: filtered.clone(),
            smoothing: Some(Some((17, 4))),
            steps: 10,
            save_every: 10,
            ema: None,
            ..opts.clone()
        },
        &device,
    )
    .expect("a short run");
    assert_eq!(light.losses, kept.losses, "the filter is not part of training");
    assert_eq!(GestureModel::load(&filtered, None, device.clone()).expect("loads").default_smoothing(), Some((17, 4)));
    assert_eq!(
        GestureModel::load(&root.join("ckpt/kept.safetensors"), None, device.clone())
            .expect("loads")
            .default_smoothing(),
        Some((21, 4)),
        "the preset's"
    );
    let err = train(
        &TrainOptions {
            out: filtered.clone(),
            smoothing: Some(None),
            resume: true,
            steps: 12,
            ema: None,
            ..opts.clone()
        },
        &device,
    )
    .expect_err("a resume that changes the filter is refused");
    assert!(err.to_string().contains("keeps its own"), "{err}");
    assert!(
        train(
            &TrainOptions {
                out: filtered,
                smoothing: Some(Some((17, 4))),
                resume: true,
                steps: 12,
                save_every: 10,
                ema: None,
                ..opts.clone()
            },
            &device
        )
        .is_ok(),
        "naming its own filter again resumes"
    );
    // A v-network: its config says so, its loss is another one from the first step, and it
    // resumes as itself but not as an ε-network.
    let v_out = root.join("ckpt/tiny_v.safetensors");
    for bad in [0.0, -1.0, f64::NAN, 6.0] {
        let err = train(
            &TrainOptions { out: v_out.clone(), prediction: Some(Prediction::V), snr_floor: Some(bad), ..opts.clone() },
            &device,
        )
        .expect_err("a bad floor is refused");
        assert!(err.to_string().contains("--snr-floor"), "{bad}: {err}");
    }
    assert!(!v_out.exists(), "refused before anything is written");
    let v_opts = TrainOptions {
        out: v_out.clone(),
        prediction: Some(Prediction::V),
        snr_floor: Some(1.0),
        steps: 20,
        save_every: 20,
        ema: None,
        ..opts.clone()
    };
    let v_state = train(&v_opts, &device).expect("train a v-network");
    assert!(v_state.losses.iter().all(|l| l.1.is_finite() && l.1 > 0.0), "{:?}", v_state.losses);
    assert_ne!(v_state.losses[0].1, first.losses[0].1, "same windows and noise, another target");
    assert_eq!(
        GestureModel::load(&v_out, None, device.clone()).expect("the v-network loads").net().config().prediction,
        Prediction::V
    );
    let err =
        train(&TrainOptions { resume: true, prediction: Some(Prediction::Eps), steps: 25, ..v_opts.clone() }, &device)
            .expect_err("a v-network is not resumed as an ε-network");
    assert!(err.to_string().contains("predicts V"), "{err}");
    assert_eq!(
        train(&TrainOptions { resume: true, prediction: None, steps: 25, ..v_opts }, &device)
            .expect("resume the v-network")
            .step,
        25
    );
    let err = train(&TrainOptions { resume: true, snr_floor: Some(1.0), steps: 65, ..opts.clone() }, &device)
        .expect_err("no floor for an ε-network");
    assert!(err.to_string().contains("--snr-floor needs a v-network"), "{err}");
    // One-step denoising by noise level: near the truth at t = 10 for both; at t = 900 the
    // ε-network's x̂₀ is its error × 1/√ᾱ (clamped), the v-network's stays near the clip.
    let (eps_rows, v_rows) = (
        denoise_levels(&out, &opts.data, &[10, 900], 0, &device).expect("probe ε"),
        denoise_levels(&v_out, &opts.data, &[10, 900], 0, &device).expect("probe v"),
    );
    assert_eq!(eps_rows.iter().map(|r| r.t).collect::<Vec<_>>(), vec![10, 900]);
    for rows in [&eps_rows, &v_rows] {
        assert!(rows[0].error < 0.05 && (rows[0].slope - 1.0).abs() < 0.05, "{rows:?}");
    }
    assert!(eps_rows[1].error > 5.0 && v_rows[1].error < 5.0, "{eps_rows:?} {v_rows:?}");
    assert_eq!(denoise_levels(&v_out, &opts.data, &[10, 900], 0, &device).expect("again"), v_rows, "seeded");
    assert!(denoise_levels(&out, &opts.data, &[1000], 0, &device).is_err(), "t = N is no step");
    assert!(denoise_levels(&out, &opts.data, &[], 0, &device).is_err(), "no level");
    opts.resume = true;
    opts.steps = 80;
    let second = train(&opts, &device).expect("resume");
    assert_eq!(second.step, 80);
    assert_eq!(second.losses[..first.losses.len()], first.losses[..], "history kept");
    assert!(second.losses.last().expect("loss").1 < l0);
    assert_eq!(second.ema_updates, 80, "the resumed run continues the saved average");
    assert!((second.lr.expect("lr kept") - cosine(79.0, 80.0)).abs() < 1e-12, "{:?}", second.lr);
    assert_ne!(std::fs::read(ema_path(&out)).expect("EMA weights"), averaged, "the average moved on");
    // The average is a complete checkpoint: it loads and generates like the trained one.
    let smoothed = GestureModel::load(&ema_path(&out), None, device.clone()).expect("load the average");
    let wave0 = load_wav(&takes[0].wav).expect("wav");
    let clip = smoothed
        .generate(
            &wave0,
            SamplerOptions::new(SamplerKind::Ddim { steps: 4, eta: 0.0, grid: TimestepGrid::default() }),
            0,
            &CancelToken::new(),
        )
        .expect("generate from the average");
    assert!(clip.data.iter().all(|v| v.is_finite()));

    let model = GestureModel::load(&out, None, device.clone()).expect("load checkpoint");
    let pipe = MotionPipeline::load(&out.with_extension("pipeline.json")).expect("pipeline");
    let wave = load_wav(&takes[0].wav).expect("wav");
    let clip = model.generate(&wave, SamplerOptions::default(), 0, &CancelToken::new()).expect("generate");
    let motion = MotionClip::from_features(&pipe, &clip.data).expect("decode");
    let bvh = pipe.to_bvh(&motion.to_poses(Default::default()));
    let back = Bvh::parse(&bvh.to_text()).expect("BVH");
    assert_eq!(back.frames.len(), clip.frames);

    // Distil the tiny network: its student predicts v, learns, resumes, and runs in 1 step.
    let student = student_path(&out);
    let mut d = DistillOptions {
        teacher: out.clone(),
        data: opts.data.clone(),
        out: student.clone(),
        teacher_steps: 10,
        pairs: 12,
        window: 3.0,
        batch: 4,
        lr: 1e-3,
        warmup: 5,
        clip: 1.0,
        steps: 40,
        minutes: None,
        save_every: 20,
        resume: false,
        seed: 5,
        progressive: Vec::new(),
        init: None,
        prediction: None,
        velocity: 0.0,
        ema: None,
        guidance: None,
        grid: None,
        own_path: false,
        train_only: Vec::new(),
        balance_jumps: false,
        guided_student: false,
    };
    let first = distill(&d, &device).expect("distill");
    assert_eq!(first.step, 40);
    // The tiny teacher's samples are nearly noise, so its student's loss need not fall in 40
    // steps (it stays near 20 here); the loss is logged every 10 steps and stays finite.
    assert_eq!(first.losses.iter().map(|l| l.0).collect::<Vec<_>>(), vec![10, 20, 30, 40]);
    assert!(first.losses.iter().all(|l| l.1.is_finite() && l.1 > 0.0), "{:?}", first.losses);
    for ext in ["json", "optim", "state.json", "loss.svg", "pairs"] {
        assert!(student.with_extension(ext).exists(), "{ext} written");
    }
    d.resume = true;
    d.steps = 50;
    let second = distill(&d, &device).expect("resume distillation");
    assert_eq!(second.step, 50);
    assert_eq!(second.losses[..first.losses.len()], first.losses[..], "history kept");
    let s = GestureModel::load(&student, None, device.clone()).expect("student loads");
    assert_eq!(s.net().config().prediction, Prediction::V);
    let one = s
        .generate(
            &wave,
            SamplerOptions::new(SamplerKind::Ddim { steps: 1, eta: 0.0, grid: TimestepGrid::Trailing }),
            0,
            &CancelToken::new(),
        )
        .expect("one step");
    assert_eq!(one.frames, clip.frames);
    assert!(one.data.iter().all(|v| v.is_finite()));
    // The student takes the steps asked for, deterministically.
    for n in [1, 2, 4] {
        let (a, taken) = counted(&s, &wave, n, 7);
        assert_eq!(taken, n, "DDIM-{n} steps");
        assert_eq!(a.data, counted(&s, &wave, n, 7).0.data, "DDIM-{n} twice");
    }
    // The checkpoint with its student beside it hands ≤ 4 steps to the student (on the grid
    // students are distilled on, whichever a request names), more to itself.
    let both =
        open_generator_with_student(&out, None, device.clone(), &ModelOptions::default()).expect("open with student");
    assert_eq!(
        counted(both.as_ref(), &wave, 4, 3).0.data,
        counted_on(&s, &wave, 4, TimestepGrid::Truncated, 3).0.data,
        "4 steps: the student"
    );
    assert_eq!(counted(both.as_ref(), &wave, 5, 3).0.data, counted(&model, &wave, 5, 3).0.data, "5 steps: the teacher");
    assert_ne!(counted(&s, &wave, 5, 3).0.data, counted(&model, &wave, 5, 3).0.data, "student and teacher differ");
    assert_ne!(
        counted(&s, &wave, 4, 3).0.data,
        counted_on(&s, &wave, 4, TimestepGrid::Truncated, 3).0.data,
        "the grid matters"
    );
    // A student cannot be distilled again.
    let again =
        DistillOptions { teacher: student.clone(), out: root.join("again.safetensors"), resume: false, ..d.clone() };
    assert!(distill(&again, &device).is_err());

    // Progressive distillation 8 → 4 → 2 steps from the pair student: each stage writes its
    // student, the last one at `out`, and stage lists that do not halve the jumps are refused.
    let prog_out = root.join("prog.safetensors");
    let p = DistillOptions {
        out: prog_out.clone(),
        teacher_steps: 8,
        progressive: vec![4, 2],
        init: Some(student.clone()),
        steps: 6,
        resume: false,
        ..d
    };
    let state = distill_progressive(&p, &device).expect("progressive");
    assert_eq!(state.step, 12, "6 steps per stage");
    assert!(state.losses.iter().all(|l| l.1.is_finite()));
    assert!(root.join("prog.s4.safetensors").exists(), "the first stage's student");
    let s2 = GestureModel::load(&prog_out, None, device.clone()).expect("last student loads");
    assert_eq!(s2.net().config().prediction, Prediction::V);
    let two = s2
        .generate(
            &wave,
            SamplerOptions::new(SamplerKind::Ddim { steps: 2, eta: 0.0, grid: TimestepGrid::Truncated }),
            0,
            &CancelToken::new(),
        )
        .expect("two steps");
    assert!(two.data.iter().all(|v| v.is_finite()));
    // A progressive student takes the step count its last stage trained it for, no other.
    assert_eq!(s2.net().config().student_steps, Some(2));
    let with = WithStudent::new(
        Box::new(GestureModel::load(&out, None, device.clone()).expect("teacher")),
        GestureModel::load(&prog_out, None, device.clone()).expect("student"),
        4,
    )
    .expect("pair");
    assert_eq!(
        counted(&with, &wave, 2, 3).0.data,
        counted_on(&s2, &wave, 2, TimestepGrid::Truncated, 3).0.data,
        "2 steps: the student"
    );
    for n in [1, 4] {
        assert_eq!(counted(&with, &wave, n, 3).0.data, counted(&model, &wave, n, 3).0.data, "{n} steps: the teacher");
    }
    // Without an init, the first stage's student is the teacher itself in its own (ε)
    // parametrisation: after 0 steps it samples bit for bit as the teacher does.
    let same = root.join("same.safetensors");
    let z = DistillOptions { out: same.clone(), init: None, progressive: vec![4], steps: 0, ..p.clone() };
    assert_eq!(distill_progressive(&z, &device).expect("a stage of 0 steps").step, 0);
    let s4 = GestureModel::load(&same, None, device.clone()).expect("the ε-student loads");
    assert_eq!(s4.net().config().prediction, Prediction::Eps);
    assert_eq!(
        counted_on(&s4, &wave, 4, TimestepGrid::Truncated, 3).0.data,
        counted_on(&model, &wave, 4, TimestepGrid::Truncated, 3).0.data,
        "the teacher's DDIM"
    );
    // With a velocity term and an average: the average is the stage's student, the live
    // weights lie beside it, and the two differ after a few steps.
    let avg = root.join("avg.safetensors");
    let v = DistillOptions {
        out: avg.clone(),
        init: None,
        progressive: vec![4],
        steps: 3,
        velocity: 1.0,
        ema: Some(0.9),
        ..p.clone()
    };
    assert_eq!(distill_progressive(&v, &device).expect("velocity and average").step, 3);
    let (mean, live) = (
        GestureModel::load(&avg, None, device.clone()).expect("the average loads"),
        GestureModel::load(&root.join("avg.live.safetensors"), None, device.clone()).expect("the live student loads"),
    );
    assert_ne!(
        counted_on(&mean, &wave, 4, TimestepGrid::Truncated, 3).0.data,
        counted_on(&live, &wave, 4, TimestepGrid::Truncated, 3).0.data,
        "average and live weights differ"
    );
    // A guided teacher: the first stage learns its guided steps (another student than the
    // unguided one's from the same draws), a weight of 1 is the unguided teacher, and the
    // student carries no guidance of its own.
    let guided = root.join("guided.safetensors");
    let g = DistillOptions { out: guided.clone(), guidance: Some(3.0), ..v.clone() };
    assert_eq!(distill_progressive(&g, &device).expect("a guided teacher").step, 3);
    let gs = GestureModel::load(&guided, None, device.clone()).expect("the guided student loads");
    assert_eq!(gs.net().config().guidance, None, "the student runs one pass per step");
    assert_ne!(
        counted_on(&gs, &wave, 4, TimestepGrid::Truncated, 3).0.data,
        counted_on(&mean, &wave, 4, TimestepGrid::Truncated, 3).0.data,
        "guidance changes what the student learns"
    );
    let unit = root.join("unit.safetensors");
    assert_eq!(
        distill_progressive(&DistillOptions { out: unit.clone(), guidance: Some(1.0), ..v.clone() }, &device)
            .expect("weight 1")
            .step,
        3
    );
    let us = GestureModel::load(&unit, None, device.clone()).expect("the weight-1 student loads");
    assert_eq!(
        counted_on(&us, &wave, 4, TimestepGrid::Truncated, 3).0.data,
        counted_on(&mean, &wave, 4, TimestepGrid::Truncated, 3).0.data,
        "a weight of 1 is the unguided teacher"
    );
    // A guided student keeps the guidance (its config carries it, so it samples with two
    // passes a step): untrained, it is the teacher's guided DDIM bit for bit; trained, another
    // student than the one-pass one. Without a guided teacher it is refused.
    let kept = root.join("kept.safetensors");
    let k = DistillOptions { out: kept.clone(), guidance: Some(3.0), guided_student: true, steps: 0, ..v.clone() };
    assert_eq!(distill_progressive(&k, &device).expect("an untrained guided student").step, 0);
    let ks = GestureModel::load(&kept, None, device.clone()).expect("the guided student loads");
    assert_eq!(ks.net().config().guidance, Some(Guidance::new(3.0)), "the student keeps the guidance");
    let guided_teacher = SamplerOptions {
        guidance: Some(Guidance::new(3.0)),
        ..SamplerOptions::new(SamplerKind::Ddim { steps: 4, eta: 0.0, grid: TimestepGrid::Truncated })
    };
    let teacher_clip = model.generate(&wave, guided_teacher, 3, &CancelToken::new()).expect("the guided teacher").data;
    assert_eq!(
        counted_on(&ks, &wave, 4, TimestepGrid::Truncated, 3).0.data,
        teacher_clip,
        "the teacher's guided DDIM-4"
    );
    assert_eq!(
        distill_progressive(&DistillOptions { steps: 3, own_path: true, ..k.clone() }, &device)
            .expect("a guided student")
            .step,
        3
    );
    let trained = counted_on(
        &GestureModel::load(&kept, None, device.clone()).expect("loads"),
        &wave,
        4,
        TimestepGrid::Truncated,
        3,
    )
    .0
    .data;
    assert_ne!(trained, teacher_clip, "it learns");
    assert_ne!(
        trained,
        counted_on(&gs, &wave, 4, TimestepGrid::Truncated, 3).0.data,
        "another student than the one-pass one"
    );
    assert!(trained.iter().all(|v| v.is_finite()));
    assert!(
        distill_progressive(
            &DistillOptions { out: root.join("unguided.safetensors"), guidance: None, ..k.clone() },
            &device
        )
        .is_err(),
        "no guidance to keep"
    );
    for wrong in [
        DistillOptions { velocity: -1.0, ..v.clone() },
        DistillOptions { velocity: f32::NAN, ..v.clone() },
        DistillOptions { ema: Some(1.0), ..v.clone() },
        DistillOptions { guidance: Some(-1.0), ..v.clone() },
    ] {
        assert!(
            distill_progressive(&wrong, &device).is_err(),
            "refused: velocity {} ema {:?}",
            wrong.velocity,
            wrong.ema
        );
    }
    // A v-student of the ε teacher: a first stage at the teacher's own count changes the
    // parametrisation (one teacher step per jump), the next halves it; both predict v.
    let conv = root.join("conv.safetensors");
    let c = DistillOptions {
        out: conv.clone(),
        init: None,
        prediction: Some(Prediction::V),
        progressive: vec![8, 4],
        steps: 2,
        ..p.clone()
    };
    assert_eq!(distill_progressive(&c, &device).expect("ε → v, then halved").step, 4);
    let s8 = GestureModel::load(&root.join("conv.s8.safetensors"), None, device.clone())
        .expect("the converted student loads");
    assert_eq!((s8.net().config().prediction, s8.net().config().student_steps), (Prediction::V, Some(8)));
    let cv = GestureModel::load(&conv, None, device.clone()).expect("the halved v-student loads");
    assert_eq!((cv.net().config().prediction, cv.net().config().student_steps), (Prediction::V, Some(4)));
    assert!(counted_on(&cv, &wave, 4, TimestepGrid::Truncated, 3).0.data.iter().all(|v| v.is_finite()));
    // Trained on its own path, the student learns from other inputs (its own earlier jumps'
    // landings), deterministically.
    let own = root.join("own.safetensors");
    let o = DistillOptions { out: own.clone(), own_path: true, ..v.clone() };
    assert_eq!(distill_progressive(&o, &device).expect("on its own path").step, 3);
    let own_clip = counted_on(
        &GestureModel::load(&own, None, device.clone()).expect("loads"),
        &wave,
        4,
        TimestepGrid::Truncated,
        3,
    )
    .0
    .data;
    assert_ne!(
        own_clip,
        counted_on(&mean, &wave, 4, TimestepGrid::Truncated, 3).0.data,
        "another student than the data-noised one"
    );
    assert!(own_clip.iter().all(|v| v.is_finite()));
    distill_progressive(&DistillOptions { out: root.join("own2.safetensors"), ..o.clone() }, &device).expect("again");
    assert_eq!(
        counted_on(
            &GestureModel::load(&root.join("own2.safetensors"), None, device.clone()).expect("loads"),
            &wave,
            4,
            TimestepGrid::Truncated,
            3
        )
        .0
        .data,
        own_clip,
        "deterministic"
    );
    // With the jumps balanced (drawn uniformly, each loss over its own running mean) the
    // student trains on other draws and weights: another student, deterministically.
    let bal = root.join("balanced.safetensors");
    let bo = DistillOptions { out: bal.clone(), balance_jumps: true, ..o.clone() };
    assert_eq!(distill_progressive(&bo, &device).expect("balanced").step, 3);
    let bal_clip = counted_on(
        &GestureModel::load(&bal, None, device.clone()).expect("loads"),
        &wave,
        4,
        TimestepGrid::Truncated,
        3,
    )
    .0
    .data;
    assert_ne!(bal_clip, own_clip, "balancing changes what the student learns");
    distill_progressive(&DistillOptions { out: root.join("balanced2.safetensors"), ..bo.clone() }, &device)
        .expect("again");
    assert_eq!(
        counted_on(
            &GestureModel::load(&root.join("balanced2.safetensors"), None, device.clone()).expect("loads"),
            &wave,
            4,
            TimestepGrid::Truncated,
            3
        )
        .0
        .data,
        bal_clip,
        "deterministic"
    );
    // Trained only in its AdaLN modulation, the student keeps every other weight of the
    // teacher bit for bit and changes the modulation; a path matching nothing is refused.
    let mods = root.join("mods.safetensors");
    let m = DistillOptions { out: mods.clone(), train_only: vec!["modulation".into()], ema: None, ..v.clone() };
    assert_eq!(distill_progressive(&m, &device).expect("modulation only").step, 3);
    let (tb, sb) = (std::fs::read(&out).expect("teacher"), std::fs::read(&mods).expect("student"));
    let (tt, st) = (
        safetensors::SafeTensors::deserialize(&tb).expect("teacher"),
        safetensors::SafeTensors::deserialize(&sb).expect("student"),
    );
    let (mut kept, mut moved) = (0, 0);
    for name in tt.names() {
        let same = tt.tensor(name).expect("teacher's").data() == st.tensor(name).expect("the student's").data();
        if name.contains("modulation") {
            moved += usize::from(!same);
        } else {
            assert!(same, "{name} is frozen");
            kept += 1;
        }
    }
    assert!(kept > 10 && moved > 0, "{kept} kept, {moved} moved");
    assert!(
        distill_progressive(
            &DistillOptions {
                out: root.join("none.safetensors"),
                train_only: vec!["no such layer".into()],
                ..m.clone()
            },
            &device
        )
        .is_err()
    );
    // On the strided grid: the student's config names it, its checkpoint hands it 4-step
    // requests on it whatever grid they name, and a request it does not take (η ≠ 0) runs
    // on the teacher's own grid for 4 steps (truncated); the truncated default's student
    // (`mean`) names its grid too.
    assert_eq!(mean.net().config().few_step_grid, TimestepGrid::Truncated);
    let strided = root.join("strided.safetensors");
    assert_eq!(
        distill_progressive(
            &DistillOptions { out: strided.clone(), grid: Some(TimestepGrid::Strided), ..v.clone() },
            &device
        )
        .expect("a strided student")
        .step,
        3
    );
    let ss = GestureModel::load(&strided, None, device.clone()).expect("the strided student loads");
    assert_eq!(ss.net().config().few_step_grid, TimestepGrid::Strided);
    let (on_strided, on_truncated) = (
        counted_on(&ss, &wave, 4, TimestepGrid::Strided, 3).0.data,
        counted_on(&ss, &wave, 4, TimestepGrid::Truncated, 3).0.data,
    );
    assert_ne!(on_strided, on_truncated, "the grids differ");
    let with = WithStudent::new(Box::new(GestureModel::load(&out, None, device.clone()).expect("teacher")), ss, 4)
        .expect("pair");
    assert_eq!(counted_on(&with, &wave, 4, TimestepGrid::Truncated, 3).0.data, on_strided, "the student's own grid");
    assert_eq!(
        (with.grid_for_steps(4), with.grid_for_steps(5), with.grid_for_steps(10)),
        (TimestepGrid::Truncated, TimestepGrid::Truncated, TimestepGrid::Strided)
    );
    let noisy = |m: &dyn GestureGenerator, grid| {
        m.generate_cancellable(
            &wave,
            SamplerOptions::new(SamplerKind::Ddim { steps: 4, eta: 0.5, grid }),
            3,
            &CancelToken::new(),
        )
        .expect("η 0.5")
        .data
    };
    assert_eq!(
        noisy(&with, with.grid_for_steps(4)),
        noisy(&model, TimestepGrid::Truncated),
        "η ≠ 0: the teacher on its grid"
    );
    let bad = DistillOptions { progressive: vec![3], ..p };
    assert!(distill_progressive(&bad, &device).is_err(), "8 → 3 steps does not halve 8 jumps");
    std::fs::remove_dir_all(&root).ok();
}
