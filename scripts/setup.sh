#!/usr/bin/env bash
# One-step set-up on a fresh machine: creates .venv (Python 3.11), installs the pinned
# CPU build of torch, the project (editable) and the test and Blender extras (bpy 5.0.1 wheel).
# Idempotent: a second run only checks that the install matches pyproject.toml.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null 2>&1 || PY=python3
if ! "$PY" -c 'import sys; sys.exit(0 if sys.version_info[:2] == (3, 11) else 1)'; then
  echo "MeshRefine needs Python 3.11 (the bpy 5.0.1 wheel is built for it); found $("$PY" --version)" >&2
  exit 1
fi
[ -x .venv/bin/python ] || "$PY" -m venv .venv
stamp=.venv/.meshrefine-installed
want=$(sha256sum pyproject.toml scripts/setup.sh | sha256sum | cut -d' ' -f1)
if [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
  .venv/bin/python -m pip install -q --upgrade pip
  # torch first and pinned: an unpinned torch would pull a multi-GB CUDA build
  .venv/bin/python -m pip install -q "torch==2.13.0" "numpy>=1.26,<2"
  .venv/bin/python -m pip install -q -e ".[test,blender]"
  echo "$want" > "$stamp"
fi
