//! Retargeting onto the two Quaternius rigs: every model joint the rig has is mapped, the
//! others are listed, and at the model's rest pose each mapped bone points the model's way.

use bevy::prelude::*;
use bevy_persona_gestor::{RigMap, bind};
use persona_gestor_motion::Skeleton;

/// (name, parent index, local transform) of every node of the glb's default scene, parents
/// first (read straight from the glTF JSON chunk, no Bevy loader needed).
fn glb_nodes(path: &std::path::Path) -> Vec<(String, Option<usize>, Transform)> {
    let bytes = std::fs::read(path).expect("glb");
    let json_len = u32::from_le_bytes(bytes[12..16].try_into().expect("len")) as usize;
    let gltf: serde_json::Value = serde_json::from_slice(&bytes[20..20 + json_len]).expect("json");
    let nodes = gltf["nodes"].as_array().expect("nodes");
    let scene = &gltf["scenes"][gltf["scene"].as_u64().unwrap_or(0) as usize];
    let f =
        |v: &serde_json::Value, i: usize, d: f32| v.get(i).and_then(serde_json::Value::as_f64).map_or(d, |x| x as f32);
    let mut out = Vec::new();
    let mut queue: std::collections::VecDeque<(usize, Option<usize>)> =
        scene["nodes"].as_array().expect("roots").iter().map(|n| (n.as_u64().expect("idx") as usize, None)).collect();
    while let Some((n, parent)) = queue.pop_front() {
        let node = &nodes[n];
        let t = &node["translation"];
        let r = &node["rotation"];
        let s = &node["scale"];
        let tf = Transform {
            translation: Vec3::new(f(t, 0, 0.0), f(t, 1, 0.0), f(t, 2, 0.0)),
            rotation: Quat::from_xyzw(f(r, 0, 0.0), f(r, 1, 0.0), f(r, 2, 0.0), f(r, 3, 1.0)).normalize(),
            scale: Vec3::new(f(s, 0, 1.0), f(s, 1, 1.0), f(s, 2, 1.0)),
        };
        let idx = out.len();
        out.push((node["name"].as_str().unwrap_or("").to_owned(), parent, tf));
        if let Some(kids) = node["children"].as_array() {
            queue.extend(kids.iter().map(|k| (k.as_u64().expect("child") as usize, Some(idx))));
        }
    }
    out
}

fn characters() -> std::path::PathBuf {
    std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/assets/characters")
}

#[test]
fn both_quaternius_rigs_map_every_joint_they_have() {
    let skeleton = Skeleton::canonical_humanoid(true);
    let cases = [
        ("quaternius_woman_casual.glb", vec!["Spine2", "LeftToeBase", "RightToeBase"]),
        ("quaternius_man_suit.glb", vec!["Spine2", "LeftHandThumb3", "LeftToeBase", "RightHandThumb3", "RightToeBase"]),
    ];
    for (file, mut expected_missing) in cases {
        let nodes = glb_nodes(&characters().join(file));
        let bones: Vec<(Entity, String, Option<usize>, Transform)> = nodes
            .iter()
            .enumerate()
            .map(|(i, (n, p, t))| (Entity::from_raw_u32(i as u32 + 1).expect("entity"), n.clone(), *p, *t))
            .collect();
        let binding = bind(&skeleton, &bones, &RigMap::quaternius());
        let mut missing = binding.missing.clone();
        missing.sort();
        expected_missing.sort();
        assert_eq!(missing, expected_missing, "{file}");
        let mapped = binding.bones.iter().filter(|b| b.joint.is_some()).count();
        assert_eq!(mapped, skeleton.len() - expected_missing.len(), "{file}");
        // Hips drive the root; the rig is about 1.7–1.9 m tall in its own units after scale.
        assert!(binding.root_bone.is_some());
        assert!(binding.scale > 0.5 && binding.scale < 2.0, "{file}: scale {}", binding.scale);

        // At the model's rest pose every mapped bone points where the model's bone points.
        let rest = skeleton.rest_pose();
        let locals =
            binding.pose(&skeleton, &rest.rotations, skeleton.joints[0].offset[1] as f32, 1.0, &RigMap::quaternius());
        let mut char_space: Vec<Transform> = Vec::new();
        for (b, l) in binding.bones.iter().zip(&locals) {
            let c = b.parent.map_or(*l, |p| char_space[p].mul_transform(*l));
            char_space.push(c);
        }
        let model_pos = skeleton.forward_kinematics(&rest).positions;
        let v = |p: [f64; 3]| Vec3::new(p[0] as f32, p[1] as f32, p[2] as f32);
        let mut checked = 0;
        for (i, b) in binding.bones.iter().enumerate() {
            let Some(j) = b.joint else { continue };
            // Its first mapped child bone.
            let Some((c, cj)) = binding
                .bones
                .iter()
                .enumerate()
                .find_map(|(c, cb)| (cb.parent == Some(i)).then_some(cb.joint.map(|cj| (c, cj))).flatten())
            else {
                continue;
            };
            let d_rig = (char_space[c].translation - char_space[i].translation).normalize();
            let d_model = (v(model_pos[cj]) - v(model_pos[j])).normalize();
            assert!(
                d_rig.angle_between(d_model) < 0.02,
                "{file}: {} points {d_rig}, model {d_model}",
                skeleton.joints[j].name
            );
            checked += 1;
        }
        assert!(checked > 20, "{file}: only {checked} bones checked");
    }
}

