//! Denoiser kernels of the bundled demo model, in the model crate alone (no Bevy in the build,
//! so a release build takes minutes): one streamed denoising step on 8 / 16 / 40 frames (the
//! regime of real-time streaming, where fixed per-operation cost shows), the first chunk at
//! DDIM-20 and DDIM-10, a 10 s line at DDIM-20, lines per second at batch 1 / 4 / 8, one step
//! of larger networks (small, 512 × 6, the paper's 1280 × 12; random weights) on 400 frames,
//! and the GEMM rate on the demo's layer shapes and on square ones, against the multiply-add
//! peak of one core and of all threads at once.
//!
//! A step's time excludes the audio condition (made once per line). `cargo bench -p
//! persona_gestor_model --bench denoiser` (add `-- --quick` for fewer repetitions, `-- --only
//! TABLE` for one table of step, chunk, batch, batchfirst, presets, gemm; for profiles,
//! `--cpu-only` skips burn's path in the step, chunk and preset tables, `--frames N` and `--sweeps N`
//! time the step on N frames only, N sweeps of the line, and `--preset NAME` one network).
//! `RAYON_NUM_THREADS` sets the threads both paths use.
// A benchmark reports its tables on stdout and its progress on stderr.
#![allow(clippy::print_stdout, clippy::print_stderr)]

use std::hint::black_box;
use std::ops::ControlFlow;
use std::path::Path;
use std::time::Instant;

use burn::tensor::{Device, Tensor, TensorData};
use persona_gestor_model::audio::{Waveform, load_wav};
use persona_gestor_model::extractor::LocalExtractor;
use persona_gestor_model::gemm::PackedLinear;
use persona_gestor_model::net::{CpuNet, PersonaGestorConfig, PersonaGestorNet};
use persona_gestor_model::noise::Xoshiro;
use persona_gestor_model::sampler::{ChunkDenoiser, SamplerKind, StepEvent};
use persona_gestor_model::schedule::TimestepGrid;
use persona_gestor_model::{
    ChunkPlan, GestureGenerator, GestureModel, SamplerOptions, SmoothedStream, WeightPrecision,
};

fn root() -> &'static Path {
    Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/.."))
}

/// The run whose first figure is the median of `runs`.
fn middle(mut runs: Vec<(f64, f64, f64)>) -> (f64, f64, f64) {
    runs.sort_by(|a, b| a.0.total_cmp(&b.0));
    runs[runs.len() / 2]
}

fn median(mut xs: Vec<f64>) -> f64 {
    xs.sort_by(f64::total_cmp);
    xs[xs.len() / 2]
}

fn ddim(steps: usize) -> SamplerOptions {
    SamplerOptions::new(SamplerKind::Ddim { steps, eta: 0.0, grid: TimestepGrid::Trailing })
}

fn no_stop(_: &StepEvent<'_>) -> ControlFlow<()> {
    ControlFlow::Continue(())
}

/// The bundled greeting repeated to `seconds`.
fn line_of(seconds: f64) -> Waveform {
    let base = load_wav(root().join("assets/lines/greeting.wav")).expect("line").into_samples();
    let n = (seconds * 16_000.0) as usize;
    Waveform::from_samples_16k(base.iter().copied().cycle().take(n).collect()).expect("finite")
}

fn randn(n: usize, seed: u64) -> Vec<f32> {
    let mut r = Xoshiro::new(seed);
    (0..n).map(|_| r.normal() as f32).collect()
}

/// GFLOP/s of [m, k] × [k, n] (median of `reps`).
fn gemm_rate(m: usize, k: usize, n: usize, reps: usize, device: &Device) -> f64 {
    let a = Tensor::<2>::from_data(TensorData::new(randn(m * k, 1), [m, k]), device);
    let b = Tensor::<2>::from_data(TensorData::new(randn(k * n, 2), [k, n]), device);
    black_box(a.clone().matmul(b.clone()).into_data());
    let ms = median(
        (0..reps)
            .map(|_| {
                let t = Instant::now();
                black_box(a.clone().matmul(b.clone()).into_data());
                t.elapsed().as_secs_f64()
            })
            .collect(),
    );
    2.0 * (m * k * n) as f64 / ms / 1e9
}

