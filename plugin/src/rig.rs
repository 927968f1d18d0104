//! Retargeting onto any glTF humanoid: a bone map from model joints to rig bones by name,
//! presets for common namings, and rest-pose correction so a rotation means the same on a rig
//! whose bind pose differs from the model's.

use bevy::prelude::*;
use persona_gestor_motion::{Quat as MQuat, Skeleton};

/// Naming schemes the bone map knows.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Reflect)]
pub enum BonePreset {
    /// The model's own names (BEAT/Trinity: `Hips`, `Spine1`, `LeftForeArm`, …), e.g. the
    /// bundled mannequin or a Mixamo-style rig without prefix.
    #[default]
    Canonical,
    /// Quaternius modular characters (`Abdomen`, `UpperArm.L`, `Index1.L` or `Index2.L`, …).
    Quaternius,
}

/// How a speaker's rig is driven. Required by [`crate::Speaker`].
#[derive(Component, Debug, Clone, Reflect)]
#[reflect(Component)]
pub struct RigMap {
    /// Naming preset.
    pub preset: BonePreset,
    /// Extra `(model joint, rig bone)` pairs, tried before the preset.
    pub overrides: Vec<(String, String)>,
    /// Rotation from the model's space (Y up, facing +Z) to the character's.
    pub model_to_character: Quat,
    /// Model skeleton units per metre (1 for the canonical skeleton, 100 for centimetres).
    pub model_units_per_metre: f32,
}

impl Default for RigMap {
    fn default() -> Self {
        Self { preset: BonePreset::Canonical, overrides: Vec::new(), model_to_character: Quat::IDENTITY, model_units_per_metre: 1.0 }
    }
}

impl RigMap {
    /// The Quaternius preset.
    pub fn quaternius() -> Self {
        Self { preset: BonePreset::Quaternius, ..Self::default() }
    }
}

/// Candidate rig names for a model joint, best first. Fingers are numbered per rig later.
fn preset_names(preset: BonePreset, joint: &str) -> Vec<String> {
    match preset {
        BonePreset::Canonical => vec![joint.to_owned(), format!("mixamorig:{joint}")],
        BonePreset::Quaternius => {
            let (side, base) = if let Some(b) = joint.strip_prefix("Left") {
                (".L", b)
            } else if let Some(b) = joint.strip_prefix("Right") {
                (".R", b)
            } else {
                ("", joint)
            };
            let name = match base {
                "Hips" => "Hips",
                "Spine" => "Abdomen",
                "Spine1" => "Torso",
                "Spine3" => "Chest",
                "Neck" => "Neck",
                "Head" => "Head",
                "Shoulder" => "Shoulder",
                "Arm" => "UpperArm",
                "ForeArm" => "LowerArm",
                "Hand" => "Hand",
                "UpLeg" => "UpperLeg",
                "Leg" => "LowerLeg",
                "Foot" => "Foot",
                _ => return Vec::new(),
            };
            vec![format!("{name}{side}")]
        }
    }
}

/// `LeftHandIndex2` → ("Index", 2, ".L").
fn finger_parts(joint: &str) -> Option<(&str, usize, &'static str)> {
    let (side, rest) = if let Some(r) = joint.strip_prefix("LeftHand") {
        (".L", r)
    } else {
        (".R", joint.strip_prefix("RightHand")?)
    };
    let digit = rest.find(|c: char| c.is_ascii_digit())?;
    let (name, num) = rest.split_at(digit);
    Some((name, num.parse().ok()?, side))
}

/// The result of mapping a model skeleton onto a rig's bone names.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BoneMapping {
    /// For each model joint, the index of its rig bone in the name list given.
    pub bone_of_joint: Vec<Option<usize>>,
    /// Model joints the rig lacks.
    pub missing: Vec<String>,
}

/// Maps model joints onto rig bone names (pure: used by the binder and by tests).
pub fn map_bones(skeleton: &Skeleton, bone_names: &[&str], map: &RigMap) -> BoneMapping {
    let find = |n: &str| bone_names.iter().position(|b| *b == n);
    let mut bone_of_joint = Vec::with_capacity(skeleton.len());
    let mut missing = Vec::new();
    for j in &skeleton.joints {
        let mut found = map.overrides.iter().find(|(m, _)| *m == j.name).and_then(|(_, b)| find(b));
        if found.is_none() {
            found = preset_names(map.preset, &j.name).iter().find_map(|n| find(n));
        }
        if found.is_none() && map.preset == BonePreset::Quaternius {
            // Fingers: the k-th model joint of a finger takes the k-th numbered bone the rig has
            // for it (some packs number 1–3, others 2–4; thumbs may have only two).
            if let Some((finger, k, side)) = finger_parts(&j.name) {
                let mut nums: Vec<(usize, usize)> = bone_names
                    .iter()
                    .enumerate()
                    .filter_map(|(i, b)| {
                        let n = b.strip_prefix(finger)?.strip_suffix(side)?;
                        n.parse::<usize>().ok().map(|n| (n, i))
                    })
                    .collect();
                nums.sort_unstable();
                found = nums.get(k - 1).map(|(_, i)| *i);
            }
        }
        if found.is_none() {
            missing.push(j.name.clone());
        }
        bone_of_joint.push(found);
    }
    BoneMapping { bone_of_joint, missing }
}

