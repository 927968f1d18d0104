//! A released-format state dict of random weights at any size: what the benchmarks time and
//! the tests compare paths on, at the released geometry (the authors' names and shapes, a
//! 20 s window) without their checkpoints, which this machine cannot download.

use std::collections::BTreeMap;

use super::{FREQS_KEY, ReleasedDims, WINDOW_FRAMES};
use crate::noise::Xoshiro;
use crate::schedule::{BetaSchedule, NoiseSchedule};
use crate::weights::HostTensor;

/// Random weights under the authors' key names for `dims`: each weight uniform in
/// ±1/√fan_in (torch's default initialisation scale), norms near identity, a positive
/// BatchNorm variance, the fixed sinusoid table, torch's step-table frequencies and the
/// released schedule (LDM linear, β from 1e-4 to 8e-2 over 1000 steps). Deterministic in `seed`.
pub fn random_state_dict(dims: ReleasedDims, seed: u64) -> BTreeMap<String, HostTensor> {
    let ReleasedDims { audio: a, hidden: h, motion: d, heads, blocks } = dims;
    let dh = h / heads.max(1);
    let mut dict = Dict { rng: Xoshiro::new(seed), tensors: BTreeMap::new() };
    dict.weight("model.style_encoder.1", &[a, a, 500], true);
    dict.norm("model.style_encoder.3", a);
    dict.weight("model.down_sampler.1", &[h, a, 201], true);
    dict.norm("model.down_sampler.3", h);
    dict.weight("model.diffusion_embedding.projection1", &[h, 2 * h], true);
    dict.weight("model.diffusion_embedding.projection2", &[h, h], true);
    dict.weight("model.motion_encoder.net.0.sequential.1", &[h, d, 3], true);
    let pe: Vec<f32> = (0..WINDOW_FRAMES)
        .flat_map(|p| {
            (0..h).map(move |i| {
                let angle = p as f64 / 10_000f64.powf((i / 2 * 2) as f64 / h as f64);
                (if i % 2 == 0 { angle.sin() } else { angle.cos() }) as f32
            })
        })
        .collect();
    for i in 0..blocks {
        let p = format!("model.blocks.{i}");
        let m = format!("{p}.attn.0.module");
        let s = format!("{p}.attn.1.module.sequential");
        dict.put(format!("{m}.positional_encoding.pe"), vec![1, WINDOW_FRAMES, h], pe.clone());
        dict.norm(&format!("{m}.layer_norm"), h);
        for proj in ["query", "key", "value", "out"] {
            dict.weight(&format!("{m}.attention.{proj}_proj.linear"), &[h, h], true);
        }
        dict.weight(&format!("{m}.attention.pos_proj.linear"), &[h, h], false);
        for bias in ["u_bias", "v_bias"] {
            let v = dict.uniform(heads * dh, 1.0 / (dh.max(1) as f64).sqrt());
            dict.put(format!("{m}.attention.{bias}"), vec![heads, dh], v);
        }
        dict.norm(&format!("{s}.0"), h);
        dict.weight(&format!("{s}.2.conv"), &[2 * h, h, 1], true);
        dict.weight(&format!("{s}.4.conv"), &[h, 1, 3], false);
        dict.norm(&format!("{s}.5"), h);
        let mean = dict.uniform(h, 0.2);
        dict.put(format!("{s}.5.running_mean"), vec![h], mean);
        let var = dict.uniform(h, 0.5).into_iter().map(|v| 1.0 + v).collect();
        dict.put(format!("{s}.5.running_var"), vec![h], var);
        dict.weight(&format!("{s}.7.conv"), &[h, h, 1], true);
        dict.norm(&format!("{p}.adaLN_modulation.1"), h);
        dict.weight(&format!("{p}.adaLN_modulation.2"), &[6 * h, h], true);
        dict.weight(&format!("{p}.mlp.fc1"), &[4 * h, h], true);
        dict.weight(&format!("{p}.mlp.fc2"), &[h, 4 * h], true);
    }
    dict.weight("model.final_layer.adaLN_modulation.1", &[2 * h, h], true);
    dict.weight("model.motion_decoder.net.1", &[d, h, 1], true);
    dict.put(FREQS_KEY.to_owned(), vec![h], (0..h).map(|i| 10f32.powf(i as f32 * 4.0 / h as f32)).collect());
    let betas = NoiseSchedule::new(BetaSchedule::LDM, 1000).betas.iter().map(|&b| b as f32).collect();
    dict.put("betas".to_owned(), vec![1000], betas);
    dict.tensors
}

struct Dict {
    rng: Xoshiro,
    tensors: BTreeMap<String, HostTensor>,
}

impl Dict {
    fn put(&mut self, name: String, shape: Vec<usize>, data: Vec<f32>) {
        self.tensors.insert(name, HostTensor { shape, data });
    }

    fn uniform(&mut self, n: usize, bound: f64) -> Vec<f32> {
        (0..n).map(|_| ((self.rng.uniform() * 2.0 - 1.0) * bound) as f32).collect()
    }

    /// `name.weight` of `shape` (torch's [out, in, …]) and, if asked, `name.bias`.
    fn weight(&mut self, name: &str, shape: &[usize], bias: bool) {
        let fan_in: usize = shape[1..].iter().product();
        let bound = 1.0 / (fan_in.max(1) as f64).sqrt();
        let w = self.uniform(shape.iter().product(), bound);
        self.put(format!("{name}.weight"), shape.to_vec(), w);
        if bias {
            let b = self.uniform(shape[0], bound);
            self.put(format!("{name}.bias"), vec![shape[0]], b);
        }
    }

    /// A norm's `weight` near 1 and `bias` near 0 (not the identity, so that folding an
    /// affine into a product is exercised).
    fn norm(&mut self, name: &str, n: usize) {
        let w = self.uniform(n, 0.1).into_iter().map(|v| 1.0 + v).collect();
        self.put(format!("{name}.weight"), vec![n], w);
        let b = self.uniform(n, 0.1);
        self.put(format!("{name}.bias"), vec![n], b);
    }
}
