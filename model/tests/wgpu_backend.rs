//! The wgpu path gives the CPU path's numbers (run with `--features wgpu`; on a machine
//! without a GPU, Mesa's lavapipe serves Vulkan).
#![cfg(feature = "wgpu")]

mod common;

use burn::module::Module;
use burn::tensor::{Tensor, TensorData};
use persona_gestor_model::backend::device_by_name;
use persona_gestor_model::net::{PersonaGestorConfig, PersonaGestorNet};
use persona_gestor_model::noise::Xoshiro;

#[test]
fn tiny_network_matches_flex_on_wgpu() {
    let cpu = common::device();
    let gpu = device_by_name("wgpu").expect("wgpu device");
    let cfg = PersonaGestorConfig { zero_init: false, ..PersonaGestorConfig::tiny(5) };
    let net = PersonaGestorNet::new_seeded(cfg, &cpu, 1).expect("net");
    let mut r = Xoshiro::new(11);
    let tokens: Vec<f32> = (0..60 * 16).map(|_| r.normal() as f32 * 0.3).collect();
    let x: Vec<f32> = (0..30 * 5).map(|_| r.normal() as f32).collect();
    let run = |net: &PersonaGestorNet, device: &burn::tensor::Device| {
        let tok = Tensor::<3>::from_data(TensorData::new(tokens.clone(), [1, 60, 16]), device);
        let cond = net.condition(vec![(tok, 30)]).expect("cond");
        let x = Tensor::<3>::from_data(TensorData::new(x.clone(), [1, 30, 5]), device);
        common::values(&net.predict(x, &cond, &[250]).expect("eps"))
    };
    let want = run(&net, &cpu);
    let on_gpu = net.to_device(&gpu);
    let got = run(&on_gpu, &gpu);
    let diff = common::max_abs_diff(&got, &want);
    let scale = want.iter().fold(0.0f32, |m, v| m.max(v.abs()));
    assert!(diff <= 1e-4 * scale.max(1.0), "wgpu differs from flex by {diff} (scale {scale})");
}

/// `persona-gestor train --device wgpu`: autodiff and AdamW on wgpu follow the CPU run.
#[test]
fn training_steps_follow_flex_on_wgpu() {
    use burn::optim::{AdamWConfig, GradientsParams};
    let cfg = PersonaGestorConfig { zero_init: false, cond_dropout: 0.0, ..PersonaGestorConfig::tiny(5) };
    // Both runs start from the same weights, loaded the way `--resume` loads them.
    let init = std::env::temp_dir().join(format!("pg-wgpu-train-{}.safetensors", std::process::id()));
    PersonaGestorNet::new_seeded(cfg, &common::device(), 2).expect("net").save(&init).expect("save");
    let mut r = Xoshiro::new(12);
    let tokens: Vec<f32> = (0..60 * 16).map(|_| r.normal() as f32 * 0.3).collect();
    let x0: Vec<f32> = (0..30 * 5).map(|i| (i as f32 * 0.1).sin()).collect();
    let noise: Vec<f32> = (0..30 * 5).map(|_| r.normal() as f32).collect();
    let run = |device: burn::tensor::Device| -> Vec<f32> {
        let ad = device.autodiff();
        let mut net = PersonaGestorNet::load(&init, &ad).expect("load");
        let schedule = net.schedule();
        let mut optim = AdamWConfig::new().init();
        let mut losses = Vec::new();
        for _ in 0..3 {
            let tok = Tensor::<3>::from_data(TensorData::new(tokens.clone(), [1, 60, 16]), &ad);
            let cond = net.condition(vec![(tok, 30)]).expect("cond");
            let x = Tensor::<3>::from_data(TensorData::new(x0.clone(), [1, 30, 5]), &ad);
            let n = Tensor::<3>::from_data(TensorData::new(noise.clone(), [1, 30, 5]), &ad);
            let loss = net.loss_weighted(x, &cond, &[300], n, &schedule, &[0.8]).expect("loss");
            losses.push(loss.clone().into_scalar::<f32>());
            let grads = GradientsParams::from_grads(loss.backward(), &net);
            net = optim.step(1e-3, net, grads);
        }
        losses
    };
    let want = run(common::device());
    let got = run(device_by_name("wgpu").expect("wgpu device"));
    let _ = std::fs::remove_file(&init);
    let _ = std::fs::remove_file(init.with_extension("json"));
    assert!(want[2] < want[0], "the CPU run learns: {want:?}");
    for (g, w) in got.iter().zip(&want) {
        assert!((g - w).abs() <= 1e-3 * w.abs().max(1e-3), "wgpu losses {got:?} vs flex {want:?}");
    }
}
