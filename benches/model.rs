//! Model benchmarks: GEMM peak, one denoiser step and DDIM-20 sampling of the small preset at
//! 10 s and 20 s, the log-mel and a WavLM-Base-sized extractor on 10 s, parameters and FLOPs.
//!
//! `cargo bench --bench model` (add `-- --quick` for one repetition each). Writes
//! `target/bench-model.json` besides the table.
// A benchmark reports its tables on stdout and its progress on stderr.
#![allow(clippy::print_stdout, clippy::print_stderr)]

use std::hint::black_box;
use std::ops::ControlFlow;
use std::time::Instant;

use burn::tensor::{Device, Tensor, TensorData};
use persona_gestor::model::audio::Waveform;
use persona_gestor::model::extractor::LocalExtractor;
use persona_gestor::model::mel::{LogMel, LogMelConfig};
use persona_gestor::model::net::{LocalExtractorConfig, PersonaGestorConfig, PersonaGestorNet};
use persona_gestor::model::noise::Xoshiro;
use persona_gestor::model::sampler::SamplerKind;
use persona_gestor::model::wavlm::{WavLm, WavLmConfig};
use persona_gestor::model::{GestureModel, SamplerOptions};

fn median(mut xs: Vec<f64>) -> f64 {
    xs.sort_by(f64::total_cmp);
    xs[xs.len() / 2]
}

fn time<F: FnMut()>(reps: usize, mut f: F) -> f64 {
    time_with(reps, || (), |()| f())
}

/// Median wall time of `run` over `reps` calls (after one warm-up), each on a fresh input made
/// by `setup` outside the timed region.
fn time_with<T, S: FnMut() -> T, F: FnMut(T)>(reps: usize, mut setup: S, mut run: F) -> f64 {
    run(setup());
    median(
        (0..reps)
            .map(|_| {
                let input = setup();
                let s = Instant::now();
                run(input);
                s.elapsed().as_secs_f64()
            })
            .collect(),
    )
}

fn randn(n: usize, seed: u64) -> Vec<f32> {
    let mut r = Xoshiro::new(seed);
    (0..n).map(|_| r.normal() as f32).collect()
}

fn speech(seconds: f64) -> Waveform {
    let n = (seconds * 16_000.0) as usize;
    Waveform::from_samples_16k((0..n).map(|i| 0.3 * ((i as f32) * 0.05).sin() * ((i as f32) * 0.0007).sin()).collect())
        .expect("finite")
}

