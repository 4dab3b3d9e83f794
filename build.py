#!/usr/bin/env python
"""Build the MeshRefine Blender extension zip and validate it with Blender's own extension tool.

    python build.py [--out dist] [--wheels DIR] [--split-platforms] [--blender-ext PATH]

The zip holds the add-on (``addon/`` at the zip's root, with ``blender_manifest.toml``), the core
as a subpackage (``meshrefine_core/``), so the add-on imports it relatively and the worker gets the
extension folder on its PYTHONPATH, and ``requirements.txt``: pyproject.toml's dependencies, the
one list, which the add-on's installer reads (addon/deps.py). ``--wheels DIR`` bundles the ``*.whl`` files in DIR (e.g. made
with ``pip download --only-binary=:all: --dest DIR torch==2.13.0 ...`` for each target platform) and
lists them in the manifest, for offline installs; Blender installs bundled wheels itself.

Blender's tool is ``blender_ext.py`` (``build`` and ``validate``), shipped inside Blender and the bpy
wheel at ``<bpy>/<version>/scripts/addons_core/bl_pkg/cli/blender_ext.py``; it is found there, or
given with ``--blender-ext`` / the ``BLENDER_EXT`` environment variable.
"""

from __future__ import annotations

import argparse
import glob
import importlib.util
import os
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from addon import deps  # bpy-free: the requirement list's reader and its file name

ROOT = Path(__file__).resolve().parent
ADDON = ROOT / "addon"
CORE = ROOT / "meshrefine_core"
MANIFEST = ROOT / "blender_manifest.toml"
IGNORE = shutil.ignore_patterns("__pycache__", "*.pyc", "*.pyo", ".*")


def core_ignore(folder: str, names: list[str]) -> set[str]:
    """What the extension leaves out of the core: IGNORE, and the benchmark/test meshes (3 MB the add-on never reads)."""
    skip = set(IGNORE(folder, names))
    if Path(folder).name == "data":
        skip |= {"meshes"} & set(names)
    return skip


class BuildError(RuntimeError):
    pass


def requirements_text() -> str:
    """``requirements.txt`` of the extension: pyproject.toml's ``[project] dependencies``, one per line."""
    head = "# The core's dependencies, written by build.py from pyproject.toml (do not edit here).\n"
    return head + "".join(r + "\n" for r in deps.pyproject_requirements(str(ROOT / "pyproject.toml")))


def find_blender_ext(explicit: str | None = None) -> Path:
    """Blender's extension CLI: ``--blender-ext``, ``$BLENDER_EXT``, or inside the installed bpy wheel."""
    for cand in (explicit, os.environ.get("BLENDER_EXT")):
        if cand:
            p = Path(cand)
            if not p.is_file():
                raise BuildError(f"blender_ext.py not found at {p}")
            return p
    spec = importlib.util.find_spec("bpy")  # finds the package without importing (starting) Blender
    roots = list(spec.submodule_search_locations or []) if spec else []
    for root in roots:
        hits = sorted(glob.glob(os.path.join(root, "*", "scripts", "addons_core", "bl_pkg", "cli", "blender_ext.py")))
        if hits:
            return Path(hits[-1])
    raise BuildError(
        "cannot find Blender's extension tool blender_ext.py: install the bpy wheel "
        "(pip install bpy==5.0.1), or pass --blender-ext PATH "
        "(<blender>/<version>/scripts/addons_core/bl_pkg/cli/blender_ext.py)"
    )


def core_version() -> str:
    m = re.search(r'^__version__\s*=\s*"([^"]+)"', (CORE / "__init__.py").read_text(), re.M)
    if not m:
        raise BuildError("meshrefine_core/__init__.py has no __version__")
    return m.group(1)


