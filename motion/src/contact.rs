//! Foot contact, foot skating (GMD-style ratio and per-frame skate speed) and an optional
//! foot lock that pins planted feet with two-bone IK on the legs.

use serde::{Deserialize, Serialize};

use crate::rotation::{Quat, Vec3, cross, dot, norm, scale, sub};
use crate::skeleton::{Pose, Skeleton};

/// Thresholds, in metres and metres per second (scaled by `units_per_metre` for files in
/// other units).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ContactConfig {
    /// A foot joint is in contact below this height above the estimated floor.
    pub height: f64,
    /// Skating is horizontal speed above this during contact (GMD: 0.5 m/s).
    pub speed: f64,
    /// File units per metre (1 for metres, 100 for centimetres).
    pub units_per_metre: f64,
}

impl Default for ContactConfig {
    fn default() -> Self {
        Self { height: 0.05, speed: 0.5, units_per_metre: 1.0 }
    }
}

/// One leg's chain: hip (UpLeg), knee (Leg), ankle (Foot) and the joints that touch the floor.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Leg {
    /// UpLeg / hip joint.
    pub hip: usize,
    /// Leg / knee joint.
    pub knee: usize,
    /// Foot / ankle joint.
    pub ankle: usize,
    /// Joints checked for contact (ankle and toe).
    pub contacts: Vec<usize>,
}

/// Finds the two legs by the usual names (BEAT/Trinity `LeftUpLeg`…, CMU-style `LeftHip`,
/// `LeftKnee`, `LeftAnkle`, `LeftToes`).
pub fn find_legs(s: &Skeleton) -> Option<[Leg; 2]> {
    let pick = |side: &str, names: &[&str]| names.iter().find_map(|n| s.index(&format!("{side}{n}")));
    let leg = |side: &str| -> Option<Leg> {
        let hip = pick(side, &["UpLeg", "Hip", "Thigh"])?;
        let knee = pick(side, &["Leg", "Knee", "Shin"])?;
        let ankle = pick(side, &["Foot", "Ankle"])?;
        let mut contacts = vec![ankle];
        contacts.extend(pick(side, &["ToeBase", "Toes", "Toe"]));
        Some(Leg { hip, knee, ankle, contacts })
    };
    Some([leg("Left")?, leg("Right")?])
}

/// Per-frame contact and skating of a clip.
#[derive(Debug, Clone, PartialEq)]
pub struct SkateReport {
    /// Estimated floor height (file units).
    pub floor: f64,
    /// Per frame, per leg: in contact.
    pub contact: Vec<[bool; 2]>,
    /// Per frame: the fastest horizontal speed of a foot in contact, m/s (0 if none).
    pub skate_speed: Vec<f64>,
    /// GMD skate ratio: frames where a foot in contact (now and next frame) moves faster than
    /// the threshold, with its 5-frame mean speed also above it, over T − 1.
    pub ratio: f64,
}

/// World positions of every frame.
pub fn world_positions(s: &Skeleton, poses: &[Pose]) -> Vec<Vec<Vec3>> {
    poses.iter().map(|p| s.forward_kinematics(p).positions).collect()
}

/// The floor: the 2nd percentile of the contact joints' heights over the clip (so a clip
/// whose root height drifted is still judged against its own ground).
pub fn estimate_floor(pos: &[Vec<Vec3>], legs: &[Leg; 2]) -> f64 {
    let mut hs: Vec<f64> = pos
        .iter()
        .flat_map(|p| legs.iter().flat_map(|l| l.contacts.iter().map(|&j| p[j][1])).collect::<Vec<_>>())
        .collect();
    if hs.is_empty() {
        return 0.0;
    }
    hs.sort_by(f64::total_cmp);
    hs[(hs.len() as f64 * 0.02) as usize]
}

/// Contact and skating of poses at `fps`.
pub fn skate_report(s: &Skeleton, poses: &[Pose], legs: &[Leg; 2], fps: f64, cfg: &ContactConfig) -> SkateReport {
    let pos = world_positions(s, poses);
    skate_report_from_positions(&pos, legs, fps, cfg)
}

