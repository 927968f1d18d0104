//! Skeletons: joint hierarchy, offsets, channel layout, forward kinematics, and the canonical
//! humanoid in BEAT/Trinity naming.

use serde::{Deserialize, Serialize};

use crate::rotation::{EulerOrder, Quat, Vec3, add};

/// One animated channel of a BVH joint.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Channel {
    /// Translation along X.
    Xposition,
    /// Translation along Y.
    Yposition,
    /// Translation along Z.
    Zposition,
    /// Rotation about X, degrees in files.
    Xrotation,
    /// Rotation about Y.
    Yrotation,
    /// Rotation about Z.
    Zrotation,
}

impl Channel {
    /// The BVH keyword.
    pub fn name(self) -> &'static str {
        match self {
            Self::Xposition => "Xposition",
            Self::Yposition => "Yposition",
            Self::Zposition => "Zposition",
            Self::Xrotation => "Xrotation",
            Self::Yrotation => "Yrotation",
            Self::Zrotation => "Zrotation",
        }
    }

    /// Parses a BVH keyword (case-insensitive).
    pub fn parse(s: &str) -> Option<Self> {
        [Self::Xposition, Self::Yposition, Self::Zposition, Self::Xrotation, Self::Yrotation, Self::Zrotation]
            .into_iter()
            .find(|c| c.name().eq_ignore_ascii_case(s))
    }

    /// Axis index 0..3.
    pub fn axis(self) -> usize {
        match self {
            Self::Xposition | Self::Xrotation => 0,
            Self::Yposition | Self::Yrotation => 1,
            Self::Zposition | Self::Zrotation => 2,
        }
    }

    /// Whether it is a rotation channel.
    pub fn is_rotation(self) -> bool {
        matches!(self, Self::Xrotation | Self::Yrotation | Self::Zrotation)
    }
}

/// One joint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Joint {
    /// Name (unique in the skeleton).
    pub name: String,
    /// Parent index; `None` for the root. Parents always precede children.
    pub parent: Option<usize>,
    /// Rest offset from the parent, in the file's units.
    pub offset: Vec3,
    /// Animated channels in file order.
    pub channels: Vec<Channel>,
    /// `End Site` offset, if the joint has one.
    pub end_site: Option<Vec3>,
}

impl Joint {
    /// The order of this joint's rotation channels (ZXY if it has fewer than three).
    pub fn rotation_order(&self) -> EulerOrder {
        let axes: Vec<usize> = self.channels.iter().filter(|c| c.is_rotation()).map(|c| c.axis()).collect();
        match axes.as_slice() {
            [a, b, c] => EulerOrder::from_axes([*a, *b, *c]).unwrap_or(EulerOrder::ZXY),
            _ => EulerOrder::ZXY,
        }
    }
}

/// A joint hierarchy.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Skeleton {
    /// Joints, parents before children.
    pub joints: Vec<Joint>,
}

/// One pose: local translation and rotation of every joint. A joint's translation is its rest
/// offset unless the file animates its position (always the case for the root).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    /// Local translation of every joint (the root's is its world position).
    pub translations: Vec<Vec3>,
    /// Local rotation of every joint.
    pub rotations: Vec<Quat>,
}

impl Pose {
    /// World position of the root.
    pub fn root_position(&self) -> Vec3 {
        self.translations.first().copied().unwrap_or([0.0; 3])
    }
}

/// World-space result of forward kinematics.
#[derive(Debug, Clone, PartialEq)]
pub struct WorldPose {
    /// Joint positions.
    pub positions: Vec<Vec3>,
    /// Joint world rotations.
    pub rotations: Vec<Quat>,
}

impl Skeleton {
    /// Index of a joint by exact name.
    pub fn index(&self, name: &str) -> Option<usize> {
        self.joints.iter().position(|j| j.name == name)
    }

    /// Number of joints.
    pub fn len(&self) -> usize {
        self.joints.len()
    }

    /// Whether the skeleton has no joint.
    pub fn is_empty(&self) -> bool {
        self.joints.is_empty()
    }

