//! The system sets the plugins of the group run in: [`GestureSystems`], for the game to order
//! against, and the steps inside them that order one plugin's systems after another's.

use bevy::prelude::*;

/// The plugin's systems, in the order they run. Order your own systems against these.
///
/// - [`Jobs`](Self::Jobs), in `Update`: the engine's load is polled, dialogue requests and
///   stops are taken, jobs start on the worker threads up to the concurrency cap once their
///   audio asset is loaded (with [`Generation::Sliced`](crate::Generation::Sliced), this
///   frame's slices of generation run here, on the main thread), running jobs are polled
///   (never awaited) and a line starts playing the frame its first chunk arrives; rigs that
///   appeared are bound. Send
///   [`DialogueRequest`](crate::DialogueRequest)s before this set to have them picked up the
///   same frame.
/// - [`Playback`](Self::Playback), in `PostUpdate` after Bevy's `AnimationSystems`: line
///   clocks advance (following the audio; held when a chunk is late), root motion moves the
///   speaker's `Transform`, lines that ended go back to idle.
/// - [`Pose`](Self::Pose): bone `Transform`s are written over whatever the game's animation
///   wrote this frame (layered by [`GestureLayer`](crate::GestureLayer)), before
///   `TransformSystems::Propagate` so the frame renders the new pose.
/// - [`FootCheck`](Self::FootCheck): foot contact and skating are measured.
///
/// A set whose plugin is disabled is simply empty; the order of the others stays.
#[derive(SystemSet, Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum GestureSystems {
    /// Engine load, requests, job start, polling, rig binding (`Update`).
    Jobs,
    /// Clocks, root motion, line ends (`PostUpdate`).
    Playback,
    /// Bone transforms (`PostUpdate`).
    Pose,
    /// Foot-skate check (`PostUpdate`).
    FootCheck,
}

/// The steps of [`GestureSystems::Jobs`], in order: each plugin puts its `Update` systems in
/// one (commands of a step are applied before the next).
#[derive(SystemSet, Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub(crate) enum JobSteps {
    /// The engine plugin: waiting for a checkpoint asset, polling the load.
    Engine,
    /// The jobs plugin: workers, requests, job start, polling.
    Requests,
    /// The playback plugin: binding rigs.
    Bind,
}

/// The steps of [`GestureSystems::Playback`], in order.
#[derive(SystemSet, Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub(crate) enum PlaybackSteps {
    /// The audio plugin: the mock backend renders, the listener moves.
    Audio,
    /// The playback plugin: line clocks (read from the audio), root motion, line ends.
    Clock,
}
