//! The motion feature pipeline of spec §e.2 (PyMO's, as StyleGestures and Persona-Gestor use it)
//! and its exact inverse: resample to 20 fps → optional mirror → joint selection → root height,
//! heading-frame velocity and yaw rate → exponential maps (unrolled) → constant-channel removal
//! → standard scaler. Fitted once, saved as JSON.

use serde::{Deserialize, Serialize};

use crate::bvh::Bvh;
use crate::error::MotionError;
use crate::resample::resample_poses;
use crate::root::{Integrator, RootFrame, RootStart, decompose};
use crate::rotation::{Quat, Vec3, unroll_expmaps};
use crate::skeleton::{Pose, Skeleton};

/// Choices made before fitting.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PipelineConfig {
    /// Target frame rate.
    pub fps: f64,
    /// Append left/right-mirrored copies of every take.
    pub mirror: bool,
    /// Joints whose rotations become features (the root always does); `None` = every joint
    /// with rotation channels.
    pub joints: Option<Vec<String>>,
    /// Channels with a standard deviation below this are constant and dropped.
    pub constant_eps: f64,
}

impl Default for PipelineConfig {
    fn default() -> Self {
        Self { fps: 20.0, mirror: false, joints: None, constant_eps: 1e-6 }
    }
}

/// One take as features.
#[derive(Debug, Clone, PartialEq)]
pub struct FeatureClip {
    /// Frames at the pipeline's fps.
    pub frames: usize,
    /// Scaled features, row-major [frames, dim].
    pub data: Vec<f32>,
    /// Where its root trajectory starts (needed to put the inverse back in place).
    pub start: RootStart,
    /// Whether this is a mirrored copy.
    pub mirrored: bool,
}

/// A fitted pipeline.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MotionPipeline {
    /// The settings it was fitted with.
    pub config: PipelineConfig,
    /// The source hierarchy.
    pub skeleton: Skeleton,
    /// Joints with exp-map columns, root first.
    pub selected: Vec<usize>,
    /// Names of the raw columns, before constant removal.
    pub columns: Vec<String>,
    /// Raw columns kept as features, in order.
    pub kept: Vec<usize>,
    /// Removed constant columns and their value.
    pub constants: Vec<(usize, f64)>,
    /// Scaler mean of each kept column.
    pub mean: Vec<f64>,
    /// Scaler standard deviation of each kept column.
    pub std: Vec<f64>,
    /// Rotation of every joint in the inverse when it is not selected (mean over the fit data).
    pub fill_rotations: Vec<Quat>,
    /// Local translation of every joint in the inverse (the root's is integrated instead).
    pub fill_translations: Vec<Vec3>,
    /// For each joint, its left/right counterpart (itself if none).
    pub mirror_map: Vec<usize>,
}

/// Counterpart of a joint name: Left↔Right anywhere, else a leading L/R before a capital.
pub fn mirror_name(name: &str) -> String {
    if name.contains("Left") {
        return name.replacen("Left", "Right", 1);
    }
    if name.contains("Right") {
        return name.replacen("Right", "Left", 1);
    }
    let mut chars = name.chars();
    match (chars.next(), chars.next()) {
        (Some('L'), Some(c)) if c.is_uppercase() => format!("R{}", &name[1..]),
        (Some('R'), Some(c)) if c.is_uppercase() => format!("L{}", &name[1..]),
        _ => name.to_owned(),
    }
}

/// The mirror image of a pose across the YZ plane, with left and right joints swapped.
pub fn mirror_pose(pose: &Pose, map: &[usize]) -> Pose {
    let flip_t = |v: Vec3| [-v[0], v[1], v[2]];
    let flip_q = |q: Quat| Quat { w: q.w, x: q.x, y: -q.y, z: -q.z };
    let mut out = pose.clone();
    for (i, &m) in map.iter().enumerate() {
        out.rotations[i] = flip_q(pose.rotations[m]);
        out.translations[i] = if i == 0 { flip_t(pose.translations[0]) } else { pose.translations[i] };
    }
    out
}

pub(crate) const ROOT_COLUMNS: usize = 4;

