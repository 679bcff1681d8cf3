"""Ground control in step 6: plane features against surveyed control surfaces, target centres
against surveyed control points.

Control surfaces (:class:`~kls_fusion.io.control.ControlPlanes`: unit normal n_j, offset d_j, survey
1-sigma s_j along the normal).  A plane feature matched to surface j
(:func:`~kls_fusion.lidar.control_matching.match_control_planes`) gives the point-to-plane residual

    r = (n_j . c~ - d_j - e_j) / sigma_d,      c~ = R (M c_s + l [+ K_c dm]) + p     (eq. 2.6)

with c~ the feature centre georeferenced at its time (the same model, swept-feature terms included,
as the object-plane constraints: :func:`~kls_fusion.estimation.residuals.plane_residuals.plane_residuals`)
and the surface FIXED.  e_j is the surface's survey error, one unknown per surface (block
``control_plane_offsets``) with the prior ``e_j ~ N(0, s_j^2)``: every feature on a surface shares it.
Marginally each residual has the 1-sigma ``sqrt(sigma_d^2 + s_j^2)``, and the N features of one
surface carry the survey error once, not N times (a per-feature ``sqrt(sigma_d^2 + s_j^2)`` without
the shared unknown would make a 3 mm surface seen by 100 features a 0.3 mm datum).

Control points (signalised targets: a sphere's or a planar target's centre x_j, 1-sigma s_j per axis).
A target centre estimated from the scan points of one pass (:func:`fit_sphere`,
:func:`target_observations`), expressed in the scanner frame at the pass's mean time t with the
trajectory and mount it was georeferenced with, gives the 3-D residual

    r = W (R (M y_s + l) + p - x_j - e_j)

with W the whitening of the centre fit's covariance and e_j (3,) the point's survey error (block
``control_point_offsets``, prior ``N(0, s_j^2 I)``).  The rigid model holds for a target seen within a
fraction of a second, where the trajectory's correction is a smooth shift.

Both blocks chain the rotation (right perturbation at t), position, IMU delay, lever arm and boresight
Jacobians with the spline Jacobians as :class:`~kls_fusion.estimation.residuals.plane_block.PlaneBlock`
does; the tests check every block against :func:`~kls_fusion.estimation.residuals.numdiff.numerical_jacobian`.
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from kls_fusion.errors import EstimationError
from kls_fusion.estimation.residuals.plane_block import BORESIGHT, L_SCANNER, PlaneBlock
from kls_fusion.estimation.residuals.plane_residuals import PlaneRows, plane_residuals
from kls_fusion.estimation.solver.problem import JacobianBlock, Linearization, ParameterBlock, RobustLoss
from kls_fusion.estimation.spline.so3_spline import So3Eval
from kls_fusion.estimation.spline.trajectory import (
    IMU_DELAY,
    POSITION,
    POSITION_ORDER,
    ROTATION,
    ROTATION_ORDER,
    StickyWindows,
    TrajectoryModel,
)
from kls_fusion.geometry import so3
from kls_fusion.io.control import ControlPlanes
from kls_fusion.lidar.control_matching import ControlMatches
from kls_fusion.lidar.correspondences import ObjectPlanes, PlaneAssociation, in_plane_axes
from kls_fusion.lidar.features import PlaneFeatures

CONTROL_PLANE_OFFSETS = "control_plane_offsets"  # (q,) m survey error of each used control surface along its normal
CONTROL_POINT_OFFSETS = "control_point_offsets"  # (q, 3) m survey error of each used control point, map axes


def _mv(A: np.ndarray, v: np.ndarray) -> np.ndarray:
    out: np.ndarray = np.einsum("nij,nj->ni", A, v)
    return out


class _SplineChain:
    """Spline evaluation at fixed physical times and the chain rule from (rotation, position,
    velocity) Jacobians at those times to the spline's control points and the IMU delay."""

    def __init__(self, model: TrajectoryModel, t_ns: np.ndarray, knot_margin: float) -> None:
        self.model = model
        self.t_s = model.seconds(np.asarray(t_ns, dtype=np.int64))
        self.windows = {POSITION: StickyWindows(POSITION_ORDER, knot_margin),
                        ROTATION: StickyWindows(ROTATION_ORDER, knot_margin)}

    def with_delay(self, params: Mapping[str, ParameterBlock], jacobians: bool) -> bool:
        return bool(jacobians and self.model.time_base == "imu" and IMU_DELAY in params
                    and not params[IMU_DELAY].fixed)

    def evaluate(self, params: Mapping[str, ParameterBlock], jacobians: bool, velocity: bool
                 ) -> tuple[So3Eval, np.ndarray, list[np.ndarray], list[np.ndarray]]:
        delay = self.with_delay(params, jacobians)
        t = self.model.spline_time(self.t_s, params)
        rot = self.model.rotation(params).evaluate(t, derivatives=int(delay), jacobians=jacobians)
        start_p, ws, vals = self.model.position(params).evaluate_all(t, int(delay) + int(velocity))
        return rot, start_p, ws, vals

    def blocks(self, params: Mapping[str, ParameterBlock], rot: So3Eval, start_p: np.ndarray, ws: list[np.ndarray],
               vals: list[np.ndarray], J_rot: np.ndarray, J_pos: np.ndarray, J_vel: np.ndarray | None
               ) -> list[JacobianBlock]:
        """Jacobian blocks of POSITION, ROTATION (and IMU_DELAY) from the (n, rows, 3) Jacobians w.r.t.
        a right rotation perturbation, the position and the velocity at the rows' times."""
        m = self.model
        vp = np.concatenate([J_pos * ws[0][:, k, None, None] + (0.0 if J_vel is None else J_vel * ws[1][:, k, None, None])
                             for k in range(POSITION_ORDER)], axis=2)
        assert rot.J_R is not None
        vr = np.concatenate([J_rot @ rot.J_R[:, k] for k in range(ROTATION_ORDER)], axis=2)
        _, frac = m.grid.locate(m.spline_time(self.t_s, params))
        cp, vp = self.windows[POSITION].place(start_p, frac, vp, params[POSITION].value.shape[0])
        cr, vr = self.windows[ROTATION].place(rot.start, frac, vr, params[ROTATION].value.shape[0])
        out = [JacobianBlock(POSITION, cp, vp), JacobianBlock(ROTATION, cr, vr)]
        if self.with_delay(params, True):
            assert rot.omega is not None
            vd = _mv(J_rot, rot.omega) + _mv(J_pos, vals[1]) + (0.0 if J_vel is None else _mv(J_vel, vals[2]))
            out.append(JacobianBlock(IMU_DELAY, np.zeros((J_rot.shape[0], 1), np.int64), vd[:, :, None]))
        return out


