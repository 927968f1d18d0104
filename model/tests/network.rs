//! Behaviour of the paper-variant network: causality, TISA, frame counts, determinism,
//! batching and checkpoints.

mod common;

use burn::tensor::{Tensor, TensorData};
use persona_gestor_model::audio::Waveform;
use persona_gestor_model::extractor::LocalExtractor;
use persona_gestor_model::net::{LocalExtractorConfig, PersonaGestorConfig, PersonaGestorNet};
use persona_gestor_model::noise::Xoshiro;
use persona_gestor_model::sampler::SamplerKind;
use persona_gestor_model::schedule::TimestepGrid;
use persona_gestor_model::{CancelToken, GestureGenerator, GestureModel, ModelError, SamplerOptions};

const D: usize = 6;

fn untrained() -> PersonaGestorConfig {
    // Non-zero modulations so every path of the block is active.
    PersonaGestorConfig { zero_init: false, ..PersonaGestorConfig::tiny(D) }
}

fn model(config: PersonaGestorConfig) -> GestureModel {
    let device = common::device();
    let LocalExtractorConfig::LogMel(mel) = config.local.clone() else { panic!("tiny uses log-mel") };
    let net = PersonaGestorNet::new_seeded(config, &device, 1).expect("net");
    GestureModel::new(net, LocalExtractor::log_mel(mel), device)
}

/// A voiced-ish test signal: harmonics with a slow amplitude envelope.
fn speech_like(seconds: f64, pitch: f32) -> Waveform {
    let n = (seconds * 16_000.0).round() as usize;
    let mut rng = Xoshiro::new(9);
    let samples = (0..n)
        .map(|i| {
            let t = i as f32 / 16_000.0;
            let env = 0.5 + 0.5 * (2.0 * std::f32::consts::PI * 3.0 * t).sin();
            let tone: f32 = (1..5).map(|h| (2.0 * std::f32::consts::PI * pitch * h as f32 * t).sin() / h as f32).sum();
            0.2 * env * tone + 0.01 * rng.normal() as f32
        })
        .collect();
    Waveform::from_samples_16k(samples).expect("finite")
}

fn random(shape: [usize; 3], seed: u64) -> Vec<f32> {
    let mut r = Xoshiro::new(seed);
    (0..shape.iter().product::<usize>()).map(|_| r.normal() as f32).collect()
}

#[test]
fn attention_is_causal_up_to_the_encoder_reach() {
    let m = model(untrained());
    let device = m.device().clone();
    let wave = speech_like(2.0, 140.0);
    let tokens = LocalExtractor::log_mel(persona_gestor_model::mel::LogMelConfig::new(16))
        .tokens(&wave, &device)
        .expect("tokens");
    let cond = m.net().condition(vec![(tokens, 40)]).expect("cond");
    let base = random([1, 40, D], 1);
    let j = 25;
    let mut perturbed = base.clone();
    perturbed[j * D..].iter_mut().for_each(|v| *v += 1.5);
    let eps = |x: Vec<f32>| {
        common::values(
            &m.net().predict(Tensor::from_data(TensorData::new(x, [1, 40, D]), &device), &cond, &[500]).expect("eps"),
        )
    };
    let (a, b) = (eps(base), eps(perturbed));
    // The k=3 encoder lets frame j reach frame j−1; nothing earlier may move.
    let before = common::max_abs_diff(&a[..(j - 1) * D], &b[..(j - 1) * D]);
    assert!(before < 1e-5, "frames before {} changed by {before}", j - 1);
    let after = common::max_abs_diff(&a[(j - 1) * D..], &b[(j - 1) * D..]);
    assert!(after > 1e-3, "later frames should change, max change {after}");
}

