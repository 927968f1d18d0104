//! Retargeting onto any glTF humanoid: a bone map from model joints to rig bones by name,
//! presets for common namings, and rest-pose correction so a rotation means the same on a rig
//! whose bind pose differs from the model's.

use bevy::prelude::*;
use persona_gestor_motion::{Quat as MQuat, Skeleton};

use crate::error::GestureError;

/// Naming schemes the bone map knows. To add one of your own, give [`RigMap::overrides`]
/// a `(model joint, rig bone)` pair per joint ([`RigMap::from_table`]): overrides are tried
/// before the preset, so a table over [`BonePreset::Canonical`] is a complete custom preset.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Reflect)]
#[non_exhaustive]
pub enum BonePreset {
    /// The model's own names (BEAT/Trinity: `Hips`, `Spine1`, `LeftForeArm`, …), e.g. the
    /// bundled mannequin.
    #[default]
    Canonical,
    /// Quaternius modular characters (`Abdomen`, `UpperArm.L`, `Index1.L` or `Index2.L`, …).
    Quaternius,
    /// Mixamo rigs (`mixamorig:Hips`, `mixamorig:LeftForeArm`, …; also the `mixamorig_` and
    /// `mixamorig1:` spellings some exporters write).
    Mixamo,
    /// The Unreal Engine mannequin (`pelvis`, `spine_01`, `upperarm_l`, `index_01_l`, …).
    Unreal,
    /// VRM humanoid bone names (`hips`, `chest`, `leftUpperArm`, `leftIndexProximal`, …; VRM
    /// 0.x and 1.0 thumbs alike).
    Vrm,
}

/// How a speaker's rig is driven. Required by [`crate::Speaker`].
#[derive(Component, Debug, Clone, Reflect)]
#[reflect(Component)]
pub struct RigMap {
    /// Naming preset.
    pub preset: BonePreset,
    /// Extra `(model joint, rig bone)` pairs, tried before the preset.
    pub overrides: Vec<(String, String)>,
    /// `(rig bone, name)` pairs: the rig's bone is matched as if it were called `name` (a VRM
    /// file's nodes by their humanoid bone names: [`RigMap::from_vrm`]).
    pub aliases: Vec<(String, String)>,
    /// Rotation from the model's space (Y up, facing +Z) to the character's.
    pub model_to_character: Quat,
    /// Model skeleton units per metre (1 for the canonical skeleton, 100 for centimetres).
    pub model_units_per_metre: f32,
}

impl Default for RigMap {
    fn default() -> Self {
        Self {
            preset: BonePreset::Canonical,
            overrides: Vec::new(),
            aliases: Vec::new(),
            model_to_character: Quat::IDENTITY,
            model_units_per_metre: 1.0,
        }
    }
}

impl RigMap {
    /// A map with this preset.
    pub fn preset(preset: BonePreset) -> Self {
        Self { preset, ..Self::default() }
    }

    /// The Quaternius preset.
    pub fn quaternius() -> Self {
        Self::preset(BonePreset::Quaternius)
    }

    /// A custom naming: `(model joint, rig bone)` pairs.
    pub fn from_table(table: &[(&str, &str)]) -> Self {
        Self { overrides: table.iter().map(|(m, r)| ((*m).to_owned(), (*r).to_owned())).collect(), ..Self::default() }
    }

