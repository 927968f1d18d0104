//! Classifier-free guidance: the unconditional pass is the network with z_l zeroed (what
//! `train --drop-condition` shows it), guided sampling streams exactly, and a weight of 1 is
//! the plain sampler.

mod common;

use std::ops::ControlFlow;

use burn::tensor::{Tensor, TensorData};
use persona_gestor_model::audio::Waveform;
use persona_gestor_model::extractor::LocalExtractor;
use persona_gestor_model::generator::GestureGenerator;
use persona_gestor_model::net::{Condition, CpuNet, LocalExtractorConfig, PersonaGestorConfig, PersonaGestorNet};
use persona_gestor_model::noise::Xoshiro;
use persona_gestor_model::sampler::{ChunkDenoiser, Guidance, Guided, SamplerKind, SamplerOptions};
use persona_gestor_model::schedule::TimestepGrid;
use persona_gestor_model::{GestureModel, ModelError};

const D: usize = 6;

fn model() -> GestureModel {
    let device = common::device();
    let config = PersonaGestorConfig { zero_init: false, context_frames: 12, ..PersonaGestorConfig::tiny(D) };
    let LocalExtractorConfig::LogMel(mel) = config.local.clone() else { panic!("tiny uses log-mel") };
    GestureModel::new(
        PersonaGestorNet::new_seeded(config, &device, 1).expect("net"),
        LocalExtractor::log_mel(mel),
        device,
    )
}

fn speech_like(seconds: f64, pitch: f32) -> Waveform {
    let n = (seconds * 16_000.0).round() as usize;
    let mut rng = Xoshiro::new(4);
    let samples = (0..n)
        .map(|i| {
            let t = i as f32 / 16_000.0;
            let env = 0.5 + 0.5 * (2.0 * std::f32::consts::PI * 2.0 * t).sin();
            0.3 * env * (2.0 * std::f32::consts::PI * pitch * t).sin() + 0.02 * rng.normal() as f32
        })
        .collect();
    Waveform::from_samples_16k(samples).expect("finite")
}

/// A standard-normal x_t of one line, [1, frames, D].
fn noisy_state(frames: usize, seed: u64, device: &burn::tensor::Device) -> Tensor<3> {
    let mut r = Xoshiro::new(seed);
    let x: Vec<f32> = (0..frames * D).map(|_| r.normal() as f32).collect();
    Tensor::from_data(TensorData::new(x, [1, frames, D]), device)
}

fn go(_: &persona_gestor_model::sampler::StepEvent<'_>) -> ControlFlow<()> {
    ControlFlow::Continue(())
}

/// What a stream of the line sees.
#[derive(Clone, Copy)]
enum Pass {
    Conditional,
    /// z_l = 0.
    Unconditional,
    /// z_l = DS(z_s).
    StyleOnly,
}

/// One step's output over a whole line of `frames`, from a stream of the line, on the CPU path
/// `cpu` or the backend.
fn stream_eps(
    m: &GestureModel,
    wave: &Waveform,
    frames: usize,
    x: &Tensor<3>,
    pass: Pass,
    cpu: Option<std::sync::Arc<CpuNet>>,
) -> Vec<f32> {
    let tokens = LocalExtractor::log_mel(persona_gestor_model::mel::LogMelConfig::new(16))
        .tokens(wave, m.device())
        .expect("tokens");
    let net = m.net();
    let cond = net.audio_condition(tokens, frames).expect("cond");
    let mut stream = match pass {
        Pass::Conditional => net.stream(vec![cond]).expect("stream").with_cpu(cpu),
        Pass::Unconditional => net.stream(vec![cond]).expect("stream").with_cpu(cpu).unconditional(),
        Pass::StyleOnly => net.stream(vec![cond.without_audio()]).expect("stream").with_cpu(cpu),
    };
    common::values(&stream.eps_frames(0, 420, x, 0..frames, 0..frames).expect("eps"))
}

