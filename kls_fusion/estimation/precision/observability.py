"""Which calibration parameters a run's data determine, and holding the others at their priors.

Every estimated calibration parameter (scale factors, IMU delay, GNSS and scanner lever arms,
boresight, turn-on biases) enters the adjustment with a Gaussian prior (a
:class:`~kls_fusion.estimation.solver.problem.PriorResidual` or
:class:`~kls_fusion.estimation.residuals.plane_block.RotationPrior`).  After the solve, each component's
marginal posterior 1-sigma is compared with its prior 1-sigma: the ratio is 1 when the data add
nothing and falls towards 0 as they dominate.  A weak component (ratio above ``max_ratio``,
``solver.observable_max_sigma_ratio``, 0.7: the data carry less than ~1x the prior's
information) is *not observable from this run* when its weakness is a near-gauge direction:
its posterior multiple correlation with the GNSS datum -- the mean position of the trajectory,
E / N / U, which only the GNSS fixes hold and whose time-varying errors no model of the run
separates -- is at least ``min_datum_correlation`` (``solver.observable_min_datum_correlation``).
The antenna height along the head's rotation axis is such a direction (antenna = position +
R l: up to the roll / pitch a higher antenna is a lower trajectory; on an independent simulator
it moved 48 mm off a correct prior with a posterior sigma of 41 mm, correlation with the datum
height ~1).  Such components are held at the prior mean (:func:`hold_residuals`, a prior of
``HOLD_FRACTION`` of the prior sigma) and the problem is solved again, starting from the free
solution moved to the held values along the posterior regression (:meth:`HeldPosterior.warm_start`).

A weak component with no such correlation (a scale factor the run's turns determine to 0.7-0.95
of its prior sigma) stays estimated: with a correct prior the posterior mean is the better
estimate (holding the bike demo's gyro / accelerometer scale factors at 0 for a truth of
300-800 ppm worsened its cloud from 0.62 to 0.79 cm), and its sigma says how well it is known.

The uncertainty of a held component is its prior's, and it reaches everything correlated with
it: :class:`HeldPosterior` turns the posterior of the free solve (covariance ``C``, the held
components ``h``) into the one of the held estimate,
``C' = C + C[:, h] C_hh^-1 (Sigma_h - C_hh) C_hh^-1 C[h, :]`` -- the conditional covariance
given h plus the prior's spread of h propagated through the regression of the others on it
(``C'_hh = Sigma_h``).  Samples: ``z' = z + C[:, h] C_hh^-1 (Sigma_h^1/2 C_hh^-1/2 - I) z_h``.
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from kls_fusion.estimation.solver.covariance import PosteriorLike
from kls_fusion.estimation.solver.problem import (
    JacobianBlock,
    Linearization,
    ParameterBlock,
    PriorResidual,
    Problem,
    RobustLoss,
)
from kls_fusion.geometry import so3

DEFAULT_MAX_RATIO = 0.7
DEFAULT_MIN_DATUM_CORRELATION = 0.9
HOLD_FRACTION = 1e-3  # a held component's hold prior, in units of its prior sigma
_AXES = ("x", "y", "z")

# prior residual name -> the calibration parameter it belongs to (report key)
PRIOR_NAMES = {
    "gyro_scale_prior": "gyro_scale",
    "accel_scale_prior": "accel_scale",
    "imu_delay_prior": "imu_delay",
    "l_gnss_prior": "l_gnss",
    "l_scanner_prior": "l_scanner",
    "boresight_prior": "boresight",
    "gyro_bias_turn_on": "gyro_bias_turn_on",
    "accel_bias_turn_on": "accel_bias_turn_on",
}
# residuals that already hold a component (name -> (param, flat index)); those are not screened
ALREADY_HELD = {"l_gnss_vertical_hold": ("l_gnss", 2)}


@dataclass(frozen=True)
class CalibrationPrior:
    """One prior on calibration components: parameter block ``param``, flat / tangent indices
    ``index`` (k,), prior mean (k,) (Euclidean; None for a rotation, whose prior is ``R_prior``),
    prior 1-sigma (k,) in the parameter's units (rad for rotations)."""

    key: str
    param: str
    index: np.ndarray
    mean: np.ndarray | None
    sigma: np.ndarray
    R_prior: np.ndarray | None = None

    def deviation(self, params: Mapping[str, ParameterBlock]) -> np.ndarray:
        """(k,) estimate minus prior mean (rotation: Log(R_prior^T R) about the right-perturbation axes)."""
        blk = params[self.param]
        if self.R_prior is not None:
            out: np.ndarray = so3.log(self.R_prior.T @ blk.value.reshape(3, 3))[self.index]
            return out
        return np.asarray(blk.value.reshape(-1)[self.index] - self.mean)

    def label(self, j: int) -> str:
        return "" if self.index.shape[0] == 1 else _AXES[int(self.index[j]) % 3]


@runtime_checkable
class EuclideanPriorLike(Protocol):
    """A prior residual on coordinates ``index`` of block ``param`` (:class:`PriorResidual`)."""

    param: str
    index: np.ndarray
    mean: np.ndarray
    sigma: np.ndarray


