#!/usr/bin/env bash
# One entry point that does its own set-up: ./run.sh demo [args] | ./run.sh test [pytest args] | ./run.sh setup
# Creates or reuses .venv, installs the pinned dependencies and the package, and installs the
# Debian packages needed for headless EGL rendering when they are missing.
set -euo pipefail
cd "$(dirname "$0")"
ROOT=$(pwd)
VENV=${SYMNET_VENV:-$ROOT/.venv}

ensure_debian() {
  local missing=()
  for p in libegl1 libegl-mesa0 libgl1-mesa-dri; do
    dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p")
  done
  if [ ${#missing[@]} -gt 0 ]; then
    echo "[setup] installing Debian packages: ${missing[*]}"
    local SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO=sudo
    $SUDO apt-get update -qq && $SUDO apt-get install -y -qq "${missing[@]}"
  fi
}

ensure_venv() {
  local stamp="$VENV/.symnet-installed"
  local want
  want=$(cat requirements-pinned.txt pyproject.toml | sha1sum | cut -d' ' -f1)
  if [ ! -x "$VENV/bin/python" ]; then
    echo "[setup] creating virtual environment $VENV"
    python3 -m venv "$VENV"
  fi
  if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
    echo "[setup] installing pinned dependencies (torch from the local wheels takes about a minute)"
    "$VENV/bin/pip" install -q -r requirements-pinned.txt
    "$VENV/bin/pip" install -q --no-deps -e .
    echo "$want" > "$stamp"
  else
    # the package is installed editable: source changes need nothing
    :
  fi
}

cmd=${1:-help}; shift || true
case "$cmd" in
  setup) ensure_debian; ensure_venv ;;
  demo) ensure_debian; ensure_venv; exec "$VENV/bin/symnet" demo "$@" ;;
  test)
    ensure_debian; ensure_venv
    "$VENV/bin/ruff" check src tests benchmarks
    exec "$VENV/bin/python" -m pytest -q "$@" ;;
  symnet) ensure_debian; ensure_venv; exec "$VENV/bin/symnet" "$@" ;;
  *) echo "usage: ./run.sh demo [--out DIR] [--minutes M] | ./run.sh test [pytest args] | ./run.sh symnet CMD ..."; exit 2 ;;
esac
