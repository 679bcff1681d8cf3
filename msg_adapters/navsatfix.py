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

from kls_fusion.types import GnssFixes, MessageError
from msg_adapters.common import SkippedMessage, first_bad_row, header_msg, stamp_to_ns, stamps_ns, where
from msg_adapters.typesys import MessageTypes, resolve

NAVSATFIX_TYPE = "sensor_msgs/msg/NavSatFix"


def gnss_from_msgs(
    msgs: Sequence[Any], *, topic: str = "", first_index: int = 0, skipped: list[SkippedMessage] | None = None
) -> GnssFixes:
    """NavSatFix messages -> GnssFixes in message order (``t_ns`` = header stamp).

    Receivers publish NaN positions while they have no fix, so non-finite latitude,
    longitude or altitude are accepted only with ``status < 0`` (they stay NaN; consumers
    drop status -1/-2).  With ``status >= 0`` they raise MessageError naming topic, message
    index and stamp; so do non-finite covariances unless the covariance type is unknown (0),
    in which case the entries are set to 0.  With a ``skipped`` list (tolerant), such epochs
    are left out and appended to it instead (a fix without a position is no fix), and so are
    messages whose fields are not numbers of the NavSatFix layout.
    """
    if skipped is not None:
        return _gnss_tolerant(msgs, topic=topic, first_index=first_index, skipped=skipped)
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


def _row(m: Any) -> tuple[int, tuple[float, float, float], np.ndarray, int, int]:
    cov = np.asarray(m.position_covariance, dtype=np.float64).reshape(9)
    t = stamp_to_ns(m.header.stamp)
    lla = (float(m.latitude), float(m.longitude), float(m.altitude))
    return t, lla, cov, int(m.status.status), int(m.position_covariance_type)


def _gnss_tolerant(msgs: Sequence[Any], *, topic: str, first_index: int, skipped: list[SkippedMessage]) -> GnssFixes:
    """gnss_from_msgs leaving out (and recording) the epochs the strict rules refuse."""
    rows: list[tuple[int, tuple[float, float, float], np.ndarray, int, int] | None] = []
    for k, m in enumerate(msgs):
        try:
            rows.append(_row(m))
        except (AttributeError, TypeError, ValueError, OverflowError) as exc:
            skipped.append(SkippedMessage(first_index + k, _stamp_of(m), f"not a NavSatFix: {exc}"))
            rows.append(None)
    keep = [k for k, r in enumerate(rows) if r is not None and -128 <= r[3] <= 127 and -128 <= r[4] <= 127]
    kept = set(keep)
    for k, r in enumerate(rows):
        if r is not None and k not in kept:
            reason = f"status {r[3]} / covariance type {r[4]} out of range"
            skipped.append(SkippedMessage(first_index + k, r[0], reason))
    good = [r for r in (rows[k] for k in keep) if r is not None]  # (all of them: keep has no None)
    n = len(good)
    t_ns = np.array([r[0] for r in good], dtype=np.int64).reshape(n)
    lla = np.array([r[1] for r in good], dtype=np.float64).reshape(n, 3)
    cov = np.array([r[2] for r in good], dtype=np.float64).reshape(n, 3, 3)
    status = np.array([r[3] for r in good], dtype=np.int8).reshape(n)
    cov_type = np.array([r[4] for r in good], dtype=np.int8).reshape(n)
    has_fix = status >= 0
    bad_pos = ~np.isfinite(lla).all(axis=1) & has_fix
    bad_cov = ~np.isfinite(cov).all(axis=(1, 2)) & has_fix & (cov_type != 0) & ~bad_pos
    for j in np.flatnonzero(bad_pos | bad_cov).tolist():
        what = (f"non-finite position {lla[j].tolist()} with status {int(status[j])} (a fix)" if bad_pos[j]
                else f"non-finite position_covariance (type {int(cov_type[j])})")
        skipped.append(SkippedMessage(first_index + keep[j], int(t_ns[j]), what))
    skipped.sort(key=lambda s: s.index)
    ok = ~(bad_pos | bad_cov)
    cov = np.where(np.isfinite(cov), cov, 0.0)
    frame = str(msgs[keep[0]].header.frame_id) if keep else "gnss"
    return GnssFixes(t_ns=t_ns[ok], lla=lla[ok], cov=cov[ok], status=status[ok], cov_type=cov_type[ok],
                     frame_id=frame)


def _stamp_of(m: Any) -> int | None:
    try:
        return stamp_to_ns(m.header.stamp)
    except (AttributeError, TypeError, ValueError):
        return None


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