@runtime_checkable
class RotationPriorLike(Protocol):
    """A prior residual on an SO(3) block ``param`` about ``R_prior`` (the boresight's)."""

    param: str
    R_prior: np.ndarray
    sigma: np.ndarray


def calibration_priors(prob: Problem) -> list[CalibrationPrior]:
    """The priors of the free calibration parameters of ``prob`` (from its prior residuals)."""
    held = {ALREADY_HELD[r.name] for r in prob.residuals if getattr(r, "name", "") in ALREADY_HELD}
    out: list[CalibrationPrior] = []
    for r in prob.residuals:
        key = PRIOR_NAMES.get(getattr(r, "name", ""))
        if key is None:
            continue
        if not isinstance(r, (RotationPriorLike, EuclideanPriorLike)):
            continue
        blk = prob.params.get(r.param)
        if blk is None or blk.fixed:
            continue
        if isinstance(r, RotationPriorLike):
            idx = np.arange(3)
            out.append(CalibrationPrior(key, r.param, idx, None, np.asarray(r.sigma, np.float64).copy(),
                                        np.asarray(r.R_prior, np.float64).copy()))
            continue
        idx = np.asarray(r.index, dtype=np.int64)
        keep = np.array([(key, int(i)) not in held for i in idx], bool)
        if not keep.any():
            continue
        out.append(CalibrationPrior(key, r.param, idx[keep], np.asarray(r.mean, np.float64)[keep],
                                    np.asarray(r.sigma, np.float64)[keep]))
    return out


def prior_columns(priors: list[CalibrationPrior], order: Mapping[str, np.ndarray]) -> np.ndarray:
    """(K,) columns of the free unknowns of every prior's components, in order."""
    cols = [np.asarray(order[p.param])[p.index] for p in priors]
    return np.concatenate(cols).astype(np.int64) if cols else np.zeros(0, np.int64)


def datum_functional(n: int, position_cols: np.ndarray) -> np.ndarray:
    """(n, 3) the mean position of the trajectory (E, N, U) as linear functionals of the free
    unknowns: the mean of the position spline's control points (``position_cols`` (m, 3))."""
    cols = np.asarray(position_cols, np.int64).reshape(-1, 3)
    A = np.zeros((n, 3))
    for a in range(3):
        c = cols[:, a]
        c = c[c >= 0]
        if c.size:
            A[c, a] = 1.0 / c.size
    return A


def datum_correlation(posterior: Any, cols: np.ndarray, C: np.ndarray, A: np.ndarray) -> np.ndarray:
    """(K,) posterior multiple correlation of each unknown ``cols`` (K,) (covariance ``C`` (K, K)) with
    the functionals ``A`` (n, d): R_i^2 = c_i^T C_dd^-1 c_i / C_ii with c_i = cov(x_i, A^T x) (d,)
    and C_dd = A^T H^-1 A (d solves with the posterior)."""
    cols = np.asarray(cols, np.int64)
    if cols.size == 0 or A.shape[1] == 0:
        return np.zeros(cols.shape[0])
    Y = np.asarray(posterior.solve(A)).reshape(A.shape[0], -1)  # H^-1 A
    C_dd = A.T @ Y
    C_dd = 0.5 * (C_dd + C_dd.T)
    c = Y[cols]  # (K, d)
    w, U = np.linalg.eigh(C_dd)
    keep = w > 1e-12 * max(float(w.max()), 1e-300)
    Ck = c @ U[:, keep]
    r2 = np.sum(Ck**2 / w[keep], axis=1) / np.maximum(np.diag(C), 1e-300)
    out: np.ndarray = np.sqrt(np.clip(r2, 0.0, 1.0))
    return out


def screen(priors: list[CalibrationPrior], C: np.ndarray, max_ratio: float,
           datum: np.ndarray | None = None, min_datum_correlation: float = 0.0) -> list[dict[str, Any]]:
    """One entry per component: parameter, axis, prior and posterior 1-sigma, their ratio, the
    multiple correlation with the GNSS datum (``datum`` (K,), see :func:`datum_correlation`; None:
    not computed) and ``observable``.  A component is not observable when its ratio is above
    ``max_ratio`` and (with ``datum``) its datum correlation is at least ``min_datum_correlation``;
    every component is observable when max_ratio <= 0 or >= 1.  ``C`` (K, K) is the posterior
    covariance of :func:`prior_columns`."""
    post = np.sqrt(np.maximum(np.diag(C), 0.0))
    out = []
    pos = 0
    active = 0.0 < max_ratio < 1.0
    for p in priors:
        for j in range(p.index.shape[0]):
            ratio = float(post[pos] / p.sigma[j])
            rho = None if datum is None else float(datum[pos])
            weak = active and ratio > max_ratio
            gauge = rho is None or rho >= min_datum_correlation
            out.append({"parameter": p.key, "axis": p.label(j), "sigma_prior": float(p.sigma[j]),
                        "sigma_posterior": float(post[pos]), "sigma_ratio": ratio, "datum_correlation": rho,
                        "observable": bool(not (weak and gauge))})
            pos += 1
    return out


