//! Assembling a run, above the roles: the whole run config and its presets ([`config`]), the
//! run directory ([`run_dir`]), the single-process mode wired from the learner's loop and the
//! actors' collector ([`single`]), and the launcher of the distributed mode, which starts and
//! supervises the `apex-replay`, `apex-learner` and `apex-actor` processes ([`launch`]).
//! Both modes are assembled here from the same parts; no role crate depends on another.

pub mod config;
pub mod launch;
pub mod restarts;
pub mod run_dir;
pub mod single;

pub use config::{TrainConfig, resolve};
pub use run_dir::RunError;
pub use single::SingleRun;