    /// The [`Vrm`](BonePreset::Vrm) preset for one VRM file (`.vrm`, a binary glTF), its nodes
    /// matched by the humanoid bone each stands for: a VRM names its nodes freely
    /// (`J_Bip_C_Hips`, `UpperArm.L`, …) and says in its `VRM` (0.x) or `VRMC_vrm` (1.0)
    /// extension which node is which bone. A VRM 0.x model faces −Z; the binder turns
    /// `model_to_character` for it when the rig's arms say so.
    pub fn from_vrm(glb: &[u8]) -> Result<Self, GestureError> {
        let bad = |why: String| GestureError::Rig(format!("VRM: {why}"));
        let json = glb_json(glb).map_err(bad)?;
        let doc: serde_json::Value = serde_json::from_slice(json).map_err(|e| bad(format!("glTF JSON: {e}")))?;
        let node_name = |i: &serde_json::Value| -> Option<String> {
            let i = usize::try_from(i.as_u64()?).ok()?;
            Some(doc["nodes"].get(i)?["name"].as_str()?.to_owned())
        };
        let ext = &doc["extensions"];
        let mut aliases = Vec::new();
        if let Some(bones) = ext["VRMC_vrm"]["humanoid"]["humanBones"].as_object() {
            // 1.0: {"hips": {"node": 3}, …}
            aliases.extend(bones.iter().filter_map(|(bone, b)| Some((node_name(&b["node"])?, bone.clone()))));
        } else if let Some(bones) = ext["VRM"]["humanoid"]["humanBones"].as_array() {
            // 0.x: [{"bone": "hips", "node": 3}, …]
            aliases.extend(bones.iter().filter_map(|b| Some((node_name(&b["node"])?, b["bone"].as_str()?.to_owned()))));
        } else {
            return Err(bad("no VRMC_vrm or VRM humanoid extension".into()));
        }
        if aliases.is_empty() {
            return Err(bad("the humanoid table names no node".into()));
        }
        Ok(Self { aliases, ..Self::preset(BonePreset::Vrm) })
    }
}

/// The JSON chunk of a binary glTF (a 12-byte header, then chunks of length, type and data;
/// the first is the JSON).
fn glb_json(glb: &[u8]) -> Result<&[u8], String> {
    let word = |at: usize| glb.get(at..at + 4).map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize);
    if glb.get(..4) != Some(b"glTF") {
        return Err("not a binary glTF (no glTF magic)".into());
    }
    let (len, kind) = (word(12).ok_or("truncated header")?, word(16).ok_or("truncated header")?);
    if kind != 0x4E4F_534A {
        return Err("the first chunk is not JSON".into());
    }
    glb.get(20..20usize.saturating_add(len)).ok_or_else(|| format!("the JSON chunk of {len} bytes is cut short"))
}

/// Splits a canonical joint name into its side and base: `LeftForeArm` → ("Left", "ForeArm").
fn side_of(joint: &str) -> (Option<&'static str>, &str) {
    if let Some(b) = joint.strip_prefix("Left") {
        (Some("Left"), b)
    } else if let Some(b) = joint.strip_prefix("Right") {
        (Some("Right"), b)
    } else {
        (None, joint)
    }
}

/// The word a naming uses for a joint's side: `(left, right)`, nothing for the midline.
fn side_word(side: Option<&str>, words: (&'static str, &'static str)) -> &'static str {
    match side {
        Some("Left") => words.0,
        Some(_) => words.1,
        None => "",
    }
}

/// Candidate rig names for a model joint, best first. Fingers of rigs that number them their
/// own way are resolved later, from the bones the rig has.
fn preset_names(preset: BonePreset, joint: &str) -> Vec<String> {
    let (side, base) = side_of(joint);
    match preset {
        BonePreset::Canonical => vec![joint.to_owned()],
        BonePreset::Mixamo => {
            ["mixamorig:", "mixamorig_", "mixamorig1:", "mixamorig"].iter().map(|p| format!("{p}{joint}")).collect()
        }
        BonePreset::Quaternius => {
            let suffix = side_word(side, (".L", ".R"));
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
            vec![format!("{name}{suffix}")]
        }
        BonePreset::Unreal => {
            let s = side_word(side, ("_l", "_r"));
            let names: &[&str] = match base {
                "Hips" => &["pelvis"],
                "Spine" => &["spine_01"],
                "Spine1" => &["spine_02"],
                "Spine2" => &["spine_03"],
                "Spine3" => &["spine_04"],
                "Neck" => &["neck_01"],
                "Head" => &["head"],
                "Shoulder" => &["clavicle"],
                "Arm" => &["upperarm"],
                "ForeArm" => &["lowerarm"],
                "Hand" => &["hand"],
                "UpLeg" => &["thigh"],
                "Leg" => &["calf"],
                "Foot" => &["foot"],
                "ToeBase" => &["ball"],
                other => match finger_parts(joint) {
                    Some((finger, k, _)) if !other.is_empty() => {
                        return vec![format!("{}_0{k}{s}", finger.to_ascii_lowercase())];
                    }
                    _ => return Vec::new(),
                },
            };
            names.iter().map(|n| format!("{n}{s}")).collect()
        }
        BonePreset::Vrm => {
            let s = side_word(side, ("left", "right"));
            let name = match base {
                "Hips" => "hips",
                "Spine" => "spine",
                "Spine1" => "chest",
                "Spine2" => "upperChest",
                "Neck" => "neck",
                "Head" => "head",
                "Shoulder" => "Shoulder",
                "Arm" => "UpperArm",
                "ForeArm" => "LowerArm",
                "Hand" => "Hand",
                "UpLeg" => "UpperLeg",
                "Leg" => "LowerLeg",
                "Foot" => "Foot",
                "ToeBase" => "Toes",
                _ => return Vec::new(),
            };
            vec![format!("{s}{name}")]
        }
    }
}

