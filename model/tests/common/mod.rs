//! Helpers shared by the fixture tests.
#![allow(dead_code)]

use std::path::PathBuf;

use burn::tensor::{Device, Tensor};

/// Folder named by `var`, else `<repo>/../shared/fixtures/<sub>`.
pub fn fixture_dir(var: &str, sub: &str) -> PathBuf {
    match std::env::var_os(var) {
        Some(p) => PathBuf::from(p),
        None => PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/fixtures").join(sub),
    }
}

/// The CPU device every test uses.
pub fn device() -> Device {
    Device::flex()
}

/// Max |a − b| over two equally long slices; NaN when either holds a NaN anywhere (so every
/// `d <= tol` and `d > tol` fails on it: `f32::max` would drop a NaN and report 0).
pub fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len(), "length mismatch");
    worst(a.iter().zip(b).map(|(x, y)| (x - y).abs()))
}

/// The largest of `values`, NaN if any is NaN, 0 for none.
pub fn worst(values: impl IntoIterator<Item = f32>) -> f32 {
    values.into_iter().fold(0.0, |m, v| if m.is_nan() || v.is_nan() { f32::NAN } else { m.max(v) })
}

/// A tensor's values as f32.
pub fn values<const D: usize>(t: &Tensor<D>) -> Vec<f32> {
    t.to_data().convert::<f32>().try_to_vec::<f32>().expect("f32 data")
}
