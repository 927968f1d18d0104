//! Retargeting onto the two Quaternius rigs: every model joint the rig has is mapped, the
//! others are listed, and at the model's rest pose each mapped bone points the model's way.

use bevy::prelude::*;
use bevy_persona_gestor::rig::{RigMap, bind};
use persona_gestor_motion::Skeleton;

/// (name, parent index, local transform) of every node of the glb's default scene, parents
/// first (read straight from the glTF JSON chunk, no Bevy loader needed).
fn glb_nodes(path: &std::path::Path) -> Vec<(String, Option<usize>, Transform)> {
    let bytes = std::fs::read(path).expect("glb");
    let json_len = u32::from_le_bytes(bytes[12..16].try_into().expect("len")) as usize;
    let gltf: serde_json::Value = serde_json::from_slice(&bytes[20..20 + json_len]).expect("json");
    let nodes = gltf["nodes"].as_array().expect("nodes");
    let scene = &gltf["scenes"][gltf["scene"].as_u64().unwrap_or(0) as usize];
    let f = |v: &serde_json::Value, i: usize, d: f32| v.get(i).and_then(serde_json::Value::as_f64).map_or(d, |x| x as f32);
    let mut out = Vec::new();
    let mut queue: std::collections::VecDeque<(usize, Option<usize>)> = scene["nodes"].as_array().expect("roots").iter().map(|n| (n.as_u64().expect("idx") as usize, None)).collect();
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
        let bones: Vec<(Entity, String, Option<usize>, Transform)> =
            nodes.iter().enumerate().map(|(i, (n, p, t))| (Entity::from_raw_u32(i as u32 + 1).expect("entity"), n.clone(), *p, *t)).collect();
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
        let locals = binding.pose(&skeleton, &rest.rotations, skeleton.joints[0].offset[1] as f32, 1.0, &RigMap::quaternius());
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
            let Some((c, cj)) = binding.bones.iter().enumerate().find_map(|(c, cb)| (cb.parent == Some(i)).then_some(cb.joint.map(|cj| (c, cj))).flatten()) else { continue };
            let d_rig = (char_space[c].translation - char_space[i].translation).normalize();
            let d_model = (v(model_pos[cj]) - v(model_pos[j])).normalize();
            assert!(d_rig.angle_between(d_model) < 0.02, "{file}: {} points {d_rig}, model {d_model}", skeleton.joints[j].name);
            checked += 1;
        }
        assert!(checked > 20, "{file}: only {checked} bones checked");
    }
}
