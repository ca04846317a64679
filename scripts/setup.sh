#!/usr/bin/env bash
# One-command setup, idempotent: system packages, the project venv, the Rust extension.
# A second run that finds everything in place finishes in seconds.
# SETUP_FORCE_SYSTEM=1 reruns the system-package step even when it looks satisfied.
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$(pwd)
VENV="$ROOT/.venv"
STAMP_DIR="$VENV/.stamps"
PY=${PYTHON:-python3}

log() { printf '[setup] %s\n' "$*"; }

need_root() {
  if [ "$(id -u)" -ne 0 ]; then
    if command -v sudo >/dev/null; then sudo "$@"; else
      echo "[setup] error: '$*' needs root (run make setup as root or install sudo)" >&2; exit 1; fi
  else "$@"; fi
}

# --- 1. System packages: software Vulkan (Mesa >= 24.3, from bookworm-backports) -------
mesa_ok() {
  local v
  v=$(dpkg-query -W -f='${Version}' mesa-vulkan-drivers 2>/dev/null || true)
  [ -n "$v" ] && dpkg --compare-versions "$v" ge 24.3 && dpkg-query -W libvulkan1 >/dev/null 2>&1
}
if mesa_ok && [ -z "${SETUP_FORCE_SYSTEM:-}" ]; then
  log "system: mesa-vulkan-drivers $(dpkg-query -W -f='${Version}' mesa-vulkan-drivers) ok"
else
  log "system: installing software Vulkan (mesa-vulkan-drivers from bookworm-backports, libvulkan1)"
  BP=/etc/apt/sources.list.d/bookworm-backports.sources
  if [ ! -f "$BP" ]; then
    # Reuse the mirror this machine already uses for bookworm: no host is named here.
    URI=$(awk '/^URIs:/ {print $2; exit}' /etc/apt/sources.list.d/debian.sources 2>/dev/null || true)
    if [ -z "$URI" ]; then
      URI=$(awk '$1=="deb" && $3 ~ /^bookworm$/ {print $2; exit}' /etc/apt/sources.list 2>/dev/null || true)
    fi
    [ -n "$URI" ] || { echo "[setup] error: cannot find the Debian mirror in apt's sources; add bookworm-backports yourself" >&2; exit 1; }
    need_root tee "$BP" >/dev/null <<SRC
Types: deb
URIs: $URI
Suites: bookworm-backports
Components: main
Signed-By: /usr/share/keyrings/debian-archive-keyring.gpg
SRC
  fi
  need_root apt-get update -qq
  need_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq -t bookworm-backports mesa-vulkan-drivers
  need_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libvulkan1
  mesa_ok || { echo "[setup] error: mesa-vulkan-drivers >= 24.3 did not install" >&2; exit 1; }
fi

# --- 2. The project virtual environment with pinned packages ---------------------------
if [ ! -x "$VENV/bin/python" ]; then
  log "venv: creating $VENV"
  "$PY" -m venv "$VENV"
fi
mkdir -p "$STAMP_DIR"
REQ_HASH=$(cat requirements.lock pyproject.toml | sha256sum | cut -c1-16)
if [ "$(cat "$STAMP_DIR/requirements" 2>/dev/null)" != "$REQ_HASH" ]; then
  log "venv: installing pinned packages (requirements.lock; first time ~3 min, ~6.6 GB)"
  "$VENV/bin/pip" install -q --upgrade pip
  "$VENV/bin/pip" install -q -r requirements.lock
  echo "$REQ_HASH" > "$STAMP_DIR/requirements"
else
  log "venv: pinned packages ok"
fi

# --- 3. The Rust extension (release, against the venv's torch) and the harness command --
export PATH="$VENV/bin:$PATH" VIRTUAL_ENV="$VENV" LIBTORCH_USE_PYTORCH=1
SRC_HASH=$( (find policy -type f \( -name '*.rs' -o -name 'Cargo.toml' \) | sort | xargs cat; cat Cargo.toml Cargo.lock pyproject.toml 2>/dev/null; find harness tasks -name '*.py' | sort) | sha256sum | cut -c1-16)
if [ "$(cat "$STAMP_DIR/extension" 2>/dev/null)" != "$SRC_HASH" ] || ! "$VENV/bin/python" -c "import harness, tasks, chained_policy" 2>/dev/null; then
  log "extension: building the policy module (release; first build ~5 min)"
  maturin develop --release -q
  echo "$SRC_HASH" > "$STAMP_DIR/extension"
else
  log "extension: policy module up to date"
fi
# the policy server (docs/POLICY_PROTOCOL.md): cargo rebuilds it only when a source changed
if ! cargo build --release -q --bin policy-server --manifest-path policy/Cargo.toml; then
  echo "[setup] error: building target/release/policy-server failed (see above)" >&2; exit 1
fi
log "policy server: target/release/policy-server"
[ -x "$VENV/bin/harness" ] || { echo "[setup] error: .venv/bin/harness missing after install" >&2; exit 1; }
log "done (run .venv/bin/harness doctor to check every component)"
