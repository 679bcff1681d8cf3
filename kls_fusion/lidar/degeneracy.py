"""Which position directions do the plane constraints not determine?

A plane constraint's offset residual r_d constrains the position only along the plane
normal; its information on a position error is ``n n^T / sigma_d^2``.  Summed over the
correspondences of a segment (or of the whole run) this 3x3 matrix shows the geometry the
LiDAR sees: along a corridor or a tunnel with only walls and floor, the direction of travel
has (almost) no information.  :func:`position_information` sums it (per group, batched) and
:func:`weak_directions` reports eigenvalues, the 1-sigma they imply, and the weak directions
(eigenvalue below ``rel_threshold`` times the largest, or sigma above ``max_sigma``).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, eq=False)
class DegeneracyReport:
    """Eigen-analysis of (G, 3, 3) position information matrices (map axes).

    eigenvalues: (G, 3) ascending, 1/m^2; directions: (G, 3, 3), column k = eigenvector of
    eigenvalue k; sigma: (G, 3) 1/sqrt(eigenvalue) m (inf where zero); weak: (G, 3) bool;
    condition: (G,) largest / smallest eigenvalue (inf when singular).
    """

    eigenvalues: np.ndarray
    directions: np.ndarray
    sigma: np.ndarray
    weak: np.ndarray
    condition: np.ndarray

    def weak_directions(self, g: int = 0) -> np.ndarray:
        """(k, 3) unit weak directions of group g (sign arbitrary)."""
        out: np.ndarray = self.directions[g][:, self.weak[g]].T
        return out

    def as_dict(self, g: int = 0) -> dict[str, object]:
        """JSON-friendly summary of group g (for the pipeline report)."""
        return {
            "eigenvalues": self.eigenvalues[g].tolist(),
            "sigma_m": [float(s) if np.isfinite(s) else None for s in self.sigma[g]],
            "weak_directions": self.weak_directions(g).tolist(),
            "condition": float(self.condition[g]) if np.isfinite(self.condition[g]) else None,
        }


def position_information(
    n_map: np.ndarray, sigma_d: np.ndarray, group: np.ndarray | None = None, n_groups: int | None = None
) -> np.ndarray:
    """Sum of n n^T / sigma_d^2 per group: (G, 3, 3) (G = 1 without ``group``).

    n_map: (K, 3) unit plane normals in map axes (feature or object-plane normals);
    sigma_d: (K,) m; group: (K,) int64 labels (e.g. segment index).
    """
    n = np.asarray(n_map, dtype=float)
    w = 1.0 / np.maximum(np.asarray(sigma_d, dtype=float), 1e-9) ** 2
    g = np.zeros(n.shape[0], np.int64) if group is None else np.asarray(group, dtype=np.int64)
    G = (int(g.max()) + 1 if g.size else 1) if n_groups is None else int(n_groups)
    info = np.zeros((G, 3, 3))
    for i in range(3):
        for j in range(i, 3):
            v = np.bincount(g, weights=w * n[:, i] * n[:, j], minlength=G)
            info[:, i, j] = v
            info[:, j, i] = v
    return info


def weak_directions(
    info: np.ndarray, *, rel_threshold: float = 1e-2, max_sigma: float | None = None
) -> DegeneracyReport:
    """Eigen-analysis of information matrices (3, 3) or (G, 3, 3); see the module docstring."""
    A = np.asarray(info, dtype=float)
    if A.ndim == 2:
        A = A[None]
    ev, vec = np.linalg.eigh(0.5 * (A + np.swapaxes(A, 1, 2)))
    ev = np.maximum(ev, 0.0)
    with np.errstate(divide="ignore"):
        sigma = np.where(ev > 0.0, 1.0 / np.sqrt(np.where(ev > 0.0, ev, 1.0)), np.inf)
        cond = np.where(ev[:, 0] > 0.0, ev[:, 2] / np.where(ev[:, 0] > 0.0, ev[:, 0], 1.0), np.inf)
    weak = (ev < rel_threshold * ev[:, 2:3]) | (ev <= 0.0)
    if max_sigma is not None:
        weak |= sigma > max_sigma
    return DegeneracyReport(eigenvalues=ev, directions=vec, sigma=sigma, weak=weak, condition=cond)
