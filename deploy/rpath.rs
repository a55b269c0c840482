//! The build script of the crates whose binaries may link MuJoCo (`apex`, `apex-actor`,
//! `apex-learner`): where those binaries look for `libmujoco.so` without `LD_LIBRARY_PATH`.
//!
//! - `$ORIGIN/../lib`: a bundle's own copy (`scripts/bundle DIR` puts the binaries in
//!   `DIR/bin` and the library in `DIR/lib`), so the bundle runs wherever it is copied;
//! - the folder it was linked from (`MUJOCO_DYNAMIC_LINK_DIR`, which `scripts/env.sh` sets),
//!   so a binary built here runs here as it is.
//!
//! Only the package's binaries get these: no dependency is rebuilt for them.

fn main() {
    println!("cargo:rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    let mut path = String::from("$ORIGIN/../lib");
    if let Some(dir) = std::env::var_os("MUJOCO_DYNAMIC_LINK_DIR") {
        path = format!("{path}:{}", dir.to_string_lossy());
    }
    if std::env::var("CARGO_CFG_TARGET_OS").as_deref() == Ok("linux") {
        println!("cargo:rustc-link-arg-bins=-Wl,-rpath,{path}");
    }
}
