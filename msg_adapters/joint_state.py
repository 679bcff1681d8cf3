"""sensor_msgs/msg/JointState (the head's encoder angle) <-> :class:`FrameAngles`."""
from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from kls_fusion.types import FrameAngles, MessageError
from msg_adapters.common import first_bad_row, header_msg, stamps_ns, where
from msg_adapters.typesys import MessageTypes, float_seq, resolve

JOINT_STATE_TYPE = "sensor_msgs/msg/JointState"


def frame_angles_from_msgs(
    msgs: Sequence[Any],
    joint_name: str = "frame",
    *,
    topic: str = "",
    first_index: int = 0,
    allow_missing: bool = False,
) -> FrameAngles:
    """JointState messages -> FrameAngles of joint ``joint_name`` (rad, as published).

    Messages that do not name the joint are skipped (a topic may carry several joint
    groups); if no message names it, MessageError lists the names seen (unless
    ``allow_missing``: then the result is empty, for callers converting in chunks).  A message that
    names the joint without a position for it, or with a non-finite one, raises
    MessageError naming topic, message index and stamp.
    """
    n = len(msgs)
    if n == 0:
        return FrameAngles(t_ns=np.zeros(0, np.int64), angle=np.zeros(0))
    column: dict[tuple[str, ...], int] = {}
    cols = np.empty(n, dtype=np.int64)
    for k, m in enumerate(msgs):
        key = tuple(m.name)
        c = column.get(key)
        if c is None:
            c = key.index(joint_name) if joint_name in key else -1
            column[key] = c
        cols[k] = c
    t_ns = stamps_ns(msgs)
    present = cols >= 0
    if not present.any() and not allow_missing:
        seen = sorted({name for key in column for name in key})
        raise MessageError(
            f"{'topic ' + topic if topic else 'JointState messages'}: no message names joint "
            f"{joint_name!r} (names seen: {', '.join(seen) or 'none'}); set topics.frame_joint_name"
        )
    lengths = np.fromiter((len(m.position) for m in msgs), dtype=np.int64, count=n)
    ok = ~present | (lengths > cols)
    if not ok.all():
        i = first_bad_row(ok)
        raise MessageError(
            f"{where(topic, first_index + i, int(t_ns[i]))}: JointState names {joint_name!r} "
            f"but has {int(lengths[i])} positions"
        )
    if not present.any():
        return FrameAngles(t_ns=np.zeros(0, np.int64), angle=np.zeros(0))
    sel = np.flatnonzero(present)
    angle = np.fromiter((msgs[k].position[cols[k]] for k in sel.tolist()), dtype=np.float64, count=sel.size)
    ok = np.isfinite(angle)
    if not ok.all():
        i = int(sel[first_bad_row(ok)])
        raise MessageError(f"{where(topic, first_index + i, int(t_ns[i]))}: non-finite joint position")
    return FrameAngles(t_ns=t_ns[sel], angle=angle)


def frame_angles_to_msgs(
    angles: FrameAngles,
    *,
    joint_name: str = "frame",
    types: MessageTypes | None = None,
    frame_id: str = "base_link",
    velocity: np.ndarray | None = None,
) -> list[Any]:
    """FrameAngles -> JointState messages with the one joint ``joint_name``.

    ``velocity`` (n,) rad/s is optional (empty velocity arrays otherwise).
    """
    cls = resolve(types, JOINT_STATE_TYPE)
    vel = None if velocity is None else np.asarray(velocity, dtype=np.float64).reshape(-1)
    empty = np.zeros(0)
    out = []
    for k, (t, a) in enumerate(zip(angles.t_ns.tolist(), angles.angle.tolist())):
        out.append(
            cls(
                header=header_msg(t, frame_id, types),
                name=[joint_name],
                position=float_seq(cls, [a]),
                velocity=float_seq(cls, empty if vel is None else vel[k : k + 1]),
                effort=float_seq(cls, empty),
            )
        )
    return out
