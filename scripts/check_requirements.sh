#!/usr/bin/env bash
# The add-on installer's own pip command (addon/deps.py:pip_command, from pyproject.toml's list) as a
# dry run, wheels only, for each Python that Blender bundles: 3.11 (Blender 4.2-5.0, numpy 1.26) and
# 3.13 (Blender 5.1+, numpy 2). Prints what pip would install (torch, numpy, numba ... with the wheel
# file names) and exits non-zero if either does not resolve.
#   bash scripts/check_requirements.sh [CPU|CUDA]     (default CPU: needs download.pytorch.org, or a
#       local +cpu wheel in pip's find-links; CUDA resolves against PyPI alone, pip's own configuration
#       ignored, so a local CPU wheel cannot stand in for PyPI's CUDA build)
# Interpreters: $PYTHON311 / $PYTHON313, else python3.11 / python3.13 on PATH, else pyenv's.
set -euo pipefail
cd "$(dirname "$0")/.."
flavour=${1:-CPU}
find_python() {  # $1 = 3.11 | 3.13
  local var="PYTHON${1/./}"
  for cand in "${!var:-}" "python$1" "$(ls -d "${PYENV_ROOT:-$HOME/.pyenv}"/versions/"$1".*/bin/python 2>/dev/null | tail -1)"; do
    if [ -n "$cand" ] && "$cand" -c 'import sys; sys.exit(0 if "%d.%d" % sys.version_info[:2] == "'"$1"'" else 1)' 2>/dev/null; then
      echo "$cand"; return 0
    fi
  done
  echo "no Python $1 found: set $var" >&2; return 1
}
status=0
if [ "$flavour" = CUDA ]; then export PIP_CONFIG_FILE=/dev/null; unset PIP_FIND_LINKS PIP_EXTRA_INDEX_URL PIP_INDEX_URL PIP_CONSTRAINT; fi
for v in 3.11 3.13; do
  py=$(find_python "$v")
  report=$(mktemp)
  # the command the add-on runs, with --dry-run and a report added (addon/deps.py is bpy-free)
  mapfile -t cmd < <("$py" -c "
import sys; sys.path.insert(0, '.')
from addon import deps
print('\n'.join(deps.pip_command(sys.executable, '/tmp/meshrefine-dry-target', flavour='$flavour')))")
  echo "== Python $v ($py), $flavour: ${cmd[*]:1}"
  # --retries 0: where PyTorch's index is unreachable (as here), pip's find-links may still hold the wheel
  "${cmd[@]:0:4}" --dry-run --ignore-installed --quiet --retries 0 --timeout 10 --report "$report" "${cmd[@]:4}" 2>&1 |
    grep -v -e "is ignored: it is neither" -e "Retrying" -e "NewConnectionError" || true
  if [ -s "$report" ]; then
    "$py" -c "
import json, sys
d = json.load(open('$report'))
names = {i['metadata']['name'].lower(): i for i in d['install']}
print(f\"  resolves: {len(names)} packages, all wheels: {all(i['download_info']['url'].endswith('.whl') for i in d['install'])}\")
for n in ('torch', 'numpy', 'numba', 'scipy', 'xatlas', 'fast_simplification', 'diffusers', 'transformers'):
    i = names.get(n)
    print(f\"  {n} {i['metadata']['version']}: {i['download_info']['url'].rsplit('/', 1)[-1]}\" if i else f'  {n}: MISSING')
cuda = sorted(n for n in names if n.startswith(('nvidia', 'cuda')))
print(f'  CUDA packages: {len(cuda)}' + (f' ({cuda[0]} ...)' if cuda else ''))
"
  else
    echo "  does NOT resolve"; status=1
  fi
  rm -f "$report"
done
exit $status