/// One core's multiply-add peak in GFLOP/s, median of 5 runs of [`fma_rate`].
fn fma_peak() -> f64 {
    median((0..5).map(|_| fma_rate()).collect())
}

/// The multiply-add peak of all of rayon's threads at once (the sum of their rates while
/// every one runs [`fma_rate`]; median of 3), what a product on all threads can reach.
fn fma_peak_all_threads() -> f64 {
    median((0..3).map(|_| rayon::broadcast(|_| fma_rate()).iter().sum()).collect())
}

/// One run's multiply-add rate in GFLOP/s on this thread: 12 independent chains of vector
/// multiply-adds held in registers (pulp's widest SIMD), no memory traffic.
fn fma_rate() -> f64 {
    struct Peak(usize);
    impl pulp::WithSimd for Peak {
        type Output = f32;
        #[inline(always)]
        fn with_simd<S: pulp::Simd>(self, simd: S) -> f32 {
            let mut acc = [simd.splat_f32s(1.0); 12];
            let (x, y) = (simd.splat_f32s(0.999_999), simd.splat_f32s(1e-7));
            for _ in 0..self.0 {
                for a in &mut acc {
                    *a = simd.mul_add_f32s(*a, x, y);
                }
            }
            let sum = acc.iter().fold(simd.splat_f32s(0.0), |s, &a| simd.add_f32s(s, a));
            simd.reduce_sum_f32s(sum)
        }
    }
    let iters = 20_000_000;
    let secs = {
        let t = Instant::now();
        black_box(pulp::Arch::new().dispatch(Peak(black_box(iters))));
        t.elapsed().as_secs_f64()
    };
    struct Lanes;
    impl pulp::WithSimd for Lanes {
        type Output = usize;
        #[inline(always)]
        fn with_simd<S: pulp::Simd>(self, _: S) -> usize {
            S::F32_LANES
        }
    }
    let lanes = pulp::Arch::new().dispatch(Lanes);
    (iters * 12 * lanes * 2) as f64 / secs / 1e9
}

