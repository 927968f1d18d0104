//! In-engine benchmark: a headless Bevy app with 1, 4, 8 and 16 NPCs that ask for a line at
//! the same moment, with the default plugin (the bundled demo model, streamed generation on
//! the worker pool). For DDIM-20, DDIM-4 (the plugin's default) and 2 steps (the bundled
//! distilled student) it reports request → first motion latency
//! (p50 / p95 / max over the NPCs), late chunks (a line caught up with its generation and
//! held), seconds of motion generated per second of wall time, frame time p50 / p99 against
//! an idle baseline with the same NPCs, and peak memory; prints a table and writes
//! `target/bench-in-engine.svg` (copied to `assets/eval/in_engine.svg` for the README).
//!
//! `cargo bench --bench in_engine` (add `-- --quick` for 1 and 4 NPCs only, `-- --threads N`
//! for N worker threads instead of the default: cores less one; `-- --steps 20,4` for other
//! step counts; `-- --npcs 8,16` for those crowd sizes alone, without the SVG and the baked
//! row; `-- --no-settle` without pause settling; `-- --first N` a first chunk of N frames;
//! `-- --bevy-threads N` Bevy's task pools on N threads). Frames are paced at 60 Hz like a
//! game with vsync; the line is the bundled 7.45 s `greeting.wav`.
//!
//! Last, a baked line of nearly 10 minutes (a 44.1 kHz WAV and its clip in a library) starts
//! on one NPC: the worst frame from its request until it has played a second, against the
//! frames before it (`-- --baked` runs this row alone).
// A benchmark reports its tables on stdout and its progress on stderr.
#![allow(clippy::print_stdout, clippy::print_stderr)]

use std::sync::Arc;
use std::time::{Duration, Instant};

use bevy::prelude::*;
use bevy::time::TimeUpdateStrategy;
use bevy_persona_gestor::prelude::*;
use bevy_persona_gestor::{GestureJobs, default_worker_threads};
use persona_gestor::motion::Skeleton;

const FRAME: Duration = Duration::from_micros(16_667);

fn line() -> Arc<DialogueClip> {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/lines/greeting.wav");
    Arc::new(DialogueClip::from_wav_bytes(&std::fs::read(path).expect("line")).expect("decodes"))
}

fn spawn_npc(app: &mut App, x: f32) -> Entity {
    let s = Skeleton::canonical_humanoid(true);
    let speaker = app.world_mut().spawn((Speaker::default(), Transform::from_xyz(x, 0.0, 0.0))).id();
    let mut bones: Vec<Entity> = Vec::new();
    for j in &s.joints {
        let parent = j.parent.map_or(speaker, |p| bones[p]);
        let t = Vec3::new(j.offset[0] as f32, j.offset[1] as f32, j.offset[2] as f32);
        bones.push(
            app.world_mut().spawn((Name::new(j.name.clone()), Transform::from_translation(t), ChildOf(parent))).id(),
        );
    }
    speaker
}

fn percentile(xs: &[f64], p: f64) -> f64 {
    let mut v: Vec<f64> = xs.iter().copied().filter(|x| x.is_finite()).collect();
    v.sort_by(f64::total_cmp);
    v.get(((v.len() as f64 - 1.0) * p).round() as usize).copied().unwrap_or(f64::NAN)
}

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
    steps: usize,
    latency: (f64, f64, f64),
    late: u32,
    late_npcs: usize,
    motion_per_s: f64,
    idle: (f64, f64),
    busy: (f64, f64),
    rss: f64,
}

/// Request-to-first-motion latencies as the plugin reports them ([`GestureReady`]): measured in
/// the update that starts the line playing, so frame pacing is not counted.
#[derive(Resource, Default)]
struct Latencies(Vec<(Entity, f32)>);

fn collect(mut ready: MessageReader<GestureReady>, mut out: ResMut<Latencies>) {
    out.0.extend(ready.read().map(|r| (r.entity, r.latency)));
}

/// The number after `flag` on the command line, if any.
fn arg_usize(flag: &str) -> Option<usize> {
    std::env::args().skip_while(|a| a != flag).nth(1).and_then(|v| v.parse().ok())
}

