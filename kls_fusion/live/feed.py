"""Feed the live engine from containers in arrival order, and time it (tests, bench, replay).

Arrival order: every message gets an arrival time (its stamp plus a per-sensor latency,
or the bag's log time) and the streams are merged by it, ties broken IMU first, then
encoder, then GNSS.  ``run_engine`` calls ``add_imu`` per IMU sample and ``update`` after
it (timed apart: the per-IMU-message time is the propagation only, the smoother updates
are timed per keyframe by the engine), GNSS and encoder per message.
"""
from __future__ import annotations

import time
from array import array
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from kls_fusion.live.engine import KeyframeRecord, LiveEngine, LivePose
from kls_fusion.types import FrameAngles, GnssFixes, ImuSamples, PoseSamples

IMU, ENCODER, GNSS = 0, 1, 2


def merge_events(
    imu: ImuSamples,
    gnss: GnssFixes,
    frame_angles: FrameAngles | None = None,
    *,
    imu_arrival_ns: np.ndarray | None = None,
    gnss_arrival_ns: np.ndarray | None = None,
    encoder_arrival_ns: np.ndarray | None = None,
    gnss_latency_ns: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """(kind (m,) int8, index (m,) int64) of all messages sorted by arrival time.

    Arrival defaults to the stamp (GNSS: stamp + ``gnss_latency_ns``); pass arrays to
    reorder messages (e.g. shuffled arrivals in tests, log times from a bag).
    """
    parts_t, parts_k, parts_i = [], [], []
    streams: list[tuple[int, int, np.ndarray | None, np.ndarray]] = [
        (IMU, len(imu), imu_arrival_ns, imu.t_ns),
        (GNSS, len(gnss), gnss_arrival_ns, gnss.t_ns + gnss_latency_ns),
    ]
    if frame_angles is not None:
        streams.append((ENCODER, len(frame_angles), encoder_arrival_ns, frame_angles.t_ns))
    for kind, n, arrival, default in streams:
        parts_t.append(np.asarray(default if arrival is None else arrival, dtype=np.int64))
        parts_k.append(np.full(n, kind, dtype=np.int8))
        parts_i.append(np.arange(n, dtype=np.int64))
    t = np.concatenate(parts_t)
    k = np.concatenate(parts_k)
    i = np.concatenate(parts_i)
    order = np.lexsort((k, t))
    return k[order], i[order]


@dataclass
class EngineRun:
    """What a run produced: the poses (one per in-order IMU sample once tracking), their
    ROS-order covariance diagonals (n, 6) if requested, per-IMU-message processing times
    (s), the keyframe log and the final health."""

    poses: PoseSamples
    cov_diag: np.ndarray | None
    imu_seconds: np.ndarray
    keyframes: list[KeyframeRecord]
    health: dict[str, Any]
    wall_s: float
    states: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int8))


def run_engine(
    engine: LiveEngine,
    imu: ImuSamples,
    gnss: GnssFixes,
    frame_angles: FrameAngles | None = None,
    *,
    order: tuple[np.ndarray, np.ndarray] | None = None,
    gnss_latency_ns: int = 0,
    with_cov: bool = False,
    on_pose: Callable[[LivePose], None] | None = None,
    collect: bool = True,
) -> EngineRun:
    """Feed everything through ``engine`` in arrival ``order`` (default :func:`merge_events`).

    ``collect=False`` keeps no poses (memory measurements over long runs)."""
    from kls_fusion.live.engine import STATE_CODES

    kinds, idx = order if order is not None else merge_events(imu, gnss, frame_angles, gnss_latency_ns=gnss_latency_ns)
    t_imu = imu.t_ns.tolist()
    gyro, accel = imu.gyro, imu.accel
    enc_t = frame_angles.t_ns if frame_angles is not None else None
    per_imu = array("d")
    out_t: list[int] = []
    out_p: list[np.ndarray] = []
    out_q: list[np.ndarray] = []
    out_c: list[np.ndarray] = []
    out_s: list[int] = []
    clock = time.perf_counter
    add_imu, update = engine.add_imu, engine.update
    wall0 = clock()
    for kind, i in zip(kinds.tolist(), idx.tolist()):
        if kind == IMU:
            a = clock()
            pose = add_imu(t_imu[i], gyro[i], accel[i])
            per_imu.append(clock() - a)
            update()
            if collect and pose is not None and (not out_t or pose.t_ns > out_t[-1]):
                out_t.append(pose.t_ns)
                out_p.append(pose.p)
                out_q.append(pose.q)
                out_s.append(STATE_CODES[pose.state])
                if with_cov:
                    out_c.append(np.diag(pose.cov).copy())
                if on_pose is not None:
                    on_pose(pose)
        elif kind == GNSS:
            engine.add_gnss(gnss.select(slice(i, i + 1)))
        else:
            assert frame_angles is not None and enc_t is not None
            engine.add_frame_angles(frame_angles.select(slice(i, i + 1)))
    wall = clock() - wall0
    n = len(out_t)
    poses = PoseSamples(
        t_ns=np.asarray(out_t, dtype=np.int64),
        p=np.asarray(out_p, dtype=float).reshape(n, 3),
        q=np.asarray(out_q, dtype=float).reshape(n, 4),
    )
    return EngineRun(
        poses=poses,
        cov_diag=np.asarray(out_c).reshape(n, 6) if with_cov else None,
        imu_seconds=np.frombuffer(per_imu, dtype=float).copy(),
        keyframes=engine.drain_keyframe_log(),
        health=engine.health(),
        wall_s=wall,
        states=np.asarray(out_s, dtype=np.int8),
    )


def pose_errors(poses: PoseSamples, truth: PoseSamples) -> tuple[np.ndarray, np.ndarray]:
    """(position error norm (n,) m, heading error (n,) rad) of poses against truth at the
    same times (truth interpolated by :func:`kls_fusion.evaluation.trajectory_errors.interpolate_poses`).
    Heading error = the rotation about map up of R_est R_true^T.  Truth gaps of any length are
    interpolated across; poses outside the truth's time span have no truth: NaN in both (never
    extrapolated)."""
    from kls_fusion.evaluation.trajectory_errors import interpolate_poses
    from kls_fusion.geometry import so3

    err = np.full(len(poses), np.nan)
    heading = np.full(len(poses), np.nan)
    if len(poses) == 0:
        return err, heading
    p_true, q_true, ok = interpolate_poses(truth, poses.t_ns, max_gap_s=np.inf)
    R_rel = so3.quat_to_matrix(poses.q[ok]) @ np.swapaxes(so3.quat_to_matrix(q_true), -1, -2)
    heading[ok] = np.arctan2(R_rel[:, 1, 0] - R_rel[:, 0, 1], R_rel[:, 0, 0] + R_rel[:, 1, 1])
    err[ok] = np.linalg.norm(poses.p[ok] - p_true, axis=1)
    return err, heading
