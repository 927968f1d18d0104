//! The default character: a procedural mannequin on the canonical skeleton, written as a
//! skinned binary glTF (`.glb`) that Bevy's glTF loader reads like any user character.
//!
//! Every bone is a tapered box from its joint to its child, skinned rigidly to the joint;
//! joint nodes carry the canonical names, so the plugin's canonical bone preset maps them.

use persona_gestor_motion::rotation::{Vec3, add, cross, norm, scale, sub};
use persona_gestor_motion::Skeleton;
use serde_json::json;

struct MeshBuf {
    pos: Vec<[f32; 3]>,
    nrm: Vec<[f32; 3]>,
    joint: Vec<u16>,
    idx: Vec<u32>,
}

fn f3(v: Vec3) -> [f32; 3] {
    [v[0] as f32, v[1] as f32, v[2] as f32]
}

impl MeshBuf {
    /// A box from `a` to `b` with half-widths `ra` at `a` and `rb` at `b`, on joint `j`.
    fn limb(&mut self, a: Vec3, b: Vec3, ra: f64, rb: f64, j: u16) {
        let d = sub(b, a);
        let len = norm(d);
        if len < 1e-6 {
            return;
        }
        let u = scale(d, 1.0 / len);
        let helper = if u[1].abs() < 0.9 { [0.0, 1.0, 0.0] } else { [1.0, 0.0, 0.0] };
        let s = cross(u, helper);
        let s = scale(s, 1.0 / norm(s));
        let t = cross(s, u);
        let corner = |p: Vec3, r: f64, i: usize| {
            let (cs, ct) = [(1.0, 1.0), (-1.0, 1.0), (-1.0, -1.0), (1.0, -1.0)][i];
            add(p, add(scale(s, cs * r), scale(t, ct * r)))
        };
        let ca: Vec<Vec3> = (0..4).map(|i| corner(a, ra, i)).collect();
        let cb: Vec<Vec3> = (0..4).map(|i| corner(b, rb, i)).collect();
        let mut quad = |q: [Vec3; 4]| {
            let n = cross(sub(q[1], q[0]), sub(q[2], q[0]));
            let n = scale(n, 1.0 / norm(n).max(1e-12));
            let base = self.pos.len() as u32;
            for v in q {
                self.pos.push(f3(v));
                self.nrm.push(f3(n));
                self.joint.push(j);
            }
            self.idx.extend([base, base + 1, base + 2, base, base + 2, base + 3]);
        };
        for i in 0..4 {
            let k = (i + 1) % 4;
            quad([ca[i], ca[k], cb[k], cb[i]]);
        }
        quad([ca[3], ca[2], ca[1], ca[0]]);
        quad([cb[0], cb[1], cb[2], cb[3]]);
    }
}

/// Half-widths of a bone by the name of its joint (metres).
fn girth(name: &str) -> (f64, f64) {
    match name {
        n if n.contains("Hand") && n.len() > "RightHand".len() => (0.009, 0.007),
        n if n.ends_with("Hand") => (0.035, 0.03),
        n if n.ends_with("ForeArm") => (0.04, 0.033),
        n if n.ends_with("Arm") => (0.05, 0.042),
        n if n.ends_with("Shoulder") => (0.05, 0.05),
        n if n.ends_with("UpLeg") => (0.08, 0.06),
        n if n.ends_with("Leg") => (0.055, 0.045),
        n if n.ends_with("Foot") => (0.045, 0.04),
        n if n.ends_with("ToeBase") => (0.04, 0.035),
        "Head" => (0.09, 0.08),
        "Neck" => (0.045, 0.045),
        n if n.starts_with("Spine") => (0.13, 0.14),
        "Hips" => (0.14, 0.13),
        _ => (0.04, 0.04),
    }
}

fn pad4(v: &mut Vec<u8>, byte: u8) {
    while v.len() % 4 != 0 {
        v.push(byte);
    }
}