/// `LeftHandIndex2` → ("Index", 2, side suffix of the Quaternius naming).
fn finger_parts(joint: &str) -> Option<(&str, usize, &'static str)> {
    let (side, rest) =
        if let Some(r) = joint.strip_prefix("LeftHand") { (".L", r) } else { (".R", joint.strip_prefix("RightHand")?) };
    let digit = rest.find(|c: char| c.is_ascii_digit())?;
    let (name, num) = rest.split_at(digit);
    Some((name, num.parse().ok()?, side))
}

/// The bones a rig has for one finger, in order from the hand out (for rigs that number or
/// name finger segments their own way), and which of them the k-th model joint takes.
fn finger_bone(preset: BonePreset, joint: &str, bone_names: &[&str]) -> Option<usize> {
    let (finger, k, quaternius_side) = finger_parts(joint)?;
    let mut found: Vec<(usize, usize)> = match preset {
        // Some packs number 1–3, others 2–4; thumbs may have only two.
        BonePreset::Quaternius => bone_names
            .iter()
            .enumerate()
            .filter_map(|(i, b)| {
                b.strip_prefix(finger)?.strip_suffix(quaternius_side)?.parse::<usize>().ok().map(|n| (n, i))
            })
            .collect(),
        // VRM 1.0 thumbs are metacarpal–proximal–distal, VRM 0.x proximal–intermediate–distal.
        BonePreset::Vrm => {
            let side = if joint.starts_with("Left") { "left" } else { "right" };
            let finger = if finger == "Pinky" { "Little" } else { finger };
            ["Metacarpal", "Proximal", "Intermediate", "Distal"]
                .iter()
                .enumerate()
                .filter_map(|(order, seg)| {
                    let name = format!("{side}{finger}{seg}");
                    bone_names.iter().position(|b| *b == name).map(|i| (order, i))
                })
                .collect()
        }
        _ => return None,
    };
    found.sort_unstable();
    found.get(k.checked_sub(1)?).map(|(_, i)| *i)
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
    // Overrides name the rig's own bones; the preset matches the names the aliases give them.
    let own = bone_names;
    let aliased: Vec<&str> = bone_names
        .iter()
        .map(|b| map.aliases.iter().find(|(bone, _)| bone == b).map_or(*b, |(_, name)| name.as_str()))
        .collect();
    let bone_names = aliased.as_slice();
    let find_own = |n: &str| own.iter().position(|b| *b == n);
    let find = |n: &str| bone_names.iter().position(|b| *b == n);
    let mut bone_of_joint = Vec::with_capacity(skeleton.len());
    let mut missing = Vec::new();
    for j in &skeleton.joints {
        let mut found = map.overrides.iter().find(|(m, _)| *m == j.name).and_then(|(_, b)| find_own(b));
        if found.is_none() {
            found = preset_names(map.preset, &j.name).iter().find_map(|n| find(n));
        }
        if found.is_none() {
            // Fingers: the k-th model joint of a finger takes the k-th bone the rig has for it.
            found = finger_bone(map.preset, &j.name, bone_names);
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
    /// What the pose writer wrote last (a transform that differs from it was animated by
    /// something else this frame).
    pub last_written: Option<Transform>,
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
    s.forward_kinematics(&s.rest_pose())
        .positions
        .iter()
        .map(|p| Vec3::new(p[0] as f32, p[1] as f32, p[2] as f32))
        .collect()
}

/// One bone of a rig as the binder sees it: its entity, its name, its parent's index among
/// the bones (parents first; `None` for a child of the speaker) and its rest local transform.
pub type RigBone = (Entity, String, Option<usize>, Transform);

/// Each bone's rest transform relative to the speaker, from rest locals in parent-first order.
fn rest_in_character(bones: &[RigBone]) -> Vec<Transform> {
    let mut rest_char: Vec<Transform> = Vec::with_capacity(bones.len());
    for (_, _, parent, local) in bones {
        let c = match parent {
            Some(p) => rest_char[*p].mul_transform(*local),
            None => *local,
        };
        rest_char.push(c);
    }
    rest_char
}

/// The map's `model_to_character` turned half a turn about Y, where the rig faces the other way
/// than it says (VRM 0.x models and some Mixamo exports face −Z): the model's left upper arm
/// must lie on the rig's left upper arm's side. `None` when it does, or the rig lacks either
/// upper arm.
pub fn facing_fix(skeleton: &Skeleton, bones: &[RigBone], map: &RigMap) -> Option<Quat> {
    let names: Vec<&str> = bones.iter().map(|b| b.1.as_str()).collect();
    let mapping = map_bones(skeleton, &names, map);
    let joint = |n: &str| skeleton.index(n);
    let (l, r) = (joint("LeftArm")?, joint("RightArm")?);
    let (bl, br) = (mapping.bone_of_joint[l]?, mapping.bone_of_joint[r]?);
    let rest = rest_in_character(bones);
    let model = model_rest_positions(skeleton);
    let m = map.model_to_character;
    let across_model = m * (model[r] - model[l]);
    let across_rig = rest[br].translation - rest[bl].translation;
    let flat = |v: Vec3| Vec3::new(v.x, 0.0, v.z);
    (flat(across_model).dot(flat(across_rig)) < 0.0)
        .then(|| (Quat::from_rotation_y(std::f32::consts::PI) * m).normalize())
}

/// Binds a rig given its bones in parent-first order: `(entity, name, parent index, rest local)`.
pub fn bind(skeleton: &Skeleton, bones: &[RigBone], map: &RigMap) -> RigBinding {
    let names: Vec<&str> = bones.iter().map(|b| b.1.as_str()).collect();
    let mapping = map_bones(skeleton, &names, map);
    let mut joint_of_bone = vec![None; bones.len()];
    for (j, b) in mapping.bone_of_joint.iter().enumerate() {
        if let Some(b) = b {
            joint_of_bone[*b] = Some(j);
        }
    }
    let rest_char = rest_in_character(bones);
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
                if d_m.length() > 1e-6 && d_r.length() > 1e-6 {
                    Quat::from_rotation_arc(d_r.normalize(), d_m.normalize())
                } else {
                    inherited
                }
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
        .map(|(i, (e, _, parent, local))| BoundBone {
            entity: *e,
            parent: *parent,
            joint: joint_of_bone[i],
            rest_local: *local,
            rest_char: rest_char[i],
            align: align[i],
            last_written: None,
        })
        .collect();
    RigBinding { bones: bound, missing: mapping.missing, scale, root_bone, model_root_height }
}

impl RigBinding {
    /// Local transforms of every bone for model local rotations `rotations` (root relative to
    /// its heading) and root height, blended with the rest pose by `weight` ∈ [0, 1].
    pub fn pose(
        &self,
        skeleton: &Skeleton,
        rotations: &[MQuat],
        root_height: f32,
        weight: f32,
        map: &RigMap,
    ) -> Vec<Transform> {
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

    /// The canonical skeleton as a rig: bones named by `name`, offsets turned by `turn`.
    fn canonical_rig(name: impl Fn(&str) -> String, turn: Quat) -> (Skeleton, Vec<RigBone>) {
        let s = Skeleton::canonical_humanoid(false);
        let bones = s
            .joints
            .iter()
            .enumerate()
            .map(|(i, j)| {
                let o = Vec3::new(j.offset[0] as f32, j.offset[1] as f32, j.offset[2] as f32);
                let o = if j.parent.is_none() { turn * o } else { o };
                let rotation = if j.parent.is_none() { turn } else { Quat::IDENTITY };
                (
                    Entity::from_raw_u32(i as u32 + 1).expect("entity"),
                    name(&j.name),
                    j.parent,
                    Transform { translation: o, rotation, ..default() },
                )
            })
            .collect();
        (s, bones)
    }

    /// A binary glTF holding `json` alone.
    fn glb(json: &serde_json::Value) -> Vec<u8> {
        let mut text = serde_json::to_vec(json).expect("json");
        while !text.len().is_multiple_of(4) {
            text.push(b' ');
        }
        let mut out = b"glTF".to_vec();
        out.extend(2u32.to_le_bytes());
        out.extend(((20 + text.len()) as u32).to_le_bytes());
        out.extend((text.len() as u32).to_le_bytes());
        out.extend(0x4E4F_534Au32.to_le_bytes());
        out.extend(text);
        out
    }

    #[test]
    fn a_vrm_binds_by_its_humanoid_table_not_its_node_names() {
        let (s, bones) = canonical_rig(|n| format!("J_Bip_{n}"), Quat::IDENTITY);
        let nodes: Vec<serde_json::Value> = bones.iter().map(|b| serde_json::json!({ "name": b.1 })).collect();
        // Each canonical joint's VRM bone, where VRM has one.
        let table: Vec<(String, usize)> = s
            .joints
            .iter()
            .enumerate()
            .filter_map(|(i, j)| preset_names(BonePreset::Vrm, &j.name).into_iter().next().map(|b| (b, i)))
            .collect();
        assert!(table.len() >= 20, "{table:?}");
        let names: Vec<&str> = bones.iter().map(|b| b.1.as_str()).collect();
        let vrm0 = serde_json::json!({
            "nodes": nodes,
            "extensions": { "VRM": { "humanoid": { "humanBones":
                table.iter().map(|(b, n)| serde_json::json!({ "bone": b, "node": n })).collect::<Vec<_>>() } } }
        });
        let vrm1 = serde_json::json!({
            "nodes": nodes,
            "extensions": { "VRMC_vrm": { "humanoid": { "humanBones":
                table.iter().map(|(b, n)| (b.clone(), serde_json::json!({ "node": n }))).collect::<serde_json::Map<_, _>>() } } }
        });
        // The preset alone finds nothing on such names; with the file's table, every bone.
        assert_eq!(map_bones(&s, &names, &RigMap::preset(BonePreset::Vrm)).bone_of_joint.iter().flatten().count(), 0);
        for doc in [vrm0, vrm1] {
            let map = RigMap::from_vrm(&glb(&doc)).expect("a VRM");
            let mapping = map_bones(&s, &names, &map);
            assert_eq!(mapping.bone_of_joint.iter().flatten().count(), table.len(), "{:?}", mapping.missing);
            for (_, joint) in &table {
                assert_eq!(mapping.bone_of_joint[*joint], Some(*joint), "{}", s.joints[*joint].name);
            }
        }
        // Bad input is a typed error, never a panic.
        let no_ext = glb(&serde_json::json!({ "nodes": nodes }));
        for bytes in [&b"not a glb"[..], &b"glTF"[..], &glb(&serde_json::json!({}))[..20], &no_ext[..]] {
            assert!(matches!(RigMap::from_vrm(bytes), Err(GestureError::Rig(_))), "{bytes:?}");
        }
    }

    #[test]
    fn a_rig_facing_the_other_way_is_turned_half_a_turn() {
        let (s, facing_z) = canonical_rig(str::to_owned, Quat::IDENTITY);
        assert_eq!(facing_fix(&s, &facing_z, &RigMap::default()), None, "the mannequin faces +Z as the model");
        let (_, facing_minus_z) = canonical_rig(str::to_owned, Quat::from_rotation_y(std::f32::consts::PI));
        let m = facing_fix(&s, &facing_minus_z, &RigMap::default()).expect("turned");
        assert!(m.angle_between(Quat::from_rotation_y(std::f32::consts::PI)) < 1e-4, "{m}");
        // With the turn in its map, the rig is fixed: nothing more to do, and its arms are level.
        let map = RigMap { model_to_character: m, ..RigMap::default() };
        assert_eq!(facing_fix(&s, &facing_minus_z, &map), None);
        let binding = bind(&s, &facing_minus_z, &map);
        let arm = s.index("LeftArm").expect("arm");
        let bone = binding.bones.iter().find(|b| b.joint == Some(arm)).expect("bound");
        assert!(bone.align.angle_between(Quat::IDENTITY) < 1e-3, "the left arm needs no correction: {}", bone.align);
        // A rig without upper arms is left as its map says.
        let armless: Vec<_> = facing_minus_z.iter().filter(|b| !b.1.ends_with("Arm")).cloned().collect();
        assert_eq!(facing_fix(&s, &armless, &RigMap::default()), None);
    }
}
