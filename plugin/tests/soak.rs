//! Soak: 200 requests to 16 speakers over minutes of simulated time, with interrupts, stops,
//! despawns and bad audio mixed in (samples, and WAVs through the `AssetServer`: good, baked
//! into a library, corrupt, empty, truncated, missing, replaced on disk), on a test engine whose
//! lines take app frames and run in lockstep with the app (`cargo bench --bench soak` runs the same with the bundled model in
//! wall time and checks its memory bound).

mod common;

use std::sync::Arc;

use bevy_persona_gestor::StubEngine;
use bevy_persona_gestor::prelude::*;
use persona_gestor_motion::Skeleton;

#[test]
fn every_request_ends_once_and_nothing_is_left_held() {
    // A line's first chunk is due 30 app frames (1 s of game time) after it starts, each later
    // one 10 frames after the one before, run in lockstep with the app: every frame waits for the workers, so the
    // outcome is the same on any machine, debug or release, loaded or not.
    let run = |k: usize| {
        let dir = std::env::temp_dir().join(format!("pg-soak-{}-{k}", std::process::id()));
        let gate = Arc::new(common::soak::Gate::default());
        let engine = common::soak::ClockedEngine {
            stub: StubEngine { step_time: std::time::Duration::ZERO, ..StubEngine::default() },
            gate: gate.clone(),
            first_chunk_frames: 30,
            frames_per_chunk: 10,
        };
        let report = common::soak::soak(
            EngineSource::Custom(Arc::new(engine)),
            &Skeleton::canonical_humanoid(false),
            GestureSettings::default(),
            200,
            16,
            7,
            std::time::Duration::ZERO,
            Some(gate),
            Some(&dir),
            |_| {},
        );
        std::fs::remove_dir_all(&dir).ok();
        report
    };
    let report = run(0);
    assert_eq!(report.requests, 200);
    assert_eq!(report.ready + report.failed + report.cancelled, report.requests, "{report:?}");
    assert!(report.doubled.is_empty() && report.unanswered.is_empty(), "{report:?}");
    // Every line that played ended once with PlaybackFinished.
    assert!(report.finished_twice.is_empty() && report.never_finished.is_empty(), "{report:?}");
    assert_eq!(report.finished, report.ready, "{report:?}");
    // Nothing held: jobs, sounds, entities (fading lines included), assets.
    assert_eq!(
        (report.jobs_left, report.sounds_left, report.entities_gained, report.clip_assets_gained),
        (0, 0, 0, 0),
        "{report:?}"
    );
    // The mix really happened: lines played, bad audio failed, stops and despawns cancelled
    // some before they played (seed 7: 158 played, 27 failed, 15 cancelled over 122 s of game
    // time, on any machine).
    assert!(report.ready >= 100 && report.failed >= 10 && report.cancelled >= 5, "{report:?}");
    assert!(report.simulated_seconds > 100.0, "{report:?}");
    // And it is the same run again.
    assert_eq!(run(1), report, "two lockstep soaks with one seed differ");
}
