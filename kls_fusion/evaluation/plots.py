"""Evaluation figures (matplotlib, Agg backend; no display needed).

* :func:`plot_distance_top_view`: top view of the cloud coloured by signed distance, blue
  -0.055 m to red +0.055 m (the paper's Fig. 12 scale), points without a distance grey,
  randomly decimated to ``max_points`` for plotting.
* :func:`plot_distance_histogram`: histograms of one or more distance sets.
* :func:`plot_trajectory_errors`: position (E, N, U, 3D) and angle errors over time.
* :func:`distance_colors`: the same colour map as uint16 RGB for a coloured LAS.
"""
from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

DISTANCE_RANGE = 0.055  # m, colour scale +-
_CMAP = "jet"


def _figure(*args: Any, **kwargs: Any) -> Any:
    """A pyplot-free Figure (saved through the Agg canvas; never opens a window)."""
    from matplotlib.figure import Figure

    return Figure(*args, **kwargs)


def distance_colors(distances: np.ndarray, *, vmax: float = DISTANCE_RANGE) -> np.ndarray:
    """uint16 RGB (n, 3) of signed distances (n,) m on the blue..red scale; NaN -> grey."""
    from matplotlib import colormaps

    d = np.asarray(distances, dtype=np.float64)
    u = np.clip((np.nan_to_num(d) + vmax) / (2 * vmax), 0.0, 1.0)
    rgb = colormaps[_CMAP](u)[:, :3]
    rgb[~np.isfinite(d)] = 0.6
    return np.round(rgb * 65535).astype(np.uint16)


def _decimate(n: int, max_points: int, seed: int = 0) -> np.ndarray:
    if n <= max_points:
        return np.arange(n)
    return np.sort(np.random.default_rng(seed).choice(n, size=max_points, replace=False))


def plot_distance_top_view(path: str | Path, xyz: np.ndarray, distances: np.ndarray, *,
                           vmax: float = DISTANCE_RANGE, max_points: int = 400_000,
                           title: str = "signed distance") -> Path:  # fmt: skip
    """Write a PNG top view (E, N) of points (n, 3) coloured by distances (n,) m."""
    xyz = np.asarray(xyz)
    d = np.asarray(distances, dtype=np.float64)
    sel = _decimate(len(xyz), max_points)
    x, y, dd = xyz[sel, 0], xyz[sel, 1], d[sel]
    fig = _figure(figsize=(10, 8), dpi=120)
    ax = fig.add_subplot(1, 1, 1)
    nan = ~np.isfinite(dd)
    if nan.any():
        ax.scatter(x[nan], y[nan], s=0.2, c="0.75", linewidths=0, rasterized=True)
    # draw the largest |d| last so that outliers stay visible
    order = np.argsort(np.abs(dd[~nan]))
    sc = ax.scatter(x[~nan][order], y[~nan][order], s=0.3, c=dd[~nan][order], cmap=_CMAP, vmin=-vmax, vmax=vmax,
                    linewidths=0, rasterized=True)  # fmt: skip
    cb = fig.colorbar(sc, ax=ax, shrink=0.8)
    cb.set_label("distance [m]")
    ax.set_aspect("equal")
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    ax.set_title(f"{title} ({len(sel)} of {len(xyz)} points shown)")
    path = Path(path)
    fig.savefig(path)
    return path


def plot_distance_histogram(path: str | Path, distances: Mapping[str, np.ndarray], *,
                            limit: float = 0.1, bins: int = 200) -> Path:  # fmt: skip
    """Write a PNG with one histogram per named distance array (m), range +-limit."""
    fig = _figure(figsize=(8, 5), dpi=120)
    ax = fig.add_subplot(1, 1, 1)
    edges = np.linspace(-limit, limit, bins + 1)
    for name, d in distances.items():
        d = np.asarray(d)
        d = d[np.isfinite(d)]
        if len(d) == 0:
            continue
        h, _ = np.histogram(d, bins=edges)
        ax.stairs(h / max(len(d), 1) / np.diff(edges), edges * 1e3,
                  label=f"{name}: n={len(d)}, rmse={np.sqrt(np.mean(np.square(d, dtype=np.float64))) * 1e3:.1f} mm")
    ax.set_xlabel("signed distance [mm]")
    ax.set_ylabel("density [1/m]")
    ax.legend(loc="upper right", fontsize=8)
    ax.grid(alpha=0.3)
    path = Path(path)
    fig.savefig(path)
    return path


def plot_trajectory_errors(path: str | Path, errors: Any) -> Path:
    """Write a PNG of :class:`~kls_fusion.evaluation.trajectory_errors.TrajectoryErrors` over time."""
    fig = _figure(figsize=(10, 7), dpi=120)
    ax1 = fig.add_subplot(2, 1, 1)
    t = errors.t_s
    for i, name in enumerate(("east", "north", "up")):
        ax1.plot(t, errors.position[:, i] * 1e3, lw=0.8, label=name)
    ax1.plot(t, errors.position_norm * 1e3, lw=0.8, color="k", label="3D")
    ax1.set_ylabel("position error [mm]")
    ax1.legend(loc="upper right", fontsize=8, ncol=4)
    ax1.grid(alpha=0.3)
    ax2 = fig.add_subplot(2, 1, 2, sharex=ax1)
    for i, name in enumerate(("roll", "pitch", "heading")):
        ax2.plot(t, errors.rpy_deg[:, i], lw=0.8, label=name)
    ax2.plot(t, errors.angle_deg, lw=0.8, color="k", label="total angle")
    ax2.set_ylabel("orientation error [deg]")
    ax2.set_xlabel("time [s]")
    ax2.legend(loc="upper right", fontsize=8, ncol=4)
    ax2.grid(alpha=0.3)
    path = Path(path)
    fig.savefig(path)
    return path