/// One bone of a bound rig.
#[derive(Debug, Clone)]
pub struct BoundBone {
    /// The bone entity.
    pub entity: Entity,
    /// Its parent among the bound bones (`None` for a direct child of the speaker).
    pub parent: Option<usize>,
    /// Model joint driving it.
    pub joint: Option<usize>,
    /// Rest local transform.
    pub rest_local: Transform,
    /// Rest transform relative to the speaker.
    pub rest_char: Transform,
    /// Rest-pose correction: takes the rig bone's rest direction onto the model's.
    pub align: Quat,
}

/// A speaker's rig, bound once its bones exist.
#[derive(Component, Debug, Clone)]
pub struct RigBinding {
    /// Bones, parents before children.
    pub bones: Vec<BoundBone>,
    /// Model joints the rig lacks (reported once).
    pub missing: Vec<String>,
    /// Rig units per model unit, from the hips' rest heights.
    pub scale: f32,
    /// The bone driven by the model root, if any.
    pub root_bone: Option<usize>,
    /// Model rest height of the root.
    pub model_root_height: f32,
}

fn to_bevy(q: MQuat) -> Quat {
    Quat::from_xyzw(q.x as f32, q.y as f32, q.z as f32, q.w as f32).normalize()
}

/// Model rest positions (rest rotations are the identity in BVH convention).
fn model_rest_positions(s: &Skeleton) -> Vec<Vec3> {
    s.forward_kinematics(&s.rest_pose()).positions.iter().map(|p| Vec3::new(p[0] as f32, p[1] as f32, p[2] as f32)).collect()
}

/// Binds a rig given its bones in parent-first order: `(entity, name, parent index, rest local)`.
pub fn bind(skeleton: &Skeleton, bones: &[(Entity, String, Option<usize>, Transform)], map: &RigMap) -> RigBinding {
    let names: Vec<&str> = bones.iter().map(|b| b.1.as_str()).collect();
    let mapping = map_bones(skeleton, &names, map);
    let mut joint_of_bone = vec![None; bones.len()];
    for (j, b) in mapping.bone_of_joint.iter().enumerate() {
        if let Some(b) = b {
            joint_of_bone[*b] = Some(j);
        }
    }
    let mut rest_char: Vec<Transform> = Vec::with_capacity(bones.len());
    for (_, _, parent, local) in bones {
        let c = match parent {
            Some(p) => rest_char[*p].mul_transform(*local),
            None => *local,
        };
        rest_char.push(c);
    }
    let model_pos = model_rest_positions(skeleton);
    let m = map.model_to_character;
    // Children lists to find each bone's first mapped descendant.
    let mut kids = vec![Vec::new(); bones.len()];
    for (i, b) in bones.iter().enumerate() {
        if let Some(p) = b.2 {
            kids[p].push(i);
        }
    }
    let first_mapped_descendant = |i: usize| -> Option<usize> {
        let mut stack: Vec<usize> = kids[i].iter().rev().copied().collect();
        while let Some(c) = stack.pop() {
            if joint_of_bone[c].is_some() {
                return Some(c);
            }
            stack.extend(kids[c].iter().rev());
        }
        None
    };
    let mut align = vec![Quat::IDENTITY; bones.len()];
    for i in 0..bones.len() {
        let inherited = bones[i].2.map_or(Quat::IDENTITY, |p| align[p]);
        align[i] = match (joint_of_bone[i], first_mapped_descendant(i)) {
            (Some(j), Some(c)) => {
                let jc = joint_of_bone[c].unwrap_or(j);
                let d_m = m * (model_pos[jc] - model_pos[j]);
                let d_r = rest_char[c].translation - rest_char[i].translation;
                if d_m.length() > 1e-6 && d_r.length() > 1e-6 { Quat::from_rotation_arc(d_r.normalize(), d_m.normalize()) } else { inherited }
            }
            _ => inherited,
        };
    }
    let root_bone = mapping.bone_of_joint.first().copied().flatten();
    let model_root_height = model_pos.first().map_or(0.0, |p| p.y);
    let scale = match root_bone {
        Some(b) if model_root_height.abs() > 1e-6 => rest_char[b].translation.y / model_root_height,
        _ => 1.0,
    };
    let bound = bones
        .iter()
        .enumerate()
        .map(|(i, (e, _, parent, local))| BoundBone { entity: *e, parent: *parent, joint: joint_of_bone[i], rest_local: *local, rest_char: rest_char[i], align: align[i] })
        .collect();
    RigBinding { bones: bound, missing: mapping.missing, scale, root_bone, model_root_height }
}

