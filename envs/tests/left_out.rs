//! Makes a build without the `mujoco` feature say what it leaves out: its MuJoCo suites
//! (`envs/tests/mujoco_parity.rs`, `tests/tests/mujoco_envs.rs`) compile to nothing, so a green
//! `cargo test --workspace` would otherwise look like a run of them.

#[test]
#[cfg_attr(
    not(feature = "mujoco"),
    ignore = "MuJoCo suites left out: scripts/setup-mujoco, then build and test with --features apex/mujoco,apex-tests/mujoco (scripts/test does both)"
)]
fn mujoco_suites_are_built_and_mujoco_loads() {
    use apex_envs::registry::{Backend, ENTRIES};
    let mujoco = ENTRIES
        .iter()
        .filter(|e| matches!(e.backend, Backend::Mujoco));
    for e in mujoco {
        if let Err(err) = e.make() {
            panic!("{}: {err}", e.id);
        }
    }
}