fn run(npcs: usize, steps: usize, threads: usize) -> Row {
    let mut app = App::new();
    app.init_resource::<Latencies>().add_systems(Last, collect);
    // `-- --bevy-threads N`: Bevy's own task pools on N threads in all (a game that leaves the
    // worker its core); by default they size themselves from the cores.
    let minimal = match arg_usize("--bevy-threads") {
        Some(n) => MinimalPlugins
            .set(bevy::app::TaskPoolPlugin { task_pool_options: bevy::app::TaskPoolOptions::with_num_threads(n) }),
        None => MinimalPlugins.build(),
    };
    app.add_plugins((minimal, TransformPlugin)).insert_resource(TimeUpdateStrategy::ManualDuration(FRAME)).add_plugins(
        PersonaGestorPlugins::default()
            .with_model_options(ModelOptions::from_env())
            .with_audio(AudioBackendChoice::Mock)
            .with_worker_threads(threads)
            .with_settings(GestureSettings {
                ddim_steps: steps,
                max_concurrent_jobs: npcs,
                // `-- --no-settle`: without pause settling (its audio analysis per line).
                settle_pauses: !std::env::args().any(|a| a == "--no-settle"),
                // `-- --first N`: a first chunk of N frames.
                first_chunk_frames: arg_usize("--first").unwrap_or(GestureSettings::default().first_chunk_frames),
                ..GestureSettings::default()
            }),
    );
    let speakers: Vec<Entity> = (0..npcs).map(|i| spawn_npc(&mut app, i as f32)).collect();
    let started = Instant::now();
    while *app.world().resource::<EngineStatus>() == EngineStatus::Loading
        && started.elapsed() < Duration::from_secs(60)
    {
        frame(&mut app);
    }
    for _ in 0..30 {
        frame(&mut app);
    }
    let idle: Vec<f64> = (0..240).map(|_| frame(&mut app)).collect();
    let clip = line();
    let t0 = Instant::now();
    for &s in &speakers {
        app.world_mut().write_message(DialogueRequest::new(s, DialogueLine::ready(clip.clone())));
    }
    let mut busy = Vec::new();
    let mut ready_at: Vec<Option<f64>> = vec![None; npcs];
    let mut late = vec![0u32; npcs];
    let mut generated_by: Option<f64> = None;
    // Until every line has played to its end (or ten minutes passed).
    while t0.elapsed() < Duration::from_secs(600) {
        busy.push(frame(&mut app));
        let mut any_busy = false;
        for (i, &s) in speakers.iter().enumerate() {
            let state = app.world().get::<SpeakerState>(s).expect("speaker");
            any_busy |= state.is_busy();
            if let SpeakerState::Playing(p) = state {
                ready_at[i].get_or_insert(t0.elapsed().as_secs_f64());
                late[i] = late[i].max(p.late_chunks());
            }
        }
        if generated_by.is_none()
            && ready_at.iter().all(Option::is_some)
            && app.world().resource::<GestureJobs>().running() == 0
        {
            generated_by = Some(t0.elapsed().as_secs_f64());
        }
        if !any_busy && ready_at.iter().all(Option::is_some) {
            break;
        }
    }
    let reported = &app.world().resource::<Latencies>().0;
    let lat: Vec<f64> = speakers
        .iter()
        .map(|s| reported.iter().find(|(e, _)| e == s).map_or(f64::NAN, |(_, l)| f64::from(*l)))
        .collect();
    let motion = npcs as f64 * clip.seconds();
    Row {
        npcs,
        steps,
        latency: (percentile(&lat, 0.5), percentile(&lat, 0.95), lat.iter().copied().fold(0.0, f64::max)),
        late: late.iter().sum(),
        late_npcs: late.iter().filter(|&&l| l > 0).count(),
        motion_per_s: motion / generated_by.unwrap_or(f64::NAN),
        idle: (percentile(&idle, 0.5), percentile(&idle, 0.99)),
        busy: (percentile(&busy, 0.5), percentile(&busy, 0.99)),
        rss: peak_rss_mb(),
    }
}

