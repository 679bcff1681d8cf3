"""The rotating head's geometry: rotation axis, encoder zero and sense, base frame, ``base_link``, scanner axes.

Frames (REP-103 axes, DESIGN.md "Frames"):

* ``imu``: on the rotating head (the trajectory's body frame);
* ``head``: fixed on the rotating part with z along the rotation axis; the IMU sits in it tilted by a small
  rotation ``R_head_imu = Exp([tilt_x, tilt_y, 0])`` (two angles, rad: the rotation axis in imu axes is
  ``a_imu = R_head_imu^T e_z``, to first order ``(-tilt_y, tilt_x, 1)``);
* ``base``: the non-rotating lower part, z along the rotation axis, x where the encoder reads its zero
  after the zero offset: ``R_base_head = Rz(theta)``, ``theta = sense * encoder + encoder_offset``;
* ``base_link``: the vehicle (REP-105), fixed to the base: ``x_base_link = R_base_link_base x_base +
  t_base_link_base`` (the scanner's mounting on the vehicle, from its drawing).

So ``R_base_imu = Rz(sense * encoder + offset) R_head_imu`` and, with the imu origin at ``l_base_imu``
(imu axes) from the base origin on the rotation axis, ``p_map_base = p_map_imu - R_map_imu l_base_imu``.

The scanner's mounting on the imu has two parts: the nominal axes (an exact rotation taken from the
drawing, usually an axis permutation, :func:`scanner_axes_matrix`) and the small boresight angles that
are estimated: ``M_imu_scanner = A_nominal Rz(yaw) Ry(pitch) Rx(roll)``.
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from kls_fusion.geometry import so3

_AXES = {"x": 0, "y": 1, "z": 2}


def rz(angle: np.ndarray) -> np.ndarray:
    """Rotations (n, 3, 3) about z by ``angle`` (n,) rad."""
    a = np.asarray(angle, dtype=float)
    c, s = np.cos(a), np.sin(a)
    out = np.zeros(a.shape + (3, 3))
    out[..., 0, 0] = c
    out[..., 0, 1] = -s
    out[..., 1, 0] = s
    out[..., 1, 1] = c
    out[..., 2, 2] = 1.0
    return out


def scanner_axes_matrix(axes: str | list[str] | tuple[str, ...]) -> np.ndarray:
    """The nominal scanner axes in imu axes from a drawing: ``"x,y,z"`` (aligned), ``"-y,x,z"``, ...

    Entry i names the imu axis (with sign) along which the scanner's i-th axis points; e.g. a scanner
    mounted turned 90 deg about z (its x along imu y) is ``"y,-x,z"``.  Returns the (3, 3) rotation
    scanner -> imu (columns: the scanner axes in imu axes).  Raises ValueError for anything that is not a
    right-handed signed permutation (the message names the problem).
    """
    items = [a.strip().lower() for a in (axes.split(",") if isinstance(axes, str) else list(axes))]
    if len(items) != 3:
        raise ValueError(f"scanner axes need three entries such as 'x,y,z', got {axes!r}")
    M = np.zeros((3, 3))
    for col, item in enumerate(items):
        sign = -1.0 if item.startswith("-") else 1.0
        name = item.lstrip("+-")
        if name not in _AXES:
            raise ValueError(f"scanner axes entry {item!r} is not one of x, y, z with an optional sign")
        M[_AXES[name], col] = sign
    if sorted(int(np.argmax(np.abs(M[:, c]))) for c in range(3)) != [0, 1, 2]:
        raise ValueError(f"scanner axes {axes!r} name an imu axis twice")
    if np.linalg.det(M) < 0:
        raise ValueError(f"scanner axes {axes!r} are left-handed (a mirror, not a mounting)")
    return M


def split_boresight(rpy_deg: list[float] | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split a rotation given as ``Rz(yaw) Ry(pitch) Rx(roll)`` (deg) into the nearest signed axis
    permutation A and the residual small angles: ``R = A Rz(y') Ry(p') Rx(r')`` with |angles| < 45 deg.

    Returns (A (3, 3), residual rpy deg (3,)).  Used to read configurations that wrote a 90 deg
    mounting into the boresight angles.
    """
    r, p, y = (math.radians(float(v)) for v in rpy_deg)
    R = so3.euler_zyx_to_matrix(np.array(r), np.array(p), np.array(y))
    # nearest signed permutation: largest entry per column, kept a rotation
    A = np.zeros((3, 3))
    used: set[int] = set()
    for c in np.argsort(-np.max(np.abs(R), axis=0)):
        order = [i for i in np.argsort(-np.abs(R[:, c])) if i not in used]
        i = order[0]
        A[i, c] = math.copysign(1.0, R[i, c])
        used.add(int(i))
    if np.linalg.det(A) < 0:  # unreachable for a rotation near a permutation; keep a rotation
        A[:, 2] *= -1.0
    rr, pp, yy = so3.matrix_to_euler_zyx(A.T @ R)
    return A, np.degrees(np.array([float(rr), float(pp), float(yy)]))