# ----------------------------------------------------------------- control surfaces


def control_plane_rows(features: PlaneFeatures, matches: ControlMatches, planes: ControlPlanes) -> PlaneRows:
    """The rows of the matched features: ``plane`` indexes the control planes, (c0, n0) is the control
    surface (centre, unit normal) of each row, ``feature`` the features."""
    k1, k2 = in_plane_axes(planes.normal) if len(planes.ids) else (np.zeros((0, 3)), np.zeros((0, 3)))
    q = len(planes.ids)
    obj = ObjectPlanes(planes.centre, planes.normal, k1, k2, np.zeros(q, np.int64), np.zeros(q, np.int64))
    return PlaneRows.from_association(features, PlaneAssociation(obj, matches.feature.astype(np.int64),
                                                                 matches.plane.astype(np.int64)))


class ControlPlaneBlock:
    """Point-to-plane residuals of K features against fixed control surfaces (one row each).

    Args:
        model: the trajectory model; rows: :func:`control_plane_rows` (``plane`` indexes the offsets
            block ``CONTROL_PLANE_OFFSETS``, whose entries are the surfaces' survey errors);
        loss: robust loss on |r|, or None.
    """

    dim = 1

    def __init__(self, model: TrajectoryModel, rows: PlaneRows, loss: RobustLoss | None,
                 name: str = "control_plane", knot_margin: float = 0.05) -> None:
        self.model = model
        self.rows = rows
        self.loss = loss
        self.name = name
        self.sigma = np.maximum(np.asarray(rows.sigma_d, dtype=float), 1e-5)
        self._chain = _SplineChain(model, rows.t_ns, knot_margin)

    def __len__(self) -> int:
        return len(self.rows)

    def raw(self, params: Mapping[str, ParameterBlock]) -> np.ndarray:
        """(K,) n_j . c~ - d_j (m, the survey offsets not applied)."""
        lin = self.linearize(params, False)
        assert lin.raw is not None
        out: np.ndarray = lin.raw[:, 0] + params[CONTROL_PLANE_OFFSETS].value[self.rows.plane]
        return out

    def linearize(self, params: Mapping[str, ParameterBlock], jacobians: bool) -> Linearization:
        rows = self.rows
        terms = rows.mount_terms
        rot, start_p, ws, vals = self._chain.evaluate(params, jacobians, velocity=terms is not None)
        M, lever = PlaneBlock.mount(params)
        K = len(rows)
        pr = plane_residuals(rot.R, vals[0], rows.c_scanner, rows.n_scanner, M, lever, np.zeros((K, 3)),
                             rows.c0, rows.n0, rows.k1_0, rows.k2_0, jacobians=jacobians, mount_terms=terms,
                             v_map_imu=vals[1] if terms is not None else None)
        e = params[CONTROL_PLANE_OFFSETS].value[rows.plane]
        raw = -pr.r[:, 0] - e  # plane_residuals' r_d = (c0 - c~) . n = d - n . c~
        w = 1.0 / self.sigma
        r = (w * raw)[:, None]
        if not jacobians:
            return Linearization(r, [], raw[:, None])
        assert pr.J_rot is not None and pr.J_pos is not None and pr.J_lever is not None and pr.J_boresight is not None

        def row0(J: np.ndarray) -> np.ndarray:
            out: np.ndarray = -w[:, None, None] * J[:, 0:1, :]
            return out

        J_vel = row0(pr.J_vel) if terms is not None and pr.J_vel is not None else None
        eye3 = np.broadcast_to(np.arange(3), (K, 3))
        blocks = self._chain.blocks(params, rot, start_p, ws, vals, row0(pr.J_rot), row0(pr.J_pos), J_vel)
        blocks += [
            JacobianBlock(L_SCANNER, eye3, row0(pr.J_lever)),
            JacobianBlock(BORESIGHT, eye3, row0(pr.J_boresight)),
            JacobianBlock(CONTROL_PLANE_OFFSETS, rows.plane[:, None].astype(np.int64), -w[:, None, None] * np.ones((K, 1, 1))),
        ]
        return Linearization(r, blocks, raw[:, None])


