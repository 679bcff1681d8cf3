"""IMU residuals at sensor level (paper eq. 2.4; MATH.md "IMU measurement model").

For a sample stamped ``s`` (s after the reference epoch) with delay ``delta`` the physical
time is ``s - delta``; the splines are evaluated at ``tau = TrajectoryModel.imu_time(s)``,
which is ``s`` itself in the default IMU-clock time base (then the delay does not enter
here but in the GNSS/LiDAR residuals) and ``s - delta`` in the physical time base.  The
modelled measurements are

    omega~ = (I + S_w) (omega_body(tau) + R(tau)^T w_ie) + b_w(tau)
    f~     = (I + S_f) R(tau)^T (a(tau) + 2 w_ie x v(tau) - g(p(tau))) + b_f(tau)

with the rotation spline's body angular velocity, the position spline's v, a, normal
gravity at the point (:func:`kls_fusion.geometry.earth.gravity_enu`, evaluated at the
current position estimate) and the Earth rate in the map frame.  Residual = (model -
measured) / sigma, sigma = noise_density * sqrt(rate) per sample.

Jacobians (analytic): position and rotation control points (right perturbations), bias
knots, scale diagonals and (physical time base) the delay.  Two documented simplifications, both tested:
``dg/dp`` is taken as 0 (normal gravity changes by 3e-6 m/s^2 per metre, 1e-11 of the
acceleration term), and in the delay derivative ``dg/dt`` is dropped.  The delay
derivative is analytic: ``d/dtau omega~ = (I+S_w)(alpha + (R^T w_ie) x omega_body) + db_w/dt``
and ``d/dtau f~ = (I+S_f)(-omega_body x f + R^T (jerk + 2 w_ie x a)) + db_f/dt`` with the
spline's angular acceleration and jerk.
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from kls_fusion.estimation.solver.problem import JacobianBlock, Linearization, ParameterBlock, RobustLoss
from kls_fusion.estimation.spline.trajectory import (
    ACCEL_BIAS,
    ACCEL_SCALE,
    BIAS_ORDER,
    GYRO_BIAS,
    GYRO_SCALE,
    IMU_DELAY,
    POSITION,
    POSITION_ORDER,
    ROTATION,
    ROTATION_ORDER,
    TrajectoryModel,
    spline_columns,
)
from kls_fusion.geometry import so3
from kls_fusion.geometry.earth import gravity_enu


@dataclass(frozen=True)
class ImuModelTerms:
    """Modelled measurements and intermediate terms at n samples (imu axes)."""

    omega: np.ndarray  # (n, 3) true angular rate (body + Earth) rad/s
    f: np.ndarray  # (n, 3) true specific force m/s^2
    gyro: np.ndarray  # (n, 3) modelled gyro reading
    accel: np.ndarray  # (n, 3) modelled accelerometer reading


def _diag_cols(n: int) -> np.ndarray:
    return np.broadcast_to(np.arange(3), (n, 3))


class ImuResidual:
    """All IMU samples as one residual block: 6 rows per sample (gyro xyz, accel xyz).

    t_s (n,) stamps in s after the reference epoch; gyro, accel (n, 3) measurements;
    sigma_gyro rad/s, sigma_accel m/s^2 per sample; w_ie (3,) Earth rate in map;
    origin_lla (3,) of the map frame (for normal gravity).
    """

    dim = 6
    loss: RobustLoss | None = None

    def __init__(
        self,
        model: TrajectoryModel,
        t_s: np.ndarray,
        gyro: np.ndarray,
        accel: np.ndarray,
        sigma_gyro: float,
        sigma_accel: float,
        w_ie: np.ndarray,
        origin_lla: np.ndarray,
        name: str = "imu",
    ) -> None:
        self.model = model
        self.t_s = np.asarray(t_s, dtype=float)
        self.gyro = np.asarray(gyro, dtype=float)
        self.accel = np.asarray(accel, dtype=float)
        self.sigma_gyro = float(sigma_gyro)
        self.sigma_accel = float(sigma_accel)
        self.w_ie = np.asarray(w_ie, dtype=float)
        self.origin_lla = np.asarray(origin_lla, dtype=float)
        self.name = name
        self.groups = {"gyro": slice(0, 3), "accel": slice(3, 6)}

    def predict(self, params: Mapping[str, ParameterBlock]) -> ImuModelTerms:
        """Modelled gyro and accelerometer readings at the sample stamps."""
        lin, terms = self._evaluate(params, jacobians=False)
        return terms

    def linearize(self, params: Mapping[str, ParameterBlock], jacobians: bool) -> Linearization:
        lin, _ = self._evaluate(params, jacobians)
        return lin

    def _evaluate(self, params: Mapping[str, ParameterBlock], jacobians: bool) -> tuple[Linearization, ImuModelTerms]:
        m = self.model
        n = self.t_s.shape[0]
        tau = m.imu_time(self.t_s, params)
        delay_free = m.time_base == "physical" and IMU_DELAY in params and not params[IMU_DELAY].fixed
        rot = m.rotation(params).evaluate(tau, derivatives=2 if jacobians and delay_free else 1, jacobians=jacobians)
        start_p, wp, (p, v, a, jerk) = m.position(params).evaluate_all(tau, 3)
        sg = 1.0 + params[GYRO_SCALE].value.reshape(3)
        sa = 1.0 + params[ACCEL_SCALE].value.reshape(3)
        bg_spl = m.bias(params, GYRO_BIAS)
        ba_spl = m.bias(params, ACCEL_BIAS)
        start_b, wb, (bg, bg_dot) = bg_spl.evaluate_all(tau, 1)
        _, _, (ba, ba_dot) = ba_spl.evaluate_all(tau, 1)

        g = gravity_enu(p, self.origin_lla)
        RT = np.swapaxes(rot.R, 1, 2)
        y = a + 2.0 * np.cross(self.w_ie, v) - g
        f = np.einsum("nij,nj->ni", RT, y)
        omega_e = RT @ self.w_ie
        omega = rot.omega + omega_e
        gyro_model = sg * omega + bg
        accel_model = sa * f + ba
        raw = np.concatenate([gyro_model - self.gyro, accel_model - self.accel], axis=1)
        inv = np.array([1.0 / self.sigma_gyro] * 3 + [1.0 / self.sigma_accel] * 3)
        r = raw * inv
        terms = ImuModelTerms(omega, f, gyro_model, accel_model)
        if not jacobians:
            return Linearization(r, [], raw), terms

        ig, ia = 1.0 / self.sigma_gyro, 1.0 / self.sigma_accel
        blocks: list[JacobianBlock] = []
        # position: accel rows only; d f / d c_l = R^T (w2_l I + 2 w1_l [w_ie]x)
        DRT = (sa * ia)[None, :, None] * RT
        DRTW = DRT @ so3.hat(self.w_ie)
        vp = np.empty((n, 3, 3 * POSITION_ORDER))
        for l in range(POSITION_ORDER):
            vp[:, :, 3 * l : 3 * l + 3] = wp[2][:, l, None, None] * DRT + 2.0 * wp[1][:, l, None, None] * DRTW
        blocks.append(JacobianBlock(POSITION, spline_columns(start_p, POSITION_ORDER), vp, row_offset=3))
        # rotation: gyro d/deps (R^T w_ie) = [R^T w_ie]x, accel d/deps (R^T y) = [f]x
        Hw = so3.hat(omega_e)
        Hf = so3.hat(f)
        vr = np.empty((n, 6, 3 * ROTATION_ORDER))
        assert rot.J_R is not None and rot.J_omega is not None
        for l in range(ROTATION_ORDER):
            JR = rot.J_R[:, l]
            vr[:, 0:3, 3 * l : 3 * l + 3] = (sg * ig)[None, :, None] * (rot.J_omega[:, l] + Hw @ JR)
            vr[:, 3:6, 3 * l : 3 * l + 3] = (sa * ia)[None, :, None] * (Hf @ JR)
        blocks.append(JacobianBlock(ROTATION, spline_columns(rot.start, ROTATION_ORDER), vr))
        # bias knots
        eye = np.eye(3)
        cb = spline_columns(start_b, BIAS_ORDER)
        vb = np.concatenate([wb[0][:, l, None, None] * eye for l in range(BIAS_ORDER)], axis=2)
        blocks.append(JacobianBlock(GYRO_BIAS, cb, vb * ig))
        blocks.append(JacobianBlock(ACCEL_BIAS, cb, vb * ia, row_offset=3))
        # scale factors (diagonal)
        blocks.append(JacobianBlock(GYRO_SCALE, _diag_cols(n), (omega * ig)[:, :, None] * eye))
        blocks.append(JacobianBlock(ACCEL_SCALE, _diag_cols(n), (f * ia)[:, :, None] * eye, row_offset=3))
        if not delay_free:
            return Linearization(r, blocks, raw), terms
        # delay (physical time base only): d r / d delta = - d model / d tau
        assert rot.alpha is not None and rot.omega is not None
        dgyro = sg * (rot.alpha + np.cross(omega_e, rot.omega)) + bg_dot
        dacc = sa * (-np.cross(rot.omega, f) + np.einsum("nij,nj->ni", RT, jerk + 2.0 * np.cross(self.w_ie, a))) + ba_dot
        vd = -np.concatenate([dgyro * ig, dacc * ia], axis=1)[:, :, None]
        blocks.append(JacobianBlock(IMU_DELAY, np.zeros((n, 1), np.int64), vd))
        return Linearization(r, blocks, raw), terms
