//! The speaker component, its line state, the [`JobId`] of each line, and what a game sends
//! a speaker: [`DialogueRequest`] and [`StopSpeaking`] (or [`SpeakerCommands`]). What comes
//! back is in [`messages`](crate::messages).

use std::num::NonZeroU64;
use std::sync::Arc;

use bevy::prelude::*;
use persona_gestor_motion::cue::Cue;
use persona_gestor_motion::{MotionClip, SampledPose};

use crate::audio::SoundId;
use crate::dialogue::DialogueLine;
use crate::rig::RigMap;

/// Identifies one requested line, a job, in every message and state about it. Ids count up
/// from 1 in request order, and an app never gives one out twice.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct JobId(NonZeroU64);

impl JobId {
    /// The id after the `issued` ids already given out.
    pub(crate) fn after(issued: u64) -> Self {
        Self(NonZeroU64::MIN.saturating_add(issued))
    }

    /// The id as a number (1 for an app's first request).
    pub fn get(self) -> u64 {
        self.0.get()
    }
}

impl std::fmt::Display for JobId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}", self.0)
    }
}

/// Marks a character root that speaks with gestures. Brings its line state and rig map (and,
/// with the foot check, its [`FootSkate`](crate::FootSkate) readout). Removing it (or
/// despawning the entity) cancels its line and stops its audio.
#[derive(Component, Debug, Clone, Default, Reflect)]
#[reflect(Component)]
#[require(SpeakerState, RigMap, Transform)]
pub struct Speaker {
    lines_requested: u64,
}

impl Speaker {
    /// Lines requested so far (feeds the per-line seed).
    pub fn lines_requested(&self) -> u64 {
        self.lines_requested
    }

    pub(crate) fn next_line(&mut self) -> u64 {
        self.lines_requested += 1;
        self.lines_requested
    }
}

/// Where a speaker is in a line.
// `Playing` is the common state of a busy speaker; boxing it would add an allocation per line
// and an indirection to every frame's read of this component.
#[allow(clippy::large_enum_variant)]
#[derive(Component, Debug, Clone, Default)]
#[non_exhaustive]
pub enum SpeakerState {
    /// Not speaking.
    #[default]
    Idle,
    /// Waiting for the engine, the line's asset or a worker.
    Queued {
        /// The line's job.
        job: JobId,
    },
    /// A worker is generating; nothing plays yet.
    Generating {
        /// The line's job.
        job: JobId,
    },
    /// Speaking: the first chunk plays (later chunks may still be generating).
    Playing(Playback),
}

impl SpeakerState {
    /// Whether a line is queued, generating or playing.
    pub fn is_busy(&self) -> bool {
        !matches!(self, Self::Idle)
    }

    /// The job of the current line, if any.
    pub fn job(&self) -> Option<JobId> {
        match self {
            Self::Idle => None,
            Self::Queued { job } | Self::Generating { job } => Some(*job),
            Self::Playing(p) => Some(p.job),
        }
    }
}

/// A line being played (and perhaps still being generated).
#[derive(Debug, Clone)]
pub struct Playback {
    pub(crate) job: JobId,
    /// The frames received so far.
    pub(crate) clip: MotionClip,
    /// Frames of the first chunk (what the foot check finds the floor from).
    pub(crate) first_chunk: usize,
    pub(crate) total_frames: usize,
    pub(crate) complete: bool,
    /// Seconds since the line started.
    pub(crate) time: f32,
    pub(crate) audio: Option<SoundId>,
    pub(crate) root_motion: bool,
    /// The clip sampled at `time` (set once per frame by the playback systems, read by the pose
    /// writer and the foot check).
    pub(crate) pose: Option<SampledPose>,
    /// Time at which a stop began the blend out.
    pub(crate) stop_at: Option<f32>,
    /// Waiting for a late chunk (audio paused, pose held).
    pub(crate) holding: bool,
    pub(crate) late_chunks: u32,
    /// Bone transforms when the line began, blended from (taken by the pose writer).
    pub(crate) from_pose: Option<Arc<Vec<Transform>>>,
    /// The line's script cues (its clip's sidecar's, then the request's).
    pub(crate) cues: Arc<[Cue]>,
}

