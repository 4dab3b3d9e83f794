#!/usr/bin/env bash
# The add-on's tests on the bpy wheels of several Blender releases, each in its own cached venv,
# then a results table (Markdown).
#
#   bash scripts/test_blender_versions.sh                 # 4.2, 4.5, 5.0 and 5.2
#   bash scripts/test_blender_versions.sh 5.2             # a subset: any of 4.2 4.5 5.0 5.2
#   bash scripts/test_blender_versions.sh 4.2 5.0 -- -x -k render   # after --: arguments for pytest
#   bash scripts/test_blender_versions.sh --rebuild 5.2   # recreate the venvs from scratch
#   bash scripts/test_blender_versions.sh --setup-only    # only create/check the venvs
#
# Venvs: $MESHREFINE_VENVS/bpy-<bpy version>/ (default .venvs/ in the checkout); each holds a stamp
# (a hash of pyproject.toml, this script's install recipe and the versions) and is reused while the
# stamp matches; pip's output goes to bpy-<bpy version>.install.log beside it.
# Results: $MESHREFINE_VENVS/results/<key>.xml (JUnit XML) and <key>.json, and table.md.
# Interpreters: $PYTHON311 / $PYTHON313 (or PYTHON3XX for another minor), else python3.X on PATH,
# else pyenv's versions folder ($PYENV_ROOT/versions/3.X.*), else /usr/bin, /usr/local/bin.
#
# Each leg runs what `python -m pytest -q -m blender` runs plus the add-on's bpy-free unit tests
# (tests/test_addon_units.py is not marked blender): scripts/blender_matrix_select.py selects them.
set -uo pipefail
cd "$(dirname "$0")/.."
ROOT=$(pwd)

# key → bpy wheel version and Python minor version (what that Blender release bundles)
declare -A BPY=([4.2]=4.2.23 [4.5]=4.5.18 [5.0]=5.0.1 [5.2]=5.2.3)
declare -A PYV=([4.2]=3.11 [4.5]=3.11 [5.0]=3.11 [5.2]=3.13)
ALL=(4.2 4.5 5.0 5.2)
TORCH="torch==2.13.0" # installed first and pinned: an unpinned torch pulls a multi-GB CUDA build

VENVS=${MESHREFINE_VENVS:-$ROOT/.venvs}
RESULTS=$VENVS/results

usage() { sed -n '2,19p' "$0" | sed 's/^# \{0,1\}//'; }

rebuild=0
setup_only=0
versions=()
pytest_args=()
while [ $# -gt 0 ]; do
  case $1 in
    --rebuild) rebuild=1 ;;
    --setup-only) setup_only=1 ;;
    -h | --help) usage; exit 0 ;;
    --) shift; pytest_args=("$@"); break ;;
    *)
      if [ -z "${BPY[$1]+x}" ]; then
        echo "unknown Blender version '$1' (known: ${ALL[*]})" >&2
        exit 2
      fi
      versions+=("$1") ;;
  esac
  shift
done
[ ${#versions[@]} -gt 0 ] || versions=("${ALL[@]}")

# ---------------------------------------------------------------------------- interpreters
is_minor() { # is_minor PYTHON 3.X: runs and is that minor version
  "$1" -c "import sys; sys.exit(0 if '%d.%d' % sys.version_info[:2] == '$2' else 1)" >/dev/null 2>&1
}

find_python() { # find_python 3.X → prints the interpreter's path, or fails
  local minor=$1 var="PYTHON${1/./}" cand
  if [ -n "${!var:-}" ]; then
    if is_minor "${!var}" "$minor"; then echo "${!var}"; return 0; fi
    echo "\$$var=${!var} is not a working Python $minor" >&2
    return 1
  fi
  # python3.X on PATH (a pyenv shim exists for every installed version but fails unless selected)
  cand=$(command -v "python$minor" 2>/dev/null) && is_minor "$cand" "$minor" && { echo "$cand"; return 0; }
  for cand in $(ls -d "${PYENV_ROOT:-$HOME/.pyenv}/versions/$minor".* 2>/dev/null | sort -V -r); do
    is_minor "$cand/bin/python" "$minor" && { echo "$cand/bin/python"; return 0; }
  done
  for cand in "/usr/bin/python$minor" "/usr/local/bin/python$minor"; do
    is_minor "$cand" "$minor" && { echo "$cand"; return 0; }
  done
  echo "no Python $minor found: set \$$var, put python$minor on PATH or install it with pyenv" >&2
  return 1
}

# ---------------------------------------------------------------------------- venvs
numpy_req() { # the pyproject marker's numpy for a Python minor
  case $1 in 3.11 | 3.12) echo "numpy>=1.26,<2" ;; *) echo "numpy>=2.1,<3" ;; esac
}

