//! The speaker component, its playback state, and the messages and events of a line's life:
//! request → started → ready (playing) → finished, or failed.

use std::sync::Arc;

use bevy::prelude::*;
use persona_gestor_motion::MotionClip;

use crate::engine::{DialogueLine, GestureError};
use crate::rig::RigMap;

/// Marks a character root that speaks with gestures. Brings its playback state, rig map and
/// foot-skate readout.
#[derive(Component, Debug, Clone, Default, Reflect)]
#[reflect(Component)]
#[require(SpeakerState, RigMap, FootSkate, Transform)]
pub struct Speaker {
    /// Lines requested so far (feeds the per-line seed).
    pub lines_requested: u64,
}

/// Where a speaker is in a line.
#[derive(Component, Debug, Clone, Default)]
pub enum SpeakerState {
    /// Not speaking; the rig holds its rest pose.
    #[default]
    Idle,
    /// Waiting for a worker.
    Queued {
        /// Job id.
        job: u64,
    },
    /// A worker is generating.
    Generating {
        /// Job id.
        job: u64,
    },
    /// Speaking.
    Playing(Playback),
}

/// A line being played.
#[derive(Debug, Clone)]
pub struct Playback {
    /// Job id of the line.
    pub job: u64,
    /// The motion.
    pub clip: Arc<MotionClip>,
    /// Seconds since the line started.
    pub time: f32,
    /// Whether its audio is playing through the audio backend.
    pub audio: Option<crate::audio::SoundId>,
    /// Root motion on for this line.
    pub root_motion: bool,
    /// Legs and floor of the clip, if its skeleton has legs.
    pub feet: Option<crate::engine::FeetInfo>,
    /// The clip sampled at `time` (set once per frame by the playback systems, read by the pose
    /// writer and the foot check).
    pub pose: Option<persona_gestor_motion::SampledPose>,
}

impl SpeakerState {
    /// Whether a line is queued, generating or playing.
    pub fn is_busy(&self) -> bool {
        !matches!(self, Self::Idle)
    }
}

/// Per-frame foot contact and skating of a speaker (metres, m/s).
#[derive(Component, Debug, Clone, Default, Reflect)]
#[reflect(Component)]
pub struct FootSkate {
    /// Left, right foot planted.
    pub contact: [bool; 2],
    /// Horizontal speed of the fastest planted foot this frame, m/s.
    pub skate_speed: f32,
    /// Exponential moving average of `skate_speed` over about a second.
    pub mean_skate_speed: f32,
    /// Frames of the current line in which a planted foot skated.
    pub skating_frames: u32,
    /// Frames of the current line.
    pub frames: u32,
    #[reflect(ignore)]
    pub(crate) last_feet: Option<[Vec3; 2]>,
}

impl FootSkate {
    /// Share of frames with a skating planted foot in the current line.
    pub fn ratio(&self) -> f32 {
        if self.frames == 0 { 0.0 } else { self.skating_frames as f32 / self.frames as f32 }
    }
}

/// Ask a speaker to say a line. A new request replaces (cancels) the speaker's current one.
#[derive(Message, Debug, Clone)]
pub struct DialogueRequest {
    /// The speaker.
    pub speaker: Entity,
    /// The audio.
    pub line: DialogueLine,
}

/// A worker started generating a line.
#[derive(Message, EntityEvent, Debug, Clone)]
pub struct GestureStarted {
    /// The speaker.
    pub entity: Entity,
    /// Job id.
    pub job: u64,
}

/// A line's motion is ready and starts playing this frame, together with its audio.
#[derive(Message, EntityEvent, Debug, Clone)]
pub struct GestureReady {
    /// The speaker.
    pub entity: Entity,
    /// Job id.
    pub job: u64,
    /// Seconds from request to ready.
    pub latency: f32,
    /// Seconds of motion generated.
    pub duration: f32,
}

/// A line failed; the speaker stays (or goes back to) idle.
#[derive(Message, EntityEvent, Debug, Clone)]
pub struct GestureFailed {
    /// The speaker.
    pub entity: Entity,
    /// Job id (0 if none was made).
    pub job: u64,
    /// Why.
    pub error: GestureError,
}

/// A line finished playing and the speaker blended back to idle.
#[derive(Message, EntityEvent, Debug, Clone)]
pub struct PlaybackFinished {
    /// The speaker.
    pub entity: Entity,
    /// Job id.
    pub job: u64,
}