fn svg(rows: &[Row]) -> String {
    let (w, h, pad) = (720.0, 380.0, 56.0);
    let max = rows.iter().map(|r| r.latency.2).fold(0.2, f64::max) * 1.15;
    let counts: Vec<usize> = {
        let mut c: Vec<usize> = rows.iter().map(|r| r.npcs).collect();
        c.dedup();
        c
    };
    let x = |i: usize| pad + (w - 2.0 * pad) * (i as f64 + 0.5) / counts.len() as f64;
    let y = |v: f64| h - pad - (h - 2.0 * pad) * v / max;
    let mut s = format!(
        "<svg xmlns='http://www.w3.org/2000/svg' width='{w}' height='{h}' font-family='sans-serif' font-size='12'>\n<rect width='100%' height='100%' fill='white'/>\n"
    );
    s += &format!(
        "<text x='{}' y='20' text-anchor='middle'>Request to first motion (s), p95 over the NPCs, demo model</text>\n",
        w / 2.0
    );
    s += &format!("<line x1='{pad}' y1='{}' x2='{}' y2='{}' stroke='black'/>\n", h - pad, w - pad, h - pad);
    for (k, tick) in [0.0, max / 2.0, max].iter().enumerate() {
        s += &format!(
            "<text x='{}' y='{}' text-anchor='end'>{tick:.2}</text>\n",
            pad - 6.0,
            y(*tick) + 4.0 - 0.0 * k as f64
        );
    }
    s += &format!(
        "<line x1='{pad}' y1='{}' x2='{}' y2='{}' stroke='#999' stroke-dasharray='4'/><text x='{}' y='{}' fill='#666'>150 ms</text>\n",
        y(0.15),
        w - pad,
        y(0.15),
        w - pad - 50.0,
        y(0.15) - 4.0
    );
    for (i, n) in counts.iter().enumerate() {
        for (k, (steps, color)) in [(20usize, "#c55"), (4, "#58a"), (2, "#5a5")].iter().enumerate() {
            let Some(r) = rows.iter().find(|r| r.npcs == *n && r.steps == *steps) else { continue };
            let bw = 22.0;
            let x0 = x(i) - 1.5 * bw + k as f64 * bw;
            s += &format!(
                "<rect x='{x0}' y='{}' width='{bw}' height='{}' fill='{color}'/>\n",
                y(r.latency.1),
                h - pad - y(r.latency.1)
            );
            s += &format!(
                "<text x='{}' y='{}' text-anchor='middle' font-size='10'>{:.0}</text>\n",
                x0 + bw / 2.0,
                y(r.latency.1) - 4.0,
                1e3 * r.latency.1
            );
        }
        s += &format!("<text x='{}' y='{}' text-anchor='middle'>{n} NPCs</text>\n", x(i), h - pad + 16.0);
    }
    s += &format!(
        "<text x='{pad}' y='{}'>red: DDIM-20, blue: DDIM-4 (the default), green: 2 steps on the distilled student (labels in ms)</text>\n</svg>\n",
        h - 14.0
    );
    s
}

/// Frame times (ms) around the start of a baked line of `seconds`: the idle median and worst
/// of the 120 frames before the request, the worst frame from the request until the line has
/// played a second, and the frames it took to start playing.
fn baked_start(seconds: f64) -> ((f64, f64), f64, usize) {
    use bevy_persona_gestor::{GestureLibraries, GestureLibrary, StubEngine};
    let dir = std::env::temp_dir().join(format!("pg-bench-baked-{}", std::process::id()));
    std::fs::create_dir_all(dir.join("lines")).expect("tmp");
    let rate = 44_100u32;
    let spec =
        hound::WavSpec { channels: 1, sample_rate: rate, bits_per_sample: 16, sample_format: hound::SampleFormat::Int };
    let mut w = hound::WavWriter::create(dir.join("lines/long.wav"), spec).expect("wav");
    for i in 0..(seconds * f64::from(rate)) as usize {
        w.write_sample((3000.0 * (i as f32 * 0.03).sin()) as i16).expect("sample");
    }
    w.finalize().expect("wav");
    // The clip a bake would hold: 20 fps for the whole line, the arms swinging.
    let skeleton = Skeleton::canonical_humanoid(false);
    let arm = skeleton.index("RightArm").expect("arm");
    let frames = (seconds * 20.0) as usize;
    let clip = persona_gestor::motion::MotionClip {
        fps: 20.0,
        frames: (0..frames)
            .map(|f| {
                let mut rotations = vec![persona_gestor::motion::Quat::IDENTITY; skeleton.len()];
                rotations[arm] =
                    persona_gestor::motion::Quat::from_axis_angle([0.0, 0.0, 1.0], 0.5 * (f as f64 * 0.2).sin());
                persona_gestor::motion::ClipFrame {
                    rotations,
                    root_height: skeleton.rest_height(),
                    velocity: [0.0; 2],
                    yaw_rate: 0.0,
                }
            })
            .collect(),
        skeleton,
    };
    let mut app = App::new();
    app.add_plugins((
        MinimalPlugins,
        TransformPlugin,
        AssetPlugin { file_path: dir.to_string_lossy().into_owned(), ..default() },
    ))
    .insert_resource(TimeUpdateStrategy::ManualDuration(FRAME))
    .add_plugins(
        PersonaGestorPlugins::default()
            .with_engine(EngineSource::Custom(Arc::new(StubEngine::default())))
            .with_audio(AudioBackendChoice::Mock),
    );
    let library = app
        .world_mut()
        .resource_mut::<Assets<GestureLibrary>>()
        .add(GestureLibrary::from_clips([("lines/long.wav".to_owned(), clip)]));
    app.world_mut().resource_mut::<GestureLibraries>().0.push(library);
    let npc = spawn_npc(&mut app, 0.0);
    let wav: Handle<DialogueClip> = app.world().resource::<AssetServer>().load("lines/long.wav");
    // The WAV loads on Bevy's IO tasks: wait for it, then time idle frames.
    let started = Instant::now();
    while app.world().resource::<Assets<DialogueClip>>().get(&wav).is_none()
        && started.elapsed() < Duration::from_secs(120)
    {
        frame(&mut app);
    }
    let idle: Vec<f64> = (0..120).map(|_| frame(&mut app)).collect();
    app.world_mut().commands().entity(npc).say(wav);
    let (mut worst, mut to_start, mut played) = (0.0f64, 0usize, 0usize);
    for n in 1..=2_000 {
        worst = worst.max(frame(&mut app));
        if matches!(app.world().get::<SpeakerState>(npc), Some(SpeakerState::Playing(_))) {
            if to_start == 0 {
                to_start = n;
            }
            played += 1;
            if played >= 60 {
                break;
            }
        }
    }
    std::fs::remove_dir_all(&dir).ok();
    ((percentile(&idle, 0.5), percentile(&idle, 1.0)), worst, to_start)
}