/// Maps the canonical skeleton (fingers included) onto a rig named by `name_of` (`None`: the
/// rig has no such bone) and checks every joint lands on its own bone.
fn check_preset(preset: bevy_persona_gestor::BonePreset, name_of: impl Fn(&str) -> Option<String>) {
    let skeleton = Skeleton::canonical_humanoid(true);
    // Rig bones in a shuffled order, with a couple of extra bones the model does not know.
    let mut names: Vec<String> = skeleton.joints.iter().rev().filter_map(|j| name_of(&j.name)).collect();
    names.push("Root".into());
    names.push("Twist_helper".into());
    let refs: Vec<&str> = names.iter().map(String::as_str).collect();
    let mapping = bevy_persona_gestor::map_bones(&skeleton, &refs, &RigMap::preset(preset));
    for (j, joint) in skeleton.joints.iter().enumerate() {
        let want = name_of(&joint.name);
        let got = mapping.bone_of_joint[j].map(|b| names[b].clone());
        assert_eq!(got, want, "{preset:?}: {}", joint.name);
    }
    let missing: Vec<String> =
        skeleton.joints.iter().filter(|j| name_of(&j.name).is_none()).map(|j| j.name.clone()).collect();
    assert_eq!(mapping.missing, missing, "{preset:?}");
}

fn side(joint: &str) -> (&str, &str) {
    joint
        .strip_prefix("Left")
        .map(|b| ("l", b))
        .or_else(|| joint.strip_prefix("Right").map(|b| ("r", b)))
        .unwrap_or(("", joint))
}

#[test]
fn mixamo_rigs_map_with_any_prefix_spelling() {
    for prefix in ["mixamorig:", "mixamorig_", "mixamorig1:"] {
        // Mixamo has three spine bones: no Spine3.
        check_preset(bevy_persona_gestor::BonePreset::Mixamo, |j| (j != "Spine3").then(|| format!("{prefix}{j}")));
    }
}

#[test]
fn the_unreal_mannequin_maps() {
    check_preset(bevy_persona_gestor::BonePreset::Unreal, |j| {
        let (s, base) = side(j);
        let suffix = if s.is_empty() { String::new() } else { format!("_{s}") };
        let name = match base {
            "Hips" => "pelvis".to_owned(),
            "Spine" => "spine_01".into(),
            "Spine1" => "spine_02".into(),
            "Spine2" => "spine_03".into(),
            "Spine3" => "spine_04".into(),
            "Neck" => "neck_01".into(),
            "Head" => "head".into(),
            "Shoulder" => "clavicle".into(),
            "Arm" => "upperarm".into(),
            "ForeArm" => "lowerarm".into(),
            "Hand" => "hand".into(),
            "UpLeg" => "thigh".into(),
            "Leg" => "calf".into(),
            "Foot" => "foot".into(),
            "ToeBase" => "ball".into(),
            finger => {
                let f = finger.strip_prefix("Hand")?;
                let (name, k) = f.split_at(f.len() - 1);
                format!("{}_0{k}", name.to_ascii_lowercase())
            }
        };
        Some(format!("{name}{suffix}"))
    });
}

fn vrm(j: &str, thumb: [&str; 3]) -> Option<String> {
    let (s, base) = side(j);
    let s = match s {
        "l" => "left",
        "r" => "right",
        _ => "",
    };
    let name = match base {
        "Hips" => "hips".to_owned(),
        "Spine" => "spine".into(),
        "Spine1" => "chest".into(),
        "Spine2" => "upperChest".into(),
        "Spine3" => return None,
        "Neck" => "neck".into(),
        "Head" => "head".into(),
        "Shoulder" => "Shoulder".into(),
        "Arm" => "UpperArm".into(),
        "ForeArm" => "LowerArm".into(),
        "Hand" => "Hand".into(),
        "UpLeg" => "UpperLeg".into(),
        "Leg" => "LowerLeg".into(),
        "Foot" => "Foot".into(),
        "ToeBase" => "Toes".into(),
        finger => {
            let f = finger.strip_prefix("Hand")?;
            let (name, k) = f.split_at(f.len() - 1);
            let k: usize = k.parse().ok()?;
            let segs = if name == "Thumb" { thumb } else { ["Proximal", "Intermediate", "Distal"] };
            let name = if name == "Pinky" { "Little" } else { name };
            format!("{name}{}", segs[k - 1])
        }
    };
    Some(format!("{s}{name}"))
}

#[test]
fn vrm_humanoid_bones_map_for_both_thumb_conventions() {
    check_preset(bevy_persona_gestor::BonePreset::Vrm, |j| vrm(j, ["Metacarpal", "Proximal", "Distal"]));
    check_preset(bevy_persona_gestor::BonePreset::Vrm, |j| vrm(j, ["Proximal", "Intermediate", "Distal"]));
}

#[test]
fn a_table_is_a_custom_preset() {
    let skeleton = Skeleton::canonical_humanoid(false);
    let map = RigMap::from_table(&[("Hips", "pelvis_custom"), ("Head", "skull")]);
    let mapping = bevy_persona_gestor::map_bones(&skeleton, &["skull", "pelvis_custom", "Spine"], &map);
    assert_eq!(mapping.bone_of_joint[0], Some(1));
    assert_eq!(mapping.bone_of_joint[skeleton.index("Head").expect("head")], Some(0));
    // The table is tried first, the preset's names after it.
    assert_eq!(mapping.bone_of_joint[skeleton.index("Spine").expect("spine")], Some(2));
}