    /// Vertical extent of the rest pose (lowest to highest joint), in skeleton units: a
    /// standing character's height without the skull above the head joint.
    pub fn rest_height(&self) -> f64 {
        let w = self.forward_kinematics(&self.rest_pose());
        let (lo, hi) = w.positions.iter().fold((f64::MAX, f64::MIN), |(lo, hi), p| (lo.min(p[1]), hi.max(p[1])));
        if hi >= lo { hi - lo } else { 0.0 }
    }

    /// Joint indices in depth-first order (a BVH file's order).
    pub fn depth_first(&self) -> Vec<usize> {
        let children = self.children();
        let mut order = Vec::with_capacity(self.joints.len());
        let mut stack: Vec<usize> = (0..self.joints.len()).filter(|&i| self.joints[i].parent.is_none()).rev().collect();
        while let Some(i) = stack.pop() {
            order.push(i);
            stack.extend(children[i].iter().rev());
        }
        order
    }

    /// Children of each joint.
    pub fn children(&self) -> Vec<Vec<usize>> {
        let mut c = vec![Vec::new(); self.joints.len()];
        for (i, j) in self.joints.iter().enumerate() {
            if let Some(p) = j.parent {
                c[p].push(i);
            }
        }
        c
    }

    /// The rest pose (identity rotations, every joint at its offset).
    pub fn rest_pose(&self) -> Pose {
        Pose {
            translations: self.joints.iter().map(|j| j.offset).collect(),
            rotations: vec![Quat::IDENTITY; self.joints.len()],
        }
    }

    /// Forward kinematics: world positions and rotations of every joint.
    pub fn forward_kinematics(&self, pose: &Pose) -> WorldPose {
        let n = self.joints.len();
        let mut positions = vec![[0.0; 3]; n];
        let mut rotations = vec![Quat::IDENTITY; n];
        for (i, j) in self.joints.iter().enumerate() {
            let local = pose.rotations.get(i).copied().unwrap_or(Quat::IDENTITY);
            let t = pose.translations.get(i).copied().unwrap_or(j.offset);
            match j.parent {
                None => {
                    positions[i] = t;
                    rotations[i] = local;
                }
                Some(p) => {
                    positions[i] = add(positions[p], rotations[p].rotate(t));
                    rotations[i] = rotations[p] * local;
                }
            }
        }
        WorldPose { positions, rotations }
    }

    /// The canonical humanoid (BEAT/Trinity names, metres, Y up, facing +Z), optionally with
    /// three-joint fingers and thumbs. All joints rotate in ZXY order; the root also translates.
    pub fn canonical_humanoid(fingers: bool) -> Self {
        let mut b = Builder::default();
        let hips = b.root("Hips", [0.0, 0.95, 0.0]);
        let spine = b.joint("Spine", hips, [0.0, 0.08, 0.0]);
        let s1 = b.joint("Spine1", spine, [0.0, 0.10, 0.0]);
        let s2 = b.joint("Spine2", s1, [0.0, 0.10, 0.0]);
        let s3 = b.joint("Spine3", s2, [0.0, 0.10, 0.0]);
        let neck = b.joint("Neck", s3, [0.0, 0.10, 0.01]);
        let head = b.joint("Head", neck, [0.0, 0.09, 0.02]);
        b.end(head, [0.0, 0.18, 0.0]);
        // Joints are added depth-first (arms under Spine3, then legs under Hips), the order a
        // BVH file lists them in, so a written and re-read skeleton keeps its joint indices.
        for (side, sx) in [("Left", 1.0), ("Right", -1.0)] {
            let sh = b.joint(&format!("{side}Shoulder"), s3, [sx * 0.04, 0.07, 0.0]);
            let arm = b.joint(&format!("{side}Arm"), sh, [sx * 0.14, 0.0, 0.0]);
            let fore = b.joint(&format!("{side}ForeArm"), arm, [sx * 0.28, 0.0, 0.0]);
            let hand = b.joint(&format!("{side}Hand"), fore, [sx * 0.25, 0.0, 0.0]);
            if fingers {
                for (f, (dz, len)) in [
                    ("Thumb", (0.03, 0.03)),
                    ("Index", (0.025, 0.035)),
                    ("Middle", (0.005, 0.038)),
                    ("Ring", (-0.015, 0.035)),
                    ("Pinky", (-0.032, 0.028)),
                ] {
                    let base = if f == "Thumb" { [sx * 0.025, -0.01, dz] } else { [sx * 0.09, 0.0, dz] };
                    let mut parent = hand;
                    let mut off = base;
                    for k in 1..=3 {
                        parent = b.joint(&format!("{side}Hand{f}{k}"), parent, off);
                        off = [sx * len, 0.0, 0.0];
                    }
                    b.end(parent, [sx * len * 0.8, 0.0, 0.0]);
                }
            } else {
                b.end(hand, [sx * 0.18, 0.0, 0.0]);
            }
        }
        for (side, sx) in [("Left", 1.0), ("Right", -1.0)] {
            let up = b.joint(&format!("{side}UpLeg"), hips, [sx * 0.09, -0.05, 0.0]);
            let leg = b.joint(&format!("{side}Leg"), up, [0.0, -0.42, 0.0]);
            let foot = b.joint(&format!("{side}Foot"), leg, [0.0, -0.41, -0.02]);
            let toe = b.joint(&format!("{side}ToeBase"), foot, [0.0, -0.06, 0.13]);
            b.end(toe, [0.0, 0.0, 0.05]);
        }
        Skeleton { joints: b.joints }
    }
}