impl RigBinding {
    /// Local transforms of every bone for model local rotations `rotations` (root relative to
    /// its heading) and root height, blended with the rest pose by `weight` ∈ [0, 1].
    pub fn pose(&self, skeleton: &Skeleton, rotations: &[MQuat], root_height: f32, weight: f32, map: &RigMap) -> Vec<Transform> {
        let m = map.model_to_character;
        let m_inv = m.inverse();
        // Model world rotations in character space.
        let mut world: Vec<Quat> = Vec::with_capacity(skeleton.len());
        for (j, joint) in skeleton.joints.iter().enumerate() {
            let local = rotations.get(j).map_or(Quat::IDENTITY, |q| to_bevy(*q));
            let w = match joint.parent {
                Some(p) => world[p] * local,
                None => local,
            };
            world.push(w);
        }
        let world: Vec<Quat> = world.iter().map(|w| m * *w * m_inv).collect();
        let mut cur: Vec<Transform> = Vec::with_capacity(self.bones.len());
        let mut out = Vec::with_capacity(self.bones.len());
        for (i, b) in self.bones.iter().enumerate() {
            let parent_char = b.parent.map_or(Transform::IDENTITY, |p| cur[p]);
            let mut local = b.rest_local;
            if let Some(j) = b.joint {
                let target = world[j] * b.align * b.rest_char.rotation;
                let anim = (parent_char.rotation.inverse() * target).normalize();
                local.rotation = b.rest_local.rotation.slerp(anim, weight.clamp(0.0, 1.0));
                if Some(i) == self.root_bone {
                    let dy = (root_height - self.model_root_height) * self.scale * weight;
                    let pos_char = b.rest_char.translation + Vec3::Y * dy;
                    let inv = parent_char.compute_affine().inverse();
                    local.translation = inv.transform_point3(pos_char);
                }
            }
            cur.push(parent_char.mul_transform(local));
            out.push(local);
        }
        out
    }
}

/// Finds the bones under each unbound speaker and binds them once any bone exists.
pub(crate) fn bind_rigs(
    mut commands: Commands,
    skeleton: Option<Res<crate::jobs::ModelSkeleton>>,
    speakers: Query<(Entity, &RigMap, Option<&Children>), (With<crate::Speaker>, Without<RigBinding>)>,
    nodes: Query<(Option<&Name>, &Transform, Option<&Children>)>,
) {
    let Some(skeleton) = skeleton else { return };
    for (speaker, map, children) in &speakers {
        let Some(children) = children else { continue };
        let mut bones: Vec<(Entity, String, Option<usize>, Transform)> = Vec::new();
        let mut queue: std::collections::VecDeque<(Entity, Option<usize>)> = children.iter().map(|c| (c, None)).collect();
        while let Some((e, parent)) = queue.pop_front() {
            let Ok((name, tf, kids)) = nodes.get(e) else { continue };
            let idx = bones.len();
            bones.push((e, name.map(|n| n.as_str().to_owned()).unwrap_or_default(), parent, *tf));
            if let Some(kids) = kids {
                queue.extend(kids.iter().map(|k| (k, Some(idx))));
            }
        }
        let binding = bind(&skeleton.0, &bones, map);
        if binding.root_bone.is_none() && binding.bones.iter().all(|b| b.joint.is_none()) {
            // The rig's scene has not spawned yet; try again next frame.
            continue;
        }
        if !binding.missing.is_empty() {
            log::info!("speaker {speaker}: rig lacks {} model joints ({}); they are skipped", binding.missing.len(), binding.missing.join(", "));
        }
        commands.entity(speaker).insert(binding);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quaternius_fingers_follow_each_rigs_numbering() {
        let s = Skeleton::canonical_humanoid(true);
        let woman = ["Hips", "Index1.L", "Index2.L", "Index3.L", "Thumb1.L", "Thumb2.L", "Thumb3.L"];
        let man = ["Hips", "Index2.L", "Index3.L", "Index4.L", "Thumb2.L", "Thumb3.L"];
        let i1 = s.index("LeftHandIndex1").expect("joint");
        let t3 = s.index("LeftHandThumb3").expect("joint");
        let w = map_bones(&s, &woman, &RigMap::quaternius());
        assert_eq!(w.bone_of_joint[i1], Some(1));
        assert_eq!(w.bone_of_joint[t3], Some(6));
        let m = map_bones(&s, &man, &RigMap::quaternius());
        assert_eq!(m.bone_of_joint[i1], Some(1));
        assert_eq!(m.bone_of_joint[t3], None);
        assert!(m.missing.contains(&"LeftHandThumb3".to_owned()));
    }
}
