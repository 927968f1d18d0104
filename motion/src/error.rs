//! Typed errors of the motion crate.

use crate::bvh::BvhError;

/// Errors of the feature pipeline, datasets and metrics.
#[derive(Debug, thiserror::Error)]
pub enum MotionError {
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
