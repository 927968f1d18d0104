//! Streaming benchmark of the bundled demo model, outside the engine: time to the first chunk
//! (what a player waits for) at DDIM-20, DDIM-10 and DDIM-4 (the plugin's default), each on the
//! model's own grid for that count and with its own guidance, the cost of one denoising step on the few
//! frames a streamed step computes (8, 16, 40), and the cost and peak memory of a whole line
//! against its length (5–300 s, each length in a fresh process so peak RSS is its own).
//! Prints tables and writes `target/bench-stream.svg` (copied to `assets/eval/stream_cost.svg`).
//!
//! `cargo bench --bench stream` (add `-- --quick` for fewer repetitions and lengths).
// A benchmark reports its tables on stdout and its progress on stderr.
#![allow(clippy::print_stdout, clippy::print_stderr)]

use std::hint::black_box;
use std::ops::ControlFlow;
use std::path::Path;
use std::time::Instant;

use burn::tensor::{Device, Tensor, TensorData};
use persona_gestor::model::ModelOptions;
use persona_gestor::model::audio::{Waveform, load_wav};
use persona_gestor::model::extractor::LocalExtractor;
use persona_gestor::model::noise::Xoshiro;
use persona_gestor::model::sampler::{ChunkDenoiser, SamplerKind, SamplerOptions};
use persona_gestor::model::{ChunkPlan, GestureGenerator, GestureModel, SmoothedStream};

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

fn demo() -> GestureModel {
    GestureModel::load(&root().join("assets/demo/persona_gestor_demo.safetensors"), None, Device::flex())
        .expect("demo checkpoint")
        .with_options(&ModelOptions::from_env())
}

fn median(mut xs: Vec<f64>) -> f64 {
    xs.sort_by(f64::total_cmp);
    xs[xs.len() / 2]
}

/// DDIM-`steps` as the plugin and `generate` run it: on the model's grid for that count.
fn ddim(model: &GestureModel, steps: usize) -> SamplerOptions {
    SamplerOptions::new(SamplerKind::Ddim { steps, eta: 0.0, grid: model.grid_for_steps(steps) })
}

/// The step counts of the first-chunk table.
const STEPS: [usize; 3] = [20, 10, 4];

fn peak_rss_mb() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM"))
                .and_then(|l| l.split_whitespace().nth(1))
                .and_then(|v| v.parse::<f64>().ok())
        })
        .map_or(f64::NAN, |kb| kb / 1024.0)
}

/// The bundled line repeated to `seconds`.
fn line_of(seconds: f64) -> Waveform {
    let base = load_wav(root().join("assets/lines/greeting.wav")).expect("line").into_samples();
    let n = (seconds * 16_000.0) as usize;
    Waveform::from_samples_16k(base.iter().copied().cycle().take(n).collect()).expect("finite")
}

/// Child-process mode: one whole line of `seconds`, printing `seconds wall_s peak_mb`.
fn one_length(seconds: f64) {
    let model = demo();
    let wave = line_of(seconds);
    let t = Instant::now();
    let out = model.generate_with(&wave, ddim(&model, 20), 1, &mut |_| ControlFlow::Continue(())).expect("line");
    black_box(out.data.len());
    println!("{seconds} {} {}", t.elapsed().as_secs_f64(), peak_rss_mb());
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if let Some(s) =
        args.iter().position(|a| a == "--one-length").and_then(|i| args.get(i + 1)).and_then(|v| v.parse().ok())
    {
        return one_length(s);
    }
    let quick = args.iter().any(|a| a == "--quick");
    let reps = if quick { 3 } else { 11 };
    let model = demo();
    let wave = load_wav(root().join("assets/lines/greeting.wav")).expect("line");
    let channels = model.motion_channels();

    println!("| demo model, greeting.wav (7.45 s) | DDIM-20 | DDIM-10 | DDIM-4 |\n| --- | ---: | ---: | ---: |");
    let mut first = Vec::new();
    let mut whole = Vec::new();
    for steps in STEPS {
        let (mut f, mut w) = (Vec::new(), Vec::new());
        for _ in 0..reps {
            let t = Instant::now();
            let mut s = SmoothedStream::new(
                model.stream(&wave, ddim(&model, steps), 1).expect("stream"),
                channels,
                model.default_smoothing(),
                ChunkPlan::default(),
            );
            let mut go = |_: &persona_gestor::model::sampler::StepEvent<'_>| ControlFlow::Continue(());
            black_box(s.next_chunk(&mut go).expect("chunk"));
            f.push(t.elapsed().as_secs_f64() * 1e3);
            while s.next_chunk(&mut go).expect("chunk").is_some() {}
            w.push(t.elapsed().as_secs_f64() * 1e3);
        }
        first.push(median(f));
        whole.push(median(w));
    }
    let row = |xs: &[f64], f: &dyn Fn(f64) -> String| xs.iter().map(|&x| f(x)).collect::<Vec<_>>().join(" | ");
    println!("| first chunk (0.5 s of motion), ms | {} |", row(&first, &|x| format!("{x:.0}")));
    println!("| whole line streamed, ms | {} |", row(&whole, &|x| format!("{x:.0}")));
    println!(
        "| real-time factor (motion s per compute s) | {} |",
        row(&whole, &|x| format!("{:.1}", wave.seconds() * 1e3 / x))
    );

    // One step on the few frames a streamed step computes: its fixed cost shows.
    let device = Device::flex();
    let net = model.net();
    let tokens = LocalExtractor::from_config(&net.config().local, None, &device)
        .expect("extractor")
        .tokens(&wave, &device)
        .expect("tokens");
    println!("\n| denoising step on n frames (demo) | ms | ms per frame |\n| ---: | ---: | ---: |");
    for n in [8usize, 16, 40, 149] {
        let mut times = Vec::new();
        let mut r = Xoshiro::new(2);
        for _ in 0..reps {
            // The line's condition is made once, not per step; the stream runs the model's
            // own path (the CPU kernels unless PERSONA_GESTOR_CPU_KERNELS=off).
            let mut cond = net.audio_condition(tokens.clone(), 149).expect("cond");
            net.extend_condition(&mut cond, 149);
            let mut stream = net.stream(vec![cond]).expect("stream").with_cpu(model.cpu_net().cloned());
            let x = Tensor::<3>::from_data(
                TensorData::new((0..149 * channels).map(|_| r.normal() as f32).collect::<Vec<_>>(), [1, 149, channels]),
                &device,
            );
            // Warm the condition and caches with the frames before, then time the range.
            let a = 149 - n;
            if a > 0 {
                black_box(stream.eps_frames(0, 500, &x.clone().narrow(1, 0, a + 1), 0..a + 1, 0..a).expect("eps"));
            }
            let window = a.saturating_sub(1)..149;
            let xw = x.narrow(1, window.start, window.len());
            let t = Instant::now();
            black_box(stream.eps_frames(0, 500, &xw, window, a..149).expect("eps").into_data());
            times.push(t.elapsed().as_secs_f64() * 1e3);
        }
        let ms = median(times);
        println!("| {n} | {ms:.2} | {:.3} |", ms / n as f64);
    }

    // Cost and peak memory against line length, each in its own process.
    let lengths: &[f64] = if quick { &[5.0, 20.0, 60.0] } else { &[5.0, 10.0, 20.0, 60.0, 300.0] };
    let exe = std::env::current_exe().expect("exe");
    let mut points = Vec::new();
    println!(
        "\n| line length (s) | DDIM-20 wall (s) | s per s of speech | peak RSS (MB) |\n| ---: | ---: | ---: | ---: |"
    );
    for &s in lengths {
        let out = std::process::Command::new(&exe).args(["--one-length", &s.to_string()]).output().expect("child");
        let text = String::from_utf8_lossy(&out.stdout);
        let v: Vec<f64> = text.split_whitespace().filter_map(|x| x.parse().ok()).collect();
        if let [len, wall, rss] = v[..] {
            println!("| {len:.0} | {wall:.2} | {:.3} | {rss:.0} |", wall / len);
            points.push((len, wall, rss));
        }
    }
    let svg = plot(&points);
    let out = root().join("target/bench-stream.svg");
    if let Err(e) = std::fs::write(&out, svg) {
        eprintln!("could not write {}: {e}", out.display());
    }
}

