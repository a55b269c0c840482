//! The cross-process tests, as one binary: each file is a module (`apex_mode`, `checkpoint`,
//! …), so CI links one executable of the whole stack instead of ten.

mod apex_mode;
mod checkpoint;
mod cli;
mod env_bridge;
mod fleet;
mod learning;
mod mujoco_envs;
mod multi_host;
mod prometheus;
mod remote_actors;
mod replay_memory;
mod replay_server;
mod segments;
mod stops;