impl MotionPipeline {
    /// Fits the pipeline on takes that share one hierarchy.
    pub fn fit(config: PipelineConfig, takes: &[&Bvh]) -> Result<Self, MotionError> {
        let first = takes.first().ok_or_else(|| MotionError::Empty("no take to fit on".into()))?;
        let mut pipe = Self::layout(config, first.skeleton.clone())?;
        // Gather raw rows (and poses for the fill values) over every take and its mirror.
        let mut rows: Vec<Vec<f64>> = Vec::new();
        let mut rot_sum = vec![[0.0f64; 4]; pipe.skeleton.len()];
        let mut trans_sum = vec![[0.0f64; 3]; pipe.skeleton.len()];
        let mut pose_count = 0usize;
        for take in takes {
            pipe.check_skeleton(take)?;
            for poses in pipe.prepared_poses(take) {
                let first = poses.first().map(|p| p.rotations.clone()).unwrap_or_default();
                for p in &poses {
                    for (i, q) in p.rotations.iter().enumerate() {
                        let s = if q.dot(first[i]) < 0.0 { -1.0 } else { 1.0 };
                        rot_sum[i] = [
                            rot_sum[i][0] + s * q.w,
                            rot_sum[i][1] + s * q.x,
                            rot_sum[i][2] + s * q.y,
                            rot_sum[i][3] + s * q.z,
                        ];
                    }
                    for (i, t) in p.translations.iter().enumerate() {
                        trans_sum[i] = [trans_sum[i][0] + t[0], trans_sum[i][1] + t[1], trans_sum[i][2] + t[2]];
                    }
                }
                pose_count += poses.len();
                rows.extend(pipe.raw_rows(&poses).0);
            }
        }
        if rows.is_empty() {
            return Err(MotionError::Empty("the takes hold no frame at the target rate".into()));
        }
        let n = rows.len() as f64;
        let width = pipe.columns.len();
        for c in 0..width {
            let mean = rows.iter().map(|r| r[c]).sum::<f64>() / n;
            let std = (rows.iter().map(|r| (r[c] - mean).powi(2)).sum::<f64>() / n).sqrt();
            if std < pipe.config.constant_eps {
                pipe.constants.push((c, mean));
            } else {
                pipe.kept.push(c);
                pipe.mean.push(mean);
                pipe.std.push(std);
            }
        }
        let pc = pose_count.max(1) as f64;
        pipe.fill_rotations =
            rot_sum.iter().map(|s| Quat { w: s[0], x: s[1], y: s[2], z: s[3] }.normalized()).collect();
        pipe.fill_translations = trans_sum.iter().map(|s| [s[0] / pc, s[1] / pc, s[2] / pc]).collect();
        Ok(pipe)
    }

    /// The unfitted pipeline of a hierarchy: joint selection, the raw column layout (root
    /// height, heading-frame velocity X/Z and yaw rate, then the exp-map alpha/beta/gamma of
    /// each selected joint, root first) and the mirror map; no column kept yet.
    pub(crate) fn layout(config: PipelineConfig, skeleton: Skeleton) -> Result<Self, MotionError> {
        if skeleton.is_empty() {
            return Err(MotionError::Empty("skeleton without joints".into()));
        }
        let selected = select_joints(&skeleton, config.joints.as_deref())?;
        let mirror_map: Vec<usize> = skeleton
            .joints
            .iter()
            .enumerate()
            .map(|(i, j)| skeleton.index(&mirror_name(&j.name)).unwrap_or(i))
            .collect();
        let root_name = &skeleton.joints[0].name;
        let mut columns = vec![
            format!("{root_name}_Yposition"),
            format!("{root_name}_dXposition"),
            format!("{root_name}_dZposition"),
            format!("{root_name}_dYrotation"),
        ];
        for &j in &selected {
            let n = &skeleton.joints[j].name;
            columns.extend([format!("{n}_alpha"), format!("{n}_beta"), format!("{n}_gamma")]);
        }
        Ok(Self {
            config,
            skeleton,
            selected,
            columns,
            kept: Vec::new(),
            constants: Vec::new(),
            mean: Vec::new(),
            std: Vec::new(),
            fill_rotations: Vec::new(),
            fill_translations: Vec::new(),
            mirror_map,
        })
    }