#[test]
fn the_unconditional_pass_is_the_network_with_its_condition_zeroed() {
    let m = model();
    let device = m.device().clone();
    let wave = speech_like(2.0, 150.0);
    let frames = 40;
    let x = noisy_state(frames, 2, &device);
    // What training shows the network for a dropped item: the whole condition times 0.
    let tokens = LocalExtractor::log_mel(persona_gestor_model::mel::LogMelConfig::new(16))
        .tokens(&wave, &device)
        .expect("tokens");
    let cond = m.net().condition(vec![(tokens, frames)]).expect("cond");
    let dropped = Condition { features: cond.features.clone() * 0.0, lengths: cond.lengths.clone() };
    let want = common::values(&m.net().predict(x.clone(), &dropped, &[420]).expect("dropped"));
    let with_audio = common::values(&m.net().predict(x.clone(), &cond, &[420]).expect("conditional"));
    let scale = want.iter().fold(0.0f32, |s, v| s.max(v.abs()));
    assert!(
        common::max_abs_diff(&want, &with_audio) > 1e-2 * scale,
        "the audio must matter for this test to see anything"
    );
    // Without the audio but with the style token: what `train --drop-audio` shows it.
    let tokens = LocalExtractor::log_mel(persona_gestor_model::mel::LogMelConfig::new(16))
        .tokens(&wave, &device)
        .expect("tokens");
    let styled = m.net().condition_keeping_audio(vec![(tokens, frames)], &[false]).expect("style only");
    let style_only = common::values(&m.net().predict(x.clone(), &styled, &[420]).expect("style only"));
    assert!(common::max_abs_diff(&style_only, &want) > 1e-2 * scale, "the style token must matter");
    assert!(common::max_abs_diff(&style_only, &with_audio) > 1e-2 * scale, "the audio must matter beside the style");
    for cpu in [None, m.cpu_net().cloned()] {
        let path = if cpu.is_some() { "CPU path" } else { "backend" };
        let got = stream_eps(&m, &wave, frames, &x, Pass::Unconditional, cpu.clone());
        let diff = common::max_abs_diff(&got, &want);
        assert!(
            diff <= 1e-5 * scale.max(1.0),
            "{path}: unconditional stream off the zeroed condition by {diff} (scale {scale})"
        );
        let got = stream_eps(&m, &wave, frames, &x, Pass::StyleOnly, cpu.clone());
        let diff = common::max_abs_diff(&got, &style_only);
        assert!(
            diff <= 1e-5 * scale.max(1.0),
            "{path}: style-only stream off the style-only condition by {diff} (scale {scale})"
        );
        let cond_stream = stream_eps(&m, &wave, frames, &x, Pass::Conditional, cpu);
        assert!(common::max_abs_diff(&cond_stream, &with_audio) <= 1e-5 * scale.max(1.0), "{path}: conditional stream");
    }
}

#[test]
fn guided_output_is_u_plus_w_times_c_minus_u() {
    let m = model();
    let device = m.device().clone();
    let wave = speech_like(1.5, 170.0);
    let frames = 30;
    let tokens = LocalExtractor::log_mel(persona_gestor_model::mel::LogMelConfig::new(16))
        .tokens(&wave, &device)
        .expect("tokens");
    let net = m.net();
    let cond = net.audio_condition(tokens, frames).expect("cond");
    let x = noisy_state(frames, 3, &device);
    let c = stream_eps(&m, &wave, frames, &x, Pass::Conditional, m.cpu_net().cloned());
    let u = stream_eps(&m, &wave, frames, &x, Pass::Unconditional, m.cpu_net().cloned());
    let w = 2.5f32;
    let mut guided = Guided::new(
        net.stream(vec![cond.clone()]).expect("c").with_cpu(m.cpu_net().cloned()),
        net.stream(vec![cond]).expect("u").with_cpu(m.cpu_net().cloned()).unconditional(),
        Guidance::new(f64::from(w)),
    )
    .expect("guided");
    let got = common::values(&guided.eps_frames(0, 420, &x, 0..frames, 0..frames).expect("eps"));
    let want: Vec<f32> = u.iter().zip(&c).map(|(u, c)| u + w * (c - u)).collect();
    let scale = want.iter().fold(0.0f32, |s, v| s.max(v.abs()));
    assert!(common::max_abs_diff(&got, &want) <= 1e-5 * scale.max(1.0));
    for bad in [-0.5, f64::NAN, f64::INFINITY] {
        let cond = net
            .audio_condition(
                LocalExtractor::log_mel(persona_gestor_model::mel::LogMelConfig::new(16))
                    .tokens(&wave, &device)
                    .expect("tokens"),
                frames,
            )
            .expect("cond");
        let made = Guided::new(
            net.stream(vec![cond.clone()]).expect("c"),
            net.stream(vec![cond]).expect("u").unconditional(),
            Guidance::new(bad),
        );
        assert!(matches!(made, Err(ModelError::InvalidInput(_))), "weight {bad} must be refused");
    }
}