fn main() {
    let quick = std::env::args().any(|a| a == "--quick");
    let reps = if quick { 1 } else { 5 };
    let device = Device::flex();
    let mut rows: Vec<(String, f64, String)> = Vec::new();

    // GEMM peak: fresh inputs every call and a full read-back, so nothing is cached.
    let mut peak: f64 = 0.0;
    for n in [1024usize, 2048] {
        let mut seed = 0;
        let secs = time_with(
            reps,
            || {
                seed += 1;
                let a = Tensor::<2>::from_data(TensorData::new(randn(n * n, seed), [n, n]), &device);
                let b = Tensor::<2>::from_data(TensorData::new(randn(n * n, seed + 100), [n, n]), &device);
                (a, b)
            },
            |(a, b)| {
                black_box(a.matmul(b).into_data());
            },
        );
        let gflops = 2.0 * (n as f64).powi(3) / secs / 1e9;
        peak = peak.max(gflops);
        rows.push((format!("GEMM {n}x{n} (flex)"), secs * 1e3, format!("{gflops:.1} GFLOP/s")));
    }

    let cfg = PersonaGestorConfig::small(75);
    let net = PersonaGestorNet::new(cfg.clone(), &device).expect("net");
    rows.push(("small preset parameters".into(), f64::NAN, format!("{}", net.parameter_count())));
    let LocalExtractorConfig::LogMel(mel_cfg) = cfg.local.clone() else { panic!("the small preset uses log-mel") };
    let model = GestureModel::new(net, LocalExtractor::log_mel(mel_cfg.clone()), device.clone())
        .with_options(&persona_gestor::model::ModelOptions::from_env());

    for seconds in [10.0, 20.0] {
        let frames = cfg.frames_for_seconds(seconds);
        let wave = speech(seconds);
        let tokens = LocalExtractor::log_mel(mel_cfg.clone()).tokens(&wave, &device).expect("tokens");
        let cond = model.net().condition(vec![(tokens, frames)]).expect("cond");
        let flops = cfg.flops_per_step(frames);
        let mut seed = 0;
        let step = time_with(
            reps,
            || {
                seed += 1;
                Tensor::<3>::from_data(TensorData::new(randn(frames * 75, seed), [1, frames, 75]), &device)
            },
            |x| {
                black_box(model.net().predict(x, &cond, &[500]).expect("eps").into_data());
            },
        );
        rows.push((
            format!("small: one denoiser step, {seconds} s ({frames} frames)"),
            step * 1e3,
            format!(
                "{:.2} GFLOP, {:.1} GFLOP/s = {:.0}% of GEMM peak",
                flops / 1e9,
                flops / step / 1e9,
                100.0 * flops / step / 1e9 / peak
            ),
        ));
        let cond_t = time(reps, || {
            let tokens = LocalExtractor::log_mel(mel_cfg.clone()).tokens(&wave, &device).expect("tokens");
            black_box(model.net().condition(vec![(tokens, frames)]).expect("cond").features.into_data());
        });
        rows.push((
            format!("small: audio condition (log-mel + style + downsampler), {seconds} s"),
            cond_t * 1e3,
            format!("{:.2} GFLOP", cfg.flops_condition(frames, LogMel::num_tokens(wave.samples().len())) / 1e9),
        ));
        let opts = SamplerOptions::new(SamplerKind::Ddim { steps: 20, eta: 0.0, grid: Default::default() });
        let full = time(reps.min(3), || {
            black_box(model.generate_batch(&[(&wave, 1)], opts, &mut |_| ControlFlow::Continue(())).expect("clip"));
        });
        rows.push((
            format!("small: DDIM-20 clip incl. features, {seconds} s"),
            full * 1e3,
            format!("{:.1}x real time", seconds / full),
        ));
    }

    let wave10 = speech(10.0);
    let mel = LogMel::new(LogMelConfig::new(80));
    let t = time(reps, || {
        black_box(mel.compute(wave10.samples()));
    });
    rows.push(("log-mel (80 bands), 10 s".into(), t * 1e3, format!("{:.0}x real time", 10.0 / t)));

    let wavlm = WavLm::zeros(WavLmConfig::base(), &device).expect("wavlm");
    let (wl_reps, wl_layers) = (reps.min(3), 12);
    let t = time_with(
        wl_reps,
        || Tensor::<2>::from_data(TensorData::new(wave10.samples().to_vec(), [1, 160_000]), &device),
        |x| {
            black_box(wavlm.hidden_state(x, wl_layers).expect("wavlm").into_data());
        },
    );
    rows.push(("WavLM-Base-sized, 12 layers, 10 s".into(), t * 1e3, format!("{:.1}x real time", 10.0 / t)));

    let mut table = String::from("| benchmark | ms | notes |\n| --- | ---: | --- |\n");
    for (name, ms, note) in &rows {
        let ms = if ms.is_nan() { "".to_owned() } else { format!("{ms:.1}") };
        table.push_str(&format!("| {name} | {ms} | {note} |\n"));
    }
    print!("{table}");
    let json: Vec<serde_json::Value> = rows.iter().map(|(n, ms, note)| serde_json::json!({"name": n, "ms": if ms.is_nan() { None } else { Some(*ms) }, "note": note})).collect();
    let out = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("target/bench-model.json");
    if let Err(e) = std::fs::write(&out, serde_json::to_string_pretty(&json).unwrap_or_default()) {
        eprintln!("could not write {}: {e}", out.display());
    }
}
