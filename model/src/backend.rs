//! Choosing a burn device by name, for binaries and tools (library code takes a `Device`).

use burn::tensor::Device;

use crate::error::{ModelError, Result};

/// Names accepted by [`device_by_name`].
pub const DEVICE_NAMES: &[&str] = &["flex", "wgpu"];

/// `flex` (pure-Rust CPU, always built) or `wgpu` (needs the `wgpu` feature).
pub fn device_by_name(name: &str) -> Result<Device> {
    match name {
        "flex" | "cpu" => Ok(Device::flex()),
        #[cfg(feature = "wgpu")]
        "wgpu" | "gpu" => Ok(Device::wgpu(Default::default())),
        #[cfg(not(feature = "wgpu"))]
        "wgpu" | "gpu" => {
            Err(ModelError::InvalidConfig("this build has no wgpu backend: rebuild with `--features wgpu`".into()))
        }
        other => Err(ModelError::InvalidConfig(format!("unknown device `{other}` (one of {DEVICE_NAMES:?})"))),
    }
}
