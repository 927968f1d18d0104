//! WavLM on the CPU kernels against burn's path (`wavlm_parity.rs` checks both against HF),
//! on both fixture models (Base-style post-LN with GroupNorm, Large-style pre-LN with
//! LayerNorms) and on random weights at the real Base and Large widths (d_h = 64 over several
//! panels, 512-channel convs in many blocks, conv biases): every intermediate, a batch, lines
//! long enough for several attention tiles, and the switch back to burn's path.

mod common;

use burn::module::{Module, ModuleMapper, Param};
use burn::tensor::{Tensor, TensorData};
use persona_gestor_model::noise::Xoshiro;
use persona_gestor_model::wavlm::{WavLm, WavLmConfig};

fn model(name: &str) -> WavLm {
    let dir = common::fixture_dir("PERSONA_GESTOR_WAVLM_FIXTURES", "wavlm").join(name);
    WavLm::from_hf_dir(&dir, &common::device()).unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
}

/// A speech-like test signal: noise under a syllable-rate envelope plus a gliding tone.
fn signal(samples: usize, seed: u64) -> Vec<f32> {
    let mut rng = Xoshiro::new(seed);
    (0..samples)
        .map(|i| {
            let s = i as f32 / 16_000.0;
            let envelope = (0.5 + 0.5 * (std::f32::consts::TAU * 4.0 * s).sin()).powi(2);
            let tone = (std::f32::consts::TAU * (180.0 + 40.0 * s) * s).sin();
            0.3 * envelope * (tone + 0.5 * rng.normal() as f32)
        })
        .collect()
}

fn wave(data: Vec<f32>, batch: usize) -> Tensor<2> {
    let len = data.len() / batch;
    Tensor::from_data(TensorData::new(data, [batch, len]), &common::device())
}

/// Max |got − want| over the largest |want|.
fn rel(got: &[f32], want: &[f32]) -> f32 {
    let scale = want.iter().fold(1e-30f32, |m, v| m.max(v.abs()));
    common::max_abs_diff(got, want) / scale
}

/// Every parameter drawn afresh: vectors (norm affines, biases, gate constants) 1 + 0.2·N,
/// matrices and kernels N / √fan-in, so activations stay of order one.
struct Randomise(Xoshiro);

impl ModuleMapper for Randomise {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let t = param.val();
        let (shape, device) = (t.shape(), t.device());
        let dims = t.dims();
        // burn's Linear is [in, out]; a conv [out, in / groups, k].
        let fan_in: usize = match D {
            1 => 1,
            2 => dims[0],
            _ => dims[1..].iter().product(),
        };
        let n = dims.iter().product();
        let data: Vec<f32> = (0..n)
            .map(|_| {
                let z = self.0.normal() as f32;
                if D == 1 { 1.0 + 0.2 * z } else { z / (fan_in as f32).sqrt() }
            })
            .collect();
        Param::from_tensor(Tensor::from_data(TensorData::new(data, shape), &device))
    }
}

#[test]
fn random_weights_at_the_real_widths_match_burns_path() {
    for (config, seed) in [(WavLmConfig::base(), 11), (WavLmConfig::large(), 12)] {
        let config = WavLmConfig { num_hidden_layers: 2, conv_bias: true, ..config };
        let name = format!("{} wide", config.hidden_size);
        let mut m = WavLm::zeros(config, &common::device()).expect("model").map(&mut Randomise(Xoshiro::new(seed)));
        m.set_cpu_kernels(true);
        assert!(m.has_cpu_kernels());
        // 1.5 s: 74 tokens (two query tiles), 2399 second-conv frames (10 blocks of 256).
        let data = signal(24_000, seed);
        let cpu = m.forward(wave(data.clone(), 1), 2).expect("cpu");
        let back = m.forward_backend(wave(data, 1), 2).expect("backend");
        for (what, a, b) in [
            ("conv_features", &cpu.conv_features, &back.conv_features),
            ("pos_conv_embedding", &cpu.pos_conv_embedding, &back.pos_conv_embedding),
            ("hidden state 1", &cpu.hidden_states[1], &back.hidden_states[1]),
            (
                "last_hidden_state",
                cpu.last_hidden_state.as_ref().expect("ran"),
                back.last_hidden_state.as_ref().expect("ran"),
            ),
        ] {
            let (a, b) = (common::values(a), common::values(b));
            let spread = b.iter().fold(0.0f32, |m, v| m.max(v.abs()));
            assert!(spread > 0.1, "{name}: {what} is degenerate (max |v| {spread})");
            let d = rel(&a, &b);
            assert!(d <= 1e-5, "{name}: {what} differs from burn's path by {d:e} of its scale");
        }
    }
}