def manifest_text(wheels: list[str]) -> str:
    """The manifest with its version checked against the core's and the bundled wheels listed."""
    text = MANIFEST.read_text()
    m = re.search(r'^version\s*=\s*"([^"]+)"', text, re.M)
    if not m or m.group(1) != core_version():
        raise BuildError(
            f"blender_manifest.toml version {m.group(1) if m else '?'} differs from "
            f"meshrefine_core {core_version()}; make them equal"
        )
    if wheels:
        listing = "wheels = [\n" + "".join(f'  "./wheels/{w}",\n' for w in wheels) + "]\n\n"
        first_table = re.search(r"^\[", text, re.M)
        pos = first_table.start() if first_table else len(text)
        text = text[:pos] + listing + text[pos:]
    return text


def stage(dest: Path, wheels_dir: str | None = None) -> Path:
    """Lay out the extension's files in ``dest``."""
    if dest.exists():
        shutil.rmtree(dest)
    shutil.copytree(ADDON, dest, ignore=IGNORE)
    shutil.copytree(CORE, dest / "meshrefine_core", ignore=core_ignore)
    wheels: list[str] = []
    if wheels_dir:
        src = Path(wheels_dir)
        files = sorted(src.glob("*.whl"))
        if not files:
            raise BuildError(f"--wheels {src}: no .whl files there")
        (dest / "wheels").mkdir()
        for w in files:
            shutil.copy2(w, dest / "wheels" / w.name)
            wheels.append(w.name)
    (dest / "blender_manifest.toml").write_text(manifest_text(wheels))
    (dest / deps.REQUIREMENTS_FILE).write_text(requirements_text())
    if (ROOT / "LICENSE").is_file():
        shutil.copy2(ROOT / "LICENSE", dest / "LICENSE")
    return dest


def run_tool(tool: Path, args: list[str]) -> str:
    cp = subprocess.run([sys.executable, str(tool), *args], capture_output=True, text=True)
    out = (cp.stdout + cp.stderr).strip()
    if cp.returncode != 0 or "FATAL_ERROR" in out or re.search(r"^Error", out, re.M):
        raise BuildError(f"blender_ext.py {args[0]} failed:\n{out}")
    return out


def build(
    out_dir: str | Path = ROOT / "dist",
    wheels_dir: str | None = None,
    split_platforms: bool = False,
    blender_ext: str | None = None,
    verbose: bool = False,
) -> list[Path]:
    """Build (and validate) the extension; returns the zip path(s)."""
    tool = find_blender_ext(blender_ext)
    out = Path(out_dir).resolve()
    out.mkdir(parents=True, exist_ok=True)
    zips: list[Path] = []
    with tempfile.TemporaryDirectory(prefix="meshrefine_build_") as tmp:
        src = stage(Path(tmp) / "meshrefine", wheels_dir)
        built = Path(tmp) / "out"
        built.mkdir()
        args = ["build", "--source-dir", str(src), "--output-dir", str(built)]
        if split_platforms:
            args.append("--split-platforms")
        log = run_tool(tool, args)
        if verbose:
            print(log)
        for z in sorted(built.glob("*.zip")):
            zips.append(Path(shutil.move(str(z), str(out / z.name))))
    if not zips:
        raise BuildError(f"blender_ext.py build wrote no zip (output: {log})")
    for z in zips:
        log = run_tool(tool, ["validate", str(z)])
        if verbose:
            print(log)
    return zips


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default=str(ROOT / "dist"), help="output folder (default: dist/)")
    p.add_argument("--wheels", default=None, metavar="DIR", help="bundle the .whl files in DIR")
    p.add_argument("--split-platforms", action="store_true", help="one zip per platform of the bundled wheels")
    p.add_argument("--blender-ext", default=None, metavar="PATH", help="path of Blender's blender_ext.py")
    p.add_argument("-v", "--verbose", action="store_true")
    args = p.parse_args(argv)
    try:
        for z in build(args.out, args.wheels, args.split_platforms, args.blender_ext, args.verbose):
            print(z)
    except BuildError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
