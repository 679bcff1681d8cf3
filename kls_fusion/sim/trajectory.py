"""The true kinematics of the rotating head: base trajectory + head angle + mounting.

Frames (MATH.md, DESIGN.md): ``map`` ENU; ``base_link`` the non-rotating base, origin on
the head's rotation axis; ``imu`` on the head.  With theta(t) the head angle about the
base z axis (encoder offset 0):

    R_map_imu(t) = R_map_base(t) Rz(theta(t))
    p_imu(t)     = p_ref(t) + R_map_base(t) (l_ref_axis + Rz(theta(t)) r_axis_imu)
    p_base(t)    = p_ref(t) + R_map_base(t) l_ref_axis = p_imu - R_map_imu r_axis_imu

(``r_axis_imu``: the imu origin from the base origin, in imu axes; a few cm off the axis.)
An IMU tilted against the rotation axis (``R_head_imu``, a small fixed rotation; identity by
default) makes R_map_imu = R_map_base Rz(theta) R_head_imu and moves the imu origin by
R_map_base Rz(theta) R_head_imu r_axis_imu.
Velocity, acceleration and body rates follow analytically from the quintic base spline
(exact derivatives), the Euler-rate kinematics and the closed-form head profile, so the
IMU readings computed from them are exactly consistent with the poses (MATH.md strapdown):

    f     = R_map_imu^T (a + 2 w_ie x v - g(p))
    omega = omega_imu + R_map_imu^T w_ie

Times are float64 seconds from the start of the run.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kls_fusion.geometry import earth
from kls_fusion.geometry.so3 import euler_zyx_to_matrix
from kls_fusion.sim.platforms import BaseTrajectory


@dataclass(frozen=True)
class HeadProfile:
    """Head rotation about the base z axis: +-rate, reversing every ``period`` s.

    Each reversal is a raised-cosine rate ramp of ``ramp`` s centred on
    ``first_reversal + k period``: omega(u) = s W cos(pi u / ramp), u in [0, ramp]
    (continuous angular acceleration).  ``enabled=False``: theta = theta0 always.
    """

    rate: float = np.radians(150.0)  # rad/s
    period: float = 15.0  # s between reversals
    ramp: float = 0.8  # s
    theta0: float = 0.0  # rad at t = 0
    direction: int = 1  # sign of the rate at t = 0
    first_reversal: float = 15.0  # s, centre of the first ramp
    enabled: bool = True

    def angle(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(theta rad unwrapped, theta_dot rad/s, theta_ddot rad/s^2) at t (n,) s."""
        t = np.asarray(t, dtype=float)
        if not self.enabled or self.rate == 0.0:
            z = np.zeros_like(t)
            return z + self.theta0, z, z
        W, P, Tr, s0 = self.rate, self.period, self.ramp, float(np.sign(self.direction) or 1.0)
        r0 = self.first_reversal - Tr / 2.0  # start of the first ramp
        if r0 <= 0 or Tr >= P:
            raise ValueError("HeadProfile: need 0 < ramp < period and the first ramp after t = 0")
        k = np.floor((t - r0) / P)  # index of the last ramp started (-1: none yet)
        j = np.maximum(k, 0.0)
        sj = s0 * np.where(j % 2 == 0, 1.0, -1.0)  # rate sign before ramp j
        theta_r0 = self.theta0 + s0 * W * r0
        # angle at the start of ramp j (each ramp integrates to zero)
        Theta = theta_r0 + W * (P - Tr) * s0 * np.where(j % 2 == 1, -1.0, 0.0)
        u = t - (r0 + j * P)
        in_ramp = (k >= 0) & (u < Tr)
        ph = np.pi * np.clip(u, 0.0, Tr) / Tr
        theta = np.where(
            k < 0,
            self.theta0 + s0 * W * t,
            np.where(in_ramp, Theta + sj * W * Tr / np.pi * np.sin(ph), Theta - sj * W * (u - Tr)),
        )
        rate = np.where(k < 0, s0 * W, np.where(in_ramp, sj * W * np.cos(ph), -sj * W))
        acc = np.where(in_ramp, -sj * W * np.pi / Tr * np.sin(ph), 0.0)
        return theta, rate, acc


def wrap_angle(theta: np.ndarray) -> np.ndarray:
    """Angles wrapped to [-pi, pi)."""
    return (np.asarray(theta) + np.pi) % (2.0 * np.pi) - np.pi