# ----------------------------------------------------------------- control points (targets)


@dataclass(frozen=True)
class TargetObservations:
    """Target centres estimated from the scan (one per target and pass).

    point: (k,) int64 index into the control points; t_ns: (k,) int64 the pass's mean point time;
    c_scanner: (k, 3) m the centre in the scanner frame at t (through the trajectory and mount the
    points were georeferenced with); cov_map: (k, 3, 3) m^2 covariance of the fitted centre, map axes;
    n_points: (k,) int64; rms: (k,) m RMS of the points off the fitted surface.
    """

    point: np.ndarray
    t_ns: np.ndarray
    c_scanner: np.ndarray
    cov_map: np.ndarray
    n_points: np.ndarray
    rms: np.ndarray

    def __len__(self) -> int:
        return int(self.point.shape[0])

    def select(self, keep: np.ndarray) -> TargetObservations:
        return TargetObservations(self.point[keep], self.t_ns[keep], self.c_scanner[keep], self.cov_map[keep],
                                  self.n_points[keep], self.rms[keep])

    @classmethod
    def empty(cls) -> TargetObservations:
        zi = np.zeros(0, np.int64)
        return cls(zi, zi.copy(), np.zeros((0, 3)), np.zeros((0, 3, 3)), zi.copy(), np.zeros(0))


