//! How generated motion combines with the game's own animation: a full-body override or a
//! masked layer (e.g. the upper body over a walk cycle), with a weight and an intensity.

use bevy::prelude::*;
use persona_gestor_motion::Skeleton;

/// Which model joints the generated motion drives.
#[derive(Debug, Clone, PartialEq, Eq, Default, Reflect)]
#[non_exhaustive]
pub enum JointMask {
    /// Every joint, root height included: the line overrides the whole body.
    #[default]
    FullBody,
    /// The first spine joint and everything above it (spine, neck, head, shoulders, arms,
    /// hands, fingers); hips and legs stay with the game's animation.
    UpperBody,
    /// These model joints (and only these).
    Joints(Vec<String>),
}

impl JointMask {
    /// For each joint of `skeleton`, whether the mask drives it.
    pub fn resolve(&self, skeleton: &Skeleton) -> Vec<bool> {
        match self {
            Self::FullBody => vec![true; skeleton.len()],
            Self::Joints(names) => skeleton.joints.iter().map(|j| names.contains(&j.name)).collect(),
            Self::UpperBody => {
                let spine = skeleton
                    .joints
                    .iter()
                    .position(|j| j.name.starts_with("Spine"))
                    .or_else(|| skeleton.joints.iter().position(|j| j.name.to_ascii_lowercase().contains("spine")));
                let mut on = vec![false; skeleton.len()];
                if let Some(s) = spine {
                    // Parents come before children, so one pass marks every descendant.
                    for (i, j) in skeleton.joints.iter().enumerate() {
                        on[i] = i == s || j.parent.is_some_and(|p| on[p]);
                    }
                }
                on
            }
        }
    }
}

/// How a speaker's generated motion is applied. Optional: a speaker without it is driven
/// full body at weight 1 and intensity 1.
#[derive(Component, Debug, Clone, PartialEq, Reflect)]
#[reflect(Component)]
pub struct GestureLayer {
    /// Joints the motion drives; the rest are left to the game.
    pub mask: JointMask,
    /// How much of the motion is applied over the game's pose, 0..=1.
    pub weight: f32,
    /// Gesture amplitude about the neutral pose: 0 = still, 1 = as generated, > 1 exaggerated.
    pub intensity: f32,
}

impl Default for GestureLayer {
    fn default() -> Self {
        Self { mask: JointMask::FullBody, weight: 1.0, intensity: 1.0 }
    }
}

impl GestureLayer {
    /// The upper body over the game's own locomotion or idle animation.
    pub fn upper_body() -> Self {
        Self { mask: JointMask::UpperBody, ..Self::default() }
    }

    /// With a weight.
    pub fn with_weight(mut self, weight: f32) -> Self {
        self.weight = weight;
        self
    }

    /// With an intensity.
    pub fn with_intensity(mut self, intensity: f32) -> Self {
        self.intensity = intensity;
        self
    }
}