recipe_hash() { # what a venv is made from: pyproject.toml and this script's install recipe
  { cat pyproject.toml; echo "$TORCH"; declare -f numpy_req install_venv; } | sha256sum | cut -d' ' -f1
}

install_venv() { # install_venv DIR PYTHON_MINOR BPY_VERSION: the packages, in this order
  local pip=("$1/bin/python" -m pip install -q)
  "${pip[@]}" --upgrade pip &&
    "${pip[@]}" "$TORCH" &&
    "${pip[@]}" "$TORCH" "$(numpy_req "$2")" &&
    "${pip[@]}" "$TORCH" -e ".[test]" "bpy==$3"
}

setup_venv() { # setup_venv KEY → creates or reuses $VENVS/bpy-<version>
  local key=$1 bpy=${BPY[$1]} minor=${PYV[$1]} dir=$VENVS/bpy-${BPY[$1]} py want
  want="$(recipe_hash) bpy==$bpy python$minor"
  if [ $rebuild = 0 ] && [ -x "$dir/bin/python" ] && [ "$(cat "$dir/.meshrefine-stamp" 2>/dev/null)" = "$want" ]; then
    echo "[$key] reusing $dir"
    return 0
  fi
  py=$(find_python "$minor") || return 1
  echo "[$key] creating $dir with $py ($("$py" --version 2>&1)), bpy==$bpy (log: $dir.install.log)"
  rm -rf "$dir"
  mkdir -p "$VENVS"
  if ! { "$py" -m venv "$dir" && install_venv "$dir" "$minor" "$bpy"; } >"$dir.install.log" 2>&1; then
    grep -v "^WARNING: Location" "$dir.install.log" | tail -20 >&2
    return 1
  fi
  echo "$want" >"$dir/.meshrefine-stamp"
}

# ---------------------------------------------------------------------------- legs
mkdir -p "$RESULTS"
TABLE_PY=$(find_python 3.11 2>/dev/null || find_python 3.13 2>/dev/null || command -v python3)
status=0
ran=()
for key in "${versions[@]}"; do
  dir=$VENVS/bpy-${BPY[$key]}
  t0=$(date +%s)
  if ! setup_venv "$key"; then
    echo "[$key] venv set-up failed" >&2
    rm -f "$RESULTS/$key.xml"
    printf '{"key": "%s", "bpy": "%s", "python": "%s", "setup_failed": true}\n' \
      "$key" "${BPY[$key]}" "${PYV[$key]}" >"$RESULTS/$key.json"
    status=1
    ran+=("$key")
    continue
  fi
  t1=$(date +%s)
  [ $setup_only = 1 ] && { echo "[$key] set-up $((t1 - t0)) s"; continue; }
  echo "[$key] pytest (bpy ${BPY[$key]}, $("$dir/bin/python" --version 2>&1))"
  rm -f "$RESULTS/$key.xml"
  PYTHONPATH="$ROOT/scripts${PYTHONPATH:+:$PYTHONPATH}" "$dir/bin/python" -m pytest -q \
    -p blender_matrix_select --junitxml="$RESULTS/$key.xml" "${pytest_args[@]}"
  rc=$?
  t2=$(date +%s)
  [ $rc = 0 ] || status=1
  "$dir/bin/python" - "$key" "$rc" "$((t1 - t0))" "$((t2 - t1))" >"$RESULTS/$key.json" <<'EOF'
import json, sys
from importlib.metadata import version
key, rc, setup_s, test_s = sys.argv[1:]
print(json.dumps({"key": key, "bpy": version("bpy"), "python": sys.version.split()[0],
                  "pytest_exit": int(rc), "setup_seconds": int(setup_s), "wall_seconds": int(test_s)}))
EOF
  echo "[$key] pytest exit $rc; set-up $((t1 - t0)) s, tests $((t2 - t1)) s"
  ran+=("$key")
done

if [ ${#ran[@]} -gt 0 ] && [ $setup_only = 0 ]; then
  "$TABLE_PY" scripts/blender_versions_table.py "$RESULTS" "${ran[@]}" | tee "$RESULTS/table.md"
fi
exit $status
