//! The default character: a procedural mannequin on the canonical skeleton, written as a
//! skinned binary glTF (`.glb`) that Bevy's glTF loader reads like any user character.
//!
//! Every bone is a rounded, tapered capsule from its joint toward its child, skinned rigidly
//! to the joint: an elliptical torso, a round head with a nose that shows where it faces, flat
//! palms and three-segment fingers. Joint nodes carry the canonical names, so the plugin's
//! canonical bone preset maps them.

use persona_gestor_motion::Skeleton;
use persona_gestor_motion::rotation::{Vec3, add, cross, norm, scale, sub};
use serde_json::json;

use crate::gltf::{ARRAY_BUFFER, ELEMENT_ARRAY_BUFFER, GlbBuffer, f32_bytes, inverse_binds, joint_nodes};

struct MeshBuf {
    pos: Vec<[f32; 3]>,
    nrm: Vec<[f32; 3]>,
    joint: Vec<u16>,
    idx: Vec<u32>,
}

fn f3(v: Vec3) -> [f32; 3] {
    [v[0] as f32, v[1] as f32, v[2] as f32]
}

fn unit(v: Vec3) -> Vec3 {
    scale(v, 1.0 / norm(v).max(1e-12))
}

/// Vertices around a capsule ring, and rings per end cap.
const SIDES: usize = 14;
const CAP_RINGS: usize = 4;

/// A capsule's shape: radii at its two ends and the squash of its cross-section along the two
/// axes across it (`s` = axis × up, `t` = s × axis; 1 = round).
#[derive(Clone, Copy)]
struct Shape {
    ra: f64,
    rb: f64,
    squash_s: f64,
    squash_t: f64,
}

impl Shape {
    fn round(ra: f64, rb: f64) -> Self {
        Self { ra, rb, squash_s: 1.0, squash_t: 1.0 }
    }
}

impl MeshBuf {
    /// A tapered capsule from `a` to `b` (hemispherical ends), skinned to joint `j`.
    fn capsule(&mut self, a: Vec3, b: Vec3, shape: Shape, j: u16) {
        let d = sub(b, a);
        let len = norm(d);
        if len < 1e-6 {
            return;
        }
        let u = scale(d, 1.0 / len);
        let helper = if u[1].abs() < 0.9 { [0.0, 1.0, 0.0] } else { [1.0, 0.0, 0.0] };
        let s = unit(cross(u, helper));
        let t = cross(s, u);
        // Profile rings from the far side of a's cap to the far side of b's: (centre, radius,
        // sin and cos of the latitude for the normal).
        let mut rings: Vec<(Vec3, f64, f64, f64)> = Vec::new();
        for k in 0..=CAP_RINGS {
            let phi = -std::f64::consts::FRAC_PI_2 + std::f64::consts::FRAC_PI_2 * k as f64 / CAP_RINGS as f64;
            rings.push((add(a, scale(u, shape.ra * phi.sin())), shape.ra * phi.cos(), phi.sin(), phi.cos()));
        }
        for k in 0..=CAP_RINGS {
            let phi = std::f64::consts::FRAC_PI_2 * k as f64 / CAP_RINGS as f64;
            rings.push((add(b, scale(u, shape.rb * phi.sin())), shape.rb * phi.cos(), phi.sin(), phi.cos()));
        }
        let base = self.pos.len() as u32;
        for (c, r, sin, cos) in &rings {
            for i in 0..SIDES {
                let alpha = std::f64::consts::TAU * i as f64 / SIDES as f64;
                let (ca, sa) = (alpha.cos(), alpha.sin());
                let p = add(*c, add(scale(s, r * ca * shape.squash_s), scale(t, r * sa * shape.squash_t)));
                let across = unit(add(scale(s, ca / shape.squash_s), scale(t, sa / shape.squash_t)));
                let n = unit(add(scale(across, *cos), scale(u, *sin)));
                self.pos.push(f3(p));
                self.nrm.push(f3(n));
                self.joint.push(j);
            }
        }
        let w = SIDES as u32;
        for k in 0..rings.len() as u32 - 1 {
            for i in 0..w {
                let (i0, i1) = (i, (i + 1) % w);
                let (p, q) = (base + k * w, base + (k + 1) * w);
                self.idx.extend([p + i0, p + i1, q + i1, p + i0, q + i1, q + i0]);
            }
        }
    }
}

/// The shape of a bone by the name of its joint (metres).
fn shape_of(name: &str) -> Shape {
    let finger = name.contains("Hand") && name.len() > "RightHand".len();
    match name {
        n if finger && n.contains("Thumb") => Shape::round(0.0115, 0.0095),
        _ if finger => Shape::round(0.0095, 0.008),
        // Flat palms: wide across the fingers, thin through the hand.
        n if n.ends_with("Hand") => Shape { ra: 0.038, rb: 0.036, squash_s: 1.0, squash_t: 0.42 },
        n if n.ends_with("ForeArm") => Shape::round(0.038, 0.03),
        n if n.ends_with("Arm") => Shape::round(0.047, 0.039),
        n if n.ends_with("Shoulder") => Shape::round(0.05, 0.046),
        n if n.ends_with("UpLeg") => Shape::round(0.075, 0.055),
        n if n.ends_with("Leg") => Shape::round(0.053, 0.043),
        n if n.ends_with("Foot") => Shape { ra: 0.045, rb: 0.042, squash_s: 1.0, squash_t: 0.65 },
        n if n.ends_with("ToeBase") => Shape { ra: 0.04, rb: 0.036, squash_s: 1.0, squash_t: 0.6 },
        "Neck" => Shape::round(0.045, 0.045),
        // An elliptical torso: wide across the shoulders, shallow front to back.
        n if n.starts_with("Spine") => Shape { ra: 0.125, rb: 0.135, squash_s: 0.62, squash_t: 1.0 },
        "Hips" => Shape { ra: 0.14, rb: 0.12, squash_s: 0.68, squash_t: 1.0 },
        _ => Shape::round(0.04, 0.04),
    }
}

