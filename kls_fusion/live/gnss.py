"""GNSS fix classification and weighting for the live engine.

The rule is the batch estimators' one, :func:`kls_fusion.estimation.inertial.preprocess.classify_gnss`
(NavSatStatus and covariance; see that module's docstring); here the covariance to use is
returned with the float down-weighting applied (divided by ``gnss.floating.weight``).
"""
from __future__ import annotations

import numpy as np

from kls_fusion.config import GnssConfig
from kls_fusion.estimation.inertial.preprocess import (
    QUALITY_FIXED,
    QUALITY_FLOAT,
    QUALITY_NAMES,
    QUALITY_NONE,
    QUALITY_SINGLE,
    classify_gnss,
)
from kls_fusion.types import GnssFixes

FIXED = QUALITY_FIXED
FLOAT = QUALITY_FLOAT
SINGLE = QUALITY_SINGLE
NONE = QUALITY_NONE
__all__ = ["FIXED", "FLOAT", "SINGLE", "NONE", "QUALITY_NAMES", "classify_fixes"]


def classify_fixes(fixes: GnssFixes, cfg: GnssConfig) -> tuple[np.ndarray, np.ndarray]:
    """(quality (n,) int8 FIXED/FLOAT/SINGLE/NONE, cov (n, 3, 3) ENU m^2 to use).

    The covariance is the cleaned one (floor, unknown ones replaced by the default sigmas)
    divided by the class weight for float epochs; epochs of weight 0 are SINGLE or NONE.
    """
    c = classify_gnss(fixes, cfg)
    cov = c.cov.copy()
    flt = c.quality == FLOAT
    quality = c.quality.copy()
    if cfg.floating.weight > 0:
        cov[flt] /= cfg.floating.weight
    else:
        quality[flt] = SINGLE
    return quality, cov