/// The mannequin as GLB bytes.
pub fn mannequin_glb(fingers: bool) -> Vec<u8> {
    let s = Skeleton::canonical_humanoid(fingers);
    let world = s.forward_kinematics(&s.rest_pose()).positions;
    let children = s.children();
    let mut m = MeshBuf { pos: Vec::new(), nrm: Vec::new(), joint: Vec::new(), idx: Vec::new() };
    for (i, j) in s.joints.iter().enumerate() {
        let (ra, rb) = girth(&j.name);
        let ends: Vec<Vec3> = if j.name == "Hips" {
            // The pelvis spans the hip joints.
            vec![add(world[i], [0.0, -0.08, 0.0])]
        } else if let Some(e) = j.end_site {
            vec![add(world[i], e)]
        } else {
            // Spine and hand bones feed several children: aim at the first in line.
            children[i].first().map(|&c| vec![world[c]]).unwrap_or_default()
        };
        for e in ends {
            m.limb(world[i], e, ra, rb, i as u16);
        }
    }
    let n = m.pos.len();
    let mut bin: Vec<u8> = Vec::new();
    let mut views = Vec::new();
    let mut push = |bytes: Vec<u8>, target: Option<u32>| {
        pad4(&mut bin, 0);
        let offset = bin.len();
        bin.extend_from_slice(&bytes);
        let mut v = json!({"buffer": 0, "byteOffset": offset, "byteLength": bytes.len()});
        if let Some(t) = target {
            v["target"] = json!(t);
        }
        views.push(v);
        views.len() - 1
    };
    let f32s = |v: &[[f32; 3]]| v.iter().flat_map(|p| p.iter().flat_map(|x| x.to_le_bytes())).collect::<Vec<u8>>();
    let (lo, hi) = m.pos.iter().fold(([f32::MAX; 3], [f32::MIN; 3]), |(mut lo, mut hi), p| {
        for k in 0..3 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
        (lo, hi)
    });
    let v_pos = push(f32s(&m.pos), Some(34962));
    let v_nrm = push(f32s(&m.nrm), Some(34962));
    let v_jnt = push(m.joint.iter().flat_map(|&j| [j, 0, 0, 0]).flat_map(u16::to_le_bytes).collect(), Some(34962));
    let v_wgt = push(m.joint.iter().flat_map(|_| [1.0f32, 0.0, 0.0, 0.0]).flat_map(f32::to_le_bytes).collect(), Some(34962));
    let v_idx = push(m.idx.iter().flat_map(|i| i.to_le_bytes()).collect(), Some(34963));
    // Inverse bind matrices: rest rotations are the identity, so each is a translation by −p.
    let ibm: Vec<u8> = world
        .iter()
        .flat_map(|p| [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, -p[0] as f32, -p[1] as f32, -p[2] as f32, 1.0])
        .flat_map(f32::to_le_bytes)
        .collect();
    let v_ibm = push(ibm, None);
    let accessors = json!([
        {"bufferView": v_pos, "componentType": 5126, "count": n, "type": "VEC3", "min": lo, "max": hi},
        {"bufferView": v_nrm, "componentType": 5126, "count": n, "type": "VEC3"},
        {"bufferView": v_jnt, "componentType": 5123, "count": n, "type": "VEC4"},
        {"bufferView": v_wgt, "componentType": 5126, "count": n, "type": "VEC4"},
        {"bufferView": v_idx, "componentType": 5125, "count": m.idx.len(), "type": "SCALAR"},
        {"bufferView": v_ibm, "componentType": 5126, "count": s.len(), "type": "MAT4"},
    ]);
    // Node 0: the character root; node 1: the skinned mesh; nodes 2.. : joints.
    let mut nodes = vec![json!({"name": "Mannequin", "children": [1, 2]}), json!({"name": "MannequinMesh", "mesh": 0, "skin": 0})];
    for (i, j) in s.joints.iter().enumerate() {
        let mut node = json!({"name": j.name, "translation": f3(j.offset)});
        if !children[i].is_empty() {
            node["children"] = json!(children[i].iter().map(|c| c + 2).collect::<Vec<_>>());
        }
        nodes.push(node);
    }
    let doc = json!({
        "asset": {"version": "2.0", "generator": "persona-gestor mannequin"},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": nodes,
        "meshes": [{"name": "Mannequin", "primitives": [{"attributes": {"POSITION": 0, "NORMAL": 1, "JOINTS_0": 2, "WEIGHTS_0": 3}, "indices": 4, "material": 0}]}],
        "materials": [{"name": "Clay", "pbrMetallicRoughness": {"baseColorFactor": [0.78, 0.72, 0.64, 1.0], "metallicFactor": 0.0, "roughnessFactor": 0.8}}],
        "skins": [{"joints": (0..s.len()).map(|i| i + 2).collect::<Vec<_>>(), "inverseBindMatrices": 5, "skeleton": 2}],
        "accessors": accessors,
        "bufferViews": views,
        "buffers": [{"byteLength": bin.len()}],
    });
    let mut json_bytes = serde_json::to_vec(&doc).unwrap_or_default();
    pad4(&mut json_bytes, b' ');
    pad4(&mut bin, 0);
    let total = 12 + 8 + json_bytes.len() + 8 + bin.len();
    let mut out = Vec::with_capacity(total);
    out.extend_from_slice(b"glTF");
    out.extend_from_slice(&2u32.to_le_bytes());
    out.extend_from_slice(&(total as u32).to_le_bytes());
    out.extend_from_slice(&(json_bytes.len() as u32).to_le_bytes());
    out.extend_from_slice(b"JSON");
    out.extend_from_slice(&json_bytes);
    out.extend_from_slice(&(bin.len() as u32).to_le_bytes());
    out.extend_from_slice(b"BIN\0");
    out.extend_from_slice(&bin);
    out
}
