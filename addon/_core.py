"""Where meshrefine_core lives: bundled inside the extension, or beside ``addon/`` in a checkout.

The built extension ships ``meshrefine_core`` as a subpackage of the add-on (imported relatively,
so nothing is added to Blender's ``sys.path``); a repository checkout has it next to ``addon/``.
Only torch-free (and trimesh- and Pillow-free) core modules are imported into Blender, all of them
named below; everything else runs in the worker process (tests/test_addon_units.py checks both).
"""

from __future__ import annotations

import importlib
import os
import sys
from types import ModuleType

_HERE = os.path.dirname(os.path.abspath(__file__))
_BUNDLED = os.path.isfile(os.path.join(_HERE, "meshrefine_core", "__init__.py"))

#: Folder that holds the ``meshrefine_core`` package: put it on the worker's PYTHONPATH.
CORE_PARENT = _HERE if _BUNDLED else os.path.dirname(_HERE)
CORE_PACKAGE = (__package__ + ".meshrefine_core") if _BUNDLED else "meshrefine_core"


def module(name: str = "") -> ModuleType:
    """Import ``meshrefine_core[.name]`` from wherever it lives (see module docstring)."""
    if not _BUNDLED and CORE_PARENT not in sys.path:
        sys.path.append(CORE_PARENT)
    full = CORE_PACKAGE + (f".{name}" if name else "")
    return importlib.import_module(full)


core = module()
cameras = module("job.cameras")
errors = module("job.errors")
images = module("job.images")
folder = module("job.folder")
normalisation = module("mesh.normalisation")
progress = module("job.progress")
runner = module("job.runner")
mesh_clean = module("mesh.clean")
ply = module("mesh.ply")
mesh_region = module("mesh.region")
png = module("job.png")

MeshRefineError = errors.MeshRefineError
InputError = errors.InputError
