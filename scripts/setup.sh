#!/usr/bin/env bash
# Idempotent setup for a fresh Debian machine: system packages (Chromium for the browser tests, EGL/Mesa for
# offscreen MuJoCo rendering, GNU OpenMP for numba's thread-safe parallel layer), then a virtual environment at
# .venv with ttviz and its test and ray extras.
set -euo pipefail
cd "$(dirname "$0")/.."

apt_packages=(chromium libegl1 libgl1 libegl-mesa0 libgles2 libosmesa6 libgomp1)
missing=()
for p in "${apt_packages[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ]; then SUDO=""; else SUDO="sudo"; fi
  $SUDO apt-get update -q
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -q --no-install-recommends "${missing[@]}"
fi

PY=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q -e ".[test,ray]"