    /// Feature width D.
    pub fn dim(&self) -> usize {
        self.kept.len()
    }

    /// Names of the feature columns, in order.
    pub fn feature_names(&self) -> Vec<&str> {
        self.kept.iter().map(|&c| self.columns[c].as_str()).collect()
    }

    fn check_skeleton(&self, take: &Bvh) -> Result<(), MotionError> {
        let a: Vec<&str> = self.skeleton.joints.iter().map(|j| j.name.as_str()).collect();
        let b: Vec<&str> = take.skeleton.joints.iter().map(|j| j.name.as_str()).collect();
        if a != b {
            return Err(MotionError::SkeletonMismatch {
                take: b.first().copied().unwrap_or("?").to_owned(),
                reason: format!("{} joints vs {}", b.len(), a.len()),
            });
        }
        Ok(())
    }

    /// The take resampled to the pipeline's rate, plus its mirror if configured.
    fn prepared_poses(&self, take: &Bvh) -> Vec<Vec<Pose>> {
        let poses = resample_poses(&take.poses(), take.fps(), self.config.fps);
        if self.config.mirror {
            let mirrored = poses.iter().map(|p| mirror_pose(p, &self.mirror_map)).collect();
            vec![poses, mirrored]
        } else {
            vec![poses]
        }
    }

    /// The downsampled poses a take's features describe (what the inverse reproduces).
    pub fn target_poses(&self, take: &Bvh) -> Vec<Pose> {
        resample_poses(&take.poses(), take.fps(), self.config.fps)
    }

    /// Raw (unscaled, all columns) rows of a pose sequence, and its root start.
    fn raw_rows(&self, poses: &[Pose]) -> (Vec<Vec<f64>>, RootStart) {
        let positions: Vec<Vec3> = poses.iter().map(Pose::root_position).collect();
        let root_rot: Vec<Quat> = poses.iter().map(|p| p.rotations[0]).collect();
        let (root, start) = decompose(&positions, &root_rot);
        let mut exps: Vec<Vec<Vec3>> = self
            .selected
            .iter()
            .map(|&j| {
                poses
                    .iter()
                    .enumerate()
                    .map(|(t, p)| if j == 0 { root[t].local_rotation.to_expmap() } else { p.rotations[j].to_expmap() })
                    .collect()
            })
            .collect();
        exps.iter_mut().for_each(|e| unroll_expmaps(e));
        let rows = (0..poses.len())
            .map(|t| {
                let r = &root[t];
                let mut row = vec![r.height, r.velocity[0], r.velocity[1], r.yaw_rate];
                for e in &exps {
                    row.extend_from_slice(&e[t]);
                }
                row
            })
            .collect();
        (rows, start)
    }

    /// Features of a take (two clips when mirroring).
    pub fn transform(&self, take: &Bvh) -> Result<Vec<FeatureClip>, MotionError> {
        self.check_skeleton(take)?;
        Ok(self
            .prepared_poses(take)
            .into_iter()
            .enumerate()
            .map(|(k, poses)| {
                let (rows, start) = self.raw_rows(&poses);
                let data = rows
                    .iter()
                    .flat_map(|row| {
                        self.kept.iter().enumerate().map(move |(i, &c)| ((row[c] - self.mean[i]) / self.std[i]) as f32)
                    })
                    .collect();
                FeatureClip { frames: rows.len(), data, start, mirrored: k == 1 }
            })
            .collect())
    }

    /// The exact inverse: scaled features [frames, dim] → poses at the pipeline's rate.
    pub fn inverse(&self, data: &[f32], start: RootStart) -> Result<Vec<Pose>, MotionError> {
        let d = self.dim();
        if d == 0 || !data.len().is_multiple_of(d) {
            return Err(MotionError::Shape(format!("{} values do not make rows of {d} features", data.len())));
        }
        let mut root = Integrator::new(start);
        Ok(data
            .chunks_exact(d)
            .map(|row| {
                let (frame, joints) = self.decode_row(row);
                let (position, rotation) = root.step(&frame);
                self.pose(position, rotation, &joints)
            })
            .collect())
    }

