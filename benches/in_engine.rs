//! In-engine benchmark: a headless Bevy app with 1, 4, 8 and 16 NPCs that request lines at
//! once. Reports request → first-motion latency, seconds of motion generated per second,
//! frame time p50 / p99 against an idle baseline with the same NPCs, and peak memory; prints a
//! table and writes `target/bench-in-engine.svg`.
//!
//! `cargo bench --bench in_engine` (add `-- --quick` for 1 and 4 NPCs only). The engine is the
//! small preset's network (untrained weights cost the same as trained ones) with a motion
//! pipeline on the canonical skeleton; frames are paced at 60 Hz like a game with vsync.

use std::sync::Arc;
use std::time::{Duration, Instant};

use bevy::prelude::*;
use bevy::time::TimeUpdateStrategy;
use bevy_persona_gestor::engine::DialogueLine;
use bevy_persona_gestor::*;
use burn::tensor::Device;
use persona_gestor::model::extractor::LocalExtractor;
use persona_gestor::model::net::{LocalExtractorConfig, PersonaGestorConfig, PersonaGestorNet};
use persona_gestor::model::GestureModel;
use persona_gestor::motion::{Bvh, MotionPipeline, PipelineConfig, Quat, Skeleton};

const FRAME: Duration = Duration::from_micros(16_667);

fn pipeline() -> MotionPipeline {
    // A short take on the canonical skeleton so every joint channel varies.
    let s = Skeleton::canonical_humanoid(false);
    let poses: Vec<_> = (0..200)
        .map(|t| {
            let mut p = s.rest_pose();
            for (j, q) in p.rotations.iter_mut().enumerate() {
                let a = (t as f64 * 0.07 + j as f64).sin() * 0.3;
                *q = Quat::about(j % 3, a);
            }
            p.translations[0] = [0.01 * t as f64, 0.95, 0.0];
            p
        })
        .collect();
    let take = Bvh::from_poses(s, &poses, 0.05);
    MotionPipeline::fit(PipelineConfig::default(), &[&take]).expect("pipeline")
}

fn engine() -> Arc<dyn GestureEngine> {
    let pipe = pipeline();
    let device = Device::flex();
    let cfg = PersonaGestorConfig::small(pipe.dim());
    let LocalExtractorConfig::LogMel(mel) = cfg.local.clone() else { panic!("small uses log-mel") };
    let net = PersonaGestorNet::new(cfg, &device).expect("net");
    let model = GestureModel::new(net, LocalExtractor::log_mel(mel), device);
    Arc::new(ModelEngine::new(model, pipe).expect("engine"))
}

fn line() -> DialogueLine {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/lines/greeting.wav");
    DialogueLine::File(path)
}

fn spawn_npc(app: &mut App, x: f32) -> Entity {
    let s = Skeleton::canonical_humanoid(false);
    let speaker = app.world_mut().spawn((Speaker::default(), Transform::from_xyz(x, 0.0, 0.0))).id();
    let mut bones: Vec<Entity> = Vec::new();
    for j in &s.joints {
        let parent = j.parent.map_or(speaker, |p| bones[p]);
        let t = Vec3::new(j.offset[0] as f32, j.offset[1] as f32, j.offset[2] as f32);
        bones.push(app.world_mut().spawn((Name::new(j.name.clone()), Transform::from_translation(t), ChildOf(parent))).id());
    }
    speaker
}

fn percentile(xs: &[f64], p: f64) -> f64 {
    let mut v = xs.to_vec();
    v.sort_by(f64::total_cmp);
    v.get(((v.len() as f64 - 1.0) * p).round() as usize).copied().unwrap_or(0.0)
}

fn peak_rss_mb() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| s.lines().find(|l| l.starts_with("VmHWM")).and_then(|l| l.split_whitespace().nth(1)).and_then(|v| v.parse::<f64>().ok()))
        .map_or(f64::NAN, |kb| kb / 1024.0)
}

/// One paced frame; returns the time `update()` took, in ms.
fn frame(app: &mut App) -> f64 {
    let start = Instant::now();
    app.update();
    let took = start.elapsed();
    if took < FRAME {
        std::thread::sleep(FRAME - took);
    }
    took.as_secs_f64() * 1e3
}

struct Row {
    npcs: usize,
    latency_first: f64,
    latency_last: f64,
    motion_per_s: f64,
    idle: (f64, f64),
    busy: (f64, f64),
    rss: f64,
}

