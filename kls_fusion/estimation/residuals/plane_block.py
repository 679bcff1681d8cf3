"""Plane constraints (eqs. 2.5, 2.6) as a residual block of the spline problem, and the
parameter blocks step 6 adds: scanner lever arm, boresight, object planes.

Per correspondence K (feature observed in the scanner frame at physical time t, object plane j)
:func:`~kls_fusion.estimation.residuals.plane_residuals.plane_residuals` gives the residual
``(r_d, r_1, r_2)`` and its Jacobians w.r.t. a RIGHT perturbation of the rotation at the
feature time (``J_rot``), the position (``J_pos``), the lever arm, the boresight (right
perturbation ``M Exp(db)``) and the plane parameters ``(d, alpha, beta)``.  This block chains
them with the spline Jacobians at the feature times, vectorized over all rows:

* position control points ``start .. start+3``: ``J_pos w_l + J_vel w'_l`` (cubic basis weights
  and their time derivatives: the sensitivity terms depend on the velocity);
* rotation control points ``start .. start+2``: ``J_rot J_R[l]`` (``So3Spline`` Jacobians of
  the rotation at t w.r.t. right perturbations of the control rotations);
* IMU delay (IMU-clock time base, spline time = t + delta): ``J_rot omega + J_pos v + J_vel a``,
  with omega the spline's body angular velocity, v its velocity and a its acceleration
  (R(t + dd) = R Exp(omega dd));
* ``l_scanner`` (3,), ``boresight`` (1, 3, 3) on SO(3), ``planes`` (P, 3): the blocks as they are.

Whitening ``W`` (:func:`~kls_fusion.estimation.residuals.plane_residuals.plane_whitening`) is computed
once per outer round at the state of that round and held constant while LM runs, so the
cost LM sees is one fixed function (Gauss-Newton weights, MATH.md "Planes").  The robust
loss (``lidar.adjustment.robust_loss``) acts on the norm of the whitened 3-vector (the problem's
IRLS weights).
"""
from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from kls_fusion.errors import EstimationError
from kls_fusion.estimation.residuals.plane_residuals import PlaneRows, object_plane, plane_residuals, plane_whitening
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

L_SCANNER = "l_scanner"  # (3,) m, scanner origin in imu axes
BORESIGHT = "boresight"  # (1, 3, 3) M_imu_scanner, right perturbations M Exp(db)
PLANES = "planes"  # (P, 3) (d [m], alpha [rad], beta [rad]) relative to the initial planes


def _mv(A: np.ndarray, v: np.ndarray) -> np.ndarray:
    out: np.ndarray = np.einsum("nij,nj->ni", A, v)
    return out


