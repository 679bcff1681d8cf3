"""Small triangle meshes with known geometry for the evaluation tests."""
from __future__ import annotations

import numpy as np


def box_mesh(lo: list[float], hi: list[float]) -> tuple[np.ndarray, np.ndarray]:
    """Closed axis-aligned box from corner ``lo`` to ``hi``: vertices (8, 3) and triangles (12, 3),
    outward normals (counter-clockwise seen from outside)."""
    (x0, y0, z0), (x1, y1, z1) = lo, hi
    P = np.array([[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0],
                  [x0, y0, z1], [x1, y0, z1], [x1, y1, z1], [x0, y1, z1]], dtype=float)  # fmt: skip
    T = np.array([[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
                  [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7]])  # fmt: skip
    return P, T