class RotationAxisHold:
    """Holds components ``axes`` of Log(R_prior^T R) of an SO(3) block (value (1, 3, 3)) at 0:
    r = Log(R_prior^T R)[axes] / sigma."""

    loss: RobustLoss | None = None

    def __init__(self, name: str, param: str, R_prior: np.ndarray, axes: np.ndarray, sigma: np.ndarray) -> None:
        self.name, self.param = name, param
        self.R_prior = np.asarray(R_prior, float).reshape(3, 3)
        self.axes = np.asarray(axes, np.int64)
        self.sigma = np.asarray(sigma, float)
        self.dim = int(self.axes.shape[0])

    def linearize(self, params: Mapping[str, ParameterBlock], jacobians: bool) -> Linearization:
        e = so3.log(self.R_prior.T @ params[self.param].value.reshape(3, 3))
        r = (e[self.axes] / self.sigma)[None, :]
        blocks = []
        if jacobians:
            J = so3.right_jacobian_inv(e)[self.axes] / self.sigma[:, None]
            blocks.append(JacobianBlock(self.param, np.arange(3)[None, :], J[None]))
        return Linearization(r, blocks, raw=e[self.axes][None, :])


def hold_residuals(priors: list[CalibrationPrior], held: np.ndarray) -> list[Any]:
    """Residual blocks holding the components flagged in ``held`` (K,) bool at their prior means."""
    out: list[Any] = []
    pos = 0
    for p in priors:
        k = p.index.shape[0]
        sel = np.asarray(held[pos : pos + k], bool)
        pos += k
        if not sel.any():
            continue
        sig = p.sigma[sel] * HOLD_FRACTION
        if p.R_prior is not None:
            out.append(RotationAxisHold(f"{p.key}_held_at_prior", p.param, p.R_prior, p.index[sel], sig))
        else:
            assert p.mean is not None
            out.append(PriorResidual(f"{p.key}_held_at_prior", p.param, p.index[sel], p.mean[sel], sig))
    return out


class HeldPosterior:
    """The posterior of the held estimate from the free solve's ``posterior`` (see the module doc).

    cols_h (h,) the held components' columns; sigma_h (h,) their prior 1-sigma.  Offers what
    :func:`kls_fusion.estimation.precision.pose_sigma.pose_spread` and the covariances use: ``covariance``,
    ``samples``, ``can_sample``, ``release``.
    """

    def __init__(self, posterior: PosteriorLike, cols_h: np.ndarray, sigma_h: np.ndarray) -> None:
        self.posterior = posterior
        self.cols_h = np.asarray(cols_h, np.int64)
        n = posterior.n
        E = np.zeros((n, self.cols_h.shape[0]))
        E[self.cols_h, np.arange(self.cols_h.shape[0])] = 1.0
        self.X = np.asarray(posterior.solve(E)).reshape(n, -1)  # C[:, h]
        C_hh = 0.5 * (self.X[self.cols_h] + self.X[self.cols_h].T)
        S = np.diag(np.asarray(sigma_h, float) ** 2)
        Ci = np.linalg.inv(C_hh)
        self.K = Ci @ (S - C_hh) @ Ci
        w, U = np.linalg.eigh(C_hh)  # a square root C_hh^1/2 = U diag(sqrt w) U^T (any one works)
        inv_sqrt = U @ np.diag(1.0 / np.sqrt(np.maximum(w, 1e-300))) @ U.T
        self.T = Ci @ (np.diag(np.asarray(sigma_h, float)) @ inv_sqrt - np.eye(C_hh.shape[0]))

    @property
    def n(self) -> int:
        return int(self.posterior.n)

    @property
    def can_sample(self) -> bool:
        return bool(self.posterior.can_sample)

    def adjust(self, C: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """The held covariance of ``cols`` from the free one ``C`` of the same columns."""
        Xc = self.X[np.asarray(cols, np.int64)]
        out: np.ndarray = C + Xc @ self.K @ Xc.T
        return out

    def covariance(self, cols: np.ndarray) -> np.ndarray:
        return self.adjust(self.posterior.covariance(cols), cols)

    def samples(self, k: int, rng: np.random.Generator) -> np.ndarray:
        z = self.posterior.samples(k, rng)
        out: np.ndarray = z + self.X @ (self.T @ z[self.cols_h])
        return out

    def solve(self, b: np.ndarray) -> np.ndarray:
        out: np.ndarray = self.posterior.solve(b)
        return out

    def warm_start(self, deviation_h: np.ndarray) -> np.ndarray:
        """(n,) the step from the free solution to the held one, to first order: the held components
        from their deviations ``deviation_h`` (h,) (estimate - prior mean) to 0, every other unknown
        along its regression on them, ``dx = -C[:, h] C_hh^-1 deviation_h`` (the Gauss-Newton step of
        the held problem with hard holds)."""
        C_hh = 0.5 * (self.X[self.cols_h] + self.X[self.cols_h].T)
        dx: np.ndarray = -self.X @ np.linalg.solve(C_hh, np.asarray(deviation_h, float))
        return dx

    def release(self) -> None:
        self.posterior.release()
        self.X = np.zeros((0, 0))
