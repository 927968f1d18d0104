//! What the plugins report, as messages (read them with a `MessageReader`) and, for a line's
//! events, also triggered as entity events on the speaker (watch them with an observer):
//!
//! - a line's life: [`GestureStarted`] (a worker took it) → [`GestureReady`] (its first motion
//!   plays) → [`PlaybackFinished`]; or [`GestureFailed`], or [`GestureCancelled`] for a line
//!   that never played;
//! - the engine: [`EngineStatusChanged`] when loading ends.
//!
//! What a game sends, [`DialogueRequest`](crate::DialogueRequest) and
//! [`StopSpeaking`](crate::StopSpeaking), lives with the [`Speaker`](crate::Speaker).

use bevy::prelude::*;

use crate::engine::source::EngineStatus;
use crate::error::GestureError;
use crate::speaker::JobId;

/// A worker started generating a line.
#[derive(Message, EntityEvent, Debug, Clone)]
pub struct GestureStarted {
    /// The speaker.
    pub entity: Entity,
    /// The line's job.
    pub job: JobId,
}

/// A line's first motion is ready and starts playing this frame, together with its audio.
#[derive(Message, EntityEvent, Debug, Clone)]
pub struct GestureReady {
    /// The speaker.
    pub entity: Entity,
    /// The line's job.
    pub job: JobId,
    /// Seconds from request to first motion.
    pub latency: f32,
    /// Seconds of motion in the whole line.
    pub duration: f32,
}

/// A line failed; the speaker goes back to idle (blending out if it was playing).
#[derive(Message, EntityEvent, Debug, Clone)]
pub struct GestureFailed {
    /// The speaker (for [`GestureError::NotASpeaker`], the entity the request named).
    pub entity: Entity,
    /// The line's job; `None` when the request failed before it became one (it named an
    /// entity without a `Speaker`).
    pub job: Option<JobId>,
    /// Why.
    pub error: GestureError,
}

/// A line was cancelled before it played (a newer request, a stop, a despawn).
#[derive(Message, EntityEvent, Debug, Clone)]
pub struct GestureCancelled {
    /// The speaker.
    pub entity: Entity,
    /// The line's job.
    pub job: JobId,
}

/// A line that played has ended: it finished, was stopped, was interrupted by a new line, or
/// its speaker was despawned (then as a message only, `interrupted`).
#[derive(Message, EntityEvent, Debug, Clone)]
pub struct PlaybackFinished {
    /// The speaker.
    pub entity: Entity,
    /// The line's job.
    pub job: JobId,
    /// Whether a new line or a stop cut it short.
    pub interrupted: bool,
}

/// The engine's status changed (sent once when loading ends, either way).
#[derive(Message, Debug, Clone, PartialEq, Eq)]
pub struct EngineStatusChanged(pub EngineStatus);
