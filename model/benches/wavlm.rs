//! WavLM's whole-line pass, `hidden_state(wave, layer)`, on 10 s of 16 kHz audio for the Base
//! and Large geometries (zero weights: the pass's cost does not depend on their values), on
//! the CPU kernels and on burn's operations. The layer is the last (Base, 12) or the 12th
//! (Large: what the released checkpoints condition on), or `-- --layer N` for every config.
//!
//! `cargo bench -p persona_gestor_model --bench wavlm` (`-- --preset base|large` for one,
//! `-- --reps N` timed passes per path, `-- --cpu-only` to skip burn's path, `-- --seconds S`
//! for another length). `RAYON_NUM_THREADS` sets the threads. Hugging Face transformers'
//! `WavLMModel` on the same shapes: `benches/peer/wavlm_hf.py`.
// A benchmark reports its table on stdout and its progress on stderr.
#![allow(clippy::print_stdout, clippy::print_stderr)]

use std::hint::black_box;
use std::time::Instant;

use burn::tensor::{Device, Tensor, TensorData};
use persona_gestor_model::noise::Xoshiro;
use persona_gestor_model::wavlm::{WavLm, WavLmConfig};

fn median(mut xs: Vec<f64>) -> f64 {
    xs.sort_by(f64::total_cmp);
    xs[xs.len() / 2]
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let value = |flag: &str| args.iter().position(|a| a == flag).and_then(|i| args.get(i + 1)).cloned();
    let only = value("--preset");
    let reps: usize = value("--reps").and_then(|v| v.parse().ok()).unwrap_or(3);
    let seconds: f64 = value("--seconds").and_then(|v| v.parse().ok()).unwrap_or(10.0);
    let layer: Option<usize> = value("--layer").and_then(|v| v.parse().ok());
    let cpu_only = args.iter().any(|a| a == "--cpu-only");
    let threads = std::env::var("RAYON_NUM_THREADS").unwrap_or_else(|_| "all".into());
    let device = Device::flex();
    let samples = (seconds * 16_000.0) as usize;
    let mut rng = Xoshiro::new(1);
    let wave: Vec<f32> = (0..samples).map(|_| 0.1 * rng.normal() as f32).collect();
    println!("WavLM hidden state on {seconds} s of audio (median of {reps}), threads: {threads}\n");
    println!("| config | layer | path | ms | × real time |");
    println!("| --- | ---: | --- | ---: | ---: |");
    for (name, config) in [("base", WavLmConfig::base()), ("large", WavLmConfig::large())] {
        if only.as_deref().is_some_and(|o| o != name) {
            continue;
        }
        let layer = layer.unwrap_or(config.num_hidden_layers.min(12));
        let mut model = WavLm::zeros(config, &device).expect("model");
        let mut paths = vec![("cpu kernels", true)];
        if !cpu_only {
            paths.push(("burn ops", false));
        }
        for (path, kernels) in paths {
            model.set_cpu_kernels(kernels);
            let input = || Tensor::<2>::from_data(TensorData::new(wave.clone(), [1, samples]), &device);
            black_box(model.hidden_state(input(), layer).expect("warm-up"));
            let times: Vec<f64> = (0..reps)
                .map(|_| {
                    let t = Instant::now();
                    black_box(model.hidden_state(input(), layer).expect("pass").into_data());
                    t.elapsed().as_secs_f64() * 1e3
                })
                .collect();
            let ms = median(times.clone());
            eprintln!("{name} {path}: {times:?} ms");
            println!("| {name} | {layer} | {path} | {ms:.0} | {:.2} |", seconds * 1e3 / ms);
        }
    }
}