class PlaneBlock:
    """The plane constraints of K correspondences as one residual block (3 rows each).

    Args:
        model: the trajectory model (grids, reference epoch, time base).
        rows: the correspondences (:meth:`PlaneRows.from_association`); feature times are
            physical (scanner clock), mapped to spline time by ``model.spline_time``.
        whitening: (K, 3, 3) constant whitening matrices (see :meth:`whitening_at`).
        loss: robust loss on the whitened residual norm, or None.
    """

    dim = 3

    def __init__(
        self,
        model: TrajectoryModel,
        rows: PlaneRows,
        whitening: np.ndarray,
        loss: RobustLoss | None,
        name: str = "plane",
        knot_margin: float = 0.05,
    ) -> None:
        K = len(rows)
        W = np.asarray(whitening, dtype=float)
        if W.shape != (K, 3, 3):
            raise EstimationError(f"plane block: whitening has shape {W.shape}, expected ({K}, 3, 3)")
        self.model = model
        self.rows = rows
        self.t_s = model.seconds(rows.t_ns)
        self.whitening = W
        self.loss = loss
        self.name = name
        self.groups = {name: slice(0, 3), f"{name}_offset": slice(0, 1), f"{name}_tilt": slice(1, 3)}
        # the IMU delay moves the features along the splines: keep the pattern (StickyWindows;
        # knot_margin 0.5 holds every row's nearer neighbour: moves below half a knot keep it)
        self._windows = {POSITION: StickyWindows(POSITION_ORDER, knot_margin),
                         ROTATION: StickyWindows(ROTATION_ORDER, knot_margin)}

    def select(self, keep: np.ndarray) -> PlaneBlock:
        """A block with the rows ``keep`` (boolean mask) only.  Their spline windows are carried
        over, so the kept rows' Jacobian pattern -- and the normal matrix's, a subset of the
        present one -- stays as it is (no new symbolic analysis)."""
        out = PlaneBlock(self.model, self.rows.select(keep), self.whitening[keep], self.loss, self.name,
                         knot_margin=self._windows[POSITION].margin)
        out._windows = {key: w.select(keep) for key, w in self._windows.items()}
        return out

    def scaled(self, f_offset: float, f_tilt: float) -> PlaneBlock:
        """The block with its offset rows' sigma times ``f_offset`` and its tilt rows' times ``f_tilt``
        (the whitening is block diagonal: offset, then the two tilts); pattern and windows kept."""
        if f_offset == 1.0 and f_tilt == 1.0:
            return self
        W = self.whitening.copy()
        W[:, 0, :] /= f_offset
        W[:, 1:, :] /= f_tilt
        out = PlaneBlock(self.model, self.rows.scaled(f_offset, f_tilt), W, self.loss, self.name,
                         knot_margin=self._windows[POSITION].margin)
        every = np.ones(len(self.rows), bool)
        out._windows = {key: w.select(every) for key, w in self._windows.items()}  # copies, not shared state
        return out

    # ------------------------------------------------------------------ state helpers

    def trajectory(self, params: Mapping[str, ParameterBlock], *, derivatives: int = 0,
                   jacobians: bool = False, position_derivatives: int | None = None
                   ) -> tuple[So3Eval, np.ndarray, list[np.ndarray], list[np.ndarray]]:
        """Spline evaluation at the rows' times: (rotation So3Eval, position start, weights, values);
        the position to ``position_derivatives`` (default: ``derivatives``)."""
        t = self.model.spline_time(self.t_s, params)
        rot = self.model.rotation(params).evaluate(t, derivatives=derivatives, jacobians=jacobians)
        start_p, ws, vals = self.model.position(params).evaluate_all(
            t, derivatives if position_derivatives is None else position_derivatives)
        return rot, start_p, ws, vals

    @staticmethod
    def mount(params: Mapping[str, ParameterBlock]) -> tuple[np.ndarray, np.ndarray]:
        """Current boresight M_imu_scanner (3, 3) and lever arm l_imu_scanner (3,)."""
        return params[BORESIGHT].value.reshape(3, 3), params[L_SCANNER].value.reshape(3)

    @staticmethod
    def whitening_at(
        model: TrajectoryModel, rows: PlaneRows, params: Mapping[str, ParameterBlock]
    ) -> np.ndarray:
        """(K, 3, 3) whitening of ``rows`` at the state ``params`` (plane axes, R and M of that state)."""
        t = model.spline_time(model.seconds(rows.t_ns), params)
        R = model.rotation(params).evaluate(t, derivatives=0).R
        M = params[BORESIGHT].value.reshape(3, 3)
        prm = params[PLANES].value[rows.plane]
        _, _, k1, k2 = object_plane(prm, rows.c0, rows.n0, rows.k1_0, rows.k2_0)
        return plane_whitening(R, M, rows.sigma_d, rows.cov_n_scanner, k1, k2)

    # ------------------------------------------------------------------ residual block

    def linearize(self, params: Mapping[str, ParameterBlock], jacobians: bool) -> Linearization:
        rows = self.rows
        m = self.model
        with_delay = (jacobians and m.time_base == "imu" and IMU_DELAY in params
                      and not params[IMU_DELAY].fixed)
        terms = rows.mount_terms
        # the sensitivity terms need the velocity (and its rate for the delay)
        rot, start_p, ws, vals = self.trajectory(params, derivatives=int(with_delay), jacobians=jacobians,
                                                 position_derivatives=int(with_delay) + int(terms is not None))
        p = vals[0]
        M, lever = self.mount(params)
        prm = params[PLANES].value[rows.plane]
        pr = plane_residuals(rot.R, p, rows.c_scanner, rows.n_scanner, M, lever, prm,
                             rows.c0, rows.n0, rows.k1_0, rows.k2_0, whitening=None, jacobians=jacobians,
                             mount_terms=terms, v_map_imu=vals[1] if terms is not None else None)
        W = self.whitening
        raw = pr.r
        r = _mv(W, raw)
        if not jacobians:
            return Linearization(r, [], raw)
        K = len(rows)
        J_rot = W @ pr.J_rot
        J_pos = W @ pr.J_pos
        J_vel = W @ pr.J_vel if terms is not None else None
        w = ws[0]
        vp = np.concatenate([J_pos * w[:, l, None, None] + (0.0 if J_vel is None else J_vel * ws[1][:, l, None, None])
                             for l in range(POSITION_ORDER)], axis=2)
        assert rot.J_R is not None
        vr = np.concatenate([J_rot @ rot.J_R[:, l] for l in range(ROTATION_ORDER)], axis=2)
        eye3 = np.broadcast_to(np.arange(3), (K, 3))
        _, frac = m.grid.locate(m.spline_time(self.t_s, params))  # position within the knot spacing
        cp, vp = self._windows[POSITION].place(start_p, frac, vp, params[POSITION].value.shape[0])
        cr, vr = self._windows[ROTATION].place(rot.start, frac, vr, params[ROTATION].value.shape[0])
        blocks = [
            JacobianBlock(POSITION, cp, vp),
            JacobianBlock(ROTATION, cr, vr),
            JacobianBlock(L_SCANNER, eye3, W @ pr.J_lever),
            JacobianBlock(BORESIGHT, eye3, W @ pr.J_boresight),
            JacobianBlock(PLANES, rows.plane[:, None] * 3 + np.arange(3)[None, :], W @ pr.J_plane),
        ]
        if with_delay:
            assert rot.omega is not None
            vd = _mv(J_rot, rot.omega) + _mv(J_pos, vals[1]) + (0.0 if J_vel is None else _mv(J_vel, vals[2]))
            blocks.append(JacobianBlock(IMU_DELAY, np.zeros((K, 1), np.int64), vd[:, :, None]))
        return Linearization(r, blocks, raw)


class RotationPrior:
    """Prior on an SO(3) block of one rotation (value (1, 3, 3)): r = Log(R_prior^T R) / sigma.

    sigma: (3,) rad, about the axes of the right perturbation; Jacobian Jr^-1(Log(...)) / sigma.
    """

    dim = 3
    loss: RobustLoss | None = None

    def __init__(self, name: str, param: str, R_prior: np.ndarray, sigma: np.ndarray) -> None:
        self.name = name
        self.param = param
        self.R_prior = np.asarray(R_prior, dtype=float).reshape(3, 3)
        self.sigma = np.broadcast_to(np.asarray(sigma, dtype=float), (3,)).copy()

    def linearize(self, params: Mapping[str, ParameterBlock], jacobians: bool) -> Linearization:
        R = params[self.param].value.reshape(3, 3)
        e = so3.log(self.R_prior.T @ R)
        r = (e / self.sigma)[None, :]
        blocks = []
        if jacobians:
            J = so3.right_jacobian_inv(e) / self.sigma[:, None]
            blocks.append(JacobianBlock(self.param, np.arange(3)[None, :], J[None]))
        return Linearization(r, blocks, raw=e[None, :])
