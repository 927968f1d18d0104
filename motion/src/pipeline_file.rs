//! A [`MotionPipeline`]'s JSON file: ours as [`save`](MotionPipeline::save) writes it, or an
//! export of the authors' PyMO pipeline ([`PymoExport`]). Telling the two apart needs both
//! formats, so it sits above [`features`](crate::features) and [`pymo`](crate::pymo), which
//! then need nothing of each other's.

use std::path::Path;

use crate::error::{MAX_JSON_BYTES, MotionError, check_json_size};
use crate::features::MotionPipeline;
use crate::pymo::PymoExport;

impl MotionPipeline {
    /// Saves as JSON.
    pub fn save(&self, path: &Path) -> Result<(), MotionError> {
        let io = |reason: String| MotionError::Io { path: path.display().to_string(), reason };
        let json = serde_json::to_string(self).map_err(|e| io(e.to_string()))?;
        std::fs::write(path, json).map_err(|e| io(e.to_string()))
    }

    /// Loads what [`save`](Self::save) wrote, or an export of the authors' PyMO pipeline
    /// ([`PymoExport`], told apart by its `feature_columns`).
    pub fn load(path: &Path) -> Result<Self, MotionError> {
        let io = |reason: String| MotionError::Io { path: path.display().to_string(), reason };
        let size = std::fs::metadata(path).map_err(|e| io(e.to_string()))?.len();
        if size > MAX_JSON_BYTES as u64 {
            return Err(MotionError::TooLarge { what: "pipeline file", limit: MAX_JSON_BYTES, found: size as usize });
        }
        let text = std::fs::read_to_string(path).map_err(|e| io(e.to_string()))?;
        Self::from_json(&text).map_err(|e| io(e.to_string()))
    }

    /// [`load`](Self::load) from the JSON text itself (e.g. bytes embedded in a binary).
    /// Every index and size is checked, so a damaged file is an error, never a panic later.
    pub fn from_json(text: &str) -> Result<Self, MotionError> {
        let bad = |reason: String| MotionError::Shape(format!("pipeline file: {reason}"));
        check_json_size("pipeline file", text)?;
        let value: serde_json::Value = serde_json::from_str(text).map_err(|e| bad(e.to_string()))?;
        if value.get("feature_columns").is_some() {
            let export: PymoExport = serde_json::from_value(value).map_err(|e| bad(e.to_string()))?;
            let pipe = Self::from_pymo(&export)?;
            pipe.validate().map_err(bad)?;
            return Ok(pipe);
        }
        let pipe: Self = serde_json::from_value(value).map_err(|e| bad(e.to_string()))?;
        pipe.validate().map_err(bad)?;
        Ok(pipe)
    }
}