def _rz(theta: np.ndarray) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    R = np.zeros(np.shape(theta) + (3, 3))
    R[..., 0, 0], R[..., 0, 1], R[..., 1, 0], R[..., 1, 1], R[..., 2, 2] = c, -s, s, c, 1.0
    return R


def euler_body_rates(e: np.ndarray, ed: np.ndarray, edd: np.ndarray | None = None
                     ) -> tuple[np.ndarray, np.ndarray | None]:
    """Body angular velocity (n, 3) and its time derivative of R = Rz(yaw) Ry(pitch) Rx(roll).

    e, ed, edd: (n, 3) [roll, pitch, yaw] and their first and second time derivatives.
    omega_body = vee(R^T dR/dt); the derivative (body = map angular acceleration in body axes).
    """
    ph, th = e[:, 0], e[:, 1]
    phd, thd, psd = ed[:, 0], ed[:, 1], ed[:, 2]
    sph, cph, sth, cth = np.sin(ph), np.cos(ph), np.sin(th), np.cos(th)
    w = np.stack([
        phd - psd * sth,
        thd * cph + psd * cth * sph,
        -thd * sph + psd * cth * cph,
    ], axis=1)
    if edd is None:
        return w, None
    phdd, thdd, psdd = edd[:, 0], edd[:, 1], edd[:, 2]
    wd = np.stack([
        phdd - psdd * sth - psd * thd * cth,
        thdd * cph - thd * phd * sph + psdd * cth * sph - psd * thd * sth * sph + psd * phd * cth * cph,
        -thdd * sph - thd * phd * cph + psdd * cth * cph - psd * thd * sth * cph - psd * phd * cth * sph,
    ], axis=1)
    return w, wd


@dataclass(frozen=True, eq=False)
class ImuKinematics:
    """True state of the imu frame at n times (map ENU).

    p, v, a: (n, 3) m, m/s, m/s^2; R: (n, 3, 3) R_map_imu; omega: (n, 3) rad/s angular
    velocity of imu w.r.t. map in imu axes; theta, theta_dot: (n,) head angle / rate;
    R_base: (n, 3, 3) R_map_base; p_base: (n, 3) base origin on the rotation axis.
    """

    p: np.ndarray
    v: np.ndarray
    a: np.ndarray
    R: np.ndarray
    omega: np.ndarray
    theta: np.ndarray
    theta_dot: np.ndarray
    R_base: np.ndarray
    p_base: np.ndarray


