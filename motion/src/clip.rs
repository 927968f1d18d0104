//! A decoded gesture clip ready to drive a character: per-frame local joint rotations and the
//! root's height, heading-frame velocity and yaw rate, sampled at any time with slerp.

use crate::error::MotionError;
use crate::features::MotionPipeline;
use crate::root::{Decomposer, Integrator, RootFrame, RootStart, decompose};
use crate::rotation::Quat;
use crate::skeleton::{Pose, Skeleton};

/// One frame of a clip.
#[derive(Debug, Clone, PartialEq)]
pub struct ClipFrame {
    /// Local rotation of every joint; the root's is relative to its heading.
    pub rotations: Vec<Quat>,
    /// Root height (skeleton units).
    pub root_height: f64,
    /// Ground velocity in the heading frame, units per frame (x, z).
    pub velocity: [f64; 2],
    /// Yaw rate, radians per frame.
    pub yaw_rate: f64,
}

/// A clip on a skeleton at a fixed frame rate.
#[derive(Debug, Clone, PartialEq)]
pub struct MotionClip {
    /// The skeleton the rotations belong to.
    pub skeleton: Skeleton,
    /// Frames per second.
    pub fps: f64,
    /// The frames.
    pub frames: Vec<ClipFrame>,
}

/// A clip sampled at one instant.
#[derive(Debug, Clone, PartialEq)]
pub struct SampledPose {
    /// Local joint rotations (root relative to its heading).
    pub rotations: Vec<Quat>,
    /// Root height.
    pub root_height: f64,
    /// Ground velocity in the heading frame, units per second.
    pub velocity: [f64; 2],
    /// Yaw rate, radians per second.
    pub yaw_rate: f64,
}

impl MotionClip {
    /// A clip from poses with world root positions (e.g. a pipeline's inverse or a BVH take).
    pub fn from_poses(skeleton: Skeleton, poses: &[Pose], fps: f64) -> Self {
        let positions: Vec<_> = poses.iter().map(Pose::root_position).collect();
        let rots: Vec<_> = poses.iter().map(|p| p.rotations[0]).collect();
        let (root, _) = decompose(&positions, &rots);
        let frames = poses
            .iter()
            .zip(root)
            .map(|(p, r): (&Pose, RootFrame)| {
                let mut rotations = p.rotations.clone();
                rotations[0] = r.local_rotation;
                ClipFrame { rotations, root_height: r.height, velocity: r.velocity, yaw_rate: r.yaw_rate }
            })
            .collect();
        Self { skeleton, fps, frames }
    }

    /// Decodes model features [frames, dim] through a fitted pipeline.
    pub fn from_features(pipeline: &MotionPipeline, data: &[f32]) -> Result<Self, MotionError> {
        let mut decoder = ClipDecoder::new(pipeline);
        let mut frames = decoder.push(data)?;
        frames.extend(decoder.finish());
        Ok(Self { skeleton: pipeline.skeleton.clone(), fps: pipeline.config.fps, frames })
    }

    /// Duration in seconds (frame count over fps).
    pub fn duration(&self) -> f64 {
        self.frames.len() as f64 / self.fps
    }

    /// Number of frames.
    pub fn len(&self) -> usize {
        self.frames.len()
    }

    /// Whether the clip has no frame.
    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }

    /// The pose at `time` seconds: rotations slerped between neighbouring frames, root height
    /// interpolated; velocity and yaw rate are those of the frame the interval (t−1, t] ends
    /// on, so integrating them at any step size reproduces the frame-by-frame trajectory.
    pub fn sample(&self, time: f64) -> Option<SampledPose> {
        let last = self.frames.len().checked_sub(1)?;
        let u = (time * self.fps).clamp(0.0, last as f64);
        let i = u.floor() as usize;
        let j = (i + 1).min(last);
        let w = u - i as f64;
        let (a, b) = (&self.frames[i], &self.frames[j]);
        let k = ((time * self.fps).ceil().max(0.0) as usize).min(last);
        let f = &self.frames[k];
        Some(SampledPose {
            rotations: a.rotations.iter().zip(&b.rotations).map(|(x, y)| x.slerp(*y, w)).collect(),
            root_height: a.root_height + (b.root_height - a.root_height) * w,
            velocity: [f.velocity[0] * self.fps, f.velocity[1] * self.fps],
            yaw_rate: f.yaw_rate * self.fps,
        })
    }

    /// Poses with the root trajectory integrated from `start` (for BVH export and checks).
    pub fn to_poses(&self, start: RootStart) -> Vec<Pose> {
        let root: Vec<RootFrame> = self
            .frames
            .iter()
            .map(|f| RootFrame {
                height: f.root_height,
                velocity: f.velocity,
                yaw_rate: f.yaw_rate,
                local_rotation: f.rotations[0],
            })
            .collect();
        let (pos, rot) = crate::root::integrate(&root, start);
        self.frames
            .iter()
            .enumerate()
            .map(|(t, f)| {
                let mut p = self.skeleton.rest_pose();
                p.rotations.clone_from(&f.rotations);
                p.rotations[0] = rot[t];
                p.translations[0] = pos[t];
                p
            })
            .collect()
    }
}

