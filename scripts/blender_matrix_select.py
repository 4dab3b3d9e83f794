"""pytest plug-in of scripts/test_blender_versions.sh: keep the tests that run the add-on.

Loaded with ``-p blender_matrix_select`` (``scripts/`` on PYTHONPATH). It keeps what ``-m blender``
keeps plus the add-on's bpy-free unit tests (``tests/test_addon_units.py``, not marked blender: the
PNG/PLY I/O, job preparation and worker client that run inside each Blender's Python), and
deselects the rest. ``-m`` / ``-k`` given to pytest filter on top of this.
"""

from __future__ import annotations

#: test files that run in every leg although they are not marked ``blender``
UNMARKED_ADDON_FILES = ("test_addon_units.py",)


def _wanted(item) -> bool:
    return item.get_closest_marker("blender") is not None or item.path.name in UNMARKED_ADDON_FILES


def pytest_collection_modifyitems(config, items):
    keep = [it for it in items if _wanted(it)]
    drop = [it for it in items if not _wanted(it)]
    if drop:
        config.hook.pytest_deselected(items=drop)
        items[:] = keep
