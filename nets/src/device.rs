use burn::tensor::Device;
use serde::{Deserialize, Serialize};

/// Where the networks run, chosen at run time (`--device cpu|gpu`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DeviceChoice {
    /// burn's `flex` CPU backend.
    #[default]
    Cpu,
    /// burn's Vulkan backend; needs the `gpu` cargo feature.
    Gpu,
}

#[derive(Debug, thiserror::Error)]
pub enum DeviceError {
    #[error(
        "--device gpu needs a build with the `gpu` feature: cargo build --release --features gpu"
    )]
    GpuNotBuilt,
}

/// The burn device for `choice`, without autodiff (call `.autodiff()` to train on it).
pub fn device(choice: DeviceChoice) -> Result<Device, DeviceError> {
    match choice {
        DeviceChoice::Cpu => Ok(Device::flex()),
        #[cfg(feature = "gpu")]
        DeviceChoice::Gpu => Ok(Device::vulkan(burn::tensor::DeviceKind::DefaultDevice)),
        #[cfg(not(feature = "gpu"))]
        DeviceChoice::Gpu => Err(DeviceError::GpuNotBuilt),
    }
}
