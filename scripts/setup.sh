#!/usr/bin/env bash
# Set up ms_visavoid on a fresh Debian/Ubuntu machine:
#   1. a virtual environment in .venv/ with the package and its dev extra;
#   2. a CPU build of torch first when no NVIDIA GPU is present;
#   3. a working Vulkan device for SAPIEN's renderer: probe, and only if the
#      probe fails install Mesa's lavapipe >= 24.3 (Debian 12: bookworm-backports).
# Idempotent: re-running it skips what is already done.
set -euo pipefail
cd "$(dirname "$0")/.."

PYTHON=${PYTHON:-python3}
VENV=.venv

if [ ! -x "$VENV/bin/python" ]; then
  echo "[setup] creating $VENV with $($PYTHON --version)"
  "$PYTHON" -m venv "$VENV"
fi
PY="$VENV/bin/python"
"$PY" -m pip install -q --upgrade pip

if ! "$PY" -c "import torch" 2>/dev/null; then
  if command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi -L >/dev/null 2>&1; then
    echo "[setup] NVIDIA GPU found: installing the default (CUDA) torch build"
    "$PY" -m pip install -q "torch>=2.3"
  else
    echo "[setup] no GPU: installing the CPU build of torch first"
    "$PY" -m pip install -q "torch==2.13.0" || "$PY" -m pip install -q torch --index-url https://download.pytorch.org/whl/cpu
  fi
fi

echo "[setup] installing ms_visavoid with the dev extra (editable)"
"$PY" -m pip install -q -e ".[dev]"

probe() { "$PY" -W ignore::RuntimeWarning -m ms_visavoid.task.render_check --quiet 2>/dev/null; }

if probe; then
  echo "[setup] SAPIEN renderer works"
  exit 0
fi

echo "[setup] SAPIEN cannot find a Vulkan device; installing Mesa's lavapipe (CPU Vulkan)"
SUDO=""
if [ "$(id -u)" -ne 0 ]; then
  if command -v sudo >/dev/null 2>&1 && sudo -n true 2>/dev/null; then
    SUDO="sudo"
  else
    cat >&2 <<'MSG'
[setup] ERROR: no working Vulkan device for SAPIEN and no root to install one.
        Ask an administrator to install Mesa's Vulkan drivers, version >= 24.3:
          Debian 12:  add 'bookworm-backports' to apt's sources, then
                      apt-get install -t bookworm-backports mesa-vulkan-drivers
          Debian 13 / Ubuntu 24.10+:  apt-get install mesa-vulkan-drivers
        then re-run scripts/setup.sh. obs_mode="state" works without a renderer.
MSG
    exit 1
  fi
fi

. /etc/os-release
case "${ID:-}:${VERSION_CODENAME:-}" in
  debian:bookworm)
    if ! grep -rqs "bookworm-backports" /etc/apt/sources.list /etc/apt/sources.list.d/; then
      # the mirror of the existing bookworm entry (one-line or deb822 format)
      mirror=$( (grep -rhoE 'https?://[^ ]+/debian/?( |$)' /etc/apt/sources.list /etc/apt/sources.list.d/ 2>/dev/null || true) \
        | grep -v security | head -n1 | tr -d ' ') || true
      mirror=${mirror:-http://deb.debian.org/debian}
      echo "[setup] adding bookworm-backports from $mirror"
      echo "deb $mirror bookworm-backports main" | $SUDO tee /etc/apt/sources.list.d/bookworm-backports.list >/dev/null
    fi
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq -t bookworm-backports mesa-vulkan-drivers libvulkan1
    ;;
  debian:*|ubuntu:*)
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq mesa-vulkan-drivers libvulkan1
    ;;
  *)
    cat >&2 <<MSG
[setup] ERROR: unknown system '${PRETTY_NAME:-unknown}': cannot install a Vulkan driver automatically.
        Install Mesa's Vulkan drivers (lavapipe), version >= 24.3, with your package manager,
        then re-run scripts/setup.sh. obs_mode="state" works without a renderer.
MSG
    exit 1
    ;;
esac

if probe; then
  echo "[setup] SAPIEN renderer works (Mesa lavapipe)"
else
  echo "[setup] ERROR: the renderer still fails after installing Mesa; see: $PY -m ms_visavoid.task.render_check" >&2
  exit 1
fi
