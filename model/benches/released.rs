//! One denoising step of the authors' released ε-network, `net.predict_eps(x_t, &condition,
//! &[t])` on one 20 s window (400 frames) of random released-format weights
//! ([`random_state_dict`]), on the CPU kernels (f32 and bf16) and on burn's operations. The
//! audio condition is made once, before anything is timed, as a line makes it.
//!
//! With `-- --line`, a whole 40 s line (two windows) at full size through `ReleasedModel` with
//! a WavLM-Large of zero weights (its cost, not its output, is what is timed): first chunk
//! (streamed, one window) and the whole line, at DDIM-10 and DDIM-20.
//!
//! `cargo bench -p persona_gestor_model --bench released` (`-- --preset mid|full` for one
//! size, `-- --reps N` for N timed steps per path, `-- --cpu-only` to skip burn's path,
//! `-- --line` for the line table only, `-- --condition` to time a window's audio condition
//! too, with the long convs as products and as burn's convs).
//! `RAYON_NUM_THREADS` sets the threads. The authors' PyTorch modules on the same shapes:
//! `benches/peer/released_torch.py` (docs/performance.md has the interleaved comparison).
// A benchmark reports its table on stdout and its progress on stderr.
#![allow(clippy::print_stdout, clippy::print_stderr)]

use std::hint::black_box;
use std::time::Instant;

use burn::tensor::{Device, Tensor, TensorData};
use persona_gestor_model::audio::Waveform;
use persona_gestor_model::noise::Xoshiro;
use persona_gestor_model::released::{
    ReleasedCheckpoint, ReleasedDims, ReleasedModel, WINDOW_FRAMES, WINDOW_TOKENS, random_state_dict,
};
use persona_gestor_model::sampler::{SamplerKind, StepEvent};
use persona_gestor_model::schedule::TimestepGrid;
use persona_gestor_model::wavlm::{WavLm, WavLmConfig};
use persona_gestor_model::{GestureGenerator, SamplerOptions, WeightPrecision};

fn median(mut xs: Vec<f64>) -> f64 {
    xs.sort_by(f64::total_cmp);
    xs[xs.len() / 2]
}

fn randn(shape: [usize; 3], seed: u64, device: &Device) -> Tensor<3> {
    let mut r = Xoshiro::new(seed);
    let data: Vec<f32> = (0..shape.iter().product()).map(|_| r.normal() as f32).collect();
    Tensor::from_data(TensorData::new(data, shape), device)
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let value = |flag: &str| args.iter().position(|a| a == flag).and_then(|i| args.get(i + 1)).cloned();
    let only = value("--preset");
    let reps: usize = value("--reps").and_then(|v| v.parse().ok()).unwrap_or(5);
    let cpu_only = args.iter().any(|a| a == "--cpu-only");
    let condition = args.iter().any(|a| a == "--condition");
    let threads = std::env::var("RAYON_NUM_THREADS").unwrap_or_else(|_| "all".into());
    let device = Device::flex();
    if args.iter().any(|a| a == "--line") {
        line_table(&device);
        return;
    }
    println!("released ε-network, one step on 400 frames (median of {reps}), threads: {threads}\n");
    println!("| network | path | ms per step | s of motion per s at DDIM-10 |");
    println!("| --- | --- | ---: | ---: |");
    // The released WavLM-Large width and Trinity's 75 channels; mid is the 512 × 6.
    let presets = [
        ("mid", ReleasedDims { audio: 1024, hidden: 512, motion: 75, heads: 8, blocks: 6 }),
        ("full", ReleasedDims { audio: 1024, hidden: 1280, motion: 75, heads: 16, blocks: 12 }),
    ];
    for (name, dims) in presets {
        if only.as_deref().is_some_and(|o| o != name) {
            continue;
        }
        eprintln!("{name}: building random weights");
        let mut net = ReleasedCheckpoint::from_tensors(name.into(), random_state_dict(dims, 1), None, &device)
            .expect("random released weights load")
            .net;
        let cond = net.condition(randn([1, WINDOW_TOKENS, dims.audio], 2, &device)).expect("condition");
        let x = randn([1, WINDOW_FRAMES, dims.motion], 3, &device);
        let time = |label: &str, step: &dyn Fn() -> Tensor<3>| {
            black_box(step().into_data());
            let ms = median(
                (0..reps)
                    .map(|_| {
                        let t = Instant::now();
                        black_box(step().into_data());
                        t.elapsed().as_secs_f64() * 1e3
                    })
                    .collect(),
            );
            // 20 s of motion per window, ten steps a window.
            let rate = 20.0 / (10.0 * ms / 1e3);
            println!("| {name} {}×{} | {label} | {ms:.0} | {rate:.1} |", dims.hidden, dims.blocks);
        };
        time("CPU kernels, f32", &|| net.predict_eps(x.clone(), &cond, &[500]).expect("step"));
        if !cpu_only {
            time("burn's operations", &|| net.predict_eps_backend(x.clone(), &cond, &[500]).expect("step"));
        }
        net.set_precision(WeightPrecision::Bf16);
        time("CPU kernels, bf16", &|| net.predict_eps(x.clone(), &cond, &[500]).expect("step"));
        if condition {
            // The window's audio condition (style conv + down-sampler), once per window.
            let z = randn([1, WINDOW_TOKENS, dims.audio], 2, &device);
            for (label, on) in [("condition, convs as products", true), ("condition, burn's convs", false)] {
                net.set_cpu_kernels(on);
                let t = Instant::now();
                black_box(net.condition(z.clone()).expect("condition"));
                println!(
                    "| {name} {}×{} | {label} | {:.0} | |",
                    dims.hidden,
                    dims.blocks,
                    t.elapsed().as_secs_f64() * 1e3
                );
            }
        }
    }
}

/// First chunk and whole line of a 40 s line at full size, DDIM-10 and DDIM-20.
fn line_table(device: &Device) {
    const FULL: ReleasedDims = ReleasedDims { audio: 1024, hidden: 1280, motion: 75, heads: 16, blocks: 12 };
    eprintln!("full: building random weights and a zero WavLM-Large");
    let ckpt = ReleasedCheckpoint::from_tensors("full".into(), random_state_dict(FULL, 1), None, device)
        .expect("random released weights load");
    let wavlm = WavLm::zeros(WavLmConfig::large(), device).expect("WavLM-Large");
    let model = ReleasedModel::new(ckpt, wavlm, None, device.clone()).expect("model");
    let mut rng = Xoshiro::new(4);
    let wave = Waveform::from_samples_16k((0..640_000).map(|_| (rng.normal() * 0.1) as f32).collect()).expect("wave");
    let mut go = |_: &StepEvent<'_>| std::ops::ControlFlow::Continue(());
    println!("a 40 s line (two windows), full size, zero-weight WavLM-Large, one run each\n");
    println!("| sampler | first chunk (streamed) | whole line | s of motion per s |");
    println!("| --- | ---: | ---: | ---: |");
    for steps in [10, 20] {
        let opts = SamplerOptions::new(SamplerKind::Ddim { steps, eta: 0.0, grid: TimestepGrid::Trailing });
        let t = Instant::now();
        let mut stream = model.stream(&wave, opts, 1).expect("stream");
        black_box(stream.next_chunk(10, &mut go).expect("first chunk"));
        let first = t.elapsed().as_secs_f64();
        let t = Instant::now();
        black_box(model.generate_with(&wave, opts, 1, &mut go).expect("line"));
        let whole = t.elapsed().as_secs_f64();
        println!("| DDIM-{steps} | {first:.1} s | {whole:.1} s | {:.2} |", 40.0 / whole);
    }
}
