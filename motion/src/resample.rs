//! Frame-rate conversion of pose sequences: decimation for integer ratios, slerp otherwise.

use crate::rotation::Vec3;
use crate::skeleton::Pose;

/// Poses at `target_fps` from poses at `source_fps`.
///
/// An integer ratio r keeps frames 0, r, 2r, … (the last source frame is never used, as in
/// PyMO's `[0:-1:r]`); any other ratio samples at k / target_fps with slerp between the two
/// neighbouring frames.
pub fn resample_poses(poses: &[Pose], source_fps: f64, target_fps: f64) -> Vec<Pose> {
    if poses.is_empty() || !(source_fps > 0.0) || !(target_fps > 0.0) {
        return Vec::new();
    }
    let ratio = source_fps / target_fps;
    if (ratio - ratio.round()).abs() < 1e-6 && ratio.round() >= 1.0 {
        let r = ratio.round() as usize;
        if r == 1 {
            return poses.to_vec();
        }
        let end = poses.len().saturating_sub(1).max(1);
        return (0..end).step_by(r).map(|i| poses[i].clone()).collect();
    }
    let duration = (poses.len() - 1) as f64 / source_fps;
    let count = (duration * target_fps).floor() as usize + 1;
    (0..count)
        .map(|k| {
            let u = k as f64 / target_fps * source_fps;
            let i = (u.floor() as usize).min(poses.len() - 1);
            let j = (i + 1).min(poses.len() - 1);
            interpolate(&poses[i], &poses[j], u - i as f64)
        })
        .collect()
}

/// Slerp of rotations and lerp of translations between two poses of one skeleton.
pub fn interpolate(a: &Pose, b: &Pose, t: f64) -> Pose {
    let lerp = |x: &Vec3, y: &Vec3| [x[0] + (y[0] - x[0]) * t, x[1] + (y[1] - x[1]) * t, x[2] + (y[2] - x[2]) * t];
    Pose {
        translations: a.translations.iter().zip(&b.translations).map(|(x, y)| lerp(x, y)).collect(),
        rotations: a.rotations.iter().zip(&b.rotations).map(|(x, y)| x.slerp(*y, t)).collect(),
    }
}