@dataclass(frozen=True, eq=False)
class TruthTrajectory:
    """The exact motion of the imu frame: ``base`` spline, ``head`` profile, ``r_axis_imu`` (3,) m.

    ``origin_lla`` (3,) of the map frame (for gravity and Earth rate); ``R_head_imu`` (3, 3):
    the imu axes in the turning head's axes (its z the rotation axis), None = identity.
    """

    base: BaseTrajectory
    head: HeadProfile
    r_axis_imu: np.ndarray
    origin_lla: np.ndarray
    R_head_imu: np.ndarray | None = None

    @property
    def _tilt(self) -> np.ndarray:
        return np.eye(3) if self.R_head_imu is None else np.asarray(self.R_head_imu, dtype=float)

    @property
    def _r_head(self) -> np.ndarray:
        """(3,) the imu origin from the base origin in head axes."""
        r = np.asarray(self.r_axis_imu, dtype=float)
        return r if self.R_head_imu is None else self._tilt @ r

    @property
    def t_end(self) -> float:
        return self.base.t_end

    def pose(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(p_map_imu (n, 3), R_map_imu (n, 3, 3)) at t (n,) s - positions only, no derivatives."""
        t = np.asarray(t, dtype=float)
        (y,) = self.base.evaluate(t, order=0)
        R_b = euler_zyx_to_matrix(y[:, 3], y[:, 4], y[:, 5])
        theta, _, _ = self.head.angle(t)
        c, s = np.cos(theta), np.sin(theta)
        r = self._r_head
        x = self.base.l_ref_axis + np.stack([c * r[0] - s * r[1], s * r[0] + c * r[1], np.full_like(c, r[2])], axis=1)
        p = y[:, :3] + np.einsum("nij,nj->ni", R_b, x)
        R = R_b @ _rz(theta)
        if self.R_head_imu is not None:
            R = R @ self._tilt
        return p, R

    def imu_to_map(self, t: np.ndarray, x_imu: np.ndarray, d_imu: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Points x_imu (3,) or (n, 3) and directions d_imu (n, 3) in imu axes at times t (n,)
        -> (p_imu + R_map_imu x_imu, R_map_imu d_imu) in map, without forming (n, 3, 3)
        rotation matrices (the per-pulse hot path of the scanner)."""
        t = np.asarray(t, dtype=float)
        (y,) = self.base.evaluate(t, order=0)
        theta, _, _ = self.head.angle(t)
        c, s = np.cos(theta), np.sin(theta)
        x = np.broadcast_to(np.asarray(x_imu, dtype=float) + self.r_axis_imu, (t.size, 3))
        d = np.asarray(d_imu, dtype=float)
        if self.R_head_imu is not None:  # imu -> head axes
            x, d = x @ self._tilt.T, np.broadcast_to(d, (t.size, 3)) @ self._tilt.T
        # Rz(theta): imu -> base axes
        xb = np.stack([c * x[:, 0] - s * x[:, 1], s * x[:, 0] + c * x[:, 1], x[:, 2]]) + self.base.l_ref_axis[:, None]
        db = np.stack([c * d[:, 0] - s * d[:, 1], s * d[:, 0] + c * d[:, 1], d[:, 2]])
        cr, sr, cp, sp, cy, sy = (np.cos(y[:, 3]), np.sin(y[:, 3]), np.cos(y[:, 4]), np.sin(y[:, 4]),
                                  np.cos(y[:, 5]), np.sin(y[:, 5]))

        def rot(v: np.ndarray) -> np.ndarray:  # Rz(yaw) Ry(pitch) Rx(roll) v, v (3, n)
            a1, a2 = cr * v[1] - sr * v[2], sr * v[1] + cr * v[2]
            b0, b2 = cp * v[0] + sp * a2, -sp * v[0] + cp * a2
            return np.stack([cy * b0 - sy * a1, sy * b0 + cy * a1, b2], axis=1)

        return y[:, :3] + rot(xb), rot(db)

    def base_pose(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(p_map_base (n, 3), R_map_base (n, 3, 3)): base_link on the rotation axis."""
        (y,) = self.base.evaluate(np.asarray(t, dtype=float), order=0)
        R_b = euler_zyx_to_matrix(y[:, 3], y[:, 4], y[:, 5])
        return y[:, :3] + R_b @ self.base.l_ref_axis, R_b

    def kinematics(self, t: np.ndarray) -> ImuKinematics:
        """Full state with exact derivatives at t (n,) s."""
        t = np.asarray(t, dtype=float)
        y, yd, ydd = self.base.evaluate(t, order=2)
        e, ed, edd = y[:, 3:], yd[:, 3:], ydd[:, 3:]
        R_b = euler_zyx_to_matrix(e[:, 0], e[:, 1], e[:, 2])
        w_b, wd_b = euler_body_rates(e, ed, edd)
        theta, thd, thdd = self.head.angle(t)
        Rz = _rz(theta)
        ez = np.array([0.0, 0.0, 1.0])
        rr = np.einsum("nij,j->ni", Rz, self._r_head)  # Rz(theta) r, base axes
        x = self.base.l_ref_axis + rr
        ez_rr = np.cross(ez, rr)
        xd = thd[:, None] * ez_rr
        xdd = thdd[:, None] * ez_rr + (thd**2)[:, None] * np.cross(ez, ez_rr)
        wx = np.cross(w_b, x)
        p = y[:, :3] + np.einsum("nij,nj->ni", R_b, x)
        v = yd[:, :3] + np.einsum("nij,nj->ni", R_b, wx + xd)
        acc_b = np.cross(wd_b, x) + np.cross(w_b, wx) + 2.0 * np.cross(w_b, xd) + xdd
        a = ydd[:, :3] + np.einsum("nij,nj->ni", R_b, acc_b)
        R = R_b @ Rz
        omega = np.einsum("nji,nj->ni", Rz, w_b) + thd[:, None] * ez  # head axes
        if self.R_head_imu is not None:
            R = R @ self._tilt
            omega = omega @ self._tilt  # R_head_imu^T omega_head
        p_base = y[:, :3] + R_b @ self.base.l_ref_axis
        return ImuKinematics(p=p, v=v, a=a, R=R, omega=omega, theta=theta, theta_dot=thd, R_base=R_b, p_base=p_base)

    def imu_truth(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Error-free IMU readings at physical times t (n,): (specific force (n, 3) m/s^2,
        angular rate (n, 3) rad/s) in imu axes, REP-145, with normal gravity at the point
        and Earth rotation (MATH.md)."""
        k = self.kinematics(t)
        w, f = earth.ideal_imu(k.R, k.p, k.v, k.a, k.omega, np.asarray(self.origin_lla, dtype=float))
        return f, w
