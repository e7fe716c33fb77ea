# Shared by scripts/demo and scripts/test-all: one per-user target directory outside the clone,
# reused across clones (a cold build of zenoh + rerun + clarabel takes ~25 min on 2 cores).
# CARGO_TARGET_DIR, when set, wins.
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/dmpc-fleet/target}"
mkdir -p "$CARGO_TARGET_DIR"

# System packages the build needs (plotters draws text through fontconfig); installed only when
# missing, so a set-up machine is not touched.
ensure_system_packages() {
  local missing=()
  for p in pkg-config libfontconfig1-dev fonts-dejavu-core openssl; do
    dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p")
  done
  if [ ${#missing[@]} -gt 0 ]; then
    echo "installing ${missing[*]}"
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}"
  fi
}
