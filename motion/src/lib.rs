//! Skeletons, BVH, rotations, the motion feature pipeline and its inverse, root motion, foot
//! contact and the evaluation metrics of Persona-Gestor. No burn, no Bevy.
//!
//! The way in: a [`Bvh`] take (parsed, or made from poses), its [`Skeleton`] and per-frame
//! [`Pose`]s, forward kinematics to world positions; a [`MotionPipeline`] fitted on takes turns
//! them into the model's standardised features and back; [`MotionClip`] is what generation
//! hands the game (local rotations plus root velocity, integrated by [`root`]).
//!
//! ```
//! use persona_gestor_motion::Bvh;
//!
//! // A two-joint take: the arm swings from 0° to 90° about z over two frames.
//! let take = Bvh::parse(
//!     "HIERARCHY
//! ROOT Hips
//! {
//!   OFFSET 0 0 0
//!   CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
//!   JOINT Arm
//!   {
//!     OFFSET 0 1 0
//!     CHANNELS 3 Zrotation Xrotation Yrotation
//!     End Site
//!     {
//!       OFFSET 1 0 0
//!     }
//!   }
//! }
//! MOTION
//! Frames: 2
//! Frame Time: 0.05
//! 0 1 0 0 0 0 0 0 0
//! 0 1 0 0 0 0 90 0 0
//! ",
//! )?;
//! assert_eq!((take.skeleton.len(), take.fps()), (2, 20.0));
//! let arm = take.skeleton.index("Arm").expect("a joint named Arm");
//! let world = take.skeleton.forward_kinematics(&take.pose(1));
//! // The arm joint sits 1 above the hips, which stand at y = 1.
//! let [x, y, z] = world.positions[arm];
//! assert!((x - 0.0).abs() < 1e-9 && (y - 2.0).abs() < 1e-9 && z.abs() < 1e-9);
//! // Its bones' text round-trips.
//! assert_eq!(Bvh::parse(&take.to_text())?.poses().len(), 2);
//! # Ok::<(), persona_gestor_motion::BvhError>(())
//! ```

pub mod activity;
pub mod bake;
pub mod bvh;
pub mod clip;
pub mod contact;
pub mod cue;
pub mod dataset;
pub mod energy;
pub mod error;
pub mod features;
pub mod filter;
pub mod metrics;
pub mod onset;
mod pipeline_file;
pub mod pymo;
pub mod resample;
pub mod root;
pub mod rotation;
pub mod skeleton;
pub mod steer;

pub use bvh::{Bvh, BvhError, BvhErrorKind};
pub use clip::{ClipFrame, MotionClip, SampledPose};
pub use cue::{Cue, CueKind, CueTime, Hand};
pub use error::MotionError;
pub use features::{FeatureClip, MotionPipeline, PipelineConfig};
pub use pymo::PymoExport;
pub use rotation::{EulerOrder, Quat, Vec3};
pub use skeleton::{Channel, Joint, Pose, Skeleton, WorldPose};
pub use steer::ChannelSpan;
