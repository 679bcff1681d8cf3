"""GNSS antenna position residuals (paper eq. 2.3; MATH.md "GNSS").

``p~ = p(t) + R(t) l_g [+ b(t)] + e``, ``e ~ N(0, Sigma / weight)`` (b: the optional
time-correlated bias of :mod:`kls_fusion.estimation.residuals.gnss_bias`); t is the fix stamp (physical
time, no delay of its own), evaluated on the splines at ``TrajectoryModel.spline_time(t)``
(``t + delta`` in the IMU-clock time base, where
``dr/d delta = sqrt(weight) L^-1 (v + R (omega x l_g))``).
The residual ``r = sqrt(weight) L^-1 (p(t) + R(t) l_g - p~)`` with ``Sigma = L L^T`` (the
message covariance, whitened by its Cholesky factor) and the epoch weight from the
fixed/float classification.  A robust loss (Huber or Cauchy on the 3-D Mahalanobis norm,
IRLS weights in LM) limits outliers.

Jacobians: ``dr/dc_l = w_l sqrt(weight) L^-1`` (position control points),
``dr/deps = -sqrt(weight) L^-1 R [l_g]x`` times the rotation spline's ``J_R`` (right
perturbations), ``dr/dl_g = sqrt(weight) L^-1 R``.
"""
from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from kls_fusion.errors import DataError
from kls_fusion.estimation.residuals.gnss_bias import GNSS_BIAS, GnssBiasModel
from kls_fusion.estimation.solver.problem import JacobianBlock, Linearization, ParameterBlock, RobustLoss
from kls_fusion.estimation.spline.trajectory import (
    IMU_DELAY,
    L_GNSS,
    POSITION,
    POSITION_ORDER,
    ROTATION,
    ROTATION_ORDER,
    TrajectoryModel,
    spline_columns,
)
from kls_fusion.geometry import so3


def whitening(cov: np.ndarray, weight: np.ndarray | None = None, t_ns: np.ndarray | None = None) -> np.ndarray:
    """(n, 3, 3) ``sqrt(weight) L^-1`` of covariances (n, 3, 3) m^2; names the epoch on failure."""
    cov = np.asarray(cov, dtype=float)
    try:
        L = np.linalg.cholesky(cov)
    except np.linalg.LinAlgError:
        ok = np.array([np.all(np.linalg.eigvalsh(c) > 0) for c in cov])
        bad = int(np.flatnonzero(~ok)[0])
        when = f" (t = {int(t_ns[bad])} ns)" if t_ns is not None else ""
        raise DataError(f"GNSS epoch {bad}{when}: covariance is not positive definite") from None
    Linv = np.linalg.inv(L)
    if weight is not None:
        Linv = Linv * np.sqrt(np.asarray(weight, dtype=float))[:, None, None]
    return Linv


