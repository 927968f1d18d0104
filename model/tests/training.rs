//! The ε-MSE loss of paper Algorithm 1 (and a v-network's v-MSE): its value, and that AdamW on
//! it learns.

mod common;

use burn::optim::{AdamWConfig, GradientsParams};
use burn::tensor::{Tensor, TensorData};
use persona_gestor_model::audio::Waveform;
use persona_gestor_model::extractor::LocalExtractor;
use persona_gestor_model::mel::LogMelConfig;
use persona_gestor_model::net::{PersonaGestorConfig, PersonaGestorNet};
use persona_gestor_model::noise::Xoshiro;
use persona_gestor_model::sampler::Prediction;

const D: usize = 4;

fn randn(n: usize, seed: u64) -> Vec<f32> {
    let mut r = Xoshiro::new(seed);
    (0..n).map(|_| r.normal() as f32).collect()
}

fn setup(
    device: &burn::tensor::Device,
) -> (PersonaGestorNet, persona_gestor_model::net::Condition, Tensor<3>, Tensor<3>) {
    let cfg = PersonaGestorConfig { zero_init: false, cond_dropout: 0.0, ..PersonaGestorConfig::tiny(D) };
    let net = PersonaGestorNet::new_seeded(cfg, device, 1).expect("net");
    let wave = Waveform::from_samples_16k(randn(16_000, 3).into_iter().map(|v| 0.1 * v).collect()).expect("wave");
    let tokens = LocalExtractor::log_mel(LogMelConfig::new(16)).tokens(&wave, device).expect("tokens");
    let cond = net.condition(vec![(tokens, 20)]).expect("cond");
    // A smooth target motion and fixed noise.
    let x0: Vec<f32> = (0..20 * D).map(|i| ((i / D) as f32 * 0.3 + (i % D) as f32).sin()).collect();
    let x0 = Tensor::from_data(TensorData::new(x0, [1, 20, D]), device);
    let noise = Tensor::from_data(TensorData::new(randn(20 * D, 4), [1, 20, D]), device);
    (net, cond, x0, noise)
}

#[test]
fn loss_is_the_mse_of_predicted_noise() {
    let device = common::device();
    let (net, cond, x0, noise) = setup(&device);
    let schedule = net.schedule();
    let t = 321;
    let loss = net.loss(x0.clone(), &cond, &[t], noise.clone(), &schedule).expect("loss").into_scalar::<f32>();
    let (a, b) = schedule.q_sample_coefs(t);
    let x_t = x0 * (a as f32) + noise.clone() * (b as f32);
    let eps = common::values(&net.predict(x_t.clone(), &cond, &[t]).expect("eps"));
    // x̂₀ = (x − √(1−ᾱ)·ε̂) / √ᾱ.
    let x0_hat = common::values(&net.predict_x0(x_t.clone(), &cond, &[t]).expect("x̂₀"));
    let want_x0: Vec<f32> = common::values(&x_t).iter().zip(&eps).map(|(x, e)| (x - b as f32 * e) / a as f32).collect();
    assert!(common::max_abs_diff(&x0_hat, &want_x0) < 1e-5, "x̂₀");
    let want = eps.iter().zip(common::values(&noise)).map(|(e, n)| (e - n).powi(2)).sum::<f32>() / eps.len() as f32;
    assert!((loss - want).abs() < 1e-5 * want.max(1.0), "{loss} vs {want}");
}

#[test]
fn a_v_networks_loss_is_the_mse_of_predicted_velocity() {
    let device = common::device();
    let cfg = PersonaGestorConfig {
        zero_init: false,
        cond_dropout: 0.0,
        prediction: Prediction::V,
        ..PersonaGestorConfig::tiny(D)
    };
    let net = PersonaGestorNet::new_seeded(cfg, &device, 2).expect("net");
    let (_, _, x0, noise) = setup(&device);
    let cond = net.condition(vec![(cond_tokens(&device), 20)]).expect("cond");
    let schedule = net.schedule();
    for t in [30, 321, 990] {
        let loss = net.loss(x0.clone(), &cond, &[t], noise.clone(), &schedule).expect("loss").into_scalar::<f32>();
        let (a, b) = schedule.q_sample_coefs(t);
        let x_t = x0.clone() * (a as f32) + noise.clone() * (b as f32);
        let out = common::values(&net.predict(x_t.clone(), &cond, &[t]).expect("v"));
        // x̂₀ = √ᾱ·x − √(1−ᾱ)·v̂.
        let x0_hat = common::values(&net.predict_x0(x_t.clone(), &cond, &[t]).expect("x̂₀"));
        let want_x0: Vec<f32> =
            common::values(&x_t).iter().zip(&out).map(|(x, o)| a as f32 * x - b as f32 * o).collect();
        assert!(common::max_abs_diff(&x0_hat, &want_x0) < 1e-5, "t = {t}");
        let v: Vec<f32> =
            common::values(&noise).iter().zip(common::values(&x0)).map(|(e, x)| a as f32 * e - b as f32 * x).collect();
        let want = out.iter().zip(&v).map(|(o, v)| (o - v).powi(2)).sum::<f32>() / out.len() as f32;
        assert!((loss - want).abs() < 1e-5 * want.max(1.0), "t = {t}: {loss} vs {want}");
        // Not the ε target: at t = 990 (ᾱ ≈ 1e-7) v ≈ −x₀, far from ε.
        let eps_mse =
            out.iter().zip(common::values(&noise)).map(|(o, n)| (o - n).powi(2)).sum::<f32>() / out.len() as f32;
        assert!((loss - eps_mse).abs() > 1e-3 * want.max(1e-3), "t = {t}: the v loss is not the ε loss");
    }
}

