//! Generation sliced on the main thread (`Generation::Sliced`): every frame does at most its
//! budget of work (with no budget, one step), chunks come in the same order and with the same
//! frames as from a worker, and cancelling works between slices. Everything happens inside
//! `app.update()`, so these tests count frames, not time.

use std::time::Duration;

use bevy::prelude::*;
use bevy_persona_gestor::StubEngine;
use bevy_persona_gestor::prelude::*;
use headless::{playback, speak, state};

#[path = "common/headless.rs"]
mod headless;

fn app(stub: StubEngine, budget: Duration) -> App {
    headless::app(stub, Generation::Sliced { budget })
}

/// Updates until the speaker leaves `Queued`/`Idle`; how many frames that took.
fn until_started(app: &mut App, speaker: Entity) -> usize {
    for n in 1..=100 {
        app.update();
        if !matches!(state(app, speaker), SpeakerState::Queued { .. } | SpeakerState::Idle) {
            return n;
        }
    }
    panic!("the line never started: {:?}", state(app, speaker));
}

#[test]
fn with_no_budget_a_frame_takes_one_step_and_a_chunk_takes_a_frame_per_step() {
    let stub = StubEngine { steps: 4, step_time: Duration::ZERO, ..StubEngine::default() };
    let mut app = app(stub, Duration::ZERO);
    // 2 s at 20 fps: chunks of 10, 20 and 10 frames.
    let speaker = speak(&mut app, 2.0);
    until_started(&mut app, speaker);
    // The frame that started the line did no step; each of the next four does one.
    let mut generating = 1;
    while matches!(state(&app, speaker), SpeakerState::Generating { .. }) {
        app.update();
        generating += 1;
        assert!(generating < 100, "no first chunk");
    }
    assert_eq!(generating, 5, "the first chunk came after {generating} frames");
    let p = playback(&app, speaker).expect("playing");
    assert_eq!(p.frames(), (10, 40), "the first chunk alone is out");
    // The next chunk takes four more frames, the third four after it.
    let mut seen = vec![p.frames().0];
    for _ in 0..8 {
        app.update();
        seen.push(playback(&app, speaker).expect("playing").frames().0);
    }
    assert_eq!(seen, [10, 10, 10, 10, 30, 30, 30, 30, 40], "frames out, frame by frame");
}

#[test]
fn with_time_to_spare_a_line_is_out_the_frame_it_starts() {
    let stub = StubEngine { steps: 4, step_time: Duration::ZERO, ..StubEngine::default() };
    let mut app = app(stub, Duration::from_secs(3600));
    let speaker = speak(&mut app, 2.0);
    until_started(&mut app, speaker);
    let p = playback(&app, speaker).expect("playing the frame it started");
    assert_eq!(p.frames(), (40, 40), "every chunk made in the one frame");
}

#[test]
fn a_stopped_line_is_cancelled_between_slices_and_the_next_one_runs() {
    let stub = StubEngine { steps: 6, step_time: Duration::ZERO, ..StubEngine::default() };
    let calls = stub.calls.clone();
    let mut app = app(stub, Duration::ZERO);
    let speaker = speak(&mut app, 2.0);
    until_started(&mut app, speaker);
    app.update();
    app.world_mut().write_message(StopSpeaking { speaker });
    app.update();
    app.update();
    assert!(matches!(state(&app, speaker), SpeakerState::Idle), "{:?}", state(&app, speaker));
    let jobs = app.world().resource::<bevy_persona_gestor::GestureJobs>();
    assert_eq!(jobs.running(), 0, "the stopped line still runs");
    // Another line on the same speaker plays.
    let line = DialogueLine::mono(vec![0.0; 16_000], 16_000);
    app.world_mut().write_message(DialogueRequest { speaker, line });
    let mut frames = 0;
    while playback(&app, speaker).is_none() {
        app.update();
        frames += 1;
        assert!(frames < 100, "the next line never played: {:?}", state(&app, speaker));
    }
    assert_eq!(calls.load(std::sync::atomic::Ordering::Relaxed), 2);
}

#[test]
fn an_app_dropped_while_lines_generate_drops_cleanly() {
    let mut app = app(StubEngine { steps: 50, step_time: Duration::ZERO, ..StubEngine::default() }, Duration::ZERO);
    let speakers: Vec<Entity> = (0..3).map(|_| speak(&mut app, 3.0)).collect();
    until_started(&mut app, speakers[0]);
    app.update();
    for &s in &speakers {
        assert!(matches!(state(&app, s), SpeakerState::Generating { .. }), "{:?}", state(&app, s));
    }
    // The main thread's runner (not `Send`) is dropped with the world, on this thread.
    drop(app);
}
