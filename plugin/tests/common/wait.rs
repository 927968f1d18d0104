//! Waiting on a headless app whose workers generate in real time.

use std::time::{Duration, Instant};

use bevy::prelude::App;

/// Updates `app` until `pred` holds, for at most five minutes of wall time: the workers run on
/// their own threads, so a bound in frames would be a bet on the machine's speed.
pub fn update_until(app: &mut App, mut pred: impl FnMut(&App) -> bool) -> bool {
    let deadline = Instant::now() + Duration::from_secs(300);
    while Instant::now() < deadline {
        app.update();
        if pred(app) {
            return true;
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    false
}
