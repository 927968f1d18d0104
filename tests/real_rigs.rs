//! Rig presets on real characters (issue #40 item 12): Mixamo, Unreal-mannequin and VRM rigs
//! from public repositories, bound as the plugin binds a spawned glTF scene, then posed.
//!
//! The files are third-party data and stay out of the repository: the test reads every `.glb`
//! and `.vrm` in `$PERSONA_GESTOR_RIGS` (default `../shared/assets/rigs`) and skips, with a
//! message, where that folder is absent. Files it knows (see [`KNOWN`]) are checked against
//! their exact bone coverage; any other Mixamo-, Unreal- or VRM-named rig gets the generic
//! checks only.
//!
//! For each rig: the preset maps the joints the rig has (counted), neck and head are mapped, at
//! the model's rest pose every mapped bone points where the model's bone points, and a raised
//! arm (the model's upper arm turned 90° about +Z for the left arm, −Z for the right: up, from
//! the T-pose) raises that arm's hand by an arm's length on the rig while the other hand stays.
//! The same holds on an A-posed copy of each rig (upper arms turned 40° down before binding),
//! which is what the rest-pose correction is for.
#![allow(clippy::print_stderr)]

use std::collections::{HashMap, VecDeque};
use std::f64::consts::FRAC_PI_2;
use std::path::{Path, PathBuf};

use bevy::prelude::*;
use bevy_persona_gestor::{BonePreset, RigBinding, RigMap, bind, facing_fix, map_bones};
use persona_gestor_motion::{Quat as MQuat, Skeleton};

/// A bone as [`bind`] takes it: entity, name, parent index, rest local transform.
type Bone = (Entity, String, Option<usize>, Transform);
type Bones = Vec<Bone>;

/// What the test knows of a file.
#[derive(Debug)]
struct Known {
    file: &'static str,
    preset: BonePreset,
    /// Canonical joints the rig lacks.
    missing: &'static [&'static str],
    /// The rig faces −Z in its glTF (its left arm is on −X): `model_to_character` must turn it.
    faces_minus_z: bool,
    /// VRM only: joints the `Vrm` preset maps from the raw node names, before they are renamed
    /// by the file's humanoid table.
    raw_vrm_mapped: Option<usize>,
}

const NO_SPINE3: &[&str] = &["Spine3"];
const NO_FINGERS: &[&str] = &[
    "Spine3",
    "LeftHandThumb1",
    "LeftHandThumb2",
    "LeftHandThumb3",
    "LeftHandIndex1",
    "LeftHandIndex2",
    "LeftHandIndex3",
    "LeftHandMiddle1",
    "LeftHandMiddle2",
    "LeftHandMiddle3",
    "LeftHandRing1",
    "LeftHandRing2",
    "LeftHandRing3",
    "LeftHandPinky1",
    "LeftHandPinky2",
    "LeftHandPinky3",
    "RightHandThumb1",
    "RightHandThumb2",
    "RightHandThumb3",
    "RightHandIndex1",
    "RightHandIndex2",
    "RightHandIndex3",
    "RightHandMiddle1",
    "RightHandMiddle2",
    "RightHandMiddle3",
    "RightHandRing1",
    "RightHandRing2",
    "RightHandRing3",
    "RightHandPinky1",
    "RightHandPinky2",
    "RightHandPinky3",
];

