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
        Self::Motion(e.to_string())
    }
}

/// A panic payload as text.
pub(crate) fn panic_message(payload: &(dyn std::any::Any + Send)) -> String {
    payload
        .downcast_ref::<&str>()
        .map(|s| (*s).to_owned())
        .or_else(|| payload.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "unknown panic".into())
}
