"""The trajectory's 1-sigma from samples of the posterior.

The pose at a time depends on a handful of spline control points and, through the spline
time, on the IMU delay; its exact marginal covariance would need those columns of H^-1 at
every output time.  Instead ``k`` samples ``z ~ N(0, H^-1)`` of the whole unknown vector are
drawn through the final factorization (:class:`~kls_fusion.estimation.solver.covariance.Posterior`,
one triangular solve each) and mapped to pose perturbations on a time grid by the pose's
linearization (:class:`PoseMap`: B-spline weights of the position control points, the
rotation spline's Jacobians, and the velocity / angular rate times the delay) -- linear
propagation, like the marginal covariances.  The spread of those perturbations is the
posterior spread of the trajectory: every correlation the adjustment knows (biases, scale
factors, delay, lever arms, planes) is in it.  The sample RMS of a zero-mean quantity has a
relative standard error of 1 / sqrt(2k) (k = 32: 12.5 %).

Perturbations: position ``dp`` (map E, N, U, m), velocity ``dv`` (m/s), rotation ``dtheta``
about the map axes (rad): the perturbed rotation is ``Exp(dtheta) R``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kls_fusion.estimation.solver.covariance import PosteriorLike

SAMPLE_BLOCK = 8  # samples per triangular solve (n x 8 doubles: 80 MB for a million unknowns)


@dataclass(frozen=True, eq=False)
class PoseSpread:
    """Pose samples about the solution at times t_ns (m,) (physical, ns).

    dp (k, m, 3) m about map E, N, U; dv (k, m, 3) m/s; dtheta (k, m, 3) rad about the map
    axes (R_sample = Exp(dtheta) R).
    """

    t_ns: np.ndarray
    dp: np.ndarray
    dv: np.ndarray
    dtheta: np.ndarray

    @property
    def n_samples(self) -> int:
        return int(self.dp.shape[0])

    def position_sigma(self) -> np.ndarray:
        """(m, 3) 1-sigma of east, north, up (m)."""
        return _rms(self.dp)

    def velocity_sigma(self) -> np.ndarray:
        """(m, 3) 1-sigma of the velocity east, north, up (m/s)."""
        return _rms(self.dv)

    def attitude_sigma_deg(self) -> np.ndarray:
        """(m, 3) 1-sigma of the rotation about map east, north, up (deg)."""
        out: np.ndarray = np.degrees(_rms(self.dtheta))
        return out

    def mean_attitude_sigma_deg(self) -> np.ndarray:
        """(3,) 1-sigma of the run's mean rotation about map east, north, up (deg): what the
        adjustment claims to know about a constant attitude offset (e.g. the mean heading)."""
        out: np.ndarray = np.degrees(_rms(self.dtheta.mean(axis=1)))
        return out


def _rms(x: np.ndarray) -> np.ndarray:
    out: np.ndarray = np.sqrt(np.mean(np.square(x), axis=0))
    return out


@dataclass(frozen=True, eq=False)
class PoseMap:
    """The linearization of the poses at m times w.r.t. the unknowns (tangent columns).

    p_cols (m, kp, 3): columns of the kp position control points, p_w / v_w (m, kp) their
    B-spline weights for position and velocity; r_cols (m, 3 kr): columns of the kr control
    rotations, r_J (m, 3, 3 kr) the body-frame rotation Jacobian, R (m, 3, 3) imu -> map;
    delay_col: the IMU delay's column (None when fixed) with the spline's velocity v,
    acceleration a (m, 3) map and body angular rate omega (m, 3): d(pose)/d(delay) =
    d(spline time)/d(delay) x those (``delay_rate``: 1 on the IMU time base, else 0).
    """

    t_ns: np.ndarray
    p_cols: np.ndarray
    p_w: np.ndarray
    v_w: np.ndarray
    r_cols: np.ndarray
    r_J: np.ndarray
    R: np.ndarray
    delay_col: int | None
    v: np.ndarray
    a: np.ndarray
    omega: np.ndarray
    delay_rate: float = 1.0

    def apply(self, Z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Perturbations (dp, dv, dtheta), each (k, m, 3), of the k tangent vectors Z (n, k)."""
        Zp = Z[self.p_cols]  # (m, kp, 3, k)
        dp = np.einsum("ml,mldk->kmd", self.p_w, Zp)
        dv = np.einsum("ml,mldk->kmd", self.v_w, Zp)
        body = np.einsum("mij,mjk->kmi", self.r_J, Z[self.r_cols])
        if self.delay_col is not None:
            dd = Z[self.delay_col] * self.delay_rate  # (k,)
            dp += dd[:, None, None] * self.v[None]
            dv += dd[:, None, None] * self.a[None]
            body += dd[:, None, None] * self.omega[None]
        dtheta = np.einsum("mij,kmj->kmi", self.R, body)
        return dp, dv, dtheta


def sigma_times_ns(t0_ns: int, t1_ns: int, rate_hz: float) -> np.ndarray:
    """A grid over [t0, t1] at rate_hz, both ends included (at least 2 times)."""
    span = int(t1_ns) - int(t0_ns)
    n = max(int(np.ceil(span * 1e-9 * rate_hz)) + 1, 2)
    return int(t0_ns) + np.linspace(0.0, span, n).round().astype(np.int64)  # offsets: ns-exact ends


def pose_spread(pose_map: PoseMap, posterior: PosteriorLike, n_samples: int, rng: np.random.Generator,
                extra_cols: np.ndarray | None = None) -> tuple[PoseSpread, np.ndarray]:
    """``n_samples`` posterior samples of the pose perturbations at the map's times, and the
    sample 1-sigma (c,) of the unknowns ``extra_cols`` (c,) (e.g. bias knots) from the same samples."""
    m = pose_map.t_ns.shape[0]
    extra = np.zeros(0, np.int64) if extra_cols is None else np.asarray(extra_cols, dtype=np.int64)
    dp = np.empty((n_samples, m, 3))
    dv, dth = np.empty_like(dp), np.empty_like(dp)
    sq = np.zeros(extra.shape[0])
    for b0 in range(0, n_samples, SAMPLE_BLOCK):
        b1 = min(b0 + SAMPLE_BLOCK, n_samples)
        Z = posterior.samples(b1 - b0, rng)
        dp[b0:b1], dv[b0:b1], dth[b0:b1] = pose_map.apply(Z)
        sq += np.sum(np.square(Z[extra]), axis=1)
    return PoseSpread(pose_map.t_ns, dp, dv, dth), np.sqrt(sq / max(n_samples, 1))