#[test]
fn every_intermediate_matches_burns_path_on_both_styles() {
    for name in ["base_style", "large_style"] {
        let m = model(name);
        assert!(m.has_cpu_kernels(), "{name}: a CPU-device model takes the CPU kernels");
        let layers = m.config().num_hidden_layers;
        // Two items of 2.6 s: 129 tokens (three 64-query tiles), 8319 first-conv frames.
        let data = [signal(41_600, 1), signal(41_600, 2)].concat();
        let cpu = m.forward(wave(data.clone(), 2), layers).expect("cpu");
        let back = m.forward_backend(wave(data, 2), layers).expect("backend");
        let pairs = [
            ("conv_features", &cpu.conv_features, &back.conv_features),
            ("extract_features", &cpu.extract_features, &back.extract_features),
            ("projected_features", &cpu.projected_features, &back.projected_features),
            ("pos_conv_embedding", &cpu.pos_conv_embedding, &back.pos_conv_embedding),
            (
                "last_hidden_state",
                cpu.last_hidden_state.as_ref().expect("ran"),
                back.last_hidden_state.as_ref().expect("ran"),
            ),
        ];
        for (what, a, b) in pairs {
            assert_eq!(a.dims(), b.dims(), "{name}: {what}");
            let d = rel(&common::values(a), &common::values(b));
            assert!(d <= 1e-5, "{name}: {what} differs from burn's path by {d:e} of its scale");
        }
        assert_eq!(cpu.hidden_states.len(), layers + 1);
        for (i, (a, b)) in cpu.hidden_states.iter().zip(&back.hidden_states).enumerate() {
            let d = rel(&common::values(a), &common::values(b));
            assert!(d <= 1e-5, "{name}: hidden state {i} differs from burn's path by {d:e} of its scale");
        }
    }
}

#[test]
fn hidden_states_are_the_full_pass_bit_for_bit_and_items_are_independent() {
    let m = model("large_style");
    let (a, b) = (signal(20_000, 3), signal(20_000, 4));
    let full = m.forward(wave([a.clone(), b.clone()].concat(), 2), 3).expect("full");
    for k in 0..=3 {
        let hk = m.hidden_state(wave([a.clone(), b.clone()].concat(), 2), k).expect("hidden state");
        assert_eq!(common::values(&hk), common::values(&full.hidden_states[k]), "state {k}");
    }
    // An item alone gets the bits it gets in a batch.
    let alone = m.hidden_state(wave(b.clone(), 1), 2).expect("alone");
    let batched = common::values(&full.hidden_states[2]);
    assert_eq!(common::values(&alone), batched[batched.len() / 2..]);
}

#[test]
fn the_kernels_switch_off_to_burns_path_and_bad_input_is_refused() {
    let mut m = model("base_style");
    let x = signal(24_000, 5);
    let on = common::values(&m.hidden_state(wave(x.clone(), 1), 2).expect("on"));
    m.set_cpu_kernels(false);
    assert!(!m.has_cpu_kernels());
    let off = common::values(&m.hidden_state(wave(x.clone(), 1), 2).expect("off"));
    let backend = common::values(&m.forward_backend(wave(x.clone(), 1), 2).expect("backend").hidden_states[2]);
    assert_eq!(off, backend, "with the kernels off, burn's path runs");
    assert_ne!(on, off, "the two paths round differently, so the switch is observable");
    m.set_cpu_kernels(true);
    assert!(m.has_cpu_kernels());
    assert_eq!(common::values(&m.hidden_state(wave(x, 1), 2).expect("on again")), on, "repacking gives the same bits");
    // Fewer samples than the receptive field, and a layer the model lacks, are typed errors.
    assert!(m.hidden_state(wave(vec![0.1; 399], 1), 1).is_err());
    assert!(m.forward(wave(vec![0.1; 300], 1), 1).is_err());
    assert!(m.hidden_state(wave(vec![0.1; 4000], 1), 4).is_err());
    // Silence (every conv output constant, a zero variance) stays finite.
    let silent = common::values(&m.hidden_state(wave(vec![0.0; 8000], 1), 3).expect("silence"));
    assert!(silent.iter().all(|v| v.is_finite()));
}
