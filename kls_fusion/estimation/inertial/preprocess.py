"""Input hygiene for the estimators: IMU and GNSS rules, documented and reported.

IMU (``prepare_imu``): samples are sorted by stamp; repeated stamps keep the first sample;
samples with a non-finite value are dropped; samples whose magnitude on any axis reaches
``imu.gyro.saturation`` / ``imu.accel.saturation`` are dropped (a clipped sample is a wrong
sample; :func:`kls_fusion.io.input_checks.usable_imu` is this per-sample rule); each rule's count and the first times
it applied are reported.  Gaps longer than 3 nominal periods are reported with their start
and length (the estimators bridge them through the trajectory model, the report says
where); a stretch without usable samples longer than ``inputs.max_gap.imu_s``, or more
dropped samples than ``inputs.max_bad_fraction``, is a DataError naming its time span.

GNSS (``prepare_gnss``): epochs are sorted, repeated stamps keep the first; each epoch is
classified from NavSatStatus and covariance by :func:`classify_gnss` (NavSatStatus has no
RTK fixed/float flag), the one rule of the batch estimators and the live engine:

- ``none``   status < 0 or a non-finite position;
- ``fixed``  status >= gnss.fixed.min_status and horizontal sigma <= gnss.fixed.max_sigma_h
  (a generous limit, 0.15 m by default: the status decides for a fixed receiver reporting
  5-10 cm; a float solution under the same status reports 0.17 m and more);
- ``float``  a reported covariance with horizontal sigma <= gnss.floating.max_sigma_h;
- ``single`` otherwise.

Horizontal sigma = sqrt of the largest eigenvalue of the EN block.  A covariance that is
unknown (type 0), non-finite, or not positive semi-definite is replaced by
diag(h^2, h^2, v^2) of gnss.covariance.default_sigma_h / default_sigma_v and the epoch is counted as
``cov_replaced``; such an epoch is ``fixed`` when its status says so and ``single``
otherwise (without a covariance nothing says how good a non-RTK fix is).  Eigenvalues below
gnss.covariance.floor_sigma^2 are raised to it.  Weights: fixed 1, float gnss.floating.weight, single
and none 0; ``keep`` = weight > 0.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from kls_fusion.config import Config, GnssConfig
from kls_fusion.errors import DataError
from kls_fusion.geometry.local_frame import LocalFrame
from kls_fusion.io.input_checks import usable_imu
from kls_fusion.types import GnssFixes, ImuSamples
from msg_adapters.common import format_stamp

QUALITY_NONE, QUALITY_SINGLE, QUALITY_FLOAT, QUALITY_FIXED = 0, 1, 2, 3
QUALITY_NAMES = {QUALITY_NONE: "none", QUALITY_SINGLE: "single", QUALITY_FLOAT: "float", QUALITY_FIXED: "fixed"}


@dataclass(frozen=True, eq=False)
class GnssEpochs:
    """GNSS epochs in the map frame.

    t_ns (n,) int64; enu (n, 3) antenna position in map ENU m; cov (n, 3, 3) m^2 (cleaned);
    quality (n,) int8 QUALITY_*; weight (n,) information scale; keep (n,) bool;
    report: counts per class and per rule.
    """

    t_ns: np.ndarray
    enu: np.ndarray
    cov: np.ndarray
    quality: np.ndarray
    weight: np.ndarray
    keep: np.ndarray
    report: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])

    def kept(self) -> GnssEpochs:
        """Only the epochs with keep = True."""
        k = self.keep
        return GnssEpochs(self.t_ns[k], self.enu[k], self.cov[k], self.quality[k], self.weight[k], self.keep[k], self.report)


def _sort_unique(t_ns: np.ndarray) -> tuple[np.ndarray, int, int]:
    """Index that sorts stamps and keeps the first of repeated stamps; counts of both problems."""
    non_monotonic = int(np.count_nonzero(np.diff(t_ns) < 0))
    order = np.argsort(t_ns, kind="stable")
    ts = t_ns[order]
    first = np.ones(ts.shape[0], dtype=bool)
    first[1:] = ts[1:] != ts[:-1]
    return order[first], non_monotonic, int(np.count_nonzero(~first))


def _times(t_ns: np.ndarray, t0_ns: int, limit: int = 20) -> list[float]:
    return [round((int(t) - t0_ns) * 1e-9, 6) for t in t_ns[:limit].tolist()]


def prepare_imu(imu: ImuSamples, cfg: Config) -> tuple[ImuSamples, dict[str, Any]]:
    """Clean IMU samples by the rules in the module docstring; returns (samples, report).

    The report counts each rule and lists the first times (s from the first stamp) of the
    samples it dropped.  DataError when the dropped samples exceed ``inputs.max_bad_fraction``
    or leave a stretch without usable samples longer than ``inputs.max_gap.imu_s`` (named by
    its time span).
    """
    from kls_fusion.io.input_checks import check_bad_fraction

    topic = cfg.topics.imu
    if len(imu) < 2:
        raise DataError(f"topic {topic}: only {len(imu)} IMU samples")
    t0 = int(imu.t_ns[0])
    index, non_monotonic, duplicates = _sort_unique(imu.t_ns)
    order = np.argsort(imu.t_ns, kind="stable")
    ts = imu.t_ns[order]
    dup_t = ts[1:][ts[1:] == ts[:-1]]
    imu = imu.select(index)
    finite = np.all(np.isfinite(imu.gyro), axis=1) & np.all(np.isfinite(imu.accel), axis=1)
    good = usable_imu(imu, cfg)
    saturated = ~good & finite
    dropped_t = imu.t_ns[~good]
    n_in = int(index.shape[0] + duplicates)
    check_bad_fraction(topic, int(np.count_nonzero(~good)), n_in, cfg, "IMU samples (non-finite or saturated)")
    kept = imu.select(good)
    if len(kept) < 2:
        raise DataError(f"topic {topic}: no usable IMU samples after cleaning ({int(np.count_nonzero(~finite))} "
                        f"non-finite, {int(np.count_nonzero(saturated))} saturated of {n_in})")
    dt = np.diff(kept.t_ns)
    max_gap = cfg.inputs.max_gap.imu_s
    long = np.flatnonzero(dt > max_gap * 1e9) if max_gap > 0 else np.zeros(0, np.int64)
    if long.size:
        i = int(long[0])
        a, b = int(kept.t_ns[i]), int(kept.t_ns[i + 1])
        inside = int(np.count_nonzero((dropped_t > a) & (dropped_t < b)))
        what = (f"{inside} samples in it were dropped (non-finite or saturated)" if inside
                else "the bag has no samples in it")
        more = f" ({long.size - 1} more such stretches)" if long.size > 1 else ""
        raise DataError(
            f"topic {topic}: no usable IMU sample from {(a - t0) * 1e-9:.3f} s to {(b - t0) * 1e-9:.3f} s from the "
            f"start (stamps {format_stamp(a)} to {format_stamp(b)}, {(b - a) * 1e-9:.3f} s): {what}{more}; the "
            f"estimators bridge at most inputs.max_gap.imu_s = {max_gap:g} s; process the parts before and after "
            "it as separate bags, or raise inputs.max_gap.imu_s"
        )
    nominal = float(np.median(dt))
    rate = cfg.imu.rate_hz if cfg.imu.rate_hz > 0 else 1e9 / nominal
    gap_idx = np.flatnonzero(dt > 3.0 * 1e9 / rate)
    gaps = [{"t_start_ns": int(kept.t_ns[i]), "t_start_s": round((int(kept.t_ns[i]) - t0) * 1e-9, 6),
             "length_s": float(dt[i] * 1e-9)} for i in gap_idx[:100]]
    report = {
        "samples_in": n_in,
        "samples_used": len(kept),
        "non_monotonic_stamps": non_monotonic,
        "duplicate_stamps": duplicates,
        "duplicate_times_s": _times(dup_t, t0),
        "non_finite": int(np.count_nonzero(~finite)),
        "non_finite_times_s": _times(imu.t_ns[~finite], t0),
        "saturated": int(np.count_nonzero(saturated)),
        "saturated_times_s": _times(imu.t_ns[saturated], t0),
        "rate_hz": float(rate),
        "gaps": gaps,
        "n_gaps": int(gap_idx.shape[0]),
    }
    return kept, report


def _clean_covariances(gnss: GnssFixes, g: GnssConfig) -> tuple[np.ndarray, np.ndarray]:
    """Cleaned covariances (n, 3, 3) and a mask of replaced ones."""
    cov = np.array(gnss.cov, dtype=float).reshape(len(gnss), 3, 3)
    finite = np.all(np.isfinite(cov.reshape(-1, 9)), axis=1)
    cov = np.where(finite[:, None, None], cov, 0.0)
    cov = 0.5 * (cov + np.swapaxes(cov, 1, 2))
    w, v = np.linalg.eigh(cov)
    scale = np.maximum(np.abs(cov).max(axis=(1, 2)), 1e-30)
    psd = w[:, 0] >= -1e-9 * scale
    positive = w[:, 2] > 0.0
    replaced = (np.asarray(gnss.cov_type).astype(int) == 0) | ~finite | ~psd | ~positive
    floor = g.covariance.floor_sigma**2
    w = np.maximum(w, floor)
    cov = np.einsum("nij,nj,nkj->nik", v, w, v)
    default = np.diag([g.covariance.default_sigma_h**2, g.covariance.default_sigma_h**2, g.covariance.default_sigma_v**2])
    cov[replaced] = np.maximum(default, floor * np.eye(3))
    return cov, replaced


@dataclass(frozen=True, eq=False)
class GnssClasses:
    """Classification of n fixes: quality (n,) int8 QUALITY_*; cov (n, 3, 3) cleaned ENU m^2
    (not yet scaled by the weight); replaced (n,) bool (covariance unknown or unusable);
    sigma_h (n,) m; weight (n,) information scale (fixed 1, float gnss.floating.weight, else 0)."""

    quality: np.ndarray
    cov: np.ndarray
    replaced: np.ndarray
    sigma_h: np.ndarray
    weight: np.ndarray


def classify_gnss(gnss: GnssFixes, g: GnssConfig) -> GnssClasses:
    """Classify and weight GNSS fixes by the rules of the module docstring (batch and live)."""
    n = len(gnss)
    cov, replaced = _clean_covariances(gnss, g)
    sigma_h = np.sqrt(np.linalg.eigvalsh(cov[:, :2, :2])[:, 1]) if n else np.zeros(0)
    finite = np.all(np.isfinite(np.asarray(gnss.lla, dtype=float)), axis=1)
    status = np.asarray(gnss.status).astype(int)
    quality = np.full(n, QUALITY_SINGLE, dtype=np.int8)
    quality[~replaced & (sigma_h <= g.floating.max_sigma_h)] = QUALITY_FLOAT
    quality[(status >= g.fixed.min_status) & (sigma_h <= g.fixed.max_sigma_h)] = QUALITY_FIXED
    quality[(status < 0) | ~finite] = QUALITY_NONE
    weight = np.zeros(n)
    weight[quality == QUALITY_FIXED] = 1.0
    weight[quality == QUALITY_FLOAT] = max(float(g.floating.weight), 0.0)
    return GnssClasses(quality, cov, replaced, sigma_h, weight)


def classify_fixes(gnss: GnssFixes, cfg: Config) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(quality (n,) int8, cleaned cov (n,3,3), replaced (n,) bool): :func:`classify_gnss`."""
    c = classify_gnss(gnss, cfg.gnss)
    return c.quality, c.cov, c.replaced