/// [`skate_report`] on precomputed world positions.
pub fn skate_report_from_positions(pos: &[Vec<Vec3>], legs: &[Leg; 2], fps: f64, cfg: &ContactConfig) -> SkateReport {
    let n = pos.len();
    let floor = estimate_floor(pos, legs);
    let h_thr = cfg.height * cfg.units_per_metre;
    // Lowest contact joint height and horizontal speed (m/s) per leg.
    let low = |t: usize, l: &Leg| l.contacts.iter().map(|&j| pos[t][j][1] - floor).fold(f64::MAX, f64::min);
    let speed = |t: usize, l: &Leg| -> f64 {
        if t + 1 >= n {
            return 0.0;
        }
        l.contacts
            .iter()
            .map(|&j| {
                let d = sub(pos[t + 1][j], pos[t][j]);
                (d[0] * d[0] + d[2] * d[2]).sqrt() * fps / cfg.units_per_metre
            })
            .fold(0.0, f64::max)
    };
    let contact: Vec<[bool; 2]> = (0..n).map(|t| [0, 1].map(|k| low(t, &legs[k]) < h_thr)).collect();
    let speeds: Vec<[f64; 2]> = (0..n).map(|t| [0, 1].map(|k| speed(t, &legs[k]))).collect();
    let mut skating = 0usize;
    let mut skate_speed = vec![0.0f64; n];
    for t in 0..n.saturating_sub(1) {
        let mut any = false;
        for k in 0..2 {
            let planted = contact[t][k] && contact[t + 1][k];
            if !planted {
                continue;
            }
            skate_speed[t] = skate_speed[t].max(speeds[t][k]);
            let lo = t.saturating_sub(2);
            let hi = (t + 3).min(n - 1);
            let avg = speeds[lo..hi].iter().map(|s| s[k]).sum::<f64>() / (hi - lo).max(1) as f64;
            any |= speeds[t][k] > cfg.speed && avg > cfg.speed;
        }
        skating += usize::from(any);
    }
    SkateReport { floor, contact, skate_speed, ratio: skating as f64 / (n.saturating_sub(1)).max(1) as f64 }
}

/// Pins feet during contact: each contact segment keeps the ankle where it landed
/// (horizontally), solved with two-bone IK on hip and knee; the foot keeps its world rotation
/// and nothing above the hips changes. Transitions blend over `blend` frames.
pub fn foot_lock(
    s: &Skeleton,
    poses: &[Pose],
    legs: &[Leg; 2],
    fps: f64,
    cfg: &ContactConfig,
    blend: usize,
) -> Vec<Pose> {
    let report = skate_report(s, poses, legs, fps, cfg);
    let mut out = poses.to_vec();
    let n = poses.len();
    for (k, leg) in legs.iter().enumerate() {
        let mut t = 0;
        while t < n {
            if !report.contact[t][k] {
                t += 1;
                continue;
            }
            let start = t;
            while t < n && report.contact[t][k] {
                t += 1;
            }
            let end = t; // exclusive
            let anchor = s.forward_kinematics(&out[start]).positions[leg.ankle];
            // `f` is the frame number the lock's weight ramps are computed from, not just an index.
            #[allow(clippy::needless_range_loop)]
            for f in start..end {
                // Weight ramps in and out so the lock never pops.
                let w_in = ((f - start + 1) as f64 / (blend + 1) as f64).min(1.0);
                let w_out = ((end - f) as f64 / (blend + 1) as f64).min(1.0);
                let w = if start == 0 {
                    w_out
                } else if end == n {
                    w_in
                } else {
                    w_in.min(w_out)
                };
                let w = if blend == 0 { 1.0 } else { w };
                let world = s.forward_kinematics(&out[f]);
                let cur = world.positions[leg.ankle];
                let target = [cur[0] + (anchor[0] - cur[0]) * w, cur[1], cur[2] + (anchor[2] - cur[2]) * w];
                solve_two_bone(s, &mut out[f], leg, target);
            }
        }
    }
    out
}

