"""Cumulative uniform B-spline on SO(3) (Kim, Kim & Shin 1995; Sommer et al. 2020).

``R(u) = R_i prod_{j=1}^{k-1} A_j``, ``A_j = Exp(B~_j(u) d_j)``, ``d_j = Log(R_{i+j-1}^T R_{i+j})``
(MATH.md, "Cumulative rotation spline"); R maps imu -> map.  Default order k = 3 (quadratic),
as in the paper; any k >= 2 works.

Everything is vectorized over n evaluation times; per time the work is O(k) small 3x3
products.  Derivatives in the body frame:

* angular velocity ``omega``: ``w_1 = 0``, ``w_{j+1} = A_j^T w_j + dB~_j/dt d_j``;
* angular acceleration ``alpha = d omega/dt``: ``a_1 = 0``,
  ``a_{j+1} = A_j^T a_j + d2B~_j/dt2 d_j + (A_j^T w_j) x (dB~_j/dt d_j)``.

Jacobians (no small-angle expansions) w.r.t. RIGHT perturbations of the control rotations,
``R_l <- R_l Exp(delta_l)``, of the output rotation (also as a right perturbation,
``R(t) <- R(t) Exp(eps)``) and of omega.  With ``P_j = A_{j+1} ... A_{k-1}`` (``P_{k-1} = I``):

* ``d eps / d d_j = P_j^T B~_j Jr(B~_j d_j)``, ``d eps / d delta_i`` also has ``P_0^T``;
* ``d omega / d d_j = P_j^T (B~_j [A_j^T w_j]_x Jr(B~_j d_j) + dB~_j/dt I)``;
* ``d d_j / d delta_{i+j} = Jr^-1(d_j)``, ``d d_j / d delta_{i+j-1} = -Jl^-1(d_j)``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kls_fusion.errors import EstimationError
from kls_fusion.estimation.spline.bspline import KnotGrid, basis_weights
from kls_fusion.geometry import so3


@dataclass(frozen=True)
class So3Eval:
    """Evaluation at n times.

    start (n,): index of the first of the k control rotations touched; R (n, 3, 3) imu->map;
    omega (n, 3) body angular velocity rad/s; alpha (n, 3) body angular acceleration rad/s^2
    (None unless asked); J_R, J_omega (n, k, 3, 3) Jacobians w.r.t. right perturbations of
    control rotation ``start + l`` (None unless asked).
    """

    start: np.ndarray
    R: np.ndarray
    omega: np.ndarray | None
    alpha: np.ndarray | None
    J_R: np.ndarray | None
    J_omega: np.ndarray | None


def _matT(a: np.ndarray) -> np.ndarray:
    return np.swapaxes(a, -1, -2)


def _mv(a: np.ndarray, v: np.ndarray) -> np.ndarray:
    out: np.ndarray = np.einsum("...ij,...j->...i", a, v)
    return out


class So3Spline:
    """Cumulative B-spline of order k with control rotations ``R_ctrl`` (m, 3, 3), m = n_segments + k - 1."""

    def __init__(self, grid: KnotGrid, R_ctrl: np.ndarray, order: int = 3) -> None:
        R_ctrl = np.asarray(R_ctrl, dtype=float)
        if order < 2:
            raise EstimationError(f"So3Spline order must be >= 2, got {order}")
        if R_ctrl.shape != (grid.n_control(order), 3, 3):
            raise EstimationError(
                f"So3Spline order {order} on {grid.n_segments} segments needs "
                f"({grid.n_control(order)}, 3, 3) control rotations, got {R_ctrl.shape}"
            )
        self.grid = grid
        self.R_ctrl = R_ctrl
        self.order = order
        self._d: np.ndarray | None = None

    @property
    def deltas(self) -> np.ndarray:
        """(m-1, 3) ``d_j = Log(R_{j-1}^T R_j)`` for j = 1..m-1 (row j-1)."""
        if self._d is None:
            self._d = so3.log(_matT(self.R_ctrl[:-1]) @ self.R_ctrl[1:])
        return self._d

    def evaluate(self, t_s: np.ndarray, *, derivatives: int = 1, jacobians: bool = False) -> So3Eval:
        """R (and omega if derivatives >= 1, alpha if >= 2, Jacobians if asked) at times t_s (n,) s."""
        k = self.order
        dt = self.grid.dt_s
        i, u = self.grid.locate(t_s)
        n = i.shape[0]
        Bc = basis_weights(u, k, 0, dt, cumulative=True)  # (n, k)
        d = self.deltas[i[:, None] + np.arange(k - 1)[None, :]]  # (n, k-1, 3): d_1..d_{k-1}
        phi = Bc[:, 1:, None] * d
        A = so3.exp(phi)  # (n, k-1, 3, 3)
        R = self.R_ctrl[i].copy()
        for j in range(k - 1):
            R = R @ A[:, j]
        want_w = derivatives >= 1 or jacobians
        omega = alpha = None
        w_in: list[np.ndarray] = []  # A_j^T w_j for each j (needed by J_omega)
        if want_w:
            Bd = basis_weights(u, k, 1, dt, cumulative=True)
            w = np.zeros((n, 3))
            a = np.zeros((n, 3)) if derivatives >= 2 else None
            if a is not None:
                Bdd = basis_weights(u, k, 2, dt, cumulative=True)
            for j in range(k - 1):
                At = _matT(A[:, j])
                Atw = _mv(At, w)
                w_in.append(Atw)
                rate = Bd[:, j + 1, None] * d[:, j]
                if a is not None:
                    a = _mv(At, a) + Bdd[:, j + 1, None] * d[:, j] + np.cross(Atw, rate)
                w = Atw + rate
            omega = w
            alpha = a
        J_R = J_w = None
        if jacobians:
            eye = np.broadcast_to(np.eye(3), (n, 3, 3))
            # suffix products P_j = A_{j+1} ... A_{k-1} (index j = 0..k-1 over d_1..d_{k-1} plus P_0)
            P: list[np.ndarray] = [np.array(eye)] * k
            for j in range(k - 2, -1, -1):
                P[j] = A[:, j] @ P[j + 1]  # A index j is A_{j+1}
            J_R = np.zeros((n, k, 3, 3))
            J_w = np.zeros((n, k, 3, 3))
            J_R[:, 0] = _matT(P[0])
            Jr_inv = so3.right_jacobian_inv(d)  # (n, k-1, 3, 3)
            Jl_inv = so3.right_jacobian_inv(-d)
            Jr_phi = so3.right_jacobian(phi)
            for j in range(1, k):  # d_j, j = 1..k-1
                PjT = _matT(P[j])
                dR_dd = Bc[:, j, None, None] * (PjT @ Jr_phi[:, j - 1])
                dw_dd = PjT @ (
                    Bc[:, j, None, None] * (so3.hat(w_in[j - 1]) @ Jr_phi[:, j - 1])
                    + Bd[:, j, None, None] * eye
                )
                J_R[:, j] += dR_dd @ Jr_inv[:, j - 1]
                J_R[:, j - 1] -= dR_dd @ Jl_inv[:, j - 1]
                J_w[:, j] += dw_dd @ Jr_inv[:, j - 1]
                J_w[:, j - 1] -= dw_dd @ Jl_inv[:, j - 1]
        return So3Eval(i, R, omega, alpha, J_R, J_w)


def retract_rotations(R: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """R_j Exp(delta_j) for (m, 3, 3) rotations and (m, 3) increments, re-orthonormalized."""
    out: np.ndarray = R @ so3.exp(delta)
    # keep the matrices orthonormal against round-off drift over many updates
    u, _, vt = np.linalg.svd(out)
    return np.asarray(u @ vt)


def fit_control_rotations(grid: KnotGrid, t_s: np.ndarray, R_samples: np.ndarray, order: int = 3) -> np.ndarray:
    """Starting control rotations (m, 3, 3): the samples slerped at the Greville times.

    A starting point only; :mod:`kls_fusion.estimation.steps.gnss_imu` refines it by least squares.
    """
    tc = grid.control_times(order)
    q = so3.matrix_to_quat(R_samples)
    # make the quaternion sequence continuous (no sign flips) before interpolating
    dots = np.sum(q[1:] * q[:-1], axis=1)
    flips = np.concatenate([[1.0], np.cumprod(np.where(dots < 0, -1.0, 1.0))])
    q = q * flips[:, None]
    t = np.asarray(t_s, dtype=float)
    j = np.clip(np.searchsorted(t, tc) - 1, 0, len(t) - 2) if len(t) > 1 else np.zeros(len(tc), int)
    if len(t) == 1:
        return np.broadcast_to(so3.quat_to_matrix(q[0]), (len(tc), 3, 3)).copy()
    frac = np.clip((tc - t[j]) / (t[j + 1] - t[j]), 0.0, 1.0)
    return so3.quat_to_matrix(so3.quat_slerp(q[j], q[j + 1], frac))
