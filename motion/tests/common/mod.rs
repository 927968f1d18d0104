//! Helpers shared by the motion tests.
#![allow(dead_code)]

use std::path::PathBuf;

/// `<repo>/../shared/assets/motion`.
pub fn shared_motion_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/assets/motion")
}

/// BVH files in a folder, sorted.
pub fn bvh_files_in(dir: &std::path::Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .map(|rd| {
            rd.filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.extension().is_some_and(|e| e.eq_ignore_ascii_case("bvh")))
                .collect()
        })
        .unwrap_or_default();
    v.sort();
    v
}

/// File units per metre of a take, taking its rest-pose height as 1.7 m.
pub fn units_per_metre(bvh: &persona_gestor_motion::Bvh) -> f64 {
    bvh.skeleton.rest_height() / 1.7
}

/// `max` that keeps a NaN (for folds: a NaN anywhere makes the result NaN, which fails every
/// bound; `f64::max` would drop it).
pub fn nan_max(a: f64, b: f64) -> f64 {
    if a.is_nan() || b.is_nan() { f64::NAN } else { a.max(b) }
}
