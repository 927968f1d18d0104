//! Soak: 200 requests to 16 speakers over minutes of simulated time, with interrupts, stops,
//! despawns and bad audio mixed in (a fast test engine; `cargo bench --bench soak` runs the
//! same with the bundled model and reports memory).

mod common;

use std::sync::Arc;

use bevy_persona_gestor::StubEngine;
use bevy_persona_gestor::prelude::*;
use persona_gestor_motion::Skeleton;

#[test]
fn every_request_ends_once_and_nothing_is_left_held() {
    let settings = GestureSettings::default();
    // Slow enough (40 ms per simulated step) that new lines, stops and despawns land while
    // lines are still generating.
    let engine = StubEngine { step_time: std::time::Duration::from_millis(40), ..StubEngine::default() };
    let report = common::soak::soak(
        EngineSource::Custom(Arc::new(engine)),
        &Skeleton::canonical_humanoid(false),
        settings,
        200,
        16,
        7,
        std::time::Duration::from_micros(200),
        |_| {},
    );
    assert_eq!(report.requests, 200);
    assert_eq!(report.ready + report.failed + report.cancelled, report.requests, "{report:?}");
    assert!(report.doubled.is_empty() && report.unanswered.is_empty(), "{report:?}");
    assert_eq!((report.jobs_left, report.sounds_left), (0, 0), "{report:?}");
    // The mix really happened: lines played, bad audio failed, interrupts cancelled some.
    // (How many play depends on the machine's speed against the 40 ms steps: 141 of 200 on an
    // idle 2-core machine, 90 with a fuzzer on one core.)
    assert!(report.ready >= 50 && report.failed >= 5 && report.cancelled >= 1, "{report:?}");
    assert!(report.simulated_seconds > 120.0, "{report:?}");
}
