//! Targets for some feature channels over a run of frames, with a weight per frame: what a
//! sampler is steered towards (a script cue's key pose, the rest pose in a pause). The sampler
//! (the model crate) blends its clean-sample estimate towards the targets by the weight at
//! every denoising step, so the generated motion flows into and out of them.

use crate::error::MotionError;
use crate::features::MotionPipeline;
use crate::rotation::Quat;

/// Standardised targets for `channels` over frames `start..start + weights.len()`.
#[derive(Debug, Clone, PartialEq)]
pub struct ChannelSpan {
    /// First frame (at the pipeline's rate).
    pub start: usize,
    /// Feature channels constrained, ascending and distinct.
    pub channels: Vec<usize>,
    /// Row-major [frames, channels.len()] standardised target values.
    pub values: Vec<f32>,
    /// Per-frame weight in [0, 1]: 0 leaves the frame to the model, 1 replaces its estimate.
    pub weights: Vec<f32>,
}

impl ChannelSpan {
    /// Frames covered.
    pub fn len(&self) -> usize {
        self.weights.len()
    }

    /// Whether it covers no frame.
    pub fn is_empty(&self) -> bool {
        self.weights.is_empty()
    }

    /// One past its last frame.
    pub fn end(&self) -> usize {
        self.start + self.len()
    }

    /// First frame with a weight above 0 (the earliest frame it can change), if any.
    pub fn first_active(&self) -> Option<usize> {
        self.weights.iter().position(|&w| w > 0.0).map(|i| self.start + i)
    }

    /// Refuses sizes that disagree, channels at or past `dim`, unsorted or repeated channels,
    /// and weights or values that are not finite (weights outside [0, 1] too).
    pub fn check(&self, dim: usize) -> Result<(), MotionError> {
        if self.values.len() != self.weights.len() * self.channels.len() {
            return Err(MotionError::Shape(format!(
                "a span of {} frames and {} channels holds {} values",
                self.weights.len(),
                self.channels.len(),
                self.values.len()
            )));
        }
        if self.channels.windows(2).any(|w| w[0] >= w[1]) || self.channels.last().is_some_and(|&c| c >= dim) {
            return Err(MotionError::Shape(format!("span channels {:?} for {dim} features", self.channels)));
        }
        if self.weights.iter().any(|w| !(0.0..=1.0).contains(w)) || self.values.iter().any(|v| !v.is_finite()) {
            return Err(MotionError::Shape("span weights must lie in [0, 1] and values be finite".into()));
        }
        Ok(())
    }
}

impl MotionPipeline {
    /// The feature channels of joint `joint`'s rotation that the pipeline keeps, and the
    /// standardised values a local rotation `q` gives them (exp-map components dropped as
    /// constant have nothing to steer). The root's rotation is stored relative to its heading,
    /// so it is not offered: `None` for the root and for joints that are not features.
    pub fn rotation_channels(&self, joint: usize, q: Quat) -> Option<Vec<(usize, f32)>> {
        let k = self.selected.iter().position(|&j| j == joint).filter(|&k| k > 0)?;
        let e = q.to_expmap();
        let base = crate::features::ROOT_COLUMNS + 3 * k;
        let out: Vec<(usize, f32)> = self
            .kept
            .iter()
            .enumerate()
            .filter(|&(_, &c)| (base..base + 3).contains(&c))
            .map(|(i, &c)| (i, ((e[c - base] - self.mean[i]) / self.std[i]) as f32))
            .collect();
        (!out.is_empty()).then_some(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::features::PipelineConfig;
    use crate::{Bvh, Skeleton};

    fn pipeline() -> MotionPipeline {
        let s = Skeleton::canonical_humanoid(false);
        let arm = s.index("LeftArm").unwrap();
        let poses: Vec<_> = (0..40)
            .map(|t| {
                let mut p = s.rest_pose();
                p.rotations[arm] = Quat::about(2, -1.0 + 0.02 * t as f64);
                p
            })
            .collect();
        let take = Bvh::from_poses(s, &poses, 1.0 / 20.0);
        MotionPipeline::fit(PipelineConfig::default(), &[&take]).unwrap()
    }

    #[test]
    fn rotation_channels_invert_through_the_pipeline() {
        let p = pipeline();
        let arm = p.skeleton.index("LeftArm").unwrap();
        let q = Quat::about(2, -0.8);
        let ch = p.rotation_channels(arm, q).expect("the arm is a feature");
        // Only z of the exp map varies in this take, so one channel is steerable.
        assert_eq!(ch.len(), 1);
        let mut row = vec![0.0f32; p.dim()];
        for &(c, v) in &ch {
            row[c] = v;
        }
        let (_, joints) = p.decode_row(&row);
        let k = p.selected.iter().position(|&j| j == arm).unwrap();
        assert!(joints[k - 1].angle_to(q) < 1e-5, "decoded {:?}", joints[k - 1]);
        assert!(p.rotation_channels(0, q).is_none(), "the root is not offered");
        assert!(p.rotation_channels(p.skeleton.index("Head").unwrap(), q).is_none(), "constant joint");
    }

    #[test]
    fn span_check_refuses_bad_sizes_and_weights() {
        let ok = ChannelSpan { start: 3, channels: vec![1, 4], values: vec![0.0; 4], weights: vec![0.5, 1.0] };
        ok.check(5).unwrap();
        assert_eq!((ok.end(), ok.first_active()), (5, Some(3)));
        let mut bad = ok.clone();
        bad.values.pop();
        assert!(bad.check(5).is_err());
        let mut bad = ok.clone();
        bad.channels = vec![4, 1];
        assert!(bad.check(5).is_err());
        assert!(ok.check(4).is_err(), "channel 4 of 4");
        let mut bad = ok.clone();
        bad.weights[0] = f32::NAN;
        assert!(bad.check(5).is_err());
        let mut bad = ok;
        bad.values[0] = f32::INFINITY;
        assert!(bad.check(5).is_err());
    }
}
