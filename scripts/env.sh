# Sourced by the scripts: one persistent build folder for every build and test (builds are the
# scarce resource; CI reuses the session's build through it), and the MuJoCo library that
# scripts/setup-mujoco installs, for the `mujoco` feature every script builds with.
export CARGO_TARGET_DIR=${CARGO_TARGET_DIR:-/var/tmp/apex-target}
mkdir -p "$CARGO_TARGET_DIR"
export APEX_MUJOCO_HOME=${APEX_MUJOCO_HOME:-/var/tmp/apex-mujoco}
export MUJOCO_DYNAMIC_LINK_DIR=$APEX_MUJOCO_HOME/lib
export LD_LIBRARY_PATH=$APEX_MUJOCO_HOME/lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}
# The same features in every build and test command, so none rebuilds what another built.
APEX_FEATURES=(--features apex/mujoco,apex-tests/mujoco)
# Idempotent: fetches only what the cache lacks.
"$(dirname "${BASH_SOURCE[0]}")/setup-mujoco" >/dev/null