def choose_origin(gnss: GnssFixes, cfg: Config) -> LocalFrame:
    """frame.origin_lla if set, else the first RTK-fixed fix (else the first float fix)."""
    if cfg.frame.origin_lla:
        return LocalFrame(cfg.frame.origin_lla)
    if len(gnss) == 0:
        raise DataError(f"topic {cfg.topics.gnss}: no GNSS fixes to place the map origin")
    order = np.argsort(gnss.t_ns, kind="stable")
    quality, _, _ = classify_fixes(gnss.select(order), cfg)
    for q in (QUALITY_FIXED, QUALITY_FLOAT):
        idx = np.flatnonzero(quality == q)
        if idx.size:
            return LocalFrame(gnss.lla[order[idx[0]]])
    raise DataError(
        f"topic {cfg.topics.gnss}: no fixed or float fix to place the map origin; set frame.origin_lla in the config"
    )


def prepare_gnss(gnss: GnssFixes, cfg: Config, frame: LocalFrame) -> GnssEpochs:
    """Sort, deduplicate, classify and weight GNSS epochs; positions in map ENU."""
    if len(gnss) == 0:
        raise DataError(f"topic {cfg.topics.gnss}: no GNSS fixes")
    index, non_monotonic, duplicates = _sort_unique(gnss.t_ns)
    gnss = gnss.select(index)
    classes = classify_gnss(gnss, cfg.gnss)
    quality, cov, replaced = classes.quality, classes.cov, classes.replaced
    enu = np.full((len(gnss), 3), np.nan)
    ok = quality != QUALITY_NONE
    if np.any(ok):
        enu[ok] = frame.lla_to_enu(gnss.lla[ok])
    weight = classes.weight
    keep = weight > 0.0
    counts = {name: int(np.count_nonzero(quality == q)) for q, name in QUALITY_NAMES.items()}
    report = {
        "epochs_in": int(index.shape[0] + duplicates),
        "classes": counts,
        "used": int(np.count_nonzero(keep)),
        "non_monotonic_stamps": non_monotonic,
        "duplicate_stamps": duplicates,
        "cov_replaced": int(np.count_nonzero(replaced)),
        "rules": {
            "fixed": f"status >= {cfg.gnss.fixed.min_status} and sigma_h <= {cfg.gnss.fixed.max_sigma_h} m",
            "float": f"reported covariance, sigma_h <= {cfg.gnss.floating.max_sigma_h} m (weight {cfg.gnss.floating.weight})",
            "unknown covariance": f"default sigma {cfg.gnss.covariance.default_sigma_h} m; fixed by status, else single",
        },
    }
    if not np.any(keep):
        raise DataError(
            f"topic {cfg.topics.gnss}: none of {len(gnss)} fixes is usable ({counts}); "
            "check gnss.fixed.max_sigma_h / gnss.floating.max_sigma_h / gnss.floating.weight"
        )
    return GnssEpochs(gnss.t_ns, enu, cov, quality, weight, keep, report)
