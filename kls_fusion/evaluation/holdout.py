"""GNSS cross-validation without truth: fixes held out of the adjustment, compared with the trajectory.

``process --holdout-gnss K`` (config ``gnss.holdout_every``) keeps every K-th used fix out of
steps 2, 3 and 6 (:func:`apply_holdout` sets their ``keep`` to False).  Afterwards the antenna
position of each step's trajectory, ``p + R l_gnss``, is compared with the held-out fixes
(:func:`holdout_report`): RMSE horizontal, vertical and 3D.  Beside it stands the error of a cubic
spline through the kept fixes at the same times: what the GNSS alone predicts there.  A trajectory
that the IMU (and the LiDAR) make better than the GNSS alone has a ratio trajectory / interpolation
below 1 where the fixes are sparse or noisy; both figures contain the held-out fixes' own error
(their reported 1-sigma is given as the floor).

Epochs are held out only where the kept fixes surround them (no extrapolation).
"""
from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from kls_fusion.errors import ConfigError
from kls_fusion.evaluation.quality import step_words
from kls_fusion.types import FAIL, PASS, WARN, Check

HOLDOUT_WARN_RATIO = 1.0  # the final trajectory's 3D RMSE at held-out fixes / the interpolation's: above it warns ...
HOLDOUT_FAIL_RATIO = 3.0  # ... and above this fails


@dataclass(frozen=True)
class HeldOut:
    """The held-out fixes and the kept ones (for the interpolation).

    t_ns (m,) int64, enu (m, 3) map ENU m, cov (m, 3, 3) m^2 (reported, divided by the weight):
    the held-out fixes; kept_t_ns (k,), kept_enu (k, 3): the fixes the adjustment uses; every: K.
    """

    t_ns: np.ndarray
    enu: np.ndarray
    cov: np.ndarray
    kept_t_ns: np.ndarray
    kept_enu: np.ndarray
    every: int

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])


def holdout_mask(keep: np.ndarray, weight: np.ndarray, t_ns: np.ndarray, every: int) -> np.ndarray:
    """(n,) bool: every ``every``-th used fix (keep and weight > 0) in time order, counting from the
    first (which stays), and never the last used one (the interpolation must surround each)."""
    if int(every) < 2:
        raise ConfigError(f"config key 'gnss.holdout_every' (--holdout-gnss): must be 0 (off) or >= 2, got {every!r}")
    used = np.asarray(keep, dtype=bool) & (np.asarray(weight, dtype=float) > 0)
    idx = np.flatnonzero(used)
    idx = idx[np.argsort(np.asarray(t_ns)[idx], kind="stable")]
    held = np.zeros(used.shape[0], dtype=bool)
    if idx.shape[0] >= 3:
        held[idx[every - 1:-1:every]] = True
    return held


def apply_holdout(epochs: Any, every: int) -> tuple[Any, HeldOut]:
    """A copy of ``epochs`` (:class:`~kls_fusion.estimation.inertial.preprocess.GnssEpochs`) with every
    ``every``-th used fix not kept, and the held-out set; the copy's report counts them
    (``held_out``)."""
    held = holdout_mask(epochs.keep, epochs.weight, epochs.t_ns, every)
    kept = np.asarray(epochs.keep, dtype=bool) & (np.asarray(epochs.weight, dtype=float) > 0) & ~held
    order = np.argsort(epochs.t_ns[kept], kind="stable")
    w = np.asarray(epochs.weight, dtype=float)[held]
    out = HeldOut(
        t_ns=np.asarray(epochs.t_ns[held], dtype=np.int64),
        enu=np.asarray(epochs.enu[held], dtype=float),
        cov=np.asarray(epochs.cov[held], dtype=float) / w[:, None, None],
        kept_t_ns=np.asarray(epochs.t_ns[kept][order], dtype=np.int64),
        kept_enu=np.asarray(epochs.enu[kept][order], dtype=float),
        every=int(every),
    )
    report = dict(epochs.report, held_out=len(out), held_out_every=int(every))
    return dataclasses.replace(epochs, keep=np.asarray(epochs.keep, dtype=bool) & ~held, report=report), out


def interpolate_fixes(kept_t_ns: np.ndarray, kept_enu: np.ndarray, t_ns: np.ndarray) -> np.ndarray:
    """(m, 3) cubic spline (scipy CubicSpline per axis, not-a-knot) through the kept fixes at
    ``t_ns``; NaN outside their time span (or with fewer than 4 fixes)."""
    from scipy.interpolate import CubicSpline

    t = np.asarray(t_ns, dtype=np.int64)
    out = np.full((t.shape[0], 3), np.nan)
    tk = np.asarray(kept_t_ns, dtype=np.int64)
    if tk.shape[0] < 4:
        return out
    t0 = tk[0]
    x = (tk - t0) * 1e-9
    _, first = np.unique(x, return_index=True)
    spline = CubicSpline(x[first], np.asarray(kept_enu, dtype=float)[first], axis=0)
    q = (t - t0) * 1e-9
    inside = (t >= tk[0]) & (t <= tk[-1])
    out[inside] = spline(q[inside])
    return out


