//! Choosing a burn device by name, for binaries and tools (library code takes a `Device`), and
//! seeded initialisation on it ([`seeded`]).

use burn::module::{Module, ModuleVisitor, Param};
use burn::tensor::{Device, Tensor};

use crate::error::{ModelError, Result};

/// Makes a module with burn's random generator seeded to `seed`, under one process-wide lock.
///
/// burn's CPU backend draws every random initial weight from one generator shared by the
/// whole process, and draws a parameter's values when it is first used, not when the module
/// is made. So a seed alone does not fix a network: another thread (a parallel test, a second
/// training run) may draw in between. Here the seeding, the module and every one of its
/// weights happen under one lock that every initialisation of the crate's networks takes
/// (this or [`unseeded`]): the weights are the seed's whatever else runs.
pub fn seeded<M: Module>(device: &Device, seed: u64, init: impl FnOnce() -> Result<M>) -> Result<M> {
    let _only_us = INIT.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
    device.seed(seed);
    materialised(init()?)
}

/// [`seeded`]'s lock without the seeding: the weights take burn's generator as it stands, and
/// never land inside a seeded initialisation.
pub fn unseeded<M: Module>(init: impl FnOnce() -> Result<M>) -> Result<M> {
    let _only_us = INIT.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
    materialised(init()?)
}

/// Held while the crate draws initial weights from burn's shared generator.
static INIT: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// `module` with every float weight drawn now.
fn materialised<M: Module>(module: M) -> Result<M> {
    struct Draw;
    impl ModuleVisitor for Draw {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            let _ = param.val();
        }
    }
    module.visit(&mut Draw);
    Ok(module)
}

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
