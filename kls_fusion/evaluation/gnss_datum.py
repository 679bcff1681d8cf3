"""The GNSS datum of a simulated run: the mean error of its fixed epochs, the floor of any estimate.

GNSS is the only sensor that observes absolute position.  The part of its error common to all
epochs of a run (the slowly varying RTK error averaged over the run) moves every estimate with
it, and no estimator can separate it from the trajectory.  The simulator's ``truth/gnss.npz``
holds each epoch's error; its inverse-variance weighted mean over the fixed epochs (published,
not float) inside the evaluated span is the *datum offset*.  Position errors about that offset
measure what the estimator adds beyond the data's floor (lever arms, attitude, interpolation),
the absolute errors what a user gets.
"""
from __future__ import annotations

import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from kls_fusion.errors import DataError

GNSS_TRUTH_KEYS = ("t_ns", "error_enu", "sigma", "floating", "published")


@dataclass(frozen=True)
class GnssDatum:
    """offset (3,) m: weighted mean GNSS error (E, N, U) of the fixed epochs; n_epochs used."""

    offset: np.ndarray
    n_epochs: int


def gnss_datum(t_ns: np.ndarray, error_enu: np.ndarray, sigma: np.ndarray, floating: np.ndarray,
               published: np.ndarray, t_first_ns: int, t_last_ns: int) -> GnssDatum:  # fmt: skip
    """Inverse-variance weighted mean (per axis) of ``error_enu`` (k, 3) over the epochs that are
    published, not floating and inside [t_first_ns, t_last_ns]; DataError if there is none."""
    t_ns = np.asarray(t_ns, dtype=np.int64)
    error_enu, sigma = np.asarray(error_enu, dtype=float), np.asarray(sigma, dtype=float)
    use = (np.asarray(published, dtype=bool) & ~np.asarray(floating, dtype=bool)
           & (t_ns >= t_first_ns) & (t_ns <= t_last_ns) & np.all(sigma > 0, axis=1))  # fmt: skip
    if not use.any():
        raise DataError(f"GNSS datum: no fixed GNSS epoch between {t_first_ns * 1e-9:.3f} and "
                        f"{t_last_ns * 1e-9:.3f} s")  # fmt: skip
    w = 1.0 / np.square(sigma[use])
    return GnssDatum(offset=np.sum(w * error_enu[use], axis=0) / np.sum(w, axis=0), n_epochs=int(use.sum()))


def read_gnss_datum(path: str | Path, t_first_ns: int, t_last_ns: int) -> GnssDatum:
    """:func:`gnss_datum` of a simulator's ``gnss.npz``; DataError naming the file if keys are missing."""
    path = Path(path)
    try:
        with np.load(path) as data:
            missing = [k for k in GNSS_TRUTH_KEYS if k not in data]
            if missing:
                raise DataError(f"{path}: not a simulator GNSS truth file (missing {', '.join(missing)})")
            arrays = [data[k] for k in GNSS_TRUTH_KEYS]
    except (OSError, ValueError, zipfile.BadZipFile) as exc:
        raise DataError(f"{path}: cannot read the GNSS truth ({exc})") from exc
    return gnss_datum(*arrays, t_first_ns, t_last_ns)


def about_datum_summary(position_error: np.ndarray, datum: GnssDatum) -> dict[str, Any]:
    """RMSE (m) of position errors (n, 3) E, N, U after removing the datum offset: 3D and per axis."""
    e = np.asarray(position_error, dtype=float) - datum.offset
    axis_rmse = np.sqrt(np.mean(np.square(e), axis=0))
    return {
        "offset_enu_m": datum.offset.tolist(),
        "offset_3d_m": float(np.linalg.norm(datum.offset)),
        "n_epochs": datum.n_epochs,
        "position_3d_rmse_m": float(np.sqrt(np.mean(np.sum(np.square(e), axis=1)))),
        "position_enu_rmse_m": axis_rmse.tolist(),
    }


def format_datum_lines(summary: dict[str, Any]) -> str:
    """Two text lines for the trajectory table."""
    off = 1e3 * np.asarray(summary["offset_enu_m"])
    rm = 1e3 * np.asarray(summary["position_enu_rmse_m"])
    return (f"GNSS datum (mean error of {summary['n_epochs']} fixed epochs) E/N/U {off[0]:.1f} / {off[1]:.1f} / "
            f"{off[2]:.1f} mm, 3D {1e3 * summary['offset_3d_m']:.1f} mm: the floor of absolute position\n"
            f"position RMSE about that datum: 3D {1e3 * summary['position_3d_rmse_m']:.1f} mm "
            f"(E/N/U {rm[0]:.1f} / {rm[1]:.1f} / {rm[2]:.1f})")
