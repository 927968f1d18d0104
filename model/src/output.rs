//! What a generation hands back ([`GestureFeatures`]) and how its caller stops it
//! ([`CancelToken`]): shared by both model families, the streams and the generator interface.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use crate::error::{ModelError, Result};

/// Normalised gesture features of one utterance, row-major [frames, channels].
#[derive(Debug, Clone, PartialEq)]
pub struct GestureFeatures {
    /// Frames at `fps`.
    pub frames: usize,
    /// Channels per frame.
    pub channels: usize,
    /// Frame rate.
    pub fps: f64,
    /// Values, frame after frame.
    pub data: Vec<f32>,
}

impl GestureFeatures {
    /// Errors with the first frame holding NaN or infinity, if any.
    pub fn check_finite(&self) -> Result<()> {
        match self.data.iter().position(|v| !v.is_finite()) {
            Some(i) => Err(ModelError::NonFiniteOutput { frame: i / self.channels.max(1) }),
            None => Ok(()),
        }
    }

    /// One frame.
    pub fn frame(&self, i: usize) -> &[f32] {
        &self.data[i * self.channels..(i + 1) * self.channels]
    }
}

/// Cooperative cancellation flag shared with whoever may cancel (a game system, a UI).
#[derive(Debug, Clone, Default)]
pub struct CancelToken(Arc<AtomicBool>);

impl CancelToken {
    /// A fresh, uncancelled token.
    pub fn new() -> Self {
        Self::default()
    }
    /// Asks the generation to stop at the next step boundary.
    pub fn cancel(&self) {
        self.0.store(true, Ordering::Relaxed);
    }
    /// Whether cancellation was asked for.
    pub fn is_cancelled(&self) -> bool {
        self.0.load(Ordering::Relaxed)
    }
}