impl Playback {
    /// The line's job.
    pub fn job(&self) -> JobId {
        self.job
    }
    /// The line's script cues.
    pub fn cues(&self) -> &[Cue] {
        &self.cues
    }
    /// Seconds since the line started playing.
    pub fn time(&self) -> f32 {
        self.time
    }
    /// Seconds of motion in the whole line.
    pub fn duration(&self) -> f32 {
        (self.total_frames as f64 / self.clip.fps) as f32
    }
    /// Frames received so far and frames in the line.
    pub fn frames(&self) -> (usize, usize) {
        (self.clip.len(), self.total_frames)
    }
    /// Whether every frame has arrived.
    pub fn is_complete(&self) -> bool {
        self.complete
    }
    /// Times playback caught up with generation and held (audio paused) for the next chunk.
    pub fn late_chunks(&self) -> u32 {
        self.late_chunks
    }
    /// Whether it is holding for a late chunk right now.
    pub fn is_holding(&self) -> bool {
        self.holding
    }
    /// The frames received so far.
    pub fn clip(&self) -> &MotionClip {
        &self.clip
    }
    /// Seconds of motion received so far that can be played (interpolation needs the next
    /// frame).
    pub(crate) fn playable(&self) -> f32 {
        if self.complete { self.duration() } else { (self.clip.len().saturating_sub(1) as f64 / self.clip.fps) as f32 }
    }
}

/// A line that was interrupted or stopped before a new one started, fading out.
#[derive(Component, Debug, Clone)]
pub(crate) struct FadingLine(pub Playback);

/// Ask a speaker to say a line. A new request replaces the speaker's current line: a line
/// still being generated is cancelled, one playing cross-fades into the new one.
#[derive(Message, Debug, Clone)]
pub struct DialogueRequest {
    /// The speaker.
    pub speaker: Entity,
    /// The audio.
    pub line: DialogueLine,
}

impl DialogueRequest {
    /// `speaker` says `line`.
    pub fn new(speaker: Entity, line: impl Into<DialogueLine>) -> Self {
        Self { speaker, line: line.into() }
    }
}

/// Ask a speaker to stop: its audio fades and its motion blends out over `blend_out`; a line
/// not yet playing is cancelled.
#[derive(Message, Debug, Clone, Copy, PartialEq, Eq)]
pub struct StopSpeaking {
    /// The speaker.
    pub speaker: Entity,
}

/// `commands.entity(npc).say(line)` and `.stop_speaking()`.
///
/// A line is a WAV asset ([`DialogueClip`](crate::DialogueClip)) or samples made in code
/// ([`DialogueLine::mono`](crate::DialogueLine::mono)); saying a new line cancels the one in
/// progress.
///
/// ```
/// use bevy::prelude::*;
/// use bevy_persona_gestor::prelude::*;
///
/// #[derive(Component)]
/// struct Greeter;
///
/// /// A speaker made a greeter says hello; one that stops being a greeter falls silent.
/// fn greet(
///     mut commands: Commands,
///     assets: Res<AssetServer>,
///     new: Query<Entity, (Added<Greeter>, With<Speaker>)>,
///     mut gone: RemovedComponents<Greeter>,
/// ) {
///     for npc in &new {
///         commands.entity(npc).say(assets.load::<DialogueClip>("lines/greeting.wav"));
///     }
///     for npc in gone.read() {
///         if let Ok(mut e) = commands.get_entity(npc) {
///             e.stop_speaking();
///         }
///     }
/// }
/// # App::new().add_systems(Update, greet);
/// ```
pub trait SpeakerCommands {
    /// Sends a [`DialogueRequest`] for this entity.
    fn say(&mut self, line: impl Into<DialogueLine>) -> &mut Self;
    /// Sends [`StopSpeaking`] for this entity.
    fn stop_speaking(&mut self) -> &mut Self;
}

impl SpeakerCommands for EntityCommands<'_> {
    fn say(&mut self, line: impl Into<DialogueLine>) -> &mut Self {
        let request = DialogueRequest::new(self.id(), line);
        self.commands().queue(move |world: &mut World| {
            world.write_message(request);
        });
        self
    }

    fn stop_speaking(&mut self) -> &mut Self {
        let stop = StopSpeaking { speaker: self.id() };
        self.commands().queue(move |world: &mut World| {
            world.write_message(stop);
        });
        self
    }
}