#[test]
fn tisa_scores_depend_only_on_offset() {
    let net = PersonaGestorNet::new_seeded(untrained(), &common::device(), 2).expect("net");
    let tisa = net.blocks()[0].tisa();
    let t = 12;
    let scores = common::values(&tisa.scores(t));
    let heads = scores.len() / (t * t);
    let amp = common::values(&tisa.amplitude.val());
    let sharp = common::values(&tisa.sharpness.val());
    let off = common::values(&tisa.offset.val());
    let kernels = amp.len() / heads;
    for h in 0..heads {
        for i in 0..t {
            for j in 0..t {
                let k = j as f32 - i as f32;
                let want: f32 = (0..kernels)
                    .map(|s| {
                        amp[s * heads + h] * (-sharp[s * heads + h].abs() * (k - off[s * heads + h]).powi(2)).exp()
                    })
                    .sum();
                let got = scores[(h * t + i) * t + j];
                assert!((got - want).abs() < 1e-5, "h{h} i{i} j{j}: {got} vs {want}");
                if i + 1 < t && j + 1 < t {
                    assert_eq!(got, scores[(h * t + i + 1) * t + j + 1], "Toeplitz");
                }
            }
        }
    }
}

#[test]
fn frame_count_is_round_seconds_times_fps() {
    let m = model(untrained());
    let device = m.device().clone();
    let ex = LocalExtractor::log_mel(persona_gestor_model::mel::LogMelConfig::new(16));
    for (seconds, frames) in [(0.5, 10), (3.7, 74), (20.0, 400), (61.0, 1220)] {
        let wave = Waveform::from_samples_16k(vec![0.0; (seconds * 16_000.0) as usize]).expect("silence");
        assert_eq!(m.frames_for(&wave), frames, "{seconds} s");
        let cond = m.net().condition(vec![(ex.tokens(&wave, &device).expect("tokens"), frames)]).expect("cond");
        assert_eq!(cond.features.dims(), [1, frames, 32], "{seconds} s");
    }
}

fn fast() -> SamplerOptions {
    SamplerOptions::new(SamplerKind::Ddim { steps: 4, eta: 0.5, grid: TimestepGrid::Trailing })
}

#[test]
fn same_seed_same_clip_other_seed_other_clip() {
    let m = model(untrained());
    let wave = speech_like(0.5, 180.0);
    let none = CancelToken::new();
    let a = m.generate(&wave, fast(), 7, &none).expect("a");
    let b = m.generate(&wave, fast(), 7, &none).expect("b");
    let c = m.generate(&wave, fast(), 8, &none).expect("c");
    assert_eq!((a.frames, a.channels), (10, D));
    assert_eq!(a.data, b.data);
    assert!(common::max_abs_diff(&a.data, &c.data) > 1e-2);
    assert!(a.data.iter().all(|v| v.is_finite()));
}

#[test]
fn batch_items_match_their_solo_runs() {
    let m = model(untrained());
    let (w1, w2) = (speech_like(1.3, 120.0), speech_like(0.6, 220.0));
    let batch =
        m.generate_batch(&[(&w1, 3), (&w2, 4)], fast(), &mut |_| std::ops::ControlFlow::Continue(())).expect("batch");
    let none = CancelToken::new();
    let solo1 = m.generate(&w1, fast(), 3, &none).expect("solo 1");
    let solo2 = m.generate(&w2, fast(), 4, &none).expect("solo 2");
    assert_eq!((batch[0].frames, batch[1].frames), (26, 12));
    // Untrained outputs are large (x̂₀ at t = 999 is x/√ᾱ ≈ 1e6·x), so compare relatively.
    for (got, want) in [(&batch[0].data, &solo1.data), (&batch[1].data, &solo2.data)] {
        let scale = want.iter().fold(0.0f32, |m, v| m.max(v.abs()));
        let rel = common::max_abs_diff(got, want) / scale;
        assert!(rel < 1e-5, "relative difference {rel} (scale {scale})");
    }
}

#[test]
fn cancelled_generation_stops() {
    let m = model(untrained());
    let token = CancelToken::new();
    token.cancel();
    assert!(matches!(m.generate(&speech_like(0.5, 150.0), fast(), 1, &token), Err(ModelError::Cancelled)));
}

