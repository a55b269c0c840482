//! The learning targets of the single-process mode: Pendulum-v1 to a mean evaluation return of
//! at least −250 within 15,000 env steps, fixed seed, with the embedded preset's small networks.

use apex_proto::{Algo, Mode};
use apex_run::{SingleRun, TrainConfig};
use std::sync::atomic::AtomicBool;

fn learns(name: &str, edit: impl FnOnce(&mut TrainConfig)) {
    let mut cfg = TrainConfig::preset("Pendulum-v1").unwrap();
    cfg.mode = Mode::Single;
    cfg.learner.seed = 1;
    edit(&mut cfg);
    let dir = tempfile::tempdir().unwrap();
    let mut run = SingleRun::new(cfg, dir.path()).unwrap();
    let summary = run.run(&AtomicBool::new(false)).unwrap();
    let best = summary.best_eval_return.unwrap();
    eprintln!(
        "{name}: best eval return {best:.1} after {} env steps, {} grad steps, {:.0} s",
        summary.env_steps, summary.grad_steps, summary.wall_s
    );
    // The whole schedule ran: nothing stopped it early.
    assert_eq!(summary.env_steps, 15_000);
    assert!(best >= -250.0, "{name}: best eval return {best:.1} < -250");
}

#[test]
fn sac_ofenet_densenet_learns_pendulum() {
    learns("SAC + OFENet + DenseNet", |_| {});
}

#[test]
fn td3_ofenet_densenet_learns_pendulum() {
    learns("TD3 + OFENet + DenseNet", |c| c.learner.algo = Algo::Td3);
}

#[test]
fn sac_without_ofenet_learns_pendulum() {
    learns("SAC without OFENet", |c| c.learner.use_ofenet = false);
}