    /// One row of scaled features → its root channels and the local rotations of the selected
    /// joints after the root. `row` holds [`dim`](Self::dim) values.
    pub fn decode_row(&self, row: &[f32]) -> (RootFrame, Vec<Quat>) {
        let mut raw = vec![0.0f64; self.columns.len()];
        for &(c, v) in &self.constants {
            raw[c] = v;
        }
        for (i, &c) in self.kept.iter().enumerate() {
            raw[c] = f64::from(row[i]) * self.std[i] + self.mean[i];
        }
        let exp = |k: usize| -> Quat {
            let b = ROOT_COLUMNS + 3 * k;
            Quat::from_expmap([raw[b], raw[b + 1], raw[b + 2]])
        };
        let frame = RootFrame { height: raw[0], velocity: [raw[1], raw[2]], yaw_rate: raw[3], local_rotation: exp(0) };
        (frame, (1..self.selected.len()).map(exp).collect())
    }

    /// The full pose of a decoded row with its root placed in the world.
    pub fn pose(&self, position: Vec3, rotation: Quat, joints: &[Quat]) -> Pose {
        let mut pose = Pose { translations: self.fill_translations.clone(), rotations: self.fill_rotations.clone() };
        pose.translations[0] = position;
        pose.rotations[0] = rotation;
        for (&j, q) in self.selected.iter().skip(1).zip(joints) {
            pose.rotations[j] = *q;
        }
        pose
    }

    /// Poses as a BVH at the pipeline's rate on the source hierarchy.
    pub fn to_bvh(&self, poses: &[Pose]) -> Bvh {
        Bvh::from_poses(self.skeleton.clone(), poses, 1.0 / self.config.fps)
    }

    /// Checks that every index points inside its array and every size agrees.
    pub fn validate(&self) -> Result<(), String> {
        let n = self.skeleton.len();
        let cols = self.columns.len();
        if n == 0 || self.skeleton.joints.first().is_some_and(|j| j.parent.is_some()) {
            return Err("the skeleton needs a root joint first".into());
        }
        if let Some((i, _)) = self.skeleton.joints.iter().enumerate().find(|(i, j)| j.parent.is_some_and(|p| p >= *i)) {
            return Err(format!("joint {i} has a parent after it"));
        }
        if self.selected.first() != Some(&0) || self.selected.iter().any(|&j| j >= n) {
            return Err(format!("selected joints {:?} must start at the root and lie below {n}", self.selected));
        }
        if cols != ROOT_COLUMNS + 3 * self.selected.len() {
            return Err(format!("{cols} columns for {} selected joints", self.selected.len()));
        }
        if self.kept.iter().any(|&c| c >= cols) || self.constants.iter().any(|&(c, _)| c >= cols) {
            return Err(format!("a kept or constant column is not below {cols}"));
        }
        if self.kept.len() != self.mean.len() || self.mean.len() != self.std.len() {
            return Err(format!(
                "{} kept columns, {} means, {} scales",
                self.kept.len(),
                self.mean.len(),
                self.std.len()
            ));
        }
        if self.std.iter().chain(&self.mean).any(|v| !v.is_finite()) || self.std.iter().any(|&s| s <= 0.0) {
            return Err("means and scales must be finite, scales positive".into());
        }
        if self.fill_rotations.len() != n
            || self.fill_translations.len() != n
            || self.mirror_map.len() != n
            || self.mirror_map.iter().any(|&m| m >= n)
        {
            return Err(format!("fill and mirror arrays must have one entry per joint ({n})"));
        }
        if !(self.config.fps > 0.0 && self.config.fps.is_finite()) {
            return Err(format!("frame rate {}", self.config.fps));
        }
        Ok(())
    }
}

fn select_joints(skeleton: &Skeleton, names: Option<&[String]>) -> Result<Vec<usize>, MotionError> {
    let mut selected = vec![0];
    match names {
        None => selected
            .extend((1..skeleton.len()).filter(|&i| skeleton.joints[i].channels.iter().any(|c| c.is_rotation()))),
        Some(names) => {
            for n in names {
                let i = skeleton.index(n).ok_or_else(|| MotionError::UnknownJoint(n.clone()))?;
                if i != 0 && !selected.contains(&i) {
                    selected.push(i);
                }
            }
            selected.sort_unstable();
        }
    }
    Ok(selected)
}
