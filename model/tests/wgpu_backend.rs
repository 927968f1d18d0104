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
    let net = PersonaGestorNet::new(cfg, &cpu).expect("net");
    let mut r = Xoshiro::new(11);
    let tokens: Vec<f32> = (0..60 * 16).map(|_| r.normal() as f32 * 0.3).collect();
    let x: Vec<f32> = (0..30 * 5).map(|_| r.normal() as f32).collect();
    let run = |net: &PersonaGestorNet, device: &burn::tensor::Device| {
        let tok = Tensor::<3>::from_data(TensorData::new(tokens.clone(), [1, 60, 16]), device);
        let cond = net.condition(vec![(tok, 30)]).expect("cond");
        let x = Tensor::<3>::from_data(TensorData::new(x.clone(), [1, 30, 5]), device);
        common::values(&net.predict_eps(x, &cond, &[250]).expect("eps"))
    };
    let want = run(&net, &cpu);
    let on_gpu = net.to_device(&gpu);
    let got = run(&on_gpu, &gpu);
    let diff = common::max_abs_diff(&got, &want);
    let scale = want.iter().fold(0.0f32, |m, v| m.max(v.abs()));
    assert!(diff <= 1e-4 * scale.max(1.0), "wgpu differs from flex by {diff} (scale {scale})");
}