/// GFLOP/s of the packed product on [m, k] × [k, n] with weights in `precision` (median of
/// `reps`).
fn packed_rate(m: usize, k: usize, n: usize, reps: usize, precision: WeightPrecision) -> f64 {
    let w = PackedLinear::new(&randn(k * n, 2), k, n, None).expect("fits").to_precision(precision);
    let a = randn(m * k, 1);
    let mut out = vec![0.0; m * n];
    w.forward(&a, &mut out);
    let s = median(
        (0..reps)
            .map(|_| {
                let t = Instant::now();
                w.forward(black_box(&a), &mut out);
                black_box(&out);
                t.elapsed().as_secs_f64()
            })
            .collect(),
    );
    2.0 * (m * k * n) as f64 / s / 1e9
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let quick = args.iter().any(|a| a == "--quick");
    // `--only step|chunk|batch|presets|gemm` runs one table.
    let only = args.iter().position(|a| a == "--only").and_then(|i| args.get(i + 1)).cloned();
    let run = |table: &str| only.as_deref().is_none_or(|o| o == table);
    // `--frames N` times the step on N frames only, `--cpu-only` skips burn's path (profiling;
    // steps and presets).
    let only_frames: Option<usize> =
        args.iter().position(|a| a == "--frames").and_then(|i| args.get(i + 1)).and_then(|v| v.parse().ok());
    let cpu_only = args.iter().any(|a| a == "--cpu-only");
    // `--sweeps N` sweeps the line N times in the step table (a profile of the step alone).
    let sweeps: Option<usize> =
        args.iter().position(|a| a == "--sweeps").and_then(|i| args.get(i + 1)).and_then(|v| v.parse().ok());
    // `--preset small|mid|paper` times one of the larger networks only.
    let only_preset = args.iter().position(|a| a == "--preset").and_then(|i| args.get(i + 1)).cloned();
    let reps = if quick { 3 } else { 9 };
    let device = Device::flex();
    let model = GestureModel::load(&root().join("assets/demo/persona_gestor_demo.safetensors"), None, device.clone())
        .expect("demo checkpoint")
        .with_options(&persona_gestor_model::ModelOptions::from_env());
    let net = model.net();
    let cfg = net.config().clone();
    let channels = cfg.motion_channels;
    let threads = std::env::var("RAYON_NUM_THREADS").unwrap_or_else(|_| "all".into());
    println!(
        "demo model (H {}, {} blocks, {} heads, D {}), threads: {threads}\n",
        cfg.hidden, cfg.blocks, cfg.heads, channels
    );

    // One streamed step on n frames with the attention context full: a 30 s line swept in
    // n-frame ranges at one step, each range timed once the 120 frames before it are cached.
    let wave = line_of(7.45);
    let long = line_of(30.0);
    let frames = model.frames_for(&long);
    let tokens = LocalExtractor::from_config(&cfg.local, None, &device)
        .expect("extractor")
        .tokens(&long, &device)
        .expect("tokens");
    // z_l is made once per line, not per step: ready before anything is timed.
    let mut cond = net.audio_condition(tokens, frames).expect("cond");
    net.extend_condition(&mut cond, frames);
    let x = Tensor::<3>::from_data(TensorData::new(randn(frames * channels, 3), [1, frames, channels]), &device);
    println!(
        "| denoising step on n frames (context full) | path | ms | ms per frame | GFLOP/s |\n| ---: | --- | ---: | ---: | ---: |"
    );
    let steps_on = [8usize, 16, 40, 200].into_iter().filter(|&n| run("step") && only_frames.is_none_or(|f| f == n));
    // The same step with bf16 weights (`GestureModel::with_weights`).
    let bf16 = model
        .cpu_net()
        .and_then(|_| CpuNet::new(net))
        .map(|c| std::sync::Arc::new(c.with_precision(WeightPrecision::Bf16)));
    for (n, cpu) in steps_on
        .flat_map(|n| [(n, None), (n, model.cpu_net().cloned()), (n, bf16.clone())])
        .filter(|(_, c)| c.is_some() || !cpu_only)
    {
        let path = match &cpu {
            None => "burn ops",
            Some(c) if c.precision() == WeightPrecision::Bf16 => "CPU kernels, bf16",
            Some(_) => "CPU kernels",
        };
        let mut times = Vec::new();
        for _ in 0..sweeps.unwrap_or(if quick { 1 } else { 3 }) {
            let mut stream = net.stream(vec![cond.clone()]).expect("stream").with_cpu(cpu.clone());
            for a in (0..frames - n).step_by(n) {
                let window = a.saturating_sub(1)..(a + n + 1).min(frames);
                let xw = x.clone().narrow(1, window.start, window.len());
                let t = Instant::now();
                black_box(stream.eps_frames(0, 500, &xw, window, a..a + n).expect("eps").into_data());
                if a >= cfg.context_frames {
                    times.push(t.elapsed().as_secs_f64() * 1e3);
                }
            }
        }
        let ms = median(times);
        let gflop = cfg.flops_per_step(n) / 1e9;
        println!("| {n} | {path} | {ms:.2} | {:.3} | {:.1} |", ms / n as f64, gflop / (ms / 1e3));
    }

    // What a player waits for, and a whole line.
    println!("\n| sampler | path | first chunk (0.5 s), ms | 10 s line, ms |\n| --- | --- | ---: | ---: |");
    let ten = line_of(10.0);
    let backend = GestureModel::load(&root().join("assets/demo/persona_gestor_demo.safetensors"), None, device.clone())
        .expect("demo checkpoint")
        .without_cpu_kernels();
    // The distilled few-step student beside the demo checkpoint (`persona-gestor distill`).
    let student = GestureModel::load(
        &persona_gestor_model::student_path(&root().join("assets/demo/persona_gestor_demo.safetensors")),
        None,
        device.clone(),
    )
    .ok();
    let teacher_runs = [20, 10].into_iter().flat_map(|s| {
        [(format!("DDIM-{s}"), s, &backend, "burn ops"), (format!("DDIM-{s}"), s, &model, "CPU kernels")]
    });
    let student_runs = student.iter().flat_map(|m| [4, 2, 1].map(|s| (format!("distilled-{s}"), s, m, "CPU kernels")));
    for (label, steps, model, path) in
        teacher_runs.chain(student_runs).filter(|r| run("chunk") && !(cpu_only && r.3 == "burn ops"))
    {
        let first = median(
            (0..reps)
                .map(|_| {
                    let t = Instant::now();
                    let mut s = SmoothedStream::new(
                        model.stream(&wave, ddim(steps), 1).expect("stream"),
                        channels,
                        model.default_smoothing(),
                        ChunkPlan::default(),
                    );
                    black_box(s.next_chunk(&mut no_stop).expect("chunk"));
                    t.elapsed().as_secs_f64() * 1e3
                })
                .collect(),
        );
        let whole = median(
            (0..reps.min(5))
                .map(|_| {
                    let t = Instant::now();
                    black_box(model.generate_with(&ten, ddim(steps), 1, &mut no_stop).expect("line"));
                    t.elapsed().as_secs_f64() * 1e3
                })
                .collect(),
        );
        println!("| {label} | {path} | {first:.1} | {whole:.0} |");
    }

    // Lines per second when several NPCs' lines run as one batch.
    println!(
        "\n| batch (10 s lines) | sampler | path | s per batch | lines/s | s of motion per s |\n| ---: | --- | --- | ---: | ---: | ---: |"
    );
    let teacher_runs = [1usize, 4, 8]
        .into_iter()
        .flat_map(|b| [(b, "DDIM-20", 20, &backend, "burn ops"), (b, "DDIM-20", 20, &model, "CPU kernels")]);
    let student_runs = student.iter().flat_map(|m| [1usize, 4, 8].map(|b| (b, "distilled-4", 4, m, "CPU kernels")));
    for (b, label, steps, model, path) in teacher_runs.chain(student_runs).filter(|_| run("batch")) {
        let items: Vec<(&Waveform, u64)> = (0..b).map(|i| (&ten, i as u64)).collect();
        let s = median(
            (0..reps.min(3))
                .map(|_| {
                    let t = Instant::now();
                    black_box(model.generate_batch(&items, ddim(steps), &mut no_stop).expect("batch"));
                    t.elapsed().as_secs_f64()
                })
                .collect(),
        );
        println!("| {b} | {label} | {path} | {s:.2} | {:.2} | {:.1} |", b as f64 / s, 10.0 * b as f64 / s);
    }

    // First chunk of a batch of lines that start together (NPCs answering at once).
    if run("batchfirst") {
        // `--steps N`: the first chunk at DDIM-N (the plugin's default is 4).
        let steps: usize = args
            .iter()
            .position(|a| a == "--steps")
            .and_then(|i| args.get(i + 1))
            .and_then(|v| v.parse().ok())
            .unwrap_or(20);
        println!(
            "\n| lines started together (7.45 s each, DDIM-{steps}) | path | first 10 frames of all, ms |\n| ---: | --- | ---: |"
        );
        let paths: Vec<(&GestureModel, &str)> = if cpu_only {
            vec![(&model, "CPU kernels")]
        } else {
            vec![(&backend, "burn ops"), (&model, "CPU kernels")]
        };
        for (b, m, path) in [1usize, 4, 8, 16].into_iter().flat_map(|b| paths.iter().map(move |&(m, p)| (b, m, p))) {
            let items: Vec<(&Waveform, u64)> = (0..b).map(|i| (&wave, i as u64)).collect();
            let ms = median(
                (0..reps.min(3))
                    .map(|_| {
                        let t = Instant::now();
                        let mut s = m.stream_batch(&items, ddim(steps)).expect("batch");
                        black_box(s.next_chunk(10, &mut no_stop).expect("chunk"));
                        t.elapsed().as_secs_f64() * 1e3
                    })
                    .collect(),
            );
            println!("| {b} | {path} | {ms:.0} |");
        }
        // What the plugin's first chunk computes: the checkpoint's post-filter (its look-ahead
        // frames too), the default chunk plan and pause settling, from a batch's start.
        let pipeline =
            persona_gestor_motion::MotionPipeline::load(&root().join("assets/demo/persona_gestor_demo.pipeline.json"))
                .expect("demo pipeline");
        let smoothing = persona_gestor_model::GestureGenerator::default_smoothing(&model);
        // `--first N`: a first chunk of N frames (the plugin's `first_chunk_frames`, 10 by default).
        let plan = args
            .iter()
            .position(|a| a == "--first")
            .and_then(|i| args.get(i + 1))
            .and_then(|v| v.parse().ok())
            .map_or_else(ChunkPlan::default, |first| ChunkPlan { first, ..ChunkPlan::default() });
        println!(
            "\n| lines started together (7.45 s each, DDIM-{steps}) | first chunk as the plugin asks for it (post-filter, settle pauses), ms | of which pause analysis, ms | conditions (log-mel, style), ms |\n| ---: | ---: | ---: | ---: |"
        );
        for b in [1usize, 4, 8, 16] {
            let items: Vec<(&Waveform, u64)> = (0..b).map(|i| (&wave, i as u64)).collect();
            let ms = middle(
                (0..reps.min(3))
                    .map(|_| {
                        let t = Instant::now();
                        let frames = model.frames_for(&wave);
                        let steers = (0..b)
                            .map(|_| {
                                persona_gestor_model::steering::SettlePauses::default().steer(
                                    &pipeline,
                                    wave.samples(),
                                    frames,
                                )
                            })
                            .collect::<Result<Vec<_>, _>>()
                            .expect("settle");
                        let settled = t.elapsed().as_secs_f64() * 1e3;
                        let stream = model.stream_batch_steered(&items, ddim(steps), steers).expect("batch");
                        let started = t.elapsed().as_secs_f64() * 1e3;
                        let mut s =
                            persona_gestor_model::SmoothedBatch::new(Box::new(stream), channels, smoothing, plan);
                        black_box(s.next_chunk(&mut no_stop).expect("chunk"));
                        (t.elapsed().as_secs_f64() * 1e3, settled, started - settled)
                    })
                    .collect::<Vec<_>>(),
            );
            println!("| {b} | {:.0} | {:.1} | {:.1} |", ms.0, ms.1, ms.2);
        }
    }

    // Larger networks of the paper variant (random weights): one step on 400 frames (20 s),
    // batch 1, as the peer comparison of the kernels issue measured the released family
    // (`benches/peer/paper_variant_torch.py` is PyTorch's side).
    if run("presets") {
        println!(
            "\n| config (H × blocks) | GFLOP per step | path | s per step | GFLOP/s |\n| --- | ---: | --- | ---: | ---: |"
        );
        let mid = |c: usize| PersonaGestorConfig { hidden: 512, blocks: 6, heads: 8, ..PersonaGestorConfig::small(c) };
        for (name, cfg) in [
            ("small", PersonaGestorConfig::small(channels)),
            ("mid", mid(channels)),
            ("paper", PersonaGestorConfig::paper(channels)),
        ]
        .into_iter()
        .filter(|(name, _)| only_preset.as_deref().is_none_or(|p| p == *name))
        {
            let cfg = PersonaGestorConfig { zero_init: false, ..cfg };
            let frames = 400;
            let net = PersonaGestorNet::new(cfg.clone(), &device).expect("net");
            let cpu = CpuNet::new(&net).map(std::sync::Arc::new);
            let t_tok = 1000;
            let tokens = Tensor::<3>::from_data(
                TensorData::new(randn(t_tok * cfg.local.token_dim(), 5), [1, t_tok, cfg.local.token_dim()]),
                &device,
            );
            let mut cond = net.audio_condition(tokens, frames).expect("cond");
            net.extend_condition(&mut cond, frames);
            let x =
                Tensor::<3>::from_data(TensorData::new(randn(frames * channels, 6), [1, frames, channels]), &device);
            let gflop = cfg.flops_per_step(frames) / 1e9;
            let bf16 = CpuNet::new(&net).map(|c| std::sync::Arc::new(c.with_precision(WeightPrecision::Bf16)));
            for (path, cpu) in [("burn ops", None), ("CPU kernels", cpu.clone()), ("CPU kernels, bf16", bf16.clone())]
                .into_iter()
                .filter(|(_, c)| c.is_some() || !cpu_only)
            {
                let reps = if name == "paper" || quick { 1 } else { 3 };
                let secs = median(
                    (0..reps)
                        .map(|_| {
                            // Step 0 makes the stream's per-line state (the TISA scores);
                            // step 1 is what every further step of a line costs.
                            let mut stream = net.stream(vec![cond.clone()]).expect("stream").with_cpu(cpu.clone());
                            black_box(stream.eps_frames(0, 500, &x, 0..frames, 0..frames).expect("eps").into_data());
                            let t = Instant::now();
                            black_box(stream.eps_frames(1, 500, &x, 0..frames, 0..frames).expect("eps").into_data());
                            t.elapsed().as_secs_f64()
                        })
                        .collect(),
                );
                println!(
                    "| {name} ({} × {}) | {gflop:.1} | {path} | {secs:.3} | {:.1} |",
                    cfg.hidden,
                    cfg.blocks,
                    gflop / secs
                );
            }
            // A streamed step of 16 frames, where every weight streams past few rows: the 400
            // frames in 16-frame ranges, the median of the ranges after the first 8.
            for (path, cpu) in
                [("CPU kernels", cpu), ("CPU kernels, bf16", bf16)].into_iter().filter(|(_, c)| c.is_some())
            {
                let n = 16;
                let mut stream = net.stream(vec![cond.clone()]).expect("stream").with_cpu(cpu);
                let times: Vec<f64> = (0..frames / n)
                    .map(|i| {
                        let (a, window) = (i * n, (i * n).saturating_sub(1)..((i + 1) * n + 1).min(frames));
                        let xw = x.clone().narrow(1, window.start, window.len());
                        let t = Instant::now();
                        black_box(stream.eps_frames(0, 500, &xw, window, a..a + n).expect("eps").into_data());
                        t.elapsed().as_secs_f64()
                    })
                    .skip(8)
                    .collect();
                let secs = median(times);
                let gflop = cfg.flops_per_step(n) / 1e9;
                println!("| {name}, streamed {n} frames | {gflop:.2} | {path} | {secs:.4} | {:.1} |", gflop / secs);
            }
        }
    }

    // GEMM on the layer shapes of a 16-frame streamed step and of a whole 10 s line.
    let h = cfg.hidden;
    let mlp = (h as f64 * cfg.mlp_ratio).round() as usize;
    let all_threads = if run("gemm") {
        let all = fma_peak_all_threads();
        println!(
            "\none core's multiply-add peak (12 register chains): {:.1} GFLOP/s; all {} threads at once: {all:.1}",
            fma_peak(),
            rayon::current_num_threads()
        );
        all
    } else {
        f64::NAN
    };
    println!(
        "\n| GEMM [m, k] × [k, n] | burn matmul GFLOP/s | packed GFLOP/s | packed, % of all threads' peak | packed bf16 weights, GFLOP/s |\n| --- | ---: | ---: | ---: | ---: |"
    );
    for (m, k, n) in [
        (16, h, 4 * 6 * h + 2 * h),
        (16, h, 3 * h),
        (16, h, mlp),
        (16, mlp, h),
        (200, h, 6 * h),
        (200, h, mlp),
        (200, mlp, h),
        (400, 512, 2048),
        (400, 1280, 5120),
        (1024, 1024, 1024),
        (2048, 2048, 2048),
    ]
    .into_iter()
    .filter(|_| run("gemm"))
    {
        let packed = packed_rate(m, k, n, reps, WeightPrecision::F32);
        let bf16 = packed_rate(m, k, n, reps, WeightPrecision::Bf16);
        println!(
            "| [{m}, {k}] × [{k}, {n}] | {:.1} | {packed:.1} | {:.0} % | {bf16:.1} |",
            gemm_rate(m, k, n, reps, &device),
            100.0 * packed / all_threads
        );
    }
}