fn main() {
    if std::env::args().any(|a| a == "--baked") {
        print_baked();
        return;
    }
    let quick = std::env::args().any(|a| a == "--quick");
    let threads = std::env::args()
        .skip_while(|a| a != "--threads")
        .nth(1)
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(default_worker_threads);
    // `--npcs 8` or `--npcs 4,8`: those crowd sizes only (no SVG, no baked row: a profile).
    let only: Option<Vec<usize>> = std::env::args()
        .skip_while(|a| a != "--npcs")
        .nth(1)
        .map(|v| v.split(',').filter_map(|s| s.parse().ok()).collect());
    let counts: &[usize] = match &only {
        Some(c) => c,
        None if quick => &[1, 4],
        None => &[1, 4, 8, 16],
    };
    // 2 steps run on the bundled checkpoint's distilled student (`PERSONA_GESTOR_STUDENT=off`:
    // on the checkpoint itself).
    let steps_list: Vec<usize> = std::env::args()
        .skip_while(|a| a != "--steps")
        .nth(1)
        .map_or_else(|| vec![20, 4, 2], |v| v.split(',').filter_map(|s| s.parse().ok()).collect());
    let mut rows = Vec::new();
    for &n in counts {
        for &steps in &steps_list {
            rows.push(run(n, steps, threads));
        }
    }
    println!("worker threads: {threads}; line: greeting.wav (7.45 s); frames paced at 60 Hz");
    println!(
        "| NPCs | DDIM | first motion p50 / p95 / max (ms) | late chunks (NPCs) | motion s / s | idle p50 / p99 (ms) | generating p50 / p99 (ms) | p99 rise (ms) | peak RSS (MB) |"
    );
    println!("| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |");
    for r in &rows {
        println!(
            "| {} | {} | {:.0} / {:.0} / {:.0} | {} ({}) | {:.1} | {:.2} / {:.2} | {:.2} / {:.2} | {:.2} | {:.0} |",
            r.npcs,
            r.steps,
            1e3 * r.latency.0,
            1e3 * r.latency.1,
            1e3 * r.latency.2,
            r.late,
            r.late_npcs,
            r.motion_per_s,
            r.idle.0,
            r.idle.1,
            r.busy.0,
            r.busy.1,
            r.busy.1 - r.idle.1,
            r.rss
        );
    }
    if only.is_some() {
        return;
    }
    let out = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("target/bench-in-engine.svg");
    if let Err(e) = std::fs::write(&out, svg(&rows)) {
        eprintln!("could not write {}: {e}", out.display());
    }
    print_baked();
}

fn print_baked() {
    let seconds = 599.0;
    let ((idle, idle_max), worst, frames) = baked_start(seconds);
    println!(
        "\n| baked line starts | idle frame p50 / max (ms) | worst frame, request to 1 s played (ms) | frames to start |"
    );
    println!("| --- | ---: | ---: | ---: |");
    println!("| {:.0} min, 44.1 kHz | {idle:.2} / {idle_max:.2} | {worst:.2} | {frames} |", seconds / 60.0);
}