def control_point_residuals(R_map_imu: np.ndarray, p_map_imu: np.ndarray, c_scanner: np.ndarray,
                            M_imu_scanner: np.ndarray, l_imu_scanner: np.ndarray, x_map: np.ndarray, *,
                            jacobians: bool = True) -> tuple[np.ndarray, list[np.ndarray]]:
    """Raw residuals (k, 3) ``R (M c_s + l) + p - x`` and, with ``jacobians``, the (k, 3, 3) blocks
    [J_rot (right perturbation R Exp(d)), J_pos, J_lever, J_boresight (right perturbation M Exp(b))]."""
    R = np.asarray(R_map_imu, dtype=float)
    M = np.asarray(M_imu_scanner, dtype=float).reshape(3, 3)
    cs = np.asarray(c_scanner, dtype=float)
    y = cs @ M.T + np.asarray(l_imu_scanner, dtype=float).reshape(3)
    r = _mv(R, y) + np.asarray(p_map_imu, dtype=float) - np.asarray(x_map, dtype=float)
    if not jacobians:
        return r, []
    k = R.shape[0]
    J_rot = -R @ so3.hat(y)
    J_pos = np.broadcast_to(np.eye(3), (k, 3, 3)).copy()
    J_lever = R.copy()
    J_b = -(R @ M) @ so3.hat(cs)
    return r, [J_rot, J_pos, J_lever, J_b]


def _whitening(cov: np.ndarray) -> np.ndarray:
    """(k, 3, 3) W with W cov W^T = I (inverse Cholesky factor)."""
    C = np.asarray(cov, dtype=float) + 1e-12 * np.eye(3)[None]
    L = np.linalg.cholesky(C)
    out: np.ndarray = np.linalg.inv(L)
    return out


class ControlPointBlock:
    """3-D residuals of target centres against control points (module docstring).

    Args:
        model: the trajectory model; obs: the target observations (``point`` indexes ``x_map`` and the
            offsets block ``CONTROL_POINT_OFFSETS``); x_map: (q, 3) control coordinates, map ENU;
        loss: robust loss on the whitened norm, or None.
    """

    dim = 3

    def __init__(self, model: TrajectoryModel, obs: TargetObservations, x_map: np.ndarray, loss: RobustLoss | None,
                 name: str = "control_point", knot_margin: float = 0.05) -> None:
        if len(obs) and int(obs.point.max()) >= len(x_map):
            raise EstimationError(f"control points: an observation names point {int(obs.point.max())} of {len(x_map)}")
        self.model = model
        self.obs = obs
        self.x_map = np.asarray(x_map, dtype=float).reshape(-1, 3)
        self.loss = loss
        self.name = name
        self.whitening = _whitening(obs.cov_map) if len(obs) else np.zeros((0, 3, 3))
        self._chain = _SplineChain(model, obs.t_ns, knot_margin)

    def __len__(self) -> int:
        return len(self.obs)

    def raw(self, params: Mapping[str, ParameterBlock]) -> np.ndarray:
        """(k, 3) m: georeferenced target centre minus the control coordinate (survey offsets not applied)."""
        lin = self.linearize(params, False)
        assert lin.raw is not None
        out: np.ndarray = lin.raw + params[CONTROL_POINT_OFFSETS].value.reshape(-1, 3)[self.obs.point]
        return out

    def linearize(self, params: Mapping[str, ParameterBlock], jacobians: bool) -> Linearization:
        o = self.obs
        rot, start_p, ws, vals = self._chain.evaluate(params, jacobians, velocity=False)
        M, lever = PlaneBlock.mount(params)
        e = params[CONTROL_POINT_OFFSETS].value.reshape(-1, 3)[o.point]
        raw, J = control_point_residuals(rot.R, vals[0], o.c_scanner, M, lever, self.x_map[o.point],
                                         jacobians=jacobians)
        raw = raw - e
        W = self.whitening
        r = _mv(W, raw)
        if not jacobians:
            return Linearization(r, [], raw)
        J_rot, J_pos, J_lever, J_b = (W @ Jk for Jk in J)
        k = len(o)
        eye3 = np.broadcast_to(np.arange(3), (k, 3))
        blocks = self._chain.blocks(params, rot, start_p, ws, vals, J_rot, J_pos, None)
        blocks += [JacobianBlock(L_SCANNER, eye3, J_lever), JacobianBlock(BORESIGHT, eye3, J_b),
                   JacobianBlock(CONTROL_POINT_OFFSETS, 3 * o.point[:, None] + np.arange(3)[None, :], -W)]
        return Linearization(r, blocks, raw)
