//! Why a line produced no motion (or stopped producing it).

use persona_gestor_model::ModelError;

/// Why a dialogue line failed. Every failure of a request ends in one
/// [`GestureFailed`](crate::GestureFailed) carrying one of these.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum GestureError {
    /// The audio could not be decoded or is unusable (empty, too short, NaN samples, …).
    #[error("audio: {0}")]
    Audio(String),
    /// The line's `DialogueClip` asset failed to load.
    #[error("dialogue asset did not load: {0}")]
    AssetFailed(String),
    /// The gesture engine could not be loaded, so no line can be generated.
    #[error("gesture engine unavailable: {0}")]
    EngineUnavailable(String),
    /// The model failed while generating.
    #[error("model: {0}")]
    Model(String),
    /// The model produced NaN or infinite values; nothing of the line is played.
    #[error("the model produced a non-finite value at frame {frame}")]
    NonFinite {
        /// First frame with a bad value.
        frame: usize,
    },
    /// Features could not be decoded into motion.
    #[error("motion: {0}")]
    Motion(String),
    /// The engine's skeleton cannot drive this rig.
    #[error("rig: {0}")]
    Rig(String),
    /// The generation task panicked; the panic was caught and the app keeps running.
    #[error("generation panicked: {0}")]
    Panicked(String),
    /// Cancelled by a newer request, a stop or a despawn.
    #[error("cancelled")]
    Cancelled,
    /// A script cue cannot be played: an unknown name, a parameter out of range, a time
    /// outside the line, a word the line has no timing for, a bad `.cues.json`.
    #[error("script cue: {0}")]
    Cue(String),
    /// The request named an entity without a `Speaker`.
    #[error("entity is not a speaker")]
    NotASpeaker,
}

impl From<ModelError> for GestureError {
    fn from(e: ModelError) -> Self {
        match e {
            ModelError::Cancelled => Self::Cancelled,
            ModelError::EmptyAudio
            | ModelError::AudioTooShort { .. }
            | ModelError::NonFiniteSample { .. }
            | ModelError::UnsupportedAudio(_)
            | ModelError::CorruptAudio(_)
            | ModelError::AudioTooLong { .. }
            | ModelError::SampleRateOutOfRange { .. }
            | ModelError::ChannelCount { .. }
            | ModelError::Resample(_) => Self::Audio(e.to_string()),
            other => Self::Model(other.to_string()),
        }
    }
}

impl From<persona_gestor_motion::MotionError> for GestureError {
    fn from(e: persona_gestor_motion::MotionError) -> Self {
        match e {
            persona_gestor_motion::MotionError::Cue(m) => Self::Cue(m),
            other => Self::Motion(other.to_string()),
        }
    }
}

/// An error's text as one line for a player's log: Bevy's asset errors display their cause
/// followed by its backtrace, which goes to the log's debug level instead.
pub(crate) fn one_line(error: &impl std::fmt::Display) -> String {
    let text = error.to_string();
    let line = text.lines().map(str::trim).find(|l| !l.is_empty()).unwrap_or_default().to_owned();
    if text.trim() != line {
        log::debug!("{text}");
    }
    line
}

/// A panic payload as text.
pub(crate) fn panic_message(payload: &(dyn std::any::Any + Send)) -> String {
    payload
        .downcast_ref::<&str>()
        .map(|s| (*s).to_owned())
        .or_else(|| payload.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "unknown panic".into())
}

#[cfg(test)]
mod tests {
    use super::one_line;

    #[test]
    fn an_error_with_a_backtrace_reads_as_its_first_line() {
        let bevy_like = "Failed to load asset 'lines/bad.wav' with asset loader 'DialogueClipLoader': audio: not a WAV\n\
                         \n   0: std::backtrace::Backtrace::create\n   1: bevy_ecs::error::BevyError::new\n";
        assert_eq!(
            one_line(&bevy_like),
            "Failed to load asset 'lines/bad.wav' with asset loader 'DialogueClipLoader': audio: not a WAV"
        );
        assert_eq!(one_line(&"\n  plain message \n"), "plain message");
        assert_eq!(one_line(&""), "");
    }
}
