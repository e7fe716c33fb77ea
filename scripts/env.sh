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

# System packages the build needs (plotters draws text through fontconfig); installed only when
# missing, so a set-up machine is not touched.
ensure_system_packages() {
  local missing=()
  for p in pkg-config libfontconfig1-dev fonts-dejavu-core; do
    dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p")
  done
  if [ ${#missing[@]} -gt 0 ]; then
    echo "installing ${missing[*]}"
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}"
  fi
}