def rmse(error_enu: np.ndarray) -> dict[str, Any]:
    """Horizontal, vertical and 3D RMSE (m) of (n, 3) ENU errors; rows with NaN are left out."""
    e = np.asarray(error_enu, dtype=float).reshape(-1, 3)
    e = e[np.all(np.isfinite(e), axis=1)]
    if not len(e):
        return {"n": 0, "horizontal_m": None, "vertical_m": None, "3d_m": None}
    h = np.sum(e[:, :2] ** 2, axis=1)
    return {"n": len(e), "horizontal_m": float(np.sqrt(np.mean(h))),
            "vertical_m": float(np.sqrt(np.mean(e[:, 2] ** 2))), "3d_m": float(np.sqrt(np.mean(h + e[:, 2] ** 2)))}


def holdout_report(held: HeldOut, antennas: Mapping[str, np.ndarray]) -> dict[str, Any]:
    """The hold-out section: per step (``antennas``: step name -> (m, 3) modelled antenna at the
    held-out times, NaN where the trajectory does not reach) the RMSE against the held-out fixes,
    the interpolation's RMSE and the ratios; only epochs that the kept fixes and every trajectory
    cover count, so the figures compare like with like."""
    interp = interpolate_fixes(held.kept_t_ns, held.kept_enu, held.t_ns)
    ok = np.all(np.isfinite(interp), axis=1)
    for a in antennas.values():
        ok &= np.all(np.isfinite(np.asarray(a, dtype=float)), axis=1)
    cov = held.cov[ok]
    floor_h = float(np.sqrt(np.mean(cov[:, 0, 0] + cov[:, 1, 1]))) if ok.any() else None
    floor_v = float(np.sqrt(np.mean(cov[:, 2, 2]))) if ok.any() else None
    out: dict[str, Any] = {
        "every": held.every,
        "held_out": len(held),
        "evaluated": int(np.count_nonzero(ok)),
        "fix_sigma_m": {"horizontal_m": floor_h, "vertical_m": floor_v},
        "interpolation": rmse(interp[ok] - held.enu[ok]),
        "steps": {},
    }
    base = out["interpolation"]
    for step, a in antennas.items():
        r = rmse(np.asarray(a, dtype=float)[ok] - held.enu[ok])
        for k in ("horizontal_m", "vertical_m", "3d_m"):
            r[f"ratio_{k.removesuffix('_m')}"] = (r[k] / base[k] if r[k] is not None and base[k] else None)
        out["steps"][step] = r
    return out


def holdout_checks(report: Mapping[str, Any], step: str) -> list[Check]:
    """Warn when ``step``'s trajectory is farther from the held-out fixes than the cubic
    interpolation of the kept fixes (3D RMSE ratio > :data:`HOLDOUT_WARN_RATIO`); fail above
    :data:`HOLDOUT_FAIL_RATIO`."""
    r = report.get("steps", {}).get(step)
    base = report.get("interpolation", {})
    if not r or r.get("ratio_3d") is None:
        return []
    ratio = float(r["ratio_3d"])
    text = (f"{step_words(step)}: RMSE at {r['n']} held-out GNSS fixes horizontal / vertical / 3D "
            f"{100 * r['horizontal_m']:.1f} / {100 * r['vertical_m']:.1f} / {100 * r['3d_m']:.1f} cm, cubic "
            f"interpolation of the kept fixes {100 * base['horizontal_m']:.1f} / {100 * base['vertical_m']:.1f} / "
            f"{100 * base['3d_m']:.1f} cm (ratio {ratio:.2f})")
    advice = ("the adjustment predicts the held-out fixes worse than interpolating the GNSS alone (IMU noise "
              "model, lever arm or time offset)")
    if not ratio <= HOLDOUT_FAIL_RATIO:
        return [Check(f"{step}.holdout", FAIL, f"{text}, above the limit {HOLDOUT_FAIL_RATIO:g}: {advice}", ratio,
                      HOLDOUT_FAIL_RATIO)]
    if ratio > HOLDOUT_WARN_RATIO:
        return [Check(f"{step}.holdout", WARN, f"{text}, above {HOLDOUT_WARN_RATIO:g}: {advice}", ratio,
                      HOLDOUT_WARN_RATIO)]
    return [Check(f"{step}.holdout", PASS, f"{text} (limit {HOLDOUT_WARN_RATIO:g})", ratio, HOLDOUT_WARN_RATIO)]