#[derive(Default)]
struct Builder {
    joints: Vec<Joint>,
}

impl Builder {
    const ROT: [Channel; 3] = [Channel::Zrotation, Channel::Xrotation, Channel::Yrotation];

    fn root(&mut self, name: &str, offset: Vec3) -> usize {
        let mut channels = vec![Channel::Xposition, Channel::Yposition, Channel::Zposition];
        channels.extend(Self::ROT);
        self.joints.push(Joint { name: name.into(), parent: None, offset, channels, end_site: None });
        0
    }

    fn joint(&mut self, name: &str, parent: usize, offset: Vec3) -> usize {
        self.joints.push(Joint {
            name: name.into(),
            parent: Some(parent),
            offset,
            channels: Self::ROT.to_vec(),
            end_site: None,
        });
        self.joints.len() - 1
    }

    fn end(&mut self, joint: usize, offset: Vec3) {
        self.joints[joint].end_site = Some(offset);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn canonical_rest_pose_is_humanoid() {
        let s = Skeleton::canonical_humanoid(true);
        assert_eq!(s.len(), 23 + 2 * 15);
        assert_eq!(s.depth_first(), (0..s.len()).collect::<Vec<_>>(), "canonical joints are depth-first");
        let w = s.forward_kinematics(&s.rest_pose());
        let head = w.positions[s.index("Head").unwrap()];
        let toe = w.positions[s.index("LeftToeBase").unwrap()];
        assert!((1.5..1.8).contains(&head[1]), "head at {head:?}");
        assert!(toe[1].abs() < 0.03 && toe[2] > 0.05, "toe at {toe:?}");
        let lh = w.positions[s.index("LeftHand").unwrap()];
        assert!(lh[0] > 0.6, "left hand on +X: {lh:?}");
        assert_eq!(Skeleton::canonical_humanoid(false).len(), 23);
    }

    #[test]
    fn fk_rotates_children() {
        let s = Skeleton::canonical_humanoid(false);
        let mut pose = s.rest_pose();
        let arm = s.index("LeftArm").unwrap();
        pose.rotations[arm] = Quat::about(2, -std::f64::consts::FRAC_PI_2); // arm down
        let w = s.forward_kinematics(&pose);
        let (a, f) = (w.positions[arm], w.positions[s.index("LeftForeArm").unwrap()]);
        assert!((a[1] - f[1] - 0.28).abs() < 1e-12 && (a[0] - f[0]).abs() < 1e-12);
    }
}