#[test]
fn guided_sampling_streams_exactly_and_a_weight_of_one_is_the_plain_sampler() {
    let m = model();
    let wave = speech_like(3.0, 140.0);
    let kind = SamplerKind::Ddim { steps: 5, eta: 0.4, grid: TimestepGrid::Trailing };
    let plain = SamplerOptions::new(kind);
    let guided = SamplerOptions { guidance: Some(Guidance::new(2.0)), ..plain };
    let whole = m.generate_with(&wave, guided, 7, &mut go).expect("guided");
    assert!(whole.data.iter().all(|v| v.is_finite()));
    let mut stream = m.stream(&wave, guided, 7).expect("stream");
    let mut data = Vec::new();
    for size in [1, 9, 4].into_iter().cycle() {
        if stream.is_done() {
            break;
        }
        data.extend(stream.next_chunk(size, &mut go).expect("chunk").data);
    }
    assert_eq!(data, whole.data, "a guided line in chunks is the whole guided line");
    let reference = m.generate_with(&wave, plain, 7, &mut go).expect("plain");
    assert_eq!(
        m.generate_with(&wave, SamplerOptions { guidance: Some(Guidance::new(1.0)), ..plain }, 7, &mut go)
            .expect("w = 1")
            .data,
        reference.data
    );
    let scale = reference.data.iter().fold(0.0f32, |s, v| s.max(v.abs()));
    assert!(common::max_abs_diff(&whole.data, &reference.data) > 1e-3 * scale, "guidance 2 must change the clip");
    assert!(matches!(
        m.generate_with(&wave, SamplerOptions { guidance: Some(Guidance::new(-1.0)), ..plain }, 7, &mut go),
        Err(ModelError::InvalidInput(_))
    ));
}

#[test]
fn guidance_applies_only_at_the_steps_it_names() {
    let m = model();
    let wave = speech_like(2.0, 160.0);
    // Trailing, 5 steps: t = 999, 749, 500, 250, 0.
    let plain = SamplerOptions::new(SamplerKind::Ddim { steps: 5, eta: 0.0, grid: TimestepGrid::Trailing });
    let with = |steps: (usize, usize)| SamplerOptions {
        guidance: Some(Guidance { weight: 3.0, steps, keep_style: false }),
        ..plain
    };
    let run = |o: SamplerOptions| m.generate_with(&wave, o, 2, &mut go).expect("clip").data;
    let reference = run(plain);
    assert_eq!(run(with((800, 990))), reference, "no step of the grid lies in 800..=990");
    assert_eq!(run(with((600, 100))), reference, "an empty range guides nothing");
    let low = run(with((0, 300)));
    let every = run(with((0, 999)));
    let scale = reference.iter().fold(0.0f32, |s, v| s.max(v.abs()));
    assert!(common::max_abs_diff(&low, &reference) > 1e-4 * scale, "the two low steps are guided");
    assert!(common::max_abs_diff(&low, &every) > 1e-4 * scale, "the three high steps are not");
    let mut stream = m.stream(&wave, with((0, 300)), 2).expect("stream");
    let mut data = Vec::new();
    while !stream.is_done() {
        data.extend(stream.next_chunk(6, &mut go).expect("chunk").data);
    }
    assert_eq!(data, low, "a partly guided line streams exactly");
    // Against the style-only pass: another clip than against the zeroed condition, and it
    // streams exactly too.
    let styled = SamplerOptions { guidance: Some(Guidance { keep_style: true, ..Guidance::new(3.0) }), ..plain };
    let kept = run(styled);
    assert!(common::max_abs_diff(&kept, &every) > 1e-4 * scale, "the style-only pass is another u");
    let mut stream = m.stream(&wave, styled, 2).expect("stream");
    let mut data = Vec::new();
    while !stream.is_done() {
        data.extend(stream.next_chunk(7, &mut go).expect("chunk").data);
    }
    assert_eq!(data, kept);
}

