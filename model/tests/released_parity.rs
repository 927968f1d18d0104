//! Parity with the authors' ε-network on `../shared/fixtures/released` (or the folder in
//! `PERSONA_GESTOR_RELEASED_FIXTURES`): every intermediate and ε̂ within 2e-5 relative to the
//! tensor's max; step-table rows within 1e-6; a DDPM trace replayed when the folder has one.

// The DDPM replay says on stderr when it is skipped.
#![allow(clippy::print_stderr)]

mod common;

use std::collections::BTreeMap;

use burn::tensor::{Tensor, TensorData};
use persona_gestor_model::released::ReleasedCheckpoint;
use persona_gestor_model::weights::{HostTensor, read_safetensors};

const REL_TOL: f32 = 2e-5;

fn dir() -> std::path::PathBuf {
    common::fixture_dir("PERSONA_GESTOR_RELEASED_FIXTURES", "released")
}

fn t3(h: &HostTensor, device: &burn::tensor::Device) -> Tensor<3> {
    Tensor::from_data(TensorData::new(h.data.clone(), [h.shape[0], h.shape[1], h.shape[2]]), device)
}

fn rel(got: &[f32], want: &[f32]) -> f32 {
    let scale = want.iter().fold(0.0f32, |m, v| m.max(v.abs())).max(1e-30);
    common::max_abs_diff(got, want) / scale
}

/// `[B, T, C]` values at the given frames.
fn at_frames(v: &[f32], shape: [usize; 3], frames: &[usize]) -> Vec<f32> {
    let [b, t, c] = shape;
    (0..b)
        .flat_map(|i| frames.iter().flat_map(move |&f| (0..c).map(move |k| (i, f, k))))
        .map(|(i, f, k)| v[(i * t + f) * c + k])
        .collect()
}

fn load(
    device: &burn::tensor::Device,
) -> (ReleasedCheckpoint, BTreeMap<String, HostTensor>, BTreeMap<String, HostTensor>) {
    let d = dir();
    let (outputs, _) = read_safetensors(&d.join("outputs.safetensors")).expect("outputs.safetensors");
    let (inputs, _) = read_safetensors(&d.join("inputs.safetensors")).expect("inputs.safetensors");
    let freqs = outputs.get("diffusion_embedding_freqs").map(|t| t.data.clone());
    let ckpt = ReleasedCheckpoint::from_safetensors(&d.join("weights.safetensors"), freqs, device)
        .expect("checkpoint loads with no missing or unexpected tensor");
    (ckpt, inputs, outputs)
}

#[test]
fn every_intermediate_and_eps_match_the_authors_code() {
    let device = common::device();
    let (ckpt, inputs, outputs) = load(&device);
    let steps: Vec<usize> = inputs["n"].data.iter().map(|&v| v as usize).collect();
    let (eps, trace) =
        ckpt.net.forward_traced(t3(&inputs["x_t"], &device), t3(&inputs["z_a"], &device), &steps).expect("forward");
    let frames: Vec<usize> = outputs["tap_frames"].data.iter().map(|&v| v as usize).collect();
    let mut checked = 0;
    // Full tensors.
    let e = rel(&common::values(&eps), &outputs["eps_hat"].data);
    assert!(e <= REL_TOL, "eps_hat off by {e:e} relative");
    for name in ["z_s", "n_emb"] {
        let r = rel(&common::values(&trace[name]), &outputs[name].data);
        assert!(r <= REL_TOL, "{name} off by {r:e}");
        checked += 1;
    }
    // Tensors stored at the tap frames.
    for (ours, theirs) in [
        ("z_l", "z_l_at_frames"),
        ("c", "c_at_frames"),
        ("motion_encoder_out", "motion_encoder_out_at_frames"),
        ("block0_y", "block0_y_at_frames"),
        ("block0_mhsa_out", "block0_mhsa_out_at_frames"),
        ("block0_y2", "block0_y2_at_frames"),
        ("block0_mlp_out", "block0_mlp_out_at_frames"),
        ("block0_out", "block0_out_at_frames"),
        ("block1_out", "block1_out_at_frames"),
        ("block2_out", "block2_out_at_frames"),
        ("final_modulated", "final_modulated_at_frames"),
    ] {
        let t = &trace[ours];
        let v = at_frames(&common::values(t), t.dims(), &frames);
        let r = rel(&v, &outputs[theirs].data);
        assert!(r <= REL_TOL, "{ours} off by {r:e} relative");
        checked += 1;
    }
    // adaLN outputs of frames 0–7.
    for (ours, theirs) in [("block0_adaLN", "block0_adaLN_first8"), ("final_adaLN", "final_adaLN_first8")] {
        let t = &trace[ours];
        let v = at_frames(&common::values(t), t.dims(), &(0..8).collect::<Vec<_>>());
        let r = rel(&v, &outputs[theirs].data);
        assert!(r <= REL_TOL, "{ours} off by {r:e}");
        checked += 1;
    }
    // Step-table rows as torch builds them.
    let rows = common::values(&ckpt.net.step_table(&steps, &device));
    assert!(common::max_abs_diff(&rows, &outputs["diffusion_embedding_rows"].data) <= 1e-6);
    assert_eq!(checked, 15);
}

