//! The authors' fitted PyMO pipeline (`data_pipe_20fps.sav`) and motion scaler
//! (`output_scaler.sav`), as `tools/export_released.py` exports them, rebuilt as a
//! [`MotionPipeline`] so that their checkpoints decode through our inverse (spec §e.2, step 9).
//!
//! The export carries what the inverse needs and nothing PyMO-specific: the skeleton as a BVH
//! header with one frame (the values PyMO re-inserts for joints it did not select), the feature
//! column names in the network's order, the removed constant columns and the scaler.

use serde::{Deserialize, Serialize};

use crate::bvh::Bvh;
use crate::error::MotionError;
use crate::features::{MotionPipeline, PipelineConfig};

/// What the export script writes (`<checkpoint>.pymo.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PymoExport {
    /// Frame rate of the features (20 for every released model).
    pub fps: f64,
    /// Whether the training data was mirrored (informational; the inverse does not depend on it).
    #[serde(default)]
    pub mirror: bool,
    /// BVH text of the source hierarchy with (at least) one frame: the fill pose.
    pub hierarchy: String,
    /// Names of the network's channels, in order (PyMO's Numpyfier columns).
    pub feature_columns: Vec<String>,
    /// Columns the ConstantsRemover dropped, with their values.
    pub constants: Vec<(String, f64)>,
    /// StandardScaler `mean_`, one per feature column.
    pub scaler_mean: Vec<f64>,
    /// StandardScaler `scale_`, one per feature column.
    pub scaler_scale: Vec<f64>,
}

/// Constant root columns that our layout does not carry: the root's local X/Z after the
/// heading decomposition (≈ 0 by construction, spec §e.2 step 5).
fn is_dropped_root_offset(name: &str, root: &str) -> bool {
    name == format!("{root}_Xposition") || name == format!("{root}_Zposition")
}

impl MotionPipeline {
    /// Rebuilds a pipeline from the export. Every feature or constant column must name a
    /// column of our layout (root height, heading-frame velocity and yaw rate, then three
    /// exp-map components per selected joint), and every column of the layout must be one of
    /// the two; anything else is a [`MotionError::Shape`] naming the column.
    pub fn from_pymo(export: &PymoExport) -> Result<Self, MotionError> {
        let bvh = Bvh::parse(&export.hierarchy)?;
        let skeleton = bvh.skeleton.clone();
        let Some(root) = skeleton.joints.first().map(|j| j.name.clone()) else {
            return Err(MotionError::Empty("exported hierarchy has no joint".into()));
        };
        let d = export.feature_columns.len();
        if export.scaler_mean.len() != d || export.scaler_scale.len() != d {
            return Err(MotionError::Shape(format!(
                "{d} feature columns but a scaler of {} means and {} scales",
                export.scaler_mean.len(),
                export.scaler_scale.len()
            )));
        }
        if let Some(bad) = export.scaler_scale.iter().position(|s| !s.is_finite() || *s <= 0.0) {
            return Err(MotionError::Shape(format!(
                "scale of `{}` is {}",
                export.feature_columns[bad], export.scaler_scale[bad]
            )));
        }
        let named = export.feature_columns.iter().chain(export.constants.iter().map(|(n, _)| n));
        let mut selected: Vec<usize> = Vec::new();
        for name in named {
            let Some(joint) = ["_alpha", "_beta", "_gamma"].iter().find_map(|s| name.strip_suffix(s)) else { continue };
            let j = skeleton
                .index(joint)
                .ok_or_else(|| MotionError::Shape(format!("column `{name}` names no joint of the hierarchy")))?;
            if !selected.contains(&j) {
                selected.push(j);
            }
        }
        selected.sort_unstable();
        if selected.first() != Some(&0) {
            selected.insert(0, 0);
        }
        let selected_names: Vec<String> = selected.iter().map(|&j| skeleton.joints[j].name.clone()).collect();
        let config = PipelineConfig {
            fps: export.fps,
            mirror: export.mirror,
            joints: Some(selected_names),
            constant_eps: PipelineConfig::default().constant_eps,
        };
        let mut pipe = MotionPipeline::layout(config, skeleton)?;
        let index = |name: &str| pipe.columns.iter().position(|c| c == name);
        let mut kept = Vec::with_capacity(d);
        for name in &export.feature_columns {
            kept.push(index(name).ok_or_else(|| {
                MotionError::Shape(format!("feature column `{name}` is not in the pipeline's layout"))
            })?);
        }
        let mut constants = Vec::new();
        for (name, value) in &export.constants {
            match index(name) {
                Some(c) => constants.push((c, *value)),
                None if is_dropped_root_offset(name, &root) => {
                    if value.abs() > 1e-3 {
                        log::warn!(
                            "constant root offset `{name}` = {value} is dropped (the inverse keeps the root on its integrated path)"
                        );
                    }
                }
                None => {
                    return Err(MotionError::Shape(format!(
                        "constant column `{name}` is not in the pipeline's layout"
                    )));
                }
            }
        }
        if let Some(c) = (0..pipe.columns.len()).find(|c| !kept.contains(c) && !constants.iter().any(|(k, _)| k == c)) {
            return Err(MotionError::Shape(format!(
                "column `{}` is neither a feature nor a constant",
                pipe.columns[c]
            )));
        }
        let fill = bvh.frames.first().map(|_| bvh.pose(0)).unwrap_or_else(|| pipe.skeleton.rest_pose());
        pipe.kept = kept;
        pipe.constants = constants;
        pipe.mean = export.scaler_mean.clone();
        pipe.std = export.scaler_scale.clone();
        pipe.fill_rotations = fill.rotations;
        pipe.fill_translations = fill.translations;
        Ok(pipe)
    }

    /// The export of this pipeline (what the script would write for it), with `fill` as the
    /// hierarchy's frame. Lets a pipeline fitted here be checked against [`from_pymo`](Self::from_pymo).
    pub fn to_pymo(&self) -> PymoExport {
        let fill = crate::skeleton::Pose {
            rotations: self.fill_rotations.clone(),
            translations: self.fill_translations.clone(),
        };
        let bvh = Bvh::from_poses(self.skeleton.clone(), &[fill], 1.0 / self.config.fps);
        PymoExport {
            fps: self.config.fps,
            mirror: self.config.mirror,
            hierarchy: bvh.to_text(),
            feature_columns: self.feature_names().iter().map(|s| (*s).to_owned()).collect(),
            constants: self.constants.iter().map(|&(c, v)| (self.columns[c].clone(), v)).collect(),
            scaler_mean: self.mean.clone(),
            scaler_scale: self.std.clone(),
        }
    }
}
