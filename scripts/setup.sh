#!/usr/bin/env bash
# Creates .venv with Python 3.11 and installs vimajax with its test extras, from PyPI alone.
# Debian packages: libosmesa6 / libegl1 for headless CPU rendering with mujoco.Renderer.
set -euo pipefail
cd "$(dirname "$0")/.."
if command -v apt-get >/dev/null && [ "$(id -u)" = 0 ]; then
  if ! dpkg -s libosmesa6 libegl1 libgl1 >/dev/null 2>&1; then
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libosmesa6 libegl1 libgl1 >/dev/null
  fi
fi
PY=${PYTHON:-python3.11}
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/pip install -q --upgrade pip >/dev/null
.venv/bin/pip install -q -e '.[test]'
