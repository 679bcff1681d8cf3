"""GNSS fix classification and weighting for the live engine (the rules of :class:`GnssConfig`).

An epoch is 'fixed' when ``status >= fixed_min_status`` and its horizontal sigma is at
most ``fixed_max_sigma_h``; 'float' when the sigma is at most ``float_max_sigma_h`` (its
covariance divided by ``float_weight``; dropped when that is 0); everything else
('single', status -1/-2, non-finite) is dropped.  Sigmas below ``cov_floor_sigma`` are
raised to it.  A fix without a covariance (``position_covariance_type`` 0) gets
``fixed_max_sigma_h`` horizontally and twice that vertically when its status says fixed.
"""
from __future__ import annotations

import numpy as np

from kls_fusion.config import GnssConfig
from msg_adapters.containers import GnssFixes

FIXED = 0
FLOAT = 1
SINGLE = 2
NONE = 3
QUALITY_NAMES = ("fixed", "float", "single", "none")


def classify_fixes(fixes: GnssFixes, cfg: GnssConfig) -> tuple[np.ndarray, np.ndarray]:
    """(quality (n,) int codes FIXED/FLOAT/SINGLE/NONE, cov (n, 3, 3) ENU m^2 to use).

    The returned covariance already carries the float down-weighting and the floor.
    """
    n = len(fixes)
    cov = np.array(fixes.cov, dtype=float, copy=True).reshape(n, 3, 3)
    status = np.asarray(fixes.status).astype(int)
    finite = np.isfinite(fixes.lla).all(axis=1)
    unknown = np.asarray(fixes.cov_type).astype(int) == 0
    if unknown.any():
        s = cfg.fixed_max_sigma_h
        cov[unknown] = np.diag([s * s, s * s, 4.0 * s * s])
    sigma_h = np.sqrt(np.maximum(cov[:, 0, 0], cov[:, 1, 1]))
    quality = np.full(n, SINGLE, dtype=np.int8)
    fixed = (status >= cfg.fixed_min_status) & (sigma_h <= cfg.fixed_max_sigma_h)
    flt = ~fixed & (status >= 0) & (sigma_h <= cfg.float_max_sigma_h)
    quality[fixed] = FIXED
    quality[flt] = FLOAT
    quality[(status < 0) | ~finite] = NONE
    floor2 = cfg.cov_floor_sigma**2
    d = np.arange(3)
    cov[:, d, d] = np.maximum(cov[:, d, d], floor2)
    if cfg.float_weight > 0:
        cov[quality == FLOAT] /= cfg.float_weight
    else:
        quality[quality == FLOAT] = SINGLE
    return quality, cov