/// A line's length (s), its wall time (s) and its peak memory (MB).
type Point = (f64, f64, f64);

fn plot(points: &[Point]) -> String {
    let (w, h, pad) = (640.0, 360.0, 56.0);
    let xmax = points.iter().map(|p| p.0).fold(1.0, f64::max);
    let tmax = points.iter().map(|p| p.1).fold(0.1, f64::max) * 1.1;
    let mmax = points.iter().map(|p| p.2).fold(1.0, f64::max) * 1.1;
    let x = |v: f64| pad + (w - 2.0 * pad) * v / xmax;
    let yt = |v: f64| h - pad - (h - 2.0 * pad) * v / tmax;
    let ym = |v: f64| h - pad - (h - 2.0 * pad) * v / mmax;
    let mut s = format!(
        "<svg xmlns='http://www.w3.org/2000/svg' width='{w}' height='{h}' font-family='sans-serif' font-size='12'>\n<rect width='100%' height='100%' fill='white'/>\n"
    );
    s += &format!(
        "<text x='{}' y='20' text-anchor='middle'>Demo model, DDIM-20: time (red, s) and peak memory (blue, MB) by line length</text>\n",
        w / 2.0
    );
    s += &format!("<line x1='{pad}' y1='{}' x2='{}' y2='{}' stroke='black'/>\n", h - pad, w - pad, h - pad);
    let path = |f: &dyn Fn(&Point) -> (f64, f64)| {
        points
            .iter()
            .map(|p| {
                let (a, b) = f(p);
                format!("{a:.1},{b:.1}")
            })
            .collect::<Vec<_>>()
            .join(" ")
    };
    s += &format!("<polyline fill='none' stroke='#c55' stroke-width='2' points='{}'/>\n", path(&|p| (x(p.0), yt(p.1))));
    s += &format!("<polyline fill='none' stroke='#58a' stroke-width='2' points='{}'/>\n", path(&|p| (x(p.0), ym(p.2))));
    for p in points {
        s += &format!(
            "<circle cx='{:.1}' cy='{:.1}' r='3' fill='#c55'/><text x='{:.1}' y='{:.1}' font-size='10' fill='#c55'>{:.1} s</text>\n",
            x(p.0),
            yt(p.1),
            x(p.0) + 4.0,
            yt(p.1) - 4.0,
            p.1
        );
        s += &format!(
            "<circle cx='{:.1}' cy='{:.1}' r='3' fill='#58a'/><text x='{:.1}' y='{:.1}' font-size='10' fill='#58a'>{:.0} MB</text>\n",
            x(p.0),
            ym(p.2),
            x(p.0) + 4.0,
            ym(p.2) + 12.0,
            p.2
        );
        s += &format!("<text x='{:.1}' y='{}' text-anchor='middle'>{:.0} s</text>\n", x(p.0), h - pad + 16.0, p.0);
    }
    s += "</svg>\n";
    s
}
