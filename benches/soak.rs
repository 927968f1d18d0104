//! Soak with the bundled model: 200 requests to 16 speakers over minutes of simulated time,
//! with interrupts, stops, despawns and bad audio mixed in. Checks that every request ended
//! exactly once and nothing is left held, and reports memory after the first 20 requests and
//! at the end (the target: within 10 %).
//!
//! `cargo bench --bench soak` (release).
// A benchmark reports its tables on stdout and its progress on stderr.
#![allow(clippy::print_stdout, clippy::print_stderr)]

#[path = "../plugin/tests/common/soak.rs"]
#[allow(dead_code, reason = "the bench runs the driver in wall time, without the test's clocked engine")]
mod soak;

use std::time::{Duration, Instant};

use bevy_persona_gestor::prelude::*;
use persona_gestor_motion::Skeleton;

fn rss_mb() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmRSS"))
                .and_then(|l| l.split_whitespace().nth(1))
                .and_then(|v| v.parse::<f64>().ok())
        })
        .map_or(f64::NAN, |kb| kb / 1024.0)
}

fn main() {
    let mut marks: Vec<(usize, f64)> = Vec::new();
    let started = Instant::now();
    // 8 ms of wall time per 33 ms frame: the game runs at 4x, so the engine meets about four
    // times the demand a real-time game would put on it.
    let report = soak::soak(
        EngineSource::default(),
        &Skeleton::canonical_humanoid(true),
        GestureSettings::default(),
        200,
        16,
        7,
        Duration::from_millis(8),
        None,
        None,
        |n| marks.push((n, rss_mb())),
    );
    let warm = marks.first().map_or(f64::NAN, |m| m.1);
    let end = rss_mb();
    let wall = started.elapsed().as_secs_f64();
    println!("soak: bundled model, DDIM-{}, 200 requests, 16 speakers", GestureSettings::default().ddim_steps);
    println!(
        "| requests | ready | failed | cancelled | doubled | unanswered | jobs left | sounds left | simulated s | wall s |"
    );
    println!("| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |");
    println!(
        "| {} | {} | {} | {} | {} | {} | {} | {} | {:.0} | {:.1} |",
        report.requests,
        report.ready,
        report.failed,
        report.cancelled,
        report.doubled.len(),
        report.unanswered.len(),
        report.jobs_left,
        report.sounds_left,
        report.simulated_seconds,
        wall
    );
    println!(
        "RSS by requests ended: {}",
        marks.iter().map(|(n, mb)| format!("{n}: {mb:.1} MB")).collect::<Vec<_>>().join(", ")
    );
    println!(
        "RSS after the first 20 requests ended: {warm:.1} MB; at the end: {end:.1} MB ({:+.1} %)",
        100.0 * (end / warm - 1.0)
    );
    assert_eq!(report.ready + report.failed + report.cancelled, report.requests, "every request ends: {report:?}");
    assert!(
        report.doubled.is_empty() && report.unanswered.is_empty() && report.jobs_left == 0 && report.sounds_left == 0,
        "{report:?}"
    );
    assert!(report.finished_twice.is_empty() && report.never_finished.is_empty(), "{report:?}");
    assert_eq!((report.entities_gained, report.clip_assets_gained), (0, 0), "{report:?}");
    // The memory target: what the process holds at the end within 10 % of what it held once
    // the first 20 requests had ended (a leak grows with the requests).
    assert!(end <= 1.10 * warm, "RSS grew from {warm:.1} MB to {end:.1} MB over the soak");
}