/// The files of the closing-note run (sources and licences in the closing note).
const KNOWN: &[Known] = &[
    // three.js examples/models/gltf (Mixamo characters; not redistributable).
    Known {
        file: "Xbot.glb",
        preset: BonePreset::Mixamo,
        missing: NO_SPINE3,
        faces_minus_z: false,
        raw_vrm_mapped: None,
    },
    Known {
        file: "Soldier.glb",
        preset: BonePreset::Mixamo,
        missing: NO_SPINE3,
        faces_minus_z: true,
        raw_vrm_mapped: None,
    },
    Known {
        file: "Michelle.glb",
        preset: BonePreset::Mixamo,
        missing: NO_SPINE3,
        faces_minus_z: false,
        raw_vrm_mapped: None,
    },
    // Mesh2Motion's human rig (UE-mannequin names, CC0).
    Known {
        file: "mesh2motion_rig-human.glb",
        preset: BonePreset::Unreal,
        missing: NO_SPINE3,
        faces_minus_z: false,
        raw_vrm_mapped: None,
    },
    // pixiv/three-vrm's sphere.vrm (VRM 0.0, CC0): Blender names (`UpperArm.L`), faces −Z.
    Known {
        file: "three-vrm_sphere.vrm",
        preset: BonePreset::Vrm,
        missing: NO_FINGERS,
        faces_minus_z: true,
        raw_vrm_mapped: Some(0),
    },
    // vrm-c/vrm-specification samples (VRM 1.0, VRM Public License 1.0, redistribution allowed).
    Known {
        file: "VRMC_materials_mtoon_UV_Animation_Test.vrm",
        preset: BonePreset::Vrm,
        missing: &["Spine2", "Spine3"],
        faces_minus_z: false,
        raw_vrm_mapped: Some(5),
    },
    Known {
        file: "VRMC_vrm_expressions_isBinary_Overrides.vrm",
        preset: BonePreset::Vrm,
        missing: NO_FINGERS,
        faces_minus_z: false,
        raw_vrm_mapped: Some(0),
    },
];

fn rigs_dir() -> PathBuf {
    std::env::var_os("PERSONA_GESTOR_RIGS")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/assets/rigs"))
}

/// The rig files to test, sorted; `None` (and a message) when there is no folder.
fn rig_files() -> Option<Vec<PathBuf>> {
    let dir = rigs_dir();
    let Ok(entries) = std::fs::read_dir(&dir) else {
        eprintln!(
            "skipped: no rig folder at {} (set PERSONA_GESTOR_RIGS to a folder of .glb / .vrm rigs)",
            dir.display()
        );
        return None;
    };
    let mut files: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "glb" || x == "vrm"))
        .collect();
    files.sort();
    if files.is_empty() {
        eprintln!("skipped: no .glb or .vrm file in {}", dir.display());
        return None;
    }
    Some(files)
}

/// A rig read from a glTF file, laid out as the plugin's binder sees a spawned scene.
#[derive(Debug)]
struct Rig {
    /// Bones, parents first (breadth-first, as `bind_rigs` walks a speaker's children): the
    /// scene's root entity first (Bevy spawns one, named after the scene, above the nodes),
    /// then every node.
    bones: Bones,
    /// For VRM files, each bone's humanoid bone name from the file's `VRMC_vrm` (1.0) or `VRM`
    /// (0.x) extension.
    vrm: Option<Vec<Option<String>>>,
}

