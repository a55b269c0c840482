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
# What the cores did between two marks, from /proc/stat. `steal` is time the hypervisor gave this
# VM's cores to another guest: cloud instances of one CPU model differ in speed (issue 12), and the
# benchmarks print it beside their figures so that a slow machine shows why, or that it is not that.
cpu_mark() { awk '/^cpu /{print $2, $3, $4, $5, $6, $7, $8, $9}' /proc/stat; }
cpu_since() {
  awk -v m="$1" '/^cpu /{split(m, b, " "); t = 0; for (i = 2; i <= 9; i++) { d[i] = $i - b[i - 1]; t += d[i] }
    if (t <= 0) t = 1
    printf "busy %.1f %%, steal %.1f %%, iowait %.1f %%\n", 100 * (d[2] + d[3] + d[4] + d[7] + d[8]) / t, 100 * d[9] / t, 100 * d[6] / t }' /proc/stat
}