#[test]
fn a_checkpoints_own_guidance_is_the_default_and_a_weight_of_one_turns_it_off() {
    let device = common::device();
    let m = model();
    let dir = std::env::temp_dir().join(format!("pg_guidance_default_{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let weights = dir.join("g.safetensors");
    m.net().save(&weights).expect("save");
    let own = Guidance { weight: 2.5, steps: (200, 999), keep_style: false };
    let cfg = PersonaGestorConfig { guidance: Some(own), ..m.net().config().clone() };
    std::fs::write(weights.with_extension("json"), serde_json::to_string(&cfg).expect("json")).expect("config");
    let LocalExtractorConfig::LogMel(mel) = cfg.local.clone() else { panic!("tiny uses log-mel") };
    let guided = GestureModel::new(
        PersonaGestorNet::load(&weights, &device).expect("load"),
        LocalExtractor::log_mel(mel),
        device.clone(),
    );
    assert_eq!(guided.net().config().guidance, Some(own), "the guidance survives the round trip");

    let wave = speech_like(2.0, 150.0);
    let plain = SamplerOptions::new(SamplerKind::Ddim { steps: 5, eta: 0.0, grid: TimestepGrid::Trailing });
    let run = |m: &GestureModel, o: SamplerOptions| m.generate_with(&wave, o, 3, &mut go).expect("clip").data;
    assert_eq!(
        run(&guided, plain),
        run(&m, SamplerOptions { guidance: Some(own), ..plain }),
        "no guidance named: the checkpoint's"
    );
    assert_eq!(
        run(&guided, SamplerOptions { guidance: Some(Guidance::new(1.0)), ..plain }),
        run(&m, plain),
        "a weight of 1 is the plain sampler"
    );
    let other = SamplerOptions { guidance: Some(Guidance::new(1.5)), ..plain };
    assert_eq!(run(&guided, other), run(&m, other), "a named guidance wins over the checkpoint's");

    // A config whose guidance is not a weight is refused when it loads, not when it samples.
    for bad in ["-1.0", "1e400"] {
        let text = serde_json::to_string(&cfg).expect("json").replace("\"weight\":2.5", &format!("\"weight\":{bad}"));
        assert!(text.contains(bad), "the weight was replaced");
        std::fs::write(weights.with_extension("json"), text).expect("config");
        assert!(PersonaGestorNet::load(&weights, &device).is_err(), "weight {bad} must be refused");
    }
    // Nor is a range of steps that runs backwards (it would guide no step, silently).
    let text = serde_json::to_string(&cfg).expect("json").replace("\"steps\":[200,999]", "\"steps\":[999,200]");
    assert!(text.contains("[999,200]"), "the range was replaced");
    std::fs::write(weights.with_extension("json"), text).expect("config");
    let err = PersonaGestorNet::load(&weights, &device).expect_err("a backwards range must be refused");
    assert!(err.to_string().contains("999"), "the error names the range: {err}");
    std::fs::remove_dir_all(&dir).ok();
}
