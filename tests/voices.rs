//! Voices beyond the corpus's six: the teacher as a reference for any audio, the training voice
//! pool and pause takes, training that hears speech through a recording (`--augment`, the
//! voice-robust front end, `--init`), and the real-voice set and its scores. Needs espeak-ng
//! and sox (installed by .ci/run).

use std::path::{Path, PathBuf};

use persona_gestor::corpus::{CorpusSpec, PausePlan, persona, read_pool, teach_wave, write_corpus};
use persona_gestor::model::audio::{Waveform, load_wav};
use persona_gestor::model::mel::LogMelConfig;
use persona_gestor::model::net::{LocalExtractorConfig, PersonaGestorNet};
use persona_gestor::motion::Bvh;
use persona_gestor::motion::activity::{ActivityConfig, relative_hand_speeds, responsiveness, speech_activity};
use persona_gestor::train::{TrainOptions, train};

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("pg-voices-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("temp dir");
    d
}

/// A sentence of espeak-ng speech (16 kHz) with `pad` seconds of digital silence either side.
fn padded_line(dir: &Path, text: &str, pad: f64) -> Waveform {
    let wav = dir.join("line.wav");
    persona_gestor::corpus::speak(persona("bram").expect("bram"), text, &wav).expect("espeak-ng");
    let speech = load_wav(&wav).expect("line").samples().to_vec();
    let silence = vec![0.0f32; (pad * 16_000.0) as usize];
    Waveform::from_samples_16k(silence.iter().chain(&speech).chain(&silence).copied().collect()).expect("wave")
}

/// Hand speeds relative to the hips of a teacher clip, at 20 fps.
fn hand_speeds(bvh: &Bvh) -> Vec<f64> {
    let step = (1.0 / (20.0 * bvh.frame_time)).round() as usize;
    let poses = bvh.poses();
    let s = &bvh.skeleton;
    let pos: Vec<_> = poses.iter().step_by(step.max(1)).map(|p| s.forward_kinematics(p).positions).collect();
    let hands = [s.index("LeftHand").expect("left"), s.index("RightHand").expect("right")];
    relative_hand_speeds(&pos, &hands, s.index("Hips").unwrap_or(0), 20.0)
}