/// Moves the ankle of `leg` to `target` by rotating hip and knee; the foot keeps its world
/// rotation.
pub fn solve_two_bone(s: &Skeleton, pose: &mut Pose, leg: &Leg, target: Vec3) {
    let w = s.forward_kinematics(pose);
    let (a, b, c) = (w.positions[leg.hip], w.positions[leg.knee], w.positions[leg.ankle]);
    let foot_world = w.rotations[leg.ankle];
    let (l1, l2) = (norm(sub(b, a)), norm(sub(c, b)));
    if l1 < 1e-9 || l2 < 1e-9 {
        return;
    }
    let d = norm(sub(target, a)).clamp((l1 - l2).abs() + 1e-6, l1 + l2 - 1e-6);
    // Knee: set the interior angle by the law of cosines, about the current bend axis.
    let (ba, bc) = (sub(a, b), sub(c, b));
    let cur = (dot(ba, bc) / (l1 * l2)).clamp(-1.0, 1.0).acos();
    let want = ((l1 * l1 + l2 * l2 - d * d) / (2.0 * l1 * l2)).clamp(-1.0, 1.0).acos();
    let mut axis = cross(ba, bc);
    if norm(axis) < 1e-9 {
        // Straight leg: bend forward about the hip's local X.
        axis = w.rotations[leg.hip].rotate([1.0, 0.0, 0.0]);
    }
    let axis = scale(axis, 1.0 / norm(axis));
    // Rotating about ba × bc opens the angle from ba to bc.
    let knee_delta = Quat::from_axis_angle(axis, want - cur);
    apply_world_delta(s, pose, &w.rotations, leg.knee, knee_delta);
    // Hip: swing the new ankle direction onto the target direction.
    let w2 = s.forward_kinematics(pose);
    let c2 = w2.positions[leg.ankle];
    let hip_delta = rotation_between(sub(c2, a), sub(target, a));
    apply_world_delta(s, pose, &w2.rotations, leg.hip, hip_delta);
    // Foot: restore its world rotation.
    let w3 = s.forward_kinematics(pose);
    if let Some(p) = s.joints[leg.ankle].parent {
        pose.rotations[leg.ankle] = (w3.rotations[p].conj() * foot_world).normalized();
    }
}

fn apply_world_delta(s: &Skeleton, pose: &mut Pose, world: &[Quat], joint: usize, delta: Quat) {
    let parent = s.joints[joint].parent.map_or(Quat::IDENTITY, |p| world[p]);
    pose.rotations[joint] = (parent.conj() * delta * world[joint]).normalized();
}

/// The shortest rotation taking direction `u` to direction `v`.
pub fn rotation_between(u: Vec3, v: Vec3) -> Quat {
    let (nu, nv) = (norm(u), norm(v));
    if nu < 1e-12 || nv < 1e-12 {
        return Quat::IDENTITY;
    }
    let (u, v) = (scale(u, 1.0 / nu), scale(v, 1.0 / nv));
    let c = dot(u, v);
    if c < -1.0 + 1e-12 {
        // Opposite: any perpendicular axis.
        let p = if u[0].abs() < 0.9 { cross(u, [1.0, 0.0, 0.0]) } else { cross(u, [0.0, 1.0, 0.0]) };
        return Quat::from_axis_angle(scale(p, 1.0 / norm(p)), std::f64::consts::PI);
    }
    let axis = cross(u, v);
    Quat { w: 1.0 + c, x: axis[0], y: axis[1], z: axis[2] }.normalized()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rotation::add;

    #[test]
    fn two_bone_reaches_a_reachable_target() {
        let s = Skeleton::canonical_humanoid(false);
        let legs = find_legs(&s).expect("legs");
        let mut pose = s.rest_pose();
        let before = s.forward_kinematics(&pose).positions[legs[0].ankle];
        let target = add(before, [0.05, 0.08, 0.1]);
        solve_two_bone(&s, &mut pose, &legs[0], target);
        let after = s.forward_kinematics(&pose).positions[legs[0].ankle];
        assert!(norm(sub(after, target)) < 1e-6, "{after:?} vs {target:?}");
        assert!(s.forward_kinematics(&pose).rotations[legs[0].ankle].angle_to(Quat::IDENTITY) < 1e-9);
    }

    #[test]
    fn rotation_between_maps_directions() {
        let q = rotation_between([1.0, 0.0, 0.0], [0.0, 0.0, -2.0]);
        let v = q.rotate([1.0, 0.0, 0.0]);
        assert!(norm(sub(v, [0.0, 0.0, -1.0])) < 1e-12);
    }
}
