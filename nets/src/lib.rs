//! The networks of the method, defined once and used by the learner (training, on an autodiff
//! device) and by actors (inference, through [`Policy`]).
//!
//! - [`Torso`]: the hidden layers in one of four connectivities, MLP-DenseNet among them.
//! - [`Ofenet`]: `phi_s`, `phi_sa` and the linear head of the auxiliary task (thesis §2.3).
//! - [`Actor`] (tanh-Gaussian for SAC, deterministic for TD3) and [`TwinCritic`].
//! - [`dense`]: the fused `σ(x W + b)` every layer above runs through.
//! - [`polyak`]: target-network tracking; [`Policy`]: batched inference from `f32` slices.
//! - [`keep_freed_memory`]: the heap setting a training process runs its updates with.
//!
//! Linear weights are stored `[in, out]` (burn's row layout), so a `safetensors` checkpoint holds
//! `x @ W + b` weights, the transpose of `torch.nn.Linear.weight`.

mod activation;
mod actor;
mod critic;
mod dense;
mod device;
mod heap;
mod ofenet;
mod policy;
mod polyak;
mod tensor;
mod torso;

pub use activation::Activation;
pub use actor::{Actor, ActorKind, LOG_STD_MAX, LOG_STD_MIN};
pub use critic::TwinCritic;
pub use dense::{PARALLEL_MACS, activate, dense, dense_bn, multiply_adds};
pub use device::{DeviceChoice, DeviceError, device};
pub use heap::keep_freed_memory;
pub use ofenet::{Ofenet, OfenetConfig};
pub use policy::{Policy, PolicyError, PolicySpec};
pub use polyak::{polyak, stable_ids};
pub use tensor::{PARALLEL_CHUNK, from_rows, to_vec, update_values, with_values};
pub use torso::{Arch, Torso, TorsoConfig};

pub use burn;
