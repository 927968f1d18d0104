//! Binary glTF (`.glb`) writing: the container, buffer views and accessors, and a gesture clip
//! as a skeleton with one animation (what `bake` writes; Bevy's glTF loader and Blender read it).

use persona_gestor_motion::rotation::Quat;
use persona_gestor_motion::{MotionClip, Skeleton};
use serde_json::{Value, json};

/// The name of the node above a skeleton's root joint, in the mannequin and in every baked
/// clip: Bevy names an animation's targets by the node names from the scene root down, so a
/// baked clip drives the mannequin (or any rig under a node of this name with the model's
/// joint names) through a plain `AnimationPlayer`.
pub const ARMATURE: &str = "Armature";

/// glTF buffer-view targets.
pub const ARRAY_BUFFER: u32 = 34962;
/// Index buffers.
pub const ELEMENT_ARRAY_BUFFER: u32 = 34963;

/// The binary chunk and its views and accessors, as a glTF document is assembled.
#[derive(Debug, Default)]
pub struct GlbBuffer {
    bin: Vec<u8>,
    views: Vec<Value>,
    accessors: Vec<Value>,
}

fn pad4(v: &mut Vec<u8>, byte: u8) {
    while !v.len().is_multiple_of(4) {
        v.push(byte);
    }
}

/// Little-endian bytes of f32 values.
pub fn f32_bytes(values: impl IntoIterator<Item = f32>) -> Vec<u8> {
    values.into_iter().flat_map(f32::to_le_bytes).collect()
}

impl GlbBuffer {
    /// Appends a buffer view; returns its index.
    pub fn view(&mut self, bytes: &[u8], target: Option<u32>) -> usize {
        pad4(&mut self.bin, 0);
        let mut v = json!({"buffer": 0, "byteOffset": self.bin.len(), "byteLength": bytes.len()});
        if let Some(t) = target {
            v["target"] = json!(t);
        }
        self.bin.extend_from_slice(bytes);
        self.views.push(v);
        self.views.len() - 1
    }

    /// Appends an accessor over a new view of `bytes`; `extra` adds fields such as
    /// `min` / `max`. Returns its index.
    pub fn accessor(
        &mut self,
        bytes: &[u8],
        target: Option<u32>,
        component: u32,
        count: usize,
        kind: &str,
        extra: Value,
    ) -> usize {
        let view = self.view(bytes, target);
        let mut a = json!({"bufferView": view, "componentType": component, "count": count, "type": kind});
        if let (Some(a), Value::Object(extra)) = (a.as_object_mut(), extra) {
            a.extend(extra);
        }
        self.accessors.push(a);
        self.accessors.len() - 1
    }

    /// The `.glb` bytes of `doc` (its `accessors`, `bufferViews` and `buffers` are filled here).
    pub fn finish(mut self, mut doc: Value) -> Vec<u8> {
        pad4(&mut self.bin, 0);
        doc["accessors"] = Value::Array(self.accessors);
        doc["bufferViews"] = Value::Array(self.views);
        doc["buffers"] = json!([{"byteLength": self.bin.len()}]);
        let mut json_bytes = serde_json::to_vec(&doc).unwrap_or_default();
        pad4(&mut json_bytes, b' ');
        let total = 12 + 8 + json_bytes.len() + 8 + self.bin.len();
        let mut out = Vec::with_capacity(total);
        out.extend_from_slice(b"glTF");
        out.extend_from_slice(&2u32.to_le_bytes());
        out.extend_from_slice(&(total as u32).to_le_bytes());
        out.extend_from_slice(&(json_bytes.len() as u32).to_le_bytes());
        out.extend_from_slice(b"JSON");
        out.extend_from_slice(&json_bytes);
        out.extend_from_slice(&(self.bin.len() as u32).to_le_bytes());
        out.extend_from_slice(b"BIN\0");
        out.extend_from_slice(&self.bin);
        out
    }
}

/// Joint nodes of a skeleton as glTF nodes from index `first`: names, rest offsets, children.
pub fn joint_nodes(s: &Skeleton, first: usize) -> Vec<Value> {
    let children = s.children();
    s.joints
        .iter()
        .enumerate()
        .map(|(i, j)| {
            let mut node =
                json!({"name": j.name, "translation": [j.offset[0] as f32, j.offset[1] as f32, j.offset[2] as f32]});
            if !children[i].is_empty() {
                node["children"] = json!(children[i].iter().map(|c| c + first).collect::<Vec<_>>());
            }
            node
        })
        .collect()
}

/// Inverse bind matrices of a skeleton at its rest pose (identity rotations: a translation by
/// minus each joint's rest position), column-major.
pub fn inverse_binds(s: &Skeleton) -> Vec<u8> {
    let world = s.forward_kinematics(&s.rest_pose()).positions;
    f32_bytes(world.iter().flat_map(|p| {
        [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, -p[0] as f32, -p[1] as f32, -p[2] as f32, 1.0]
    }))
}

fn quat_xyzw(q: Quat) -> [f32; 4] {
    [q.x as f32, q.y as f32, q.z as f32, q.w as f32]
}

/// A gesture clip as a `.glb`: the skeleton (node 0 the armature root, joints from node 1,
/// a skin over them) and one animation `name` with a rotation channel per joint and the root's
/// integrated translation, one key per frame (linear).
pub fn clip_glb(clip: &MotionClip, name: &str) -> Vec<u8> {
    let s = &clip.skeleton;
    let poses = clip.to_poses(Default::default());
    let frames = poses.len();
    let mut buf = GlbBuffer::default();
    let times: Vec<f32> = (0..frames).map(|t| (t as f64 / clip.fps) as f32).collect();
    let last = times.last().copied().unwrap_or(0.0);
    let input = buf.accessor(&f32_bytes(times), None, 5126, frames, "SCALAR", json!({"min": [0.0], "max": [last]}));
    let mut samplers = Vec::new();
    let mut channels = Vec::new();
    for j in 0..s.len() {
        let rot =
            f32_bytes(poses.iter().flat_map(|p| quat_xyzw(p.rotations.get(j).copied().unwrap_or(Quat::IDENTITY))));
        let out = buf.accessor(&rot, None, 5126, frames, "VEC4", json!({}));
        channels.push(json!({"sampler": samplers.len(), "target": {"node": j + 1, "path": "rotation"}}));
        samplers.push(json!({"input": input, "output": out, "interpolation": "LINEAR"}));
    }
    let root = f32_bytes(poses.iter().flat_map(|p| p.root_position().map(|v| v as f32)));
    let out = buf.accessor(&root, None, 5126, frames, "VEC3", json!({}));
    channels.push(json!({"sampler": samplers.len(), "target": {"node": 1, "path": "translation"}}));
    samplers.push(json!({"input": input, "output": out, "interpolation": "LINEAR"}));
    let ibm = buf.accessor(&inverse_binds(s), None, 5126, s.len(), "MAT4", json!({}));
    let mut nodes = vec![json!({"name": ARMATURE, "children": [1]})];
    nodes.extend(joint_nodes(s, 1));
    let doc = json!({
        "asset": {"version": "2.0", "generator": "persona-gestor bake"},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": nodes,
        "skins": [{"joints": (1..=s.len()).collect::<Vec<_>>(), "inverseBindMatrices": ibm, "skeleton": 1}],
        "animations": [{"name": name, "samplers": samplers, "channels": channels}],
    });
    buf.finish(doc)
}
