# Shared by scripts/demo and scripts/test-all: one target directory outside the clone, reused
# across clones (a cold build of zenoh + clarabel takes ~15 min on 2 cores).
if [ -z "${CARGO_TARGET_DIR:-}" ]; then
  if [ -d /work/target ]; then
    export CARGO_TARGET_DIR=/work/target
  else
    export CARGO_TARGET_DIR="$HOME/.cache/dmpc-fleet/target"
  fi
fi
mkdir -p "$CARGO_TARGET_DIR"
