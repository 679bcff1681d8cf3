"""Odometry / PoseStamped / Path / TFMessage / DiagnosticArray -> numpy (inverse of the builders)."""
from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from kls_fusion.types import MessageError, PoseSamples
from msg_adapters.builders import Diagnostic
from msg_adapters.common import stamp_to_ns, stamps_ns
from msg_adapters.typesys import byte_to_int


def _pose_arrays(poses: Sequence[Any]) -> tuple[np.ndarray, np.ndarray]:
    n = len(poses)
    p = np.array([(x.position.x, x.position.y, x.position.z) for x in poses], dtype=np.float64).reshape(n, 3)
    q = np.array(
        [(x.orientation.x, x.orientation.y, x.orientation.z, x.orientation.w) for x in poses], dtype=np.float64
    ).reshape(n, 4)
    return p, q


def poses_from_odometry(msgs: Sequence[Any]) -> PoseSamples:
    """Odometry messages -> PoseSamples with ``cov`` (n, 6, 6); frame/child from the first message."""
    p, q = _pose_arrays([m.pose.pose for m in msgs])
    cov = np.array([np.asarray(m.pose.covariance, dtype=np.float64) for m in msgs]).reshape(len(msgs), 6, 6)
    frame = str(msgs[0].header.frame_id) if len(msgs) else "map"
    child = str(msgs[0].child_frame_id) if len(msgs) else "imu"
    return PoseSamples(t_ns=stamps_ns(msgs), p=p, q=q, cov=cov, frame=frame, child=child)


def poses_from_pose_stamped(msgs: Sequence[Any], *, child: str = "imu") -> PoseSamples:
    """PoseStamped messages -> PoseSamples (frame from the first header)."""
    p, q = _pose_arrays([m.pose for m in msgs])
    frame = str(msgs[0].header.frame_id) if len(msgs) else "map"
    return PoseSamples(t_ns=stamps_ns(msgs), p=p, q=q, frame=frame, child=child)


def poses_from_path(msg: Any, *, child: str = "imu") -> PoseSamples:
    """Path -> PoseSamples of its poses (frame from the Path header)."""
    out = poses_from_pose_stamped(list(msg.poses), child=child)
    return PoseSamples(t_ns=out.t_ns, p=out.p, q=out.q, frame=str(msg.header.frame_id), child=child)


def poses_from_tf(msgs: Sequence[Any], parent: str, child: str) -> PoseSamples:
    """All ``parent -> child`` transforms in TFMessages, in message order; MessageError if none."""
    picked = [t for m in msgs for t in m.transforms if t.header.frame_id == parent and t.child_frame_id == child]
    if msgs and not picked:
        seen = sorted({f"{t.header.frame_id}->{t.child_frame_id}" for m in msgs for t in m.transforms})
        raise MessageError(f"no transform {parent}->{child} in the TF messages (found: {', '.join(seen) or 'none'})")
    n = len(picked)
    p = np.array([(t.transform.translation.x, t.transform.translation.y, t.transform.translation.z)
                  for t in picked], dtype=np.float64).reshape(n, 3)
    q = np.array([(t.transform.rotation.x, t.transform.rotation.y, t.transform.rotation.z, t.transform.rotation.w)
                  for t in picked], dtype=np.float64).reshape(n, 4)
    t_ns = np.fromiter((stamp_to_ns(t.header.stamp) for t in picked), dtype=np.int64, count=n)
    return PoseSamples(t_ns=t_ns, p=p, q=q, frame=parent, child=child)


def diagnostics_from_msg(msg: Any) -> list[Diagnostic]:
    """DiagnosticArray -> list of :class:`Diagnostic` (values as strings)."""
    return [
        Diagnostic(
            name=str(s.name),
            level=byte_to_int(s.level),
            message=str(s.message),
            hardware_id=str(s.hardware_id),
            values={str(kv.key): str(kv.value) for kv in s.values},
        )
        for s in msg.status
    ]