#[test]
fn adamw_reduces_the_loss() {
    let device = common::device().autodiff();
    let (mut net, cond, x0, noise) = setup(&device);
    let schedule = net.schedule();
    let steps = [100usize];
    let mut optim = AdamWConfig::new().init();
    let first = net.loss(x0.clone(), &cond, &steps, noise.clone(), &schedule).expect("loss").into_scalar::<f32>();
    for _ in 0..40 {
        let cond = net.condition(vec![(cond_tokens(&device), 20)]).expect("cond");
        let loss = net.loss(x0.clone(), &cond, &steps, noise.clone(), &schedule).expect("loss");
        let grads = GradientsParams::from_grads(loss.backward(), &net);
        net = optim.step(2e-3, net, grads);
    }
    let cond = net.condition(vec![(cond_tokens(&device), 20)]).expect("cond");
    let last = net.loss(x0, &cond, &steps, noise, &schedule).expect("loss").into_scalar::<f32>();
    assert!(last < 0.5 * first, "loss {first} → {last}");
}

fn cond_tokens(device: &burn::tensor::Device) -> Tensor<3> {
    let wave = Waveform::from_samples_16k(randn(16_000, 3).into_iter().map(|v| 0.1 * v).collect()).expect("wave");
    LocalExtractor::log_mel(LogMelConfig::new(16)).tokens(&wave, device).expect("tokens")
}

#[test]
fn item_weights_scale_the_loss() {
    let device = common::device();
    let (net, cond, x0, noise) = setup(&device);
    let schedule = net.schedule();
    let plain = net.loss(x0.clone(), &cond, &[400], noise.clone(), &schedule).expect("loss").into_scalar::<f32>();
    let weighted = net
        .loss_weighted(x0.clone(), &cond, &[400], noise.clone(), &schedule, &[0.25])
        .expect("loss")
        .into_scalar::<f32>();
    assert!((weighted - 0.25 * plain).abs() <= 1e-6 * plain.max(1.0), "{weighted} vs {plain}");
    assert!(net.loss_weighted(x0.clone(), &cond, &[400], noise.clone(), &schedule, &[f32::NAN]).is_err());
    assert!(net.loss_weighted(x0, &cond, &[400], noise, &schedule, &[1.0, 1.0]).is_err(), "one weight per item");
}

#[test]
fn velocity_term_is_the_mse_of_residual_differences() {
    let device = common::device();
    let (net, cond, x0, noise) = setup(&device);
    let schedule = net.schedule();
    let (t, w, lambda) = (250, 0.5f32, 2.0f32);
    let with = |v: f32| {
        net.loss_with_velocity(x0.clone(), &cond, &[t], noise.clone(), &schedule, &[w], v)
            .expect("loss")
            .into_scalar::<f32>()
    };
    let (a, b) = schedule.q_sample_coefs(t);
    let x_t = x0.clone() * (a as f32) + noise.clone() * (b as f32);
    let r: Vec<f32> = common::values(&net.predict(x_t, &cond, &[t]).expect("eps"))
        .iter()
        .zip(common::values(&noise))
        .map(|(e, n)| e - n)
        .collect();
    let plain = w * r.iter().map(|v| v * v).sum::<f32>() / r.len() as f32;
    let diffs = (0..19 * D).map(|i| (r[i + D] - r[i]).powi(2)).sum::<f32>() / (19 * D) as f32;
    let want = plain + lambda * w * diffs;
    let got = with(lambda);
    assert!((got - want).abs() < 1e-5 * want.max(1.0), "{got} vs {want}");
    // The term is a real addition here (the residual is not constant over frames).
    assert!(diffs > 0.1 * plain / w, "{diffs} vs {plain}");
    assert_eq!(
        with(0.0),
        net.loss_weighted(x0.clone(), &cond, &[t], noise.clone(), &schedule, &[w]).expect("loss").into_scalar::<f32>()
    );
    for bad in [-1.0, f32::NAN, f32::INFINITY] {
        assert!(
            net.loss_with_velocity(x0.clone(), &cond, &[t], noise.clone(), &schedule, &[w], bad).is_err(),
            "{bad} refused"
        );
    }
}