#[test]
fn the_cpu_step_matches_the_authors_eps() {
    let device = common::device();
    let (ckpt, inputs, outputs) = load(&device);
    assert!(ckpt.net.has_cpu_kernels(), "on the CPU device the step takes the CPU kernels");
    let steps: Vec<usize> = inputs["n"].data.iter().map(|&v| v as usize).collect();
    let cond = ckpt.net.condition(t3(&inputs["z_a"], &device)).expect("condition");
    let eps = ckpt.net.predict_eps(t3(&inputs["x_t"], &device), &cond, &steps).expect("step");
    let e = rel(&common::values(&eps), &outputs["eps_hat"].data);
    assert!(e <= REL_TOL, "CPU-kernel eps_hat off by {e:e} relative");
}

#[test]
fn the_stored_schedule_is_the_ldm_one() {
    let device = common::device();
    let (ckpt, _, _) = load(&device);
    let ours =
        persona_gestor_model::schedule::NoiseSchedule::new(persona_gestor_model::schedule::BetaSchedule::LDM, 1000);
    for t in [0, 1, 499, 998, 999] {
        assert!((ckpt.schedule.betas[t] - ours.betas[t]).abs() <= 1e-6 * ours.betas[t].max(1e-4), "beta {t}");
    }
}

#[test]
fn a_missing_or_misshaped_tensor_is_named() {
    let device = common::device();
    let (mut tensors, _) = read_safetensors(&dir().join("weights.safetensors")).expect("weights");
    tensors.remove("model.blocks.1.mlp.fc2.bias");
    tensors.get_mut("model.blocks.0.attn.0.module.attention.v_bias").expect("v_bias").shape = vec![12, 4];
    let err =
        ReleasedCheckpoint::from_tensors("test".into(), tensors, None, &device).expect_err("must fail").to_string();
    assert!(err.contains("missing tensor `model.blocks.1.mlp.fc2.bias`"), "{err}");
    assert!(err.contains("v_bias` has shape [12, 4]"), "{err}");
}

#[test]
fn ddpm_traces_replay_when_present() {
    let d = dir();
    let traces: Vec<_> = std::fs::read_dir(&d)
        .map(|rd| {
            rd.filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| {
                    p.file_name()
                        .and_then(|n| n.to_str())
                        .is_some_and(|n| n.starts_with("ddpm_trace") && n.ends_with(".safetensors"))
                })
                .collect()
        })
        .unwrap_or_default();
    // A fixture set that lists a trace in its summary must have it; one that lists none (the
    // shared set today: its README documents the format) skips this replay, and says so.
    let listed: Vec<String> = std::fs::read_to_string(d.join("summary.json"))
        .ok()
        .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
        .and_then(|v| v.get("sha256").and_then(|h| h.as_object().map(|o| o.keys().cloned().collect())))
        .unwrap_or_default();
    let expected: Vec<&String> = listed.iter().filter(|k| k.starts_with("ddpm_trace")).collect();
    assert!(
        expected.is_empty() || !traces.is_empty(),
        "{}/summary.json lists {expected:?} but the folder has no ddpm_trace*.safetensors",
        d.display()
    );
    if traces.is_empty() {
        eprintln!("skipped: {} has no ddpm_trace*.safetensors and its summary lists none", d.display());
        return;
    }
    let device = common::device();
    let (ckpt, inputs, _) = load(&device);
    let (noise, _) =
        read_safetensors(&d.join("ddpm_noise.safetensors")).expect("ddpm_noise.safetensors beside the traces");
    let z = &noise["Z"];
    let per = z.data.len() / z.shape[0];
    let za = &inputs["z_a"];
    let z_a0 = Tensor::<3>::from_data(
        TensorData::new(za.data[..za.shape[1] * za.shape[2]].to_vec(), [1, za.shape[1], za.shape[2]]),
        &device,
    );
    let cond = ckpt.net.condition(z_a0).expect("cond");
    for tr in traces {
        let (t, _) = read_safetensors(&tr).expect("trace");
        let mut x = t3(&t["x_T"], &device);
        let shape = x.dims();
        let save: Vec<usize> = t["save_steps"].data.iter().map(|&v| v as usize).collect();
        let states = &t["states_after_step"];
        let s = &ckpt.schedule;
        let mut k = 0;
        for step in (0..1000).rev() {
            let eps = ckpt.net.predict_eps(x.clone(), &cond, &[step]).expect("eps");
            let (beta, abar) = (s.betas[step], s.alphas_cumprod[step]);
            let c_x = 1.0 / (1.0 - beta).sqrt();
            let c_e = -beta / ((1.0 - beta).sqrt() * (1.0 - abar).sqrt());
            let sigma = if step > 0 { s.posterior_variance(step).sqrt() } else { 0.0 };
            let zt =
                Tensor::<3>::from_data(TensorData::new(z.data[step * per..(step + 1) * per].to_vec(), shape), &device);
            x = x * (c_x as f32) + eps * (c_e as f32) + zt * (sigma as f32);
            if save.get(k) == Some(&step) {
                let want = &states.data[k * per..(k + 1) * per];
                let r = rel(&common::values(&x), want);
                assert!(r <= 3e-5, "{}: state after t = {step} off by {r:e}", tr.display());
                k += 1;
            }
        }
    }
}