fn run(npcs: usize, engine: Arc<dyn GestureEngine>, threads: Option<usize>) -> Row {
    let mut app = App::new();
    app.add_plugins((MinimalPlugins, TransformPlugin))
        .insert_resource(TimeUpdateStrategy::ManualDuration(FRAME))
        .add_plugins({
            let p = PersonaGestorPlugins::default().with_engine(EngineSource::Custom(engine)).with_audio(AudioBackendChoice::Mock).with_settings(GestureSettings { max_concurrent_jobs: npcs, ..GestureSettings::default() });
            match threads {
                Some(n) => p.with_worker_threads(n),
                None => p,
            }
        });
    let speakers: Vec<Entity> = (0..npcs).map(|i| spawn_npc(&mut app, i as f32)).collect();
    for _ in 0..30 {
        frame(&mut app);
    }
    let idle: Vec<f64> = (0..240).map(|_| frame(&mut app)).collect();
    let t0 = Instant::now();
    for &s in &speakers {
        app.world_mut().write_message(DialogueRequest { speaker: s, line: line() });
    }
    let mut busy = Vec::new();
    let mut ready_at: Vec<Option<f64>> = vec![None; npcs];
    let mut motion = 0.0;
    while ready_at.iter().any(Option::is_none) && t0.elapsed() < Duration::from_secs(600) {
        busy.push(frame(&mut app));
        for (i, &s) in speakers.iter().enumerate() {
            if ready_at[i].is_none() {
                if let Some(SpeakerState::Playing(p)) = app.world().get::<SpeakerState>(s) {
                    ready_at[i] = Some(t0.elapsed().as_secs_f64());
                    motion += p.clip.duration();
                }
            }
        }
    }
    let lat: Vec<f64> = ready_at.iter().map(|r| r.unwrap_or(f64::NAN)).collect();
    let last = lat.iter().copied().fold(0.0, f64::max);
    Row {
        npcs,
        latency_first: lat.iter().copied().fold(f64::MAX, f64::min),
        latency_last: last,
        motion_per_s: motion / last.max(1e-9),
        idle: (percentile(&idle, 0.5), percentile(&idle, 0.99)),
        busy: (percentile(&busy, 0.5), percentile(&busy, 0.99)),
        rss: peak_rss_mb(),
    }
}

fn svg(rows: &[Row]) -> String {
    let (w, h, pad) = (640.0, 360.0, 50.0);
    let max = rows.iter().map(|r| r.busy.1.max(r.idle.1)).fold(1.0, f64::max) * 1.1;
    let x = |i: usize| pad + (w - 2.0 * pad) * (i as f64 + 0.5) / rows.len() as f64;
    let y = |v: f64| h - pad - (h - 2.0 * pad) * v / max;
    let mut s = format!("<svg xmlns='http://www.w3.org/2000/svg' width='{w}' height='{h}' font-family='sans-serif' font-size='12'>\n<rect width='100%' height='100%' fill='white'/>\n");
    s += &format!("<text x='{}' y='20' text-anchor='middle'>Frame time p99 (ms): idle vs generating</text>\n", w / 2.0);
    s += &format!("<line x1='{pad}' y1='{}' x2='{}' y2='{}' stroke='black'/>\n", h - pad, w - pad, h - pad);
    for (i, r) in rows.iter().enumerate() {
        let bw = 24.0;
        s += &format!("<rect x='{}' y='{}' width='{bw}' height='{}' fill='#8aa'/>\n", x(i) - bw, y(r.idle.1), h - pad - y(r.idle.1));
        s += &format!("<rect x='{}' y='{}' width='{bw}' height='{}' fill='#c55'/>\n", x(i), y(r.busy.1), h - pad - y(r.busy.1));
        s += &format!("<text x='{}' y='{}' text-anchor='middle'>{} NPCs</text>\n", x(i), h - pad + 16.0, r.npcs);
        s += &format!("<text x='{}' y='{}' text-anchor='middle'>{:.1}</text>\n", x(i) + bw / 2.0, y(r.busy.1) - 4.0, r.busy.1);
    }
    s += &format!("<text x='{}' y='{}'>grey: idle, red: generating</text>\n</svg>\n", pad, h - 12.0);
    s
}

fn main() {
    let quick = std::env::args().any(|a| a == "--quick");
    // `-- --threads N`: a dedicated pool of N worker threads for the model (default: rayon's
    // global pool, every core).
    let threads = std::env::args().skip_while(|a| a != "--threads").nth(1).and_then(|v| v.parse().ok());
    let counts: &[usize] = if quick { &[1, 4] } else { &[1, 4, 8, 16] };
    let engine = engine();
    let rows: Vec<Row> = counts.iter().map(|&n| run(n, engine.clone(), threads)).collect();
    println!("worker threads: {}", threads.map_or("rayon global pool".to_owned(), |n| n.to_string()));
    println!("| NPCs | first ready (s) | all ready (s) | motion s / s | idle p50 / p99 (ms) | generating p50 / p99 (ms) | p99 rise (ms) | peak RSS (MB) |");
    println!("| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |");
    for r in &rows {
        println!(
            "| {} | {:.2} | {:.2} | {:.2} | {:.2} / {:.2} | {:.2} / {:.2} | {:.2} | {:.0} |",
            r.npcs, r.latency_first, r.latency_last, r.motion_per_s, r.idle.0, r.idle.1, r.busy.0, r.busy.1, r.busy.1 - r.idle.1, r.rss
        );
    }
    let out = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("target/bench-in-engine.svg");
    if let Err(e) = std::fs::write(&out, svg(&rows)) {
        eprintln!("could not write {}: {e}", out.display());
    }
}