/// The segments of one joint's bone: (from, to, shape).
fn segments(s: &Skeleton, world: &[Vec3], children: &[Vec<usize>], i: usize) -> Vec<(Vec3, Vec3, Shape)> {
    let j = &s.joints[i];
    let p = world[i];
    match j.name.as_str() {
        // The pelvis spans the hip joints.
        "Hips" => vec![(p, add(p, [0.0, -0.08, 0.0]), shape_of("Hips"))],
        // A round head above the neck and a nose that shows where it faces.
        "Head" => vec![
            (add(p, [0.0, 0.07, 0.0]), add(p, [0.0, 0.13, 0.0]), Shape::round(0.09, 0.088)),
            (add(p, [0.0, 0.095, 0.075]), add(p, [0.0, 0.085, 0.1]), Shape::round(0.014, 0.011)),
        ],
        // A palm reaches for the middle finger's base.
        n @ ("LeftHand" | "RightHand") => {
            let to = children[i]
                .iter()
                .find(|&&c| s.joints[c].name.contains("Middle"))
                .or(children[i].first())
                .map_or_else(|| add(p, j.end_site.unwrap_or([0.08, 0.0, 0.0])), |&c| world[c]);
            vec![(p, to, shape_of(n))]
        }
        _ => {
            let end = match j.end_site {
                Some(e) => Some(add(p, e)),
                // Spine bones feed several children: aim at the first in line.
                None => children[i].first().map(|&c| world[c]),
            };
            end.map(|e| vec![(p, e, shape_of(&j.name))]).unwrap_or_default()
        }
    }
}

/// The mannequin as GLB bytes.
pub fn mannequin_glb(fingers: bool) -> Vec<u8> {
    let s = Skeleton::canonical_humanoid(fingers);
    let world = s.forward_kinematics(&s.rest_pose()).positions;
    let children = s.children();
    let mut m = MeshBuf { pos: Vec::new(), nrm: Vec::new(), joint: Vec::new(), idx: Vec::new() };
    for i in 0..s.len() {
        for (a, b, shape) in segments(&s, &world, &children, i) {
            m.capsule(a, b, shape, i as u16);
        }
    }
    let n = m.pos.len();
    let (lo, hi) = m.pos.iter().fold(([f32::MAX; 3], [f32::MIN; 3]), |(mut lo, mut hi), p| {
        for k in 0..3 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
        (lo, hi)
    });
    let mut buf = GlbBuffer::default();
    let pos = buf.accessor(
        &f32_bytes(m.pos.iter().flatten().copied()),
        Some(ARRAY_BUFFER),
        5126,
        n,
        "VEC3",
        json!({"min": lo, "max": hi}),
    );
    let nrm = buf.accessor(&f32_bytes(m.nrm.iter().flatten().copied()), Some(ARRAY_BUFFER), 5126, n, "VEC3", json!({}));
    let jnt = buf.accessor(
        &m.joint.iter().flat_map(|&j| [j, 0, 0, 0]).flat_map(u16::to_le_bytes).collect::<Vec<u8>>(),
        Some(ARRAY_BUFFER),
        5123,
        n,
        "VEC4",
        json!({}),
    );
    let wgt = buf.accessor(
        &f32_bytes(m.joint.iter().flat_map(|_| [1.0f32, 0.0, 0.0, 0.0])),
        Some(ARRAY_BUFFER),
        5126,
        n,
        "VEC4",
        json!({}),
    );
    let idx = buf.accessor(
        &m.idx.iter().flat_map(|i| i.to_le_bytes()).collect::<Vec<u8>>(),
        Some(ELEMENT_ARRAY_BUFFER),
        5125,
        m.idx.len(),
        "SCALAR",
        json!({}),
    );
    let ibm = buf.accessor(&inverse_binds(&s), None, 5126, s.len(), "MAT4", json!({}));
    // Node 0: the character root; node 1: the skinned mesh; nodes 2.. : joints.
    let mut nodes = vec![
        json!({"name": crate::gltf::ARMATURE, "children": [1, 2]}),
        json!({"name": "MannequinMesh", "mesh": 0, "skin": 0}),
    ];
    nodes.extend(joint_nodes(&s, 2));
    let doc = json!({
        "asset": {"version": "2.0", "generator": "persona-gestor mannequin"},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": nodes,
        "meshes": [{"name": "Mannequin", "primitives": [{"attributes": {"POSITION": pos, "NORMAL": nrm, "JOINTS_0": jnt, "WEIGHTS_0": wgt}, "indices": idx, "material": 0}]}],
        "materials": [{"name": "Clay", "pbrMetallicRoughness": {"baseColorFactor": [0.78, 0.72, 0.64, 1.0], "metallicFactor": 0.0, "roughnessFactor": 0.8}}],
        "skins": [{"joints": (0..s.len()).map(|i| i + 2).collect::<Vec<_>>(), "inverseBindMatrices": ibm, "skeleton": 2}],
    });
    buf.finish(doc)
}