#[test]
fn too_short_audio_is_a_typed_error() {
    let m = model(untrained());
    let wave = Waveform::from_samples_16k(vec![0.0; 300]).expect("finite");
    assert!(matches!(m.generate(&wave, fast(), 1, &CancelToken::new()), Err(ModelError::AudioTooShort { .. })));
}

#[test]
fn checkpoint_round_trip_and_mismatch_errors() {
    let dir = std::env::temp_dir().join(format!("pg-ckpt-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("tmp");
    let path = dir.join("net.safetensors");
    let device = common::device();
    let m = model(untrained());
    m.net().save(&path).expect("save");
    let loaded = GestureModel::load(&path, None, device.clone()).expect("load");
    let wave = speech_like(0.5, 150.0);
    let none = CancelToken::new();
    assert_eq!(
        m.generate(&wave, fast(), 5, &none).expect("a").data,
        loaded.generate(&wave, fast(), 5, &none).expect("b").data
    );
    // A checkpoint of another width must be refused, naming tensors.
    let other =
        PersonaGestorNet::new_seeded(PersonaGestorConfig { hidden: 16, ..untrained() }, &device, 3).expect("net");
    let other_path = dir.join("other.safetensors");
    other.save(&other_path).expect("save");
    std::fs::copy(path.with_extension("json"), other_path.with_extension("json")).expect("swap config");
    let err = PersonaGestorNet::load(&other_path, &device).expect_err("mismatch");
    assert!(err.to_string().contains("encoder"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

/// `bytes` (an f32 safetensors file) with every tensor rounded to bf16 (to nearest, ties to
/// even), stored as BF16 (`stored_as_bf16`) or widened back to F32.
fn rounded_to_bf16(bytes: &[u8], stored_as_bf16: bool) -> Vec<u8> {
    use safetensors::{Dtype, SafeTensors};
    let st = SafeTensors::deserialize(bytes).expect("safetensors");
    let mut out = Vec::new();
    for (name, view) in st.tensors() {
        assert_eq!(view.dtype(), Dtype::F32, "{name}");
        let halves: Vec<u16> = view
            .data()
            .chunks_exact(4)
            .map(|b| {
                let u = u32::from_le_bytes([b[0], b[1], b[2], b[3]]);
                ((u + 0x7fff + ((u >> 16) & 1)) >> 16) as u16
            })
            .collect();
        let data: Vec<u8> = if stored_as_bf16 {
            halves.iter().flat_map(|h| h.to_le_bytes()).collect()
        } else {
            halves.iter().flat_map(|h| (u32::from(*h) << 16).to_le_bytes()).collect()
        };
        out.push((name, view.shape().to_vec(), data));
    }
    let dtype = if stored_as_bf16 { Dtype::BF16 } else { Dtype::F32 };
    let views: Vec<_> = out
        .iter()
        .map(|(n, shape, data)| {
            (n.clone(), safetensors::tensor::TensorView::new(dtype, shape.clone(), data).expect("view"))
        })
        .collect();
    safetensors::serialize(views, None).expect("serialize")
}

#[test]
fn a_bf16_checkpoint_loads_as_its_values_in_f32() {
    let dir = std::env::temp_dir().join(format!("pg-bf16-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("tmp");
    let path = dir.join("net.safetensors");
    let device = common::device();
    model(untrained()).net().save(&path).expect("save");
    let config = std::fs::read_to_string(path.with_extension("json")).expect("config");
    let bytes = std::fs::read(&path).expect("weights");
    let half = rounded_to_bf16(&bytes, true);
    assert!(half.len() < bytes.len() * 6 / 10, "{} of {} bytes", half.len(), bytes.len());
    // Loaded, then run, as the same values held in f32 (it used to fail inside burn on the
    // first product, mixing bf16 weights with f32 activations).
    let a = PersonaGestorNet::from_bytes(half, &config, "bf16", &device).expect("bf16 loads");
    let b = PersonaGestorNet::from_bytes(rounded_to_bf16(&bytes, false), &config, "f32", &device).expect("f32 loads");
    let mel = |net: &PersonaGestorNet| {
        let LocalExtractorConfig::LogMel(mel) = net.config().local.clone() else { panic!("tiny uses log-mel") };
        LocalExtractor::log_mel(mel)
    };
    let (ea, eb) = (mel(&a), mel(&b));
    let (a, b) = (GestureModel::new(a, ea, device.clone()), GestureModel::new(b, eb, device));
    let wave = speech_like(0.5, 150.0);
    let none = CancelToken::new();
    let (ga, gb) = (a.generate(&wave, fast(), 5, &none).expect("a"), b.generate(&wave, fast(), 5, &none).expect("b"));
    assert!(ga.data.iter().all(|v| v.is_finite()));
    assert_eq!(ga.data, gb.data, "bf16 widens exactly");
    // And it is the rounded network, not the original.
    let original = model(untrained()).generate(&wave, fast(), 5, &none).expect("original");
    assert_ne!(ga.data, original.data);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn presets_have_the_documented_sizes() {
    let paper = PersonaGestorConfig::paper(75);
    assert_eq!((paper.hidden, paper.blocks, paper.heads, paper.audio_dim), (1280, 12, 16, 1024));
    let LocalExtractorConfig::Wavlm { layer, wavlm, .. } = &paper.local else { panic!("paper uses WavLM") };
    assert_eq!((*layer, wavlm.hidden_size, wavlm.num_hidden_layers), (12, 1024, 24));
    let small = PersonaGestorNet::new_seeded(PersonaGestorConfig::small(75), &common::device(), 4).expect("small");
    let n = small.parameter_count();
    assert!((5_000_000..15_000_000).contains(&n), "small preset has {n} parameters");
}

#[test]
fn nan_weights_and_impossible_configs_are_refused_before_use() {
    let dir = std::env::temp_dir().join(format!("pg-nan-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("tmp");
    let path = dir.join("net.safetensors");
    let device = common::device();
    model(untrained()).net().save(&path).expect("save");
    let config = std::fs::read_to_string(path.with_extension("json")).expect("config");
    let mut bytes = std::fs::read(&path).expect("weights");
    // The last four bytes are the last value of the last tensor: make it NaN.
    let n = bytes.len();
    bytes[n - 4..].copy_from_slice(&f32::NAN.to_le_bytes());
    match PersonaGestorNet::from_bytes(bytes.clone(), &config, "nan", &device) {
        Err(ModelError::WeightMismatch { problems, .. }) => {
            assert!(problems.len() == 1 && problems[0].contains("non-finite value (NaN"), "{problems:?}")
        }
        other => panic!("{other:?}"),
    }
    // A config asking for a billion-wide network is refused, not allocated.
    let mut huge: serde_json::Value = serde_json::from_str(&config).expect("json");
    huge["hidden"] = serde_json::json!(1_000_000_000u64);
    let err = PersonaGestorNet::from_bytes(bytes.clone(), &huge.to_string(), "huge", &device).expect_err("refused");
    assert!(err.to_string().contains("hidden = 1000000000 is over the limit of 16384"), "{err}");
    // One within the caps but far larger than the file cannot be this file's.
    let mut wide = serde_json::from_str::<serde_json::Value>(&config).expect("json");
    wide["hidden"] = serde_json::json!(4096);
    wide["heads"] = serde_json::json!(4);
    let err = PersonaGestorNet::from_bytes(bytes, &wide.to_string(), "wide", &device).expect_err("refused");
    assert!(err.to_string().contains("the config describes at least"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn the_post_filter_comes_from_the_checkpoint() {
    let dir = std::env::temp_dir().join(format!("pg-smooth-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("tmp");
    let path = dir.join("net.safetensors");
    let device = common::device();
    model(untrained()).net().save(&path).expect("save");
    let config: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(path.with_extension("json")).expect("config")).expect("json");
    assert_eq!(config["smoothing"], serde_json::json!([21, 4]), "saved with the checkpoint");
    let bytes = std::fs::read(&path).expect("weights");
    // `None`: the field left out, as in configs written before it existed.
    let with = |smoothing: Option<serde_json::Value>| {
        let mut c = config.clone();
        match smoothing {
            None => drop(c.as_object_mut().expect("object").remove("smoothing")),
            Some(v) => c["smoothing"] = v,
        }
        let LocalExtractorConfig::LogMel(mel) = untrained().local else { panic!("tiny uses log-mel") };
        PersonaGestorNet::from_bytes(bytes.clone(), &c.to_string(), "net", &device)
            .map(|net| GestureModel::new(net, LocalExtractor::log_mel(mel), device.clone()))
    };
    // Older configs have no field: the spec's 21 / 4.
    assert_eq!(with(None).expect("loads").default_smoothing(), Some((21, 4)));
    assert_eq!(with(Some(serde_json::json!([11, 4]))).expect("loads").default_smoothing(), Some((11, 4)));
    assert_eq!(with(Some(serde_json::Value::Null)).expect("loads").default_smoothing(), None);
    for bad in [serde_json::json!([10, 4]), serde_json::json!([5, 5]), serde_json::json!([403, 4])] {
        let err = with(Some(bad.clone())).expect_err("refused");
        assert!(err.to_string().contains("odd window"), "{bad}: {err}");
    }
    // So does the grid of its few-step runs: the truncated one for configs without the field,
    // the strided one from 10 steps whatever the config says.
    let grid = |few: Option<&str>| {
        let mut c = config.clone();
        match few {
            None => drop(c.as_object_mut().expect("object").remove("few_step_grid")),
            Some(g) => c["few_step_grid"] = serde_json::json!(g),
        }
        let LocalExtractorConfig::LogMel(mel) = untrained().local else { panic!("tiny uses log-mel") };
        PersonaGestorNet::from_bytes(bytes.clone(), &c.to_string(), "net", &device)
            .map(|net| GestureModel::new(net, LocalExtractor::log_mel(mel), device.clone()))
    };
    assert_eq!(config["few_step_grid"], serde_json::json!("truncated"), "saved with the checkpoint");
    use persona_gestor_model::schedule::TimestepGrid;
    let at = |m: &GestureModel| [4, 9, 10].map(|s| m.grid_for_steps(s));
    assert_eq!(
        at(&grid(None).expect("loads")),
        [TimestepGrid::Truncated, TimestepGrid::Truncated, TimestepGrid::Strided]
    );
    assert_eq!(at(&grid(Some("strided")).expect("loads")), [TimestepGrid::Strided; 3]);
    assert!(grid(Some("sideways")).is_err(), "an unknown grid is refused");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_seeded_network_is_the_same_whatever_draws_beside_it() {
    use std::sync::Arc;
    use std::sync::atomic::{AtomicBool, Ordering};
    let device = common::device();
    // Another thread draws unseeded networks from burn's shared generator all along (as a
    // parallel test or a second run would).
    let stop = Arc::new(AtomicBool::new(false));
    let noisy = std::thread::spawn({
        let (device, stop) = (device.clone(), stop.clone());
        move || {
            let mut made = 0usize;
            while !stop.load(Ordering::Relaxed) {
                PersonaGestorNet::new(untrained(), &device).expect("net");
                made += 1;
            }
            made
        }
    });
    // Every weight, in the module's order.
    struct Weights(Vec<f32>);
    impl burn::module::ModuleVisitor for Weights {
        fn visit_float<const D: usize>(&mut self, param: &burn::module::Param<Tensor<D>>) {
            self.0.extend(param.val().into_data().try_to_vec::<f32>().expect("f32"));
        }
    }
    let weights: Vec<Vec<f32>> = [7, 7, 8]
        .iter()
        .map(|&seed| {
            let net = PersonaGestorNet::new_seeded(untrained(), &device, seed).expect("net");
            let mut w = Weights(Vec::new());
            burn::module::Module::visit(&net, &mut w);
            w.0
        })
        .collect();
    stop.store(true, Ordering::Relaxed);
    let made = noisy.join().expect("the other thread");
    assert!(weights[0] == weights[1], "seed 7 twice gave two networks ({made} drawn beside)");
    assert!(weights[0] != weights[2], "seeds 7 and 8 gave the same network");
}