fn load_rig(path: &Path) -> Rig {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    // Validated, as Bevy's loader does by default.
    let gltf = gltf::Gltf::from_slice(&bytes).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut human: HashMap<usize, String> = HashMap::new();
    let mut is_vrm = false;
    if let Some(v) = gltf.extension_value("VRMC_vrm") {
        is_vrm = true;
        for (bone, b) in v["humanoid"]["humanBones"].as_object().into_iter().flatten() {
            if let Some(n) = b["node"].as_u64() {
                human.insert(n as usize, bone.clone());
            }
        }
    } else if let Some(v) = gltf.extension_value("VRM") {
        is_vrm = true;
        for b in v["humanoid"]["humanBones"].as_array().into_iter().flatten() {
            if let (Some(bone), Some(n)) = (b["bone"].as_str(), b["node"].as_u64()) {
                human.insert(n as usize, bone.to_owned());
            }
        }
    }
    let scene = gltf.default_scene().or_else(|| gltf.scenes().next()).expect("a scene");
    let entity = |i: usize| Entity::from_raw_u32(i as u32 + 1).expect("entity");
    let mut bones: Bones = vec![(
        entity(0),
        scene.name().map_or_else(|| format!("Scene{}", scene.index()), ToOwned::to_owned),
        None,
        Transform::IDENTITY,
    )];
    let mut vrm: Vec<Option<String>> = vec![None];
    let mut queue: VecDeque<(gltf::Node<'_>, usize)> = scene.nodes().map(|n| (n, 0)).collect();
    while let Some((node, parent)) = queue.pop_front() {
        // What Bevy's loader writes: decomposed (or a matrix decomposed), rotation as stored.
        let tf = match node.transform() {
            gltf::scene::Transform::Matrix { matrix } => Transform::from_matrix(Mat4::from_cols_array_2d(&matrix)),
            gltf::scene::Transform::Decomposed { translation, rotation, scale } => Transform {
                translation: Vec3::from(translation),
                rotation: Quat::from_array(rotation),
                scale: Vec3::from(scale),
            },
        };
        let name = node.name().map_or_else(|| format!("GltfNode{}", node.index()), ToOwned::to_owned);
        let idx = bones.len();
        bones.push((entity(idx), name, Some(parent), tf));
        vrm.push(human.get(&node.index()).cloned());
        queue.extend(node.children().map(|c| (c, idx)));
    }
    Rig { bones, vrm: is_vrm.then_some(vrm) }
}

/// The preset a rig's names call for.
fn preset_of(rig: &Rig) -> Option<BonePreset> {
    let has = |n: &str| rig.bones.iter().any(|b| b.1 == n);
    if rig.vrm.is_some() {
        Some(BonePreset::Vrm)
    } else if rig.bones.iter().any(|b| b.1.starts_with("mixamorig")) {
        Some(BonePreset::Mixamo)
    } else if has("pelvis") && has("upperarm_l") {
        Some(BonePreset::Unreal)
    } else {
        None
    }
}

/// Rest transforms relative to the speaker.
fn rest_character(bones: &[Bone]) -> Vec<Transform> {
    let mut out: Vec<Transform> = Vec::with_capacity(bones.len());
    for (_, _, parent, local) in bones {
        let c = parent.map_or(*local, |p| out[p].mul_transform(*local));
        out.push(c);
    }
    out
}

/// Forward kinematics of the rig for the locals a pose gave.
fn character_space(binding: &RigBinding, locals: &[Transform]) -> Vec<Transform> {
    let mut out: Vec<Transform> = Vec::with_capacity(locals.len());
    for (b, l) in binding.bones.iter().zip(locals) {
        let c = b.parent.map_or(*l, |p| out[p].mul_transform(*l));
        out.push(c);
    }
    out
}

fn bone_of(binding: &RigBinding, joint: usize) -> Option<usize> {
    binding.bones.iter().position(|b| b.joint == Some(joint))
}

/// The rotation from the model's space to the rig's, from where the rig's arms are: the model's
/// left is +X, the rig's is from its right upper arm to its left one, made horizontal.
fn facing(skeleton: &Skeleton, bones: &[Bone], map: &RigMap) -> Quat {
    let names: Vec<&str> = bones.iter().map(|b| b.1.as_str()).collect();
    let mapping = map_bones(skeleton, &names, map);
    let at = |j: &str| mapping.bone_of_joint[skeleton.index(j).expect("joint")].expect("upper arms mapped");
    let rest = rest_character(bones);
    let left = rest[at("LeftArm")].translation - rest[at("RightArm")].translation;
    // The turn about +Y that takes +X to the rig's left (from_rotation_arc is ill-conditioned
    // for a rig facing -Z, whose left is -X).
    Quat::from_rotation_y((-left.z).atan2(left.x))
}

/// The largest angle (radians) between a mapped rig bone, taken to its first mapped child bone,
/// and the model's bone between the same joints; and how many bones were compared.
fn worst_direction(
    skeleton: &Skeleton,
    binding: &RigBinding,
    chars: &[Transform],
    rotations: &[MQuat],
    m: Quat,
) -> (f32, String, usize) {
    let mut pose = skeleton.rest_pose();
    pose.rotations = rotations.to_vec();
    let model = skeleton.forward_kinematics(&pose).positions;
    let v = |p: [f64; 3]| m * Vec3::new(p[0] as f32, p[1] as f32, p[2] as f32);
    let mut worst = (0.0f32, String::new(), 0);
    for (i, b) in binding.bones.iter().enumerate() {
        let Some(j) = b.joint else { continue };
        let Some((c, cj)) = binding
            .bones
            .iter()
            .enumerate()
            .find_map(|(c, cb)| (cb.parent == Some(i)).then_some(cb.joint.map(|cj| (c, cj))).flatten())
        else {
            continue;
        };
        let d_rig = chars[c].translation - chars[i].translation;
        let d_model = v(model[cj]) - v(model[j]);
        let a = d_rig.angle_between(d_model);
        worst.2 += 1;
        if !(a <= worst.0) {
            worst.0 = a;
            worst.1.clone_from(&skeleton.joints[j].name);
        }
    }
    worst
}

/// The model's rotations with one upper arm raised 90° from the T-pose.
fn raised(skeleton: &Skeleton, side: &str) -> Vec<MQuat> {
    let mut r = vec![MQuat::IDENTITY; skeleton.len()];
    let angle = if side == "Left" { FRAC_PI_2 } else { -FRAC_PI_2 };
    r[skeleton.index(&format!("{side}Arm")).expect("arm")] = MQuat::about(2, angle);
    r
}

/// Checks one bound rig: every mapped bone's direction at the model's rest and with each arm
/// raised, the arms level at rest, the raised hand up by an arm's length, the other hand still.
fn check_arms(file: &str, skeleton: &Skeleton, binding: &RigBinding, map: &RigMap) {
    let j = |n: &str| skeleton.index(n).expect("joint");
    let root_height = skeleton.joints[0].offset[1] as f32;
    let rest = vec![MQuat::IDENTITY; skeleton.len()];
    let at_rest = character_space(binding, &binding.pose(skeleton, &rest, root_height, 1.0, map));
    let (worst, name, checked) = worst_direction(skeleton, binding, &at_rest, &rest, map.model_to_character);
    assert!(worst < 0.02, "{file}: at the model's rest, {name} is {worst} rad off the model's bone");
    assert!(checked >= 15, "{file}: only {checked} bones compared");

    // The model's own raised arm goes up (the axis is right).
    let model_hand_rise = |side: &str| {
        let mut pose = skeleton.rest_pose();
        pose.rotations = raised(skeleton, side);
        let up = skeleton.forward_kinematics(&pose).positions[j(&format!("{side}Hand"))][1];
        up - skeleton.forward_kinematics(&skeleton.rest_pose()).positions[j(&format!("{side}Hand"))][1]
    };
    for (side, other) in [("Left", "Right"), ("Right", "Left")] {
        assert!(model_hand_rise(side) > 0.5, "the model's {side} arm does not rise");
        let bone = |n: &str| bone_of(binding, j(&format!("{side}{n}"))).unwrap_or_else(|| panic!("{file}: {side}{n}"));
        let other_hand = bone_of(binding, j(&format!("{other}Hand"))).expect("other hand");
        let (shoulder, hand) = (bone("Arm"), bone("Hand"));
        let arm = at_rest[hand].translation.distance(at_rest[shoulder].translation);
        assert!(arm > 0.1, "{file}: {side} arm {arm} m long");
        // At the model's rest (a T-pose) the arm is level, whatever the rig's bind pose.
        let level = (at_rest[hand].translation.y - at_rest[shoulder].translation.y).abs();
        assert!(level < 0.02 * arm, "{file}: {side} hand {level} m off the shoulder's height at rest");

        let rotations = raised(skeleton, side);
        let posed = character_space(binding, &binding.pose(skeleton, &rotations, root_height, 1.0, map));
        let (worst, name, _) = worst_direction(skeleton, binding, &posed, &rotations, map.model_to_character);
        assert!(worst < 0.02, "{file}: {side} arm raised, {name} is {worst} rad off the model's bone");
        let rise = posed[hand].translation.y - at_rest[hand].translation.y;
        assert!(rise > 0.9 * arm, "{file}: raising the {side} arm lifts its hand {rise} m (arm {arm} m)");
        let above = posed[hand].translation.y - posed[shoulder].translation.y;
        assert!(above > 0.9 * arm, "{file}: raised {side} hand only {above} m above the shoulder");
        let moved = posed[other_hand].translation.distance(at_rest[other_hand].translation);
        assert!(moved < 0.01 * arm, "{file}: raising the {side} arm moved the {other} hand {moved} m");
    }
}

/// The rig with both upper arms turned `degrees` down about the rig's forward axis (an A-pose
/// made from a T-posed rig), so the rest-pose correction has something to correct.
fn a_posed(skeleton: &Skeleton, bones: &[Bone], map: &RigMap, degrees: f32) -> Bones {
    let names: Vec<&str> = bones.iter().map(|b| b.1.as_str()).collect();
    let mapping = map_bones(skeleton, &names, map);
    let at = |j: &str| mapping.bone_of_joint[skeleton.index(j).expect("joint")].expect("arm mapped");
    let rest = rest_character(bones);
    let mut out = bones.to_vec();
    for side in ["Left", "Right"] {
        let (arm, fore) = (at(&format!("{side}Arm")), at(&format!("{side}ForeArm")));
        let along = (rest[fore].translation - rest[arm].translation).normalize();
        let q = Quat::from_axis_angle(along.cross(Vec3::NEG_Y).normalize(), degrees.to_radians());
        let parent = bones[arm].2.map_or(Quat::IDENTITY, |p| rest[p].rotation);
        out[arm].3.rotation = (parent.inverse() * q * parent * bones[arm].3.rotation).normalize();
    }
    out
}

#[test]
fn every_preset_binds_real_rigs_and_a_raised_arm_raises_that_arm() {
    let Some(files) = rig_files() else { return };
    let skeleton = Skeleton::canonical_humanoid(true);
    let mut seen: Vec<(BonePreset, String)> = Vec::new();
    for path in &files {
        let file = path.file_name().and_then(|f| f.to_str()).unwrap_or_default().to_owned();
        let rig = load_rig(path);
        let known = KNOWN.iter().find(|k| k.file == file);
        let Some(preset) = preset_of(&rig) else {
            eprintln!("{file}: no preset matches its names; skipped");
            continue;
        };
        if let Some(k) = known {
            assert_eq!(preset, k.preset, "{file}");
        }
        let bones = rig.bones.clone();
        let base = if preset == BonePreset::Vrm {
            // The preset alone matches VRM humanoid bone names, not the nodes' own names: the
            // file's humanoid table says which node is which bone.
            let names: Vec<&str> = rig.bones.iter().map(|b| b.1.as_str()).collect();
            let raw = map_bones(&skeleton, &names, &RigMap::preset(preset));
            let raw_mapped = raw.bone_of_joint.iter().flatten().count();
            eprintln!("{file}: the Vrm preset maps {raw_mapped} joints from the raw node names");
            if let Some(want) = known.and_then(|k| k.raw_vrm_mapped) {
                assert_eq!(raw_mapped, want, "{file}: Vrm preset on raw node names");
            }
            RigMap::from_vrm(&std::fs::read(path).expect("file")).unwrap_or_else(|e| panic!("{file}: {e}"))
        } else {
            RigMap::preset(preset)
        };

        // The binder's facing (what bind_rigs applies) against this test's own reading of the
        // rig's arms.
        let m = facing(&skeleton, &bones, &base);
        let faces_minus_z = (m * Vec3::X).x < 0.0;
        assert!((m * Vec3::X).x.abs() > 0.98, "{file}: the rig faces neither +Z nor -Z (its left is {})", m * Vec3::X);
        if let Some(k) = known {
            assert_eq!(faces_minus_z, k.faces_minus_z, "{file}: facing");
        }
        let fixed = facing_fix(&skeleton, &bones, &base);
        assert_eq!(fixed.is_some(), faces_minus_z, "{file}: the binder turns a rig facing -Z, and only such a rig");
        let plugin_m = fixed.unwrap_or(base.model_to_character);
        assert!(
            plugin_m.angle_between(m) < 0.05,
            "{file}: the binder's facing is {} rad off",
            plugin_m.angle_between(m)
        );
        let map = RigMap { model_to_character: plugin_m, ..base };
        let binding = bind(&skeleton, &bones, &map);

        let mapped = binding.bones.iter().filter(|b| b.joint.is_some()).count();
        let mut missing = binding.missing.clone();
        missing.sort();
        eprintln!(
            "{file}: {preset:?}, {mapped}/{} joints mapped, faces {}Z, scale {:.3}; missing {missing:?}",
            skeleton.len(),
            if faces_minus_z { "-" } else { "+" },
            binding.scale
        );
        assert_eq!(binding.bones.len(), bones.len(), "{file}");
        assert_eq!(mapped + missing.len(), skeleton.len(), "{file}: a bone drives two joints");
        if let Some(k) = known {
            let mut want: Vec<String> = k.missing.iter().map(|s| (*s).to_owned()).collect();
            want.sort();
            assert_eq!(missing, want, "{file}");
            assert_eq!(mapped, skeleton.len() - k.missing.len(), "{file}");
        } else {
            assert!(mapped >= 20, "{file}: only {mapped} joints mapped");
        }
        for j in ["Hips", "Neck", "Head", "LeftArm", "LeftHand", "RightArm", "RightHand", "LeftFoot", "RightFoot"] {
            assert!(bone_of(&binding, skeleton.index(j).expect("joint")).is_some(), "{file}: {j} unmapped");
        }
        assert!(binding.root_bone.is_some(), "{file}: no root bone");
        assert!(binding.scale > 0.3 && binding.scale < 3.0, "{file}: scale {}", binding.scale);

        check_arms(&file, &skeleton, &binding, &map);

        // Where the correction turns a bone of a rig already in the model's pose (for the
        // closing note: the rig's own rest differs from the model's there).
        let turned: Vec<String> = binding
            .bones
            .iter()
            .filter_map(|b| {
                let j = b.joint?;
                let a = b.align.angle_between(Quat::IDENTITY).to_degrees();
                (a > 10.0).then(|| format!("{} {a:.0}°", skeleton.joints[j].name))
            })
            .collect();
        eprintln!("{file}: bones the rest correction turns by more than 10°: {}", turned.join(", "));

        // An A-posed copy: the correction must bring the arms level at the model's rest.
        let a_bones = a_posed(&skeleton, &bones, &map, 40.0);
        let a_binding = bind(&skeleton, &a_bones, &map);
        let rest = rest_character(&a_bones);
        let j = |n: &str| skeleton.index(n).expect("joint");
        let (sh, hand) =
            (bone_of(&a_binding, j("LeftArm")).expect("arm"), bone_of(&a_binding, j("LeftHand")).expect("hand"));
        let arm = rest[hand].translation.distance(rest[sh].translation);
        let drop = rest[sh].translation.y - rest[hand].translation.y;
        assert!(drop > 0.5 * arm, "{file}: the A-posed copy's hand is only {drop} m below the shoulder");
        check_arms(&format!("{file} (A-posed)"), &skeleton, &a_binding, &map);

        seen.push((preset, file));
    }
    for preset in [BonePreset::Mixamo, BonePreset::Unreal, BonePreset::Vrm] {
        let files: Vec<&str> = seen.iter().filter(|(p, _)| *p == preset).map(|(_, f)| f.as_str()).collect();
        eprintln!("{preset:?}: {}", if files.is_empty() { "no rig found".to_owned() } else { files.join(", ") });
    }
}
