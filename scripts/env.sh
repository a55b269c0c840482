# Sourced by the scripts: one persistent build folder for every build and test (builds are the
# scarce resource; CI reuses the session's build through it).
export CARGO_TARGET_DIR=${CARGO_TARGET_DIR:-/var/tmp/apex-target}
mkdir -p "$CARGO_TARGET_DIR"