#[test]
fn the_teacher_follows_any_audio_and_rests_in_its_pauses() {
    let dir = tmp("teach");
    let wave =
        padded_line(&dir, "Listen carefully, because I am only going to explain this once, and then never again.", 3.0);
    let mira = persona("mira").expect("mira");
    let a = teach_wave(&wave, mira, 4);
    assert_eq!(a.to_text(), teach_wave(&wave, mira, 4).to_text(), "deterministic");
    assert_ne!(a.to_text(), teach_wave(&wave, mira, 5).to_text(), "the seed matters");
    let v = hand_speeds(&a);
    let activity = speech_activity(wave.samples(), 16_000, 20.0, v.len(), &ActivityConfig::default());
    let r = responsiveness(&v, &activity, 20.0);
    assert!(r.silent_frames >= 60, "the padding is silence: {r:?}");
    assert!(r.silence < 0.05, "the teacher rests in the pauses: {r:?}");
    assert!(r.ratio() > 5.0, "and gestures while it speaks: {r:?}");
    // The same line under a noise floor (a real recording's hiss, −30 dB): the teacher still
    // rests in the pauses, where a plain loudness would put beats on the noise.
    let mut rng = persona_gestor::model::noise::Xoshiro::new(1);
    let peak = wave.samples().iter().fold(0.0f32, |m, s| m.max(s.abs()));
    let hiss: Vec<f32> = wave.samples().iter().map(|s| s + 0.03 * peak * (rng.normal() as f32)).collect();
    let noisy = Waveform::from_samples_16k(hiss).expect("noisy");
    let rn = responsiveness(&hand_speeds(&teach_wave(&noisy, mira, 4)), &activity, 20.0);
    assert!(rn.silence < 0.05 && rn.ratio() > 5.0, "noisy: {rn:?}");
    // An unknown persona is a typed error naming the ones there are.
    let err = persona("nobody").expect_err("no such persona").to_string();
    assert!(err.contains("mira") && err.contains("ines"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn pool_voices_and_pause_takes_make_a_corpus_the_teacher_rests_in() {
    let dir = tmp("pool");
    let pool = dir.join("pool.csv");
    std::fs::write(
        &pool,
        "name,engine,persona\nwhisper-f,espeak:en-us+f5:70:170,mira\nlow-m,espeak:en-gb+m4:25:130,bram\n",
    )
    .expect("pool");
    let voices = read_pool(&pool).expect("pool");
    let sentences: Vec<String> =
        ["Mind the dog.", "The well is dry.", "Come back tomorrow."].map(String::from).to_vec();
    let spec = CorpusSpec {
        voices: voices.clone(),
        pauses: Some(PausePlan { max_sentences: 3, max_gap: 3.0, turns: 0.5 }),
        ..CorpusSpec::new(dir.join("c"), sentences.clone(), 3, 2)
    };
    let takes = write_corpus(&spec).expect("corpus");
    assert_eq!(takes.len(), 6 * sentences.len());
    let again = write_corpus(&CorpusSpec { out: dir.join("d"), ..spec.clone() }).expect("again");
    for (a, b) in takes.iter().zip(&again) {
        assert_eq!(std::fs::read(&a.wav).expect("wav"), std::fs::read(&b.wav).expect("wav"), "deterministic audio");
        assert_eq!(std::fs::read(&a.bvh).expect("bvh"), std::fs::read(&b.bvh).expect("bvh"), "deterministic motion");
    }
    // Mira's takes are spoken by the pool's mira voice (not her own en-gb+f3): one sentence
    // alone, in the pool voice, is in her first take.
    let alone = dir.join("alone.wav");
    voices[0].engine.speak(&sentences[0], &alone).expect("speak");
    let own = dir.join("own.wav");
    persona_gestor::corpus::speak(persona("mira").expect("mira"), &sentences[0], &own).expect("speak");
    let first = load_wav(&takes[0].wav).expect("take").samples().to_vec();
    let contains =
        |part: &[f32]| first.windows(part.len()).any(|w| w.iter().zip(part).all(|(a, b)| (a - b).abs() < 1e-3));
    let pool_line = load_wav(&alone).expect("alone").samples()[2000..4000].to_vec();
    let own_line = load_wav(&own).expect("own").samples()[2000..4000].to_vec();
    assert!(contains(&pool_line) && !contains(&own_line), "the take is in the pool's voice");
    // Takes hold pauses the teacher rests in: over every take, a second of silence or more
    // after the first second of it is still.
    let (mut silent, mut talking) = (Vec::new(), Vec::new());
    for t in &takes {
        let wave = load_wav(&t.wav).expect("take");
        let v = hand_speeds(&Bvh::load(&t.bvh).expect("bvh"));
        let a = speech_activity(wave.samples(), 16_000, 20.0, v.len(), &ActivityConfig::default());
        let r = responsiveness(&v, &a, 20.0);
        if r.silent_frames > 0 {
            silent.push(r.silence);
        }
        talking.push(r.talking);
    }
    assert!(silent.len() >= takes.len() / 2, "most takes have a long pause: {}", silent.len());
    assert!(silent.iter().all(|&s| s < 0.06), "the teacher rests: {silent:?}");
    // A voice the synthesiser does not have is a typed error that says which.
    let err = persona_gestor::corpus::Engine::parse("espeak:nonesuch")
        .expect("parse")
        .speak("Hello.", &dir.join("x.wav"))
        .expect_err("no such voice")
        .to_string();
    assert!(err.contains("espeak-ng") && err.contains("nonesuch"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

/// Every tensor of a checkpoint by name (the file's layout may differ run to run).
fn weights(path: &Path) -> Vec<(String, Vec<f32>)> {
    let bytes = std::fs::read(path).expect("weights");
    let (tensors, _) = persona_gestor::model::weights::parse_safetensors(&bytes).expect("safetensors");
    tensors.into_iter().map(|(k, t)| (k, t.data)).collect()
}

#[test]
fn training_can_start_from_a_checkpoint_with_a_wider_front_end_and_degraded_audio() {
    let dir = tmp("train");
    write_corpus(&CorpusSpec::new(
        dir.join("data"),
        vec!["I have been waiting all morning. What took you so long?".into()],
        1,
        0,
    ))
    .expect("corpus");
    let base = dir.join("ckpt/base.safetensors");
    let mel = |m: LogMelConfig| Some(LocalExtractorConfig::LogMel(m));
    let opts = TrainOptions {
        data: dir.join("data"),
        out: base.clone(),
        preset: "tiny".into(),
        wavlm: None,
        window: 3.0,
        batch: 2,
        lr: 1e-3,
        warmup: 2,
        clip: 0.5,
        steps: 6,
        minutes: None,
        save_every: 6,
        mirror: false,
        resume: false,
        final_lr: None,
        min_snr_gamma: None,
        snr_floor: None,
        prediction: None,
        focus: 0.5,
        velocity: 0.0,
        ema: None,
        drop_condition: 0.0,
        drop_audio: 0.0,
        seed: 3,
        smoothing: None,
        augment: 0.0,
        audio_context: 0.0,
        init: None,
        // 24 bands against the tiny preset's 16-wide audio: a token projection to widen.
        front_end: mel(LogMelConfig::new(24)),
    };
    let device = burn::tensor::Device::flex();
    train(&opts, &device).expect("base network");
    let robust = LogMelConfig {
        scaling: persona_gestor::model::mel::MelScaling::LineRelative,
        prosody: true,
        ..LogMelConfig::new(24)
    };
    // Widened, the network is the base one on the old channels: zero weights on the new ones.
    let net = PersonaGestorNet::load(&base, &device).expect("base");
    let wide = PersonaGestorNet::load(&base, &device)
        .expect("base")
        .widen_tokens(LocalExtractorConfig::LogMel(robust.clone()))
        .expect("widen");
    assert_eq!(wide.config().local.token_dim(), 29);
    let t = 60;
    let tokens: Vec<f32> = (0..t * 24).map(|i| ((i * 37 % 101) as f32 / 50.0) - 1.0).collect();
    let extra: Vec<f32> = (0..t)
        .flat_map(|k| {
            let row = tokens[k * 24..(k + 1) * 24].to_vec();
            row.into_iter().chain([0.3, 0.7, 0.1, 0.9, -0.5])
        })
        .collect();
    let tk = |v: Vec<f32>, w: usize| {
        burn::tensor::Tensor::<3>::from_data(burn::tensor::TensorData::new(v, [1, t, w]), &device)
    };
    let a = net.fuzzy_features(tk(tokens, 24), 20).into_data().try_into_vec::<f32>().expect("a");
    let b = wide.fuzzy_features(tk(extra, 29), 20).into_data().try_into_vec::<f32>().expect("b");
    let worst = a
        .iter()
        .zip(&b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0f32, |m, d| if d.is_nan() { f32::INFINITY } else { m.max(d) });
    assert!(worst < 1e-5, "the widened network ignores its new channels until trained: {worst}");
    // Narrower tokens are refused.
    let narrow = PersonaGestorNet::load(&base, &device)
        .expect("base")
        .widen_tokens(LocalExtractorConfig::LogMel(LogMelConfig::new(20)));
    assert!(narrow.is_err());
    // A run from it: widened, degraded audio, deterministic, and its config says so.
    let init = |out: &str| TrainOptions {
        out: dir.join(out),
        init: Some(base.clone()),
        front_end: mel(robust.clone()),
        augment: 1.0,
        ..opts.clone()
    };
    let (one, two) = (init("ckpt/one.safetensors"), init("ckpt/two.safetensors"));
    let state = train(&one, &device).expect("from the base");
    assert_eq!(state.step, 6, "a new run from step 0");
    train(&two, &device).expect("again");
    assert!(weights(&one.out) == weights(&two.out), "deterministic");
    let trained = PersonaGestorNet::load(&one.out, &device).expect("load");
    assert_eq!(trained.config().local, LocalExtractorConfig::LogMel(robust.clone()));
    assert_eq!(
        std::fs::read_to_string(base.with_extension("pipeline.json")).expect("pipeline"),
        std::fs::read_to_string(one.out.with_extension("pipeline.json")).expect("pipeline"),
        "the base's motion pipeline"
    );
    // The same run without degradation learns something else (the audio it heard differed).
    let clean = TrainOptions { augment: 0.0, ..init("ckpt/clean.safetensors") };
    train(&clean, &device).expect("clean");
    assert!(weights(&one.out) != weights(&clean.out), "the degraded audio changed what was learnt");
    // --init with --resume, and shares outside [0, 1], are refused before training.
    let err = train(&TrainOptions { resume: true, ..init("ckpt/r.safetensors") }, &device).expect_err("refused");
    assert!(err.to_string().contains("--resume"), "{err}");
    let err = train(&TrainOptions { augment: 1.5, ..init("ckpt/a.safetensors") }, &device).expect_err("refused");
    assert!(err.to_string().contains("--augment"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}