@dataclass(frozen=True)
class HeadModel:
    """The head's geometry (module docstring).

    tilt: (2,) rad, the IMU's tilt against the rotation axis (rotation vector x, y of R_head_imu);
    encoder_offset: rad, added to the encoder reading times ``encoder_sense`` (+1 or -1);
    l_base_imu: (3,) m, the imu origin from the base origin on the rotation axis, imu axes;
    R_base_link_base: (3, 3), t_base_link_base: (3,) m: the base in the vehicle's base_link.
    """

    tilt: np.ndarray = field(default_factory=lambda: np.zeros(2))
    encoder_offset: float = 0.0
    encoder_sense: int = 1
    l_base_imu: np.ndarray = field(default_factory=lambda: np.zeros(3))
    R_base_link_base: np.ndarray = field(default_factory=lambda: np.eye(3))
    t_base_link_base: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        object.__setattr__(self, "tilt", np.asarray(self.tilt, dtype=float).reshape(2))
        object.__setattr__(self, "l_base_imu", np.asarray(self.l_base_imu, dtype=float).reshape(3))
        object.__setattr__(self, "R_base_link_base", np.asarray(self.R_base_link_base, dtype=float).reshape(3, 3))
        object.__setattr__(self, "t_base_link_base", np.asarray(self.t_base_link_base, dtype=float).reshape(3))
        if self.encoder_sense not in (1, -1):
            raise ValueError(f"encoder sense must be +1 or -1, got {self.encoder_sense!r}")

    @property
    def R_head_imu(self) -> np.ndarray:
        """(3, 3) imu -> head rotation of the tilt."""
        out: np.ndarray = so3.exp(np.array([self.tilt[0], self.tilt[1], 0.0]))
        return out

    @property
    def axis_imu(self) -> np.ndarray:
        """(3,) unit rotation axis in imu axes."""
        out: np.ndarray = self.R_head_imu[2, :].copy()
        return out

    def head_angle(self, encoder: np.ndarray) -> np.ndarray:
        """theta (n,) rad of the head about the axis from encoder readings (n,) rad."""
        out: np.ndarray = self.encoder_sense * np.asarray(encoder, dtype=float) + self.encoder_offset
        return out

    def R_base_imu(self, encoder: np.ndarray) -> np.ndarray:
        """(n, 3, 3) imu -> base rotations at encoder readings (n,) rad."""
        return self.R_base_imu_at_angle(self.head_angle(encoder))

    def R_base_imu_at_angle(self, theta: np.ndarray) -> np.ndarray:
        """(n, 3, 3) imu -> base rotations ``Rz(theta) R_head_imu`` at head angles theta (n,) rad (the
        encoder reading times the sense plus the offset)."""
        out: np.ndarray = rz(theta) @ self.R_head_imu
        return out

    def base_from_imu(self, R_map_imu: np.ndarray, p_map_imu: np.ndarray,
                      encoder: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(R_map_base (n, 3, 3), p_map_base (n, 3)) from imu poses and encoder readings (n,)."""
        R = np.asarray(R_map_imu, dtype=float)
        R_map_base = R @ np.swapaxes(self.R_base_imu(encoder), -1, -2)
        p_map_base = np.asarray(p_map_imu, dtype=float) - R @ self.l_base_imu
        return R_map_base, p_map_base

    def base_link_from_imu(self, R_map_imu: np.ndarray, p_map_imu: np.ndarray,
                           encoder: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(R_map_base_link (n, 3, 3), p_map_base_link (n, 3)): the vehicle's pose from imu poses."""
        R_map_base, p_map_base = self.base_from_imu(R_map_imu, p_map_imu, encoder)
        R_map_bl = R_map_base @ self.R_base_link_base.T
        p_map_bl = p_map_base - R_map_bl @ self.t_base_link_base
        return R_map_bl, p_map_bl

    def imu_from_base_link(self, R_map_base_link: np.ndarray, p_map_base_link: np.ndarray,
                           encoder: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The inverse of :meth:`base_link_from_imu`: imu poses from vehicle poses and the encoder."""
        R_bl = np.asarray(R_map_base_link, dtype=float)
        R_map_base = R_bl @ self.R_base_link_base
        p_map_base = np.asarray(p_map_base_link, dtype=float) + R_bl @ self.t_base_link_base
        R_map_imu = R_map_base @ self.R_base_imu(encoder)
        p_map_imu = p_map_base + R_map_imu @ self.l_base_imu
        return R_map_imu, p_map_imu

    def base_rate(self, omega_imu: np.ndarray, encoder_rate: np.ndarray, encoder: np.ndarray) -> np.ndarray:
        """The base's angular rate (n, 3) in base axes from the imu rate (n, 3, imu axes) and the encoder
        rate (n,) rad/s: ``omega_base = R_base_imu omega_imu - sense * encoder_rate e_z``."""
        w: np.ndarray = np.einsum("nij,nj->ni", self.R_base_imu(encoder), np.asarray(omega_imu, dtype=float))
        w[:, 2] -= self.encoder_sense * np.asarray(encoder_rate, dtype=float)
        return w

    def base_rate_jacobian(self, omega_imu: np.ndarray, encoder: np.ndarray) -> np.ndarray:
        """d omega_base / d (tilt_x, tilt_y, encoder_offset): (n, 3, 3), at the model's values.

        With R_base_imu = Rz(theta) Exp(phi) (phi = (tx, ty, 0)) and ``Exp(phi + d) = Exp(J_l(phi) d) Exp(phi)``
        to first order, d(R_base_imu w) = -Rz hat(R_head_imu w) J_l(phi) d over the two tilt components;
        the offset turns the result about z: d/dtheta0 = e_z x (R_base_imu w).
        """
        w = np.asarray(omega_imu, dtype=float)
        Rz = rz(self.head_angle(encoder))
        hw = np.einsum("ij,nj->ni", self.R_head_imu, w)  # head axes
        Jl = so3.left_jacobian(np.array([self.tilt[0], self.tilt[1], 0.0]))[:, :2]
        d_tilt = -np.einsum("nij,njk,kl->nil", Rz, so3.hat(hw), Jl)
        bw = np.einsum("nij,nj->ni", Rz, hw)
        d_off = np.stack([-bw[:, 1], bw[:, 0], np.zeros(len(bw))], axis=1)
        out: np.ndarray = np.concatenate([d_tilt, d_off[:, :, None]], axis=2)
        return out


def encoder_readings(t_enc_ns: np.ndarray, readings: np.ndarray, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(reading rad, rate rad/s) of an encoder at ``t_ns`` from its readings (>= 2, may wrap at +-pi) at
    ``t_enc_ns``: unwrapped, linear between the readings, the rate their central difference."""
    t = np.asarray(t_enc_ns, dtype=np.int64)
    a = np.unwrap(np.asarray(readings, dtype=float))
    ts = (t - t[0]) * 1e-9
    rate = np.gradient(a, ts)
    q = (np.asarray(t_ns, dtype=np.int64) - t[0]) * 1e-9
    return np.interp(q, ts, a), np.interp(q, ts, rate)


@dataclass(frozen=True)
class PlatformSamples:
    """base_link at times t_ns (n,): R_map_base (n, 3, 3), p_map_base (n, 3) m, v_map (n, 3) m/s of the
    base_link origin, omega_base (n, 3) rad/s in base_link axes; R_base_imu (n, 3, 3) the head there."""

    t_ns: np.ndarray
    R_map_base: np.ndarray
    p_map_base: np.ndarray
    v_map: np.ndarray
    omega_base: np.ndarray
    R_base_imu: np.ndarray


def platform_samples(head: HeadModel, t_ns: np.ndarray, p_map_imu: np.ndarray, R_map_imu: np.ndarray,
                     v_map_imu: np.ndarray, omega_imu: np.ndarray, encoder: np.ndarray,
                     encoder_rate: np.ndarray) -> PlatformSamples:
    """base_link from imu samples (positions, rotations imu -> map, velocity map, rate imu axes) and the
    encoder (reading, rate) at the same times: ``v = v_imu - R_map_imu (omega_imu x l_base_imu)`` (and
    the base_link lever), ``omega = R_base_link_base (R_base_imu omega_imu - sense * rate e_z)``."""
    R = np.asarray(R_map_imu, dtype=float)
    w = np.asarray(omega_imu, dtype=float)
    R_bl, p_bl = head.base_link_from_imu(R, p_map_imu, encoder)
    w_bl = head.base_rate(w, encoder_rate, encoder) @ head.R_base_link_base.T
    v = (np.asarray(v_map_imu, dtype=float) - np.einsum("nij,nj->ni", R, np.cross(w, head.l_base_imu))
         - np.einsum("nij,nj->ni", R_bl, np.cross(w_bl, head.t_base_link_base)))
    return PlatformSamples(np.asarray(t_ns, dtype=np.int64), R_bl, p_bl, v, w_bl, head.R_base_imu(encoder))


class HeadKeys(Protocol):
    """The head keys of the config's ``extrinsics`` section (:class:`kls_fusion.config.ExtrinsicsConfig`)."""

    @property
    def axis_tilt_deg(self) -> Sequence[float]: ...
    @property
    def encoder_offset_deg(self) -> float: ...
    @property
    def encoder_sense(self) -> int: ...
    @property
    def l_base_imu(self) -> Sequence[float]: ...


def head_model(extrinsics: HeadKeys) -> HeadModel:
    """The head model of the config's ``extrinsics``: axis tilt, encoder zero offset and sense, and the
    imu origin from the base origin (base_link = base)."""
    return HeadModel(tilt=np.radians(np.asarray(extrinsics.axis_tilt_deg, dtype=float)),
                     encoder_offset=math.radians(extrinsics.encoder_offset_deg),
                     encoder_sense=int(extrinsics.encoder_sense),
                     l_base_imu=np.asarray(extrinsics.l_base_imu, dtype=float))