class GnssResidual:
    """GNSS epochs as one residual block (3 rows per epoch).

    t_s (n,) s after the reference epoch; enu (n, 3) antenna positions in map (m);
    sqrt_info (n, 3, 3) from :func:`whitening`; loss: robust loss or None.
    """

    dim = 3
    PAD = 3  # knots of slack each side of the current segment in the Jacobian window

    def __init__(
        self,
        model: TrajectoryModel,
        t_s: np.ndarray,
        enu: np.ndarray,
        sqrt_info: np.ndarray,
        loss: RobustLoss | None,
        name: str = "gnss",
        bias: GnssBiasModel | None = None,
    ) -> None:
        self.model = model
        self.bias = bias  # time-correlated error process (parameter GNSS_BIAS), or None
        self.t_s = np.asarray(t_s, dtype=float)
        self.enu = np.asarray(enu, dtype=float)
        self.sqrt_info = np.asarray(sqrt_info, dtype=float)
        self.loss = loss
        self.name = name
        self.fix_class: np.ndarray | None = None  # (n,) str fix class per epoch (its variance component), or None
        self._ref: dict[str, np.ndarray] = {}

    def _windowed(self, key: str, start: np.ndarray, order: int, vals: np.ndarray, m_ctrl: int) -> tuple[np.ndarray, np.ndarray]:
        """Jacobian columns over a fixed window of order + 2 PAD control points per epoch.

        The delay moves the epochs along the splines; a window PAD control points wider on
        each side than the current segment, with the unused entries set to a negligible
        1e-100 (exact zeros would vanish from J^T J; their squares stay above underflow),
        keeps the sparsity pattern of the normal matrix fixed while the delay changes by
        less than PAD knot spacings, so the sparse Cholesky's symbolic analysis is reused
        across LM iterations.
        """
        n = start.shape[0]
        pad = self.PAD
        w = order + 2 * pad
        ref = self._ref.get(key)
        if ref is None:
            ref = np.clip(start - pad, 0, max(m_ctrl - w, 0))
            self._ref[key] = ref
        off = start - ref
        bad = (off < 0) | (off > 2 * pad)
        if np.any(bad):  # moved further: re-centre those epochs' windows
            ref = ref.copy()
            ref[bad] = np.clip(start[bad] - pad, 0, max(m_ctrl - w, 0))
            self._ref[key] = ref
            off = start - ref
        out = np.full((n, 3, 3 * w), 1e-100)
        idx = (off[:, None] + np.arange(order)[None, :])  # (n, order) window slots
        slots = (idx[:, :, None] * 3 + np.arange(3)[None, None, :]).reshape(n, -1)  # (n, 3*order)
        np.put_along_axis(out, np.broadcast_to(slots[:, None, :], (n, 3, slots.shape[1])), vals, axis=2)
        out[out == 0.0] = 1e-100  # exact zeros (an epoch on a knot) would drop out of the pattern too
        return spline_columns(ref, w), out

    def linearize(self, params: Mapping[str, ParameterBlock], jacobians: bool) -> Linearization:
        m = self.model
        t = m.spline_time(self.t_s, params)
        with_delay = jacobians and m.time_base == "imu" and IMU_DELAY in params and not params[IMU_DELAY].fixed
        rot = m.rotation(params).evaluate(t, derivatives=1 if with_delay else 0, jacobians=jacobians)
        start_p, ws, (p, v) = m.position(params).evaluate_all(t, 1)
        w = ws[0]
        lg = params[L_GNSS].value.reshape(3)
        e = p + rot.R @ lg - self.enu
        bias = self.bias if GNSS_BIAS in params else None
        if bias is not None:
            e = e + bias.evaluate(params[GNSS_BIAS].value, self.t_s)
        r = np.einsum("nij,nj->ni", self.sqrt_info, e)
        if not jacobians:
            return Linearization(r, [], e)
        n = self.t_s.shape[0]
        vp = np.concatenate([w[:, l, None, None] * self.sqrt_info for l in range(POSITION_ORDER)], axis=2)
        A = -self.sqrt_info @ rot.R @ so3.hat(lg)  # (n, 3, 3)
        assert rot.J_R is not None
        vr = np.concatenate([A @ rot.J_R[:, l] for l in range(ROTATION_ORDER)], axis=2)
        vl = self.sqrt_info @ rot.R
        cp, vp = self._windowed(POSITION, start_p, POSITION_ORDER, vp, params[POSITION].value.shape[0])
        cr, vr = self._windowed(ROTATION, rot.start, ROTATION_ORDER, vr, params[ROTATION].value.shape[0])
        blocks = [
            JacobianBlock(POSITION, cp, vp),
            JacobianBlock(ROTATION, cr, vr),
            JacobianBlock(L_GNSS, np.broadcast_to(np.arange(3), (n, 3)), vl),
        ]
        if bias is not None and not params[GNSS_BIAS].fixed:
            blocks.append(bias.jacobian(self.sqrt_info, self.t_s))
        if with_delay:
            assert rot.omega is not None
            de = v + np.einsum("nij,nj->ni", rot.R, np.cross(rot.omega, lg))
            vd = np.einsum("nij,nj->ni", self.sqrt_info, de)[:, :, None]
            blocks.append(JacobianBlock(IMU_DELAY, np.zeros((n, 1), np.int64), vd))
        return Linearization(r, blocks, e)
