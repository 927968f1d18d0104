#![doc = "Skeletons, BVH, rotations, the motion feature pipeline and its inverse, root motion,\nfoot contact and the evaluation metrics of Persona-Gestor. No burn, no Bevy."]

pub mod activity;
pub mod bake;
pub mod bvh;
pub mod clip;
pub mod contact;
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

pub use bvh::{Bvh, BvhError, BvhErrorKind};
pub use clip::{ClipFrame, MotionClip, SampledPose};
pub use error::MotionError;
pub use features::{FeatureClip, MotionPipeline, PipelineConfig};
pub use pymo::PymoExport;
pub use rotation::{EulerOrder, Quat, Vec3};
pub use skeleton::{Channel, Joint, Pose, Skeleton, WorldPose};
