//! Typed errors of the motion crate.

use crate::bvh::BvhError;

/// Most bytes of JSON any reader of ours accepts (a pipeline, a config, a bake manifest): far
/// above what a real one holds (a pipeline is ~20 kB, a manifest of 100 000 lines ~60 MB is the
/// largest), small enough that a hostile file cannot exhaust memory through the JSON parser.
pub const MAX_JSON_BYTES: usize = 256 << 20;

/// Errors of the feature pipeline, datasets and metrics.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum MotionError {
    /// A file over a reader's size cap ([`MAX_JSON_BYTES`] for JSON).
    #[error("{what} is {found} bytes, over the limit of {limit}")]
    TooLarge {
        /// What was read.
        what: &'static str,
        /// The cap.
        limit: usize,
        /// Its size.
        found: usize,
    },
    /// A BVH file failed to parse.
    #[error(transparent)]
    Bvh(#[from] BvhError),
    /// Takes of one pipeline must share a hierarchy.
    #[error("take `{take}` has another skeleton: {reason}")]
    SkeletonMismatch {
        /// Which take.
        take: String,
        /// What differs.
        reason: String,
    },
    /// No data where some is needed.
    #[error("no data: {0}")]
    Empty(String),
    /// Arrays of the wrong size.
    #[error("shape mismatch: {0}")]
    Shape(String),
    /// A script cue that cannot be played: an unknown name, a parameter out of range, a
    /// time outside the line.
    #[error("script cue: {0}")]
    Cue(String),
    /// A joint name that the skeleton lacks.
    #[error("unknown joint `{0}`")]
    UnknownJoint(String),
    /// A file could not be read or written.
    #[error("{path}: {reason}")]
    Io {
        /// The file.
        path: String,
        /// Why.
        reason: String,
    },
}

/// Errors unless `text` fits [`MAX_JSON_BYTES`].
pub fn check_json_size(what: &'static str, text: &str) -> Result<(), MotionError> {
    if text.len() > MAX_JSON_BYTES {
        return Err(MotionError::TooLarge { what, limit: MAX_JSON_BYTES, found: text.len() });
    }
    Ok(())
}