/// Decodes features into clip frames as they are generated: [`MotionClip::from_features`] in
/// pieces, frame for frame the same (the pipeline's inverse, then the root split into heading
/// channels, both carried across pieces).
#[derive(Debug, Clone)]
pub struct ClipDecoder<'p> {
    pipeline: &'p MotionPipeline,
    integrator: Integrator,
    decomposer: Decomposer,
    held: Option<Vec<Quat>>,
}

impl<'p> ClipDecoder<'p> {
    /// A decoder whose clip starts at the origin facing +Z.
    pub fn new(pipeline: &'p MotionPipeline) -> Self {
        Self {
            pipeline,
            integrator: Integrator::new(RootStart::default()),
            decomposer: Decomposer::default(),
            held: None,
        }
    }

    /// Decodes rows of features [n, dim]; returns the frames now final (frame 0 comes out
    /// with frame 1).
    pub fn push(&mut self, data: &[f32]) -> Result<Vec<ClipFrame>, MotionError> {
        let d = self.pipeline.dim();
        if d == 0 || !data.len().is_multiple_of(d) {
            return Err(MotionError::Shape(format!("{} values do not make rows of {d} features", data.len())));
        }
        let mut out = Vec::with_capacity(data.len() / d + 1);
        for row in data.chunks_exact(d) {
            let (frame, joints) = self.pipeline.decode_row(row);
            let (position, rotation) = self.integrator.step(&frame);
            let rotations = self.pipeline.pose(position, rotation, &joints).rotations;
            let roots = self.decomposer.push(position, rotation);
            // The decomposer holds frame 0 back for one row; hold its rotations with it.
            let mut pending: Vec<Vec<Quat>> = self.held.take().into_iter().collect();
            pending.push(rotations);
            if roots.is_empty() {
                self.held = pending.pop();
            }
            for (root, rotations) in roots.into_iter().zip(pending) {
                out.push(Self::frame(root, rotations));
            }
        }
        Ok(out)
    }

    /// The frame still held back when the clip has only one frame.
    pub fn finish(&mut self) -> Option<ClipFrame> {
        let root = self.decomposer.finish()?;
        Some(Self::frame(root, self.held.take()?))
    }

    fn frame(root: RootFrame, mut rotations: Vec<Quat>) -> ClipFrame {
        if let Some(r) = rotations.first_mut() {
            *r = root.local_rotation;
        }
        ClipFrame { rotations, root_height: root.height, velocity: root.velocity, yaw_rate: root.yaw_rate }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sample_interpolates_and_round_trips_poses() {
        let s = Skeleton::canonical_humanoid(false);
        let poses: Vec<Pose> = (0..10)
            .map(|t| {
                let mut p = s.rest_pose();
                p.translations[0] = [0.1 * t as f64, 0.95, 0.0];
                p.rotations[0] = Quat::about(1, 0.05 * t as f64);
                p.rotations[3] = Quat::about(0, 0.1 * t as f64);
                p
            })
            .collect();
        let clip = MotionClip::from_poses(s, &poses, 20.0);
        let mid = clip.sample(2.5 / 20.0).expect("pose");
        assert!(mid.rotations[3].angle_to(Quat::about(0, 0.25)) < 1e-9);
        let back = clip.to_poses(RootStart { xz: [0.0, 0.0], yaw: 0.0 });
        for (a, b) in poses.iter().zip(&back) {
            assert!((a.translations[0][0] - b.translations[0][0]).abs() < 1e-9);
            assert!(a.rotations[0].angle_to(b.rotations[0]) < 1e-9);
        }
        assert!(clip.sample(100.0).is_some());
    }
}
