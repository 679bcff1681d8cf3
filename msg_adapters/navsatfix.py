"""sensor_msgs/msg/NavSatFix <-> :class:`GnssFixes`.

NavSatFix carries WGS84 latitude/longitude (deg), ellipsoidal height (m) and
``position_covariance`` (ENU, m^2, row-major) with ``position_covariance_type``
(0 unknown, 1 approximated, 2 diagonal known, 3 known).  ``status.status``: -2 unknown,
-1 no fix, 0 fix, 1 SBAS, 2 GBAS (the usual RTK flag; NavSatStatus has no fixed/float).
"""
from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from kls_fusion.errors import MessageError
from msg_adapters.common import first_bad_row, header_msg, stamps_ns, where
from msg_adapters.containers import GnssFixes
from msg_adapters.typesys import MessageTypes, resolve

NAVSATFIX_TYPE = "sensor_msgs/msg/NavSatFix"


def gnss_from_msgs(msgs: Sequence[Any], *, topic: str = "", first_index: int = 0) -> GnssFixes:
    """NavSatFix messages -> GnssFixes in message order (``t_ns`` = header stamp).

    Receivers publish NaN positions while they have no fix, so non-finite latitude,
    longitude or altitude are accepted only with ``status < 0`` (they stay NaN; consumers
    drop status -1/-2).  With ``status >= 0`` they raise MessageError naming topic, message
    index and stamp; so do non-finite covariances unless the covariance type is unknown (0),
    in which case the entries are set to 0.
    """
    n = len(msgs)
    lla = np.array([(m.latitude, m.longitude, m.altitude) for m in msgs], dtype=np.float64).reshape(n, 3)
    cov = np.array([np.asarray(m.position_covariance, dtype=np.float64) for m in msgs]).reshape(n, 3, 3)
    status = np.fromiter((m.status.status for m in msgs), dtype=np.int8, count=n)
    cov_type = np.fromiter((m.position_covariance_type for m in msgs), dtype=np.int8, count=n)
    t_ns = stamps_ns(msgs)

    has_fix = status >= 0
    ok = np.isfinite(lla).all(axis=1) | ~has_fix
    if not ok.all():
        i = first_bad_row(ok)
        raise MessageError(
            f"{where(topic, first_index + i, int(t_ns[i]))}: non-finite NavSatFix position "
            f"{lla[i].tolist()} with status {int(status[i])} (a fix)"
        )
    cov_finite = np.isfinite(cov).all(axis=(1, 2))
    ok = cov_finite | ~has_fix | (cov_type == 0)
    if not ok.all():
        i = first_bad_row(ok)
        raise MessageError(
            f"{where(topic, first_index + i, int(t_ns[i]))}: non-finite NavSatFix position_covariance "
            f"(type {int(cov_type[i])})"
        )
    if not cov_finite.all():
        cov = np.where(np.isfinite(cov), cov, 0.0)
    return GnssFixes(
        t_ns=t_ns,
        lla=lla,
        cov=cov,
        status=status,
        cov_type=cov_type,
        frame_id=str(msgs[0].header.frame_id) if n else "gnss",
    )


def gnss_to_msgs(
    fixes: GnssFixes,
    *,
    frame_id: str = "gnss",
    types: MessageTypes | None = None,
    service: int = 1,
) -> list[Any]:
    """GnssFixes -> list of NavSatFix messages (``service`` bit mask, 1 = GPS)."""
    fix_cls = resolve(types, NAVSATFIX_TYPE)
    status_cls = resolve(types, "sensor_msgs/msg/NavSatStatus")
    lla = fixes.lla.tolist()
    cov = fixes.cov.reshape(-1, 9).astype(np.float64)
    status = fixes.status.tolist()
    cov_type = fixes.cov_type.tolist()
    out = []
    for k, t in enumerate(fixes.t_ns.tolist()):
        out.append(
            fix_cls(
                header=header_msg(t, frame_id, types),
                status=status_cls(status=int(status[k]), service=int(service)),
                latitude=lla[k][0],
                longitude=lla[k][1],
                altitude=lla[k][2],
                position_covariance=cov[k].copy(),
                position_covariance_type=int(cov_type[k]),
            )
        )
    return out
