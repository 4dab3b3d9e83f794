"""Small meshes the stage-3 tests share (tests/test_refine.py, tests/test_region.py)."""

from __future__ import annotations

import numpy as np
import trimesh


def bumpy_sphere(sub: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """An icosphere of radius about 0.35 with smooth bumps (±0.03): detail a coarse sphere lacks."""
    m = trimesh.creation.icosphere(sub)
    d = m.vertices
    r = 0.35 + 0.03 * np.sin(6 * d[:, 0]) * np.sin(6 * d[:, 1] + 1) * np.sin(6 * d[:, 2] + 2)
    return d * r[:, None], np.asarray(m.faces)
