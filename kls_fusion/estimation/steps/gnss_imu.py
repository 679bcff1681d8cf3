"""Step 3: the batch GNSS/IMU adjustment (paper eqs. 2.1-2.4) on continuous-time splines.

``adjust_gnss_imu(imu, epochs, cfg, local_frame, init)`` builds the problem (cubic position
B-spline and quadratic cumulative rotation B-spline with knots at the IMU period, bias
random walks, scale factors, IMU delay, GNSS lever arm), initializes the control points by
a least-squares fit to the initial trajectory (not by copying samples), solves it with
sparse Levenberg-Marquardt and returns a :class:`GnssImuResult` that samples poses at any
time (rotation from the exact spline), gives biases over time, the calibration with
marginal 1-sigma, residual statistics per sensor and the convergence history.

For step 6 (planes), :func:`build_gnss_imu_problem` returns the problem before solving, so
further parameter blocks (planes, l_s, boresight) and residual blocks can be added, then
:func:`solve_gnss_imu` / :func:`kls_fusion.estimation.solver.lm.solve` runs it.

After the solve, calibration components the data do not determine (posterior 1-sigma above
``solver.observable_max_sigma_ratio`` of the prior's, along the GNSS datum) are held at their priors and
the problem solved again (:mod:`kls_fusion.estimation.precision.observability`); with ``solver.variance_components``
the sigmas of gyro, accelerometer and GNSS per fix class (and, in step 6, plane offsets and
tilts) are re-estimated first (:mod:`kls_fusion.estimation.precision.variance_components`).  The result's
``to_report()`` carries the screening (``calibration.observability``, ``<name>_observable``,
``<name>_sigma_ratio``), the variance factors and the step's quality checks
(:mod:`kls_fusion.estimation.precision.step_checks`).

The encoder is not needed.  Any IMU rate / GNSS rate works (knot spacing defaults to the IMU
period from ``imu.rate_hz`` or the median stamp interval).
"""
from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from kls_fusion.config import Config
from kls_fusion.errors import DataError, EstimationError
from kls_fusion.estimation.calibration.priors import gyro_bias_prior, gyro_scale_prior
from kls_fusion.estimation.inertial.preprocess import QUALITY_FIXED, QUALITY_NAMES, GnssEpochs
from kls_fusion.estimation.inertial.standstill import Standstill
from kls_fusion.estimation.precision import observability as obs_mod
from kls_fusion.estimation.precision import step_checks as step_checks_mod
from kls_fusion.estimation.precision import variance_components as vc_mod
from kls_fusion.estimation.precision.pose_sigma import PoseMap, PoseSpread, pose_spread, sigma_times_ns
from kls_fusion.estimation.residuals.gnss_bias import GaussMarkovPrior, gnss_bias_model
from kls_fusion.estimation.residuals.gnss_residuals import GnssResidual, whitening
from kls_fusion.estimation.residuals.imu_residuals import ImuResidual
from kls_fusion.estimation.residuals.zero_velocity import standstill_residual
from kls_fusion.estimation.solver import covariance as cov_mod
from kls_fusion.estimation.solver import lm
from kls_fusion.estimation.solver.coarse_space import coarse_space
from kls_fusion.estimation.solver.problem import (
    JacobianBlock,
    Linearization,
    ParameterBlock,
    PriorResidual,
    Problem,
    RobustLoss,
    make_loss,
)
from kls_fusion.estimation.solver.sparse_solver import SpdFactorizer
from kls_fusion.estimation.spline.bias_model import bias_grid, bias_process_density, random_walk_prior, turn_on_prior
from kls_fusion.estimation.spline.bspline import RdSpline, basis_weights, fit_grid
from kls_fusion.estimation.spline.motion_prior import AngularAccelerationPrior, JerkPrior
from kls_fusion.estimation.spline.so3_spline import fit_control_rotations
from kls_fusion.estimation.spline.trajectory import (
    ACCEL_BIAS,
    ACCEL_SCALE,
    BIAS_ORDER,
    GYRO_BIAS,
    GYRO_SCALE,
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
from kls_fusion.geometry.earth import earth_rate_enu
from kls_fusion.geometry.local_frame import LocalFrame
from kls_fusion.types import ImuSamples, PoseSamples

GLOBALS = (GYRO_SCALE, ACCEL_SCALE, IMU_DELAY, L_GNSS)


# ----------------------------------------------------------------- initial fit residuals


class _RotationSamples:
    """r = Log(R_k^T R(t_k)) / sigma (rad)."""

    loss: RobustLoss | None = None
    dim = 3

    def __init__(self, model: TrajectoryModel, t_s: np.ndarray, R: np.ndarray, sigma: float) -> None:
        self.model, self.t_s, self.R, self.sigma = model, t_s, R, sigma
        self.name = "init_rotation"

    def linearize(self, params: Mapping[str, ParameterBlock], jacobians: bool) -> Linearization:
        ev = self.model.rotation(params).evaluate(self.t_s, derivatives=0, jacobians=jacobians)
        e = so3.log(np.swapaxes(self.R, 1, 2) @ ev.R)
        blocks = []
        if jacobians:
            Ji = so3.right_jacobian_inv(e) / self.sigma
            J_R = ev.J_R
            assert J_R is not None
            vals = np.concatenate([Ji @ J_R[:, l] for l in range(ROTATION_ORDER)], axis=2)
            blocks.append(JacobianBlock(ROTATION, spline_columns(ev.start, ROTATION_ORDER), vals))
        return Linearization(e / self.sigma, blocks)


def fit_position_control(model: TrajectoryModel, t_s: np.ndarray, p: np.ndarray, v: np.ndarray | None,
                         jerk_density: float, sigma_p: float = 0.01, sigma_v: float = 0.01) -> np.ndarray:
    """Cubic control points (m_p, 3) by linear least squares on the spline basis.

    Rows: positions at t_s (sigma_p), velocities if given (sigma_v), and the white-noise
    jerk prior (which carries the fit across gaps).  The three axes share the banded
    normal matrix, solved once with three right-hand sides.
    """
    grid = model.grid
    m = grid.n_control(POSITION_ORDER)
    k = np.arange(POSITION_ORDER)
    start, ws, _ = RdSpline(grid, np.zeros((m, 1)), POSITION_ORDER).evaluate_all(t_s, 1)
    n = t_s.shape[0]
    rows = [np.repeat(np.arange(n), POSITION_ORDER)]
    cols = [(start[:, None] + k).reshape(-1)]
    vals = [ws[0].reshape(-1) / sigma_p]
    rhs = [p / sigma_p]
    r0 = n
    if v is not None:
        rows.append(r0 + np.repeat(np.arange(n), POSITION_ORDER))
        cols.append(cols[0])
        vals.append(ws[1].reshape(-1) / sigma_v)
        rhs.append(v / sigma_v)
        r0 += n
    ns = grid.n_segments
    w3 = basis_weights(np.array([0.5]), POSITION_ORDER, 3, grid.dt_s)[0]
    scale = np.sqrt(grid.dt_s) / (jerk_density if jerk_density > 0 else 100.0)
    rows.append(r0 + np.repeat(np.arange(ns), POSITION_ORDER))
    cols.append((np.arange(ns)[:, None] + k).reshape(-1))
    vals.append(np.tile(w3 * scale, ns))
    rhs.append(np.zeros((ns, 3)))
    r0 += ns
    A = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(r0, m))
    Y = np.concatenate(rhs)
    At = A.T.tocsr()
    N = (At @ A).tocsc()
    out: np.ndarray = spla.splu(N, permc_spec="NATURAL", diag_pivot_thresh=0.0).solve(At @ Y)
    return out


def fit_rotation_control(model: TrajectoryModel, t_s: np.ndarray, R: np.ndarray, alpha_density: float) -> np.ndarray:
    """Quadratic cumulative control rotations (m_r, 3, 3) by least squares to rotations at t_s."""
    prob = Problem()
    start = fit_control_rotations(model.grid, t_s, R, ROTATION_ORDER)
    tc = model.grid.control_times(ROTATION_ORDER)
    prob.add_parameter(ParameterBlock(ROTATION, start, manifold="so3", time_key=np.repeat(tc, 3)))
    prob.add_residual(_RotationSamples(model, t_s, R, 1e-3))
    prob.add_residual(AngularAccelerationPrior(model.grid, alpha_density if alpha_density > 0 else 10.0))
    # the slerped start is already close (curvature error only): one Gauss-Newton step
    lm.solve(prob, lm.LmOptions(max_iterations=1, final_normal_equations=False))
    return prob.params[ROTATION].value


# ----------------------------------------------------------------- problem assembly


@dataclass
class GnssImuSetup:
    """What :func:`build_gnss_imu_problem` made: the problem, the trajectory model and
    information for the report (rates, counts, dropped epochs)."""

    problem: Problem
    model: TrajectoryModel
    local_frame: Any
    info: dict[str, Any] = field(default_factory=dict)


def _imu_rate(imu: ImuSamples, cfg: Config) -> float:
    if cfg.imu.rate_hz > 0:
        return float(cfg.imu.rate_hz)
    d = np.diff(imu.t_ns)
    return 1e9 / float(np.median(d))


def _as_per_sample(x: Any, n: int, what: str) -> np.ndarray | None:
    if x is None:
        return None
    a = np.asarray(x, dtype=float)
    if a.shape == (3,):
        return np.broadcast_to(a, (n, 3))
    if a.shape != (n, 3):
        raise DataError(f"initial trajectory: {what} has shape {a.shape}, expected (3,) or ({n}, 3)")
    return a


def build_gnss_imu_problem(imu: ImuSamples, epochs: GnssEpochs, cfg: Config, local_frame: LocalFrame,
                           init: Any, standstill: Standstill | None = None) -> GnssImuSetup:
    """The GNSS/IMU problem, initialized from ``init`` (see :func:`adjust_gnss_imu`); with the
    zero-velocity block of ``standstill`` when ``standstill.enabled``."""
    poses: PoseSamples = init.poses
    if len(poses) < 2:
        raise DataError("initial trajectory: fewer than 2 poses")
    # the adjustment covers the initial trajectory's time span (e.g. the Kalman filter
    # starts at the first usable GNSS epoch): IMU samples outside it are left out
    delay0 = float(cfg.imu.delay_s)
    t_phys = imu.t_ns - np.int64(round(delay0 * 1e9))
    covered = (t_phys >= poses.t_ns.min()) & (t_phys <= poses.t_ns.max())
    n_outside = int(np.count_nonzero(~covered))
    if n_outside:
        imu = imu.select(covered)
    n_imu = len(imu)
    if n_imu < 20:
        raise DataError(f"topic {cfg.topics.imu}: {n_imu} IMU samples within the initial trajectory's time "
                        "span, too few for the adjustment")
    if np.any(np.diff(imu.t_ns) <= 0):
        bad = int(np.flatnonzero(np.diff(imu.t_ns) <= 0)[0])
        raise DataError(f"topic {cfg.topics.imu}: stamps not strictly increasing at t = {int(imu.t_ns[bad + 1])} ns "
                        "(run prepare_imu first)")
    rate = _imu_rate(imu, cfg)
    dt = cfg.solver.knot_spacing_s if cfg.solver.knot_spacing_s > 0 else 1.0 / rate
    t_ref = int(imu.t_ns[0])
    margin = int(np.ceil(min(4.0 * cfg.imu.delay_sigma_s, 0.05) / dt)) + 1 if cfg.imu.estimate_delay else 1
    t_imu = (imu.t_ns - np.int64(t_ref)).astype(float) * 1e-9
    # IMU-clock time base: knots on the IMU stamps (samples at u = 0), margins for the delay
    grid = fit_grid(t_imu[0], t_imu[-1], dt, margin_segments=margin)
    bgrid = bias_grid(grid.t0_s, grid.t_end_s, cfg.solver.bias_knot_spacing_s)
    model = TrajectoryModel(t_ref, grid, bgrid, time_base="imu")

    # GNSS epochs inside the spline range with positive weight
    keep = np.asarray(epochs.keep, bool) & (np.asarray(epochs.weight, float) > 0)
    t_g = model.seconds(epochs.t_ns)
    inside = (t_g + delay0 >= t_imu[0]) & (t_g + delay0 <= t_imu[-1])
    use = keep & inside
    if np.count_nonzero(use) < 3:
        raise DataError(f"topic {cfg.topics.gnss}: {int(np.count_nonzero(use))} usable GNSS epochs within the IMU "
                        "time range; at least 3 are needed")
    frac = float(cfg.gnss.correlated.fraction)
    fixed = np.asarray(epochs.quality)[use] == QUALITY_FIXED
    # with a correlated part (variance fraction f), the white part of a fixed epoch's covariance is
    # (1 - f) Sigma; float epochs keep theirs whole (their own, larger errors are not the fixed
    # solution's bias: splitting them too would weight them 3x and let them pull the trajectory)
    white = np.where(fixed, 1.0 - frac, 1.0)[:, None, None]
    sqrt_info = whitening(epochs.cov[use] * white, epochs.weight[use], epochs.t_ns[use])

    # initial trajectory -> control points by least squares
    t_init = model.seconds(poses.t_ns) + delay0  # physical -> IMU-clock spline time
    order = np.argsort(t_init, kind="stable")
    t_init = t_init[order]
    p_init = np.asarray(poses.p, float)[order]
    R_init = so3.quat_to_matrix(np.asarray(poses.q, float)[order])
    v_init = _as_per_sample(getattr(init, "velocity", None), len(poses), "velocity")
    v_init = None if v_init is None else np.asarray(v_init)[order]
    t0 = time.perf_counter()
    ctrl_p = fit_position_control(model, t_init, p_init, v_init, cfg.solver.jerk_prior_density)
    ctrl_R = fit_rotation_control(model, t_init, R_init, cfg.solver.angular_acceleration_prior_density)
    t_fit = time.perf_counter() - t0
    tb = bgrid.control_times(BIAS_ORDER)

    def bias_init(attr: str, default: np.ndarray | None = None) -> np.ndarray:
        b = _as_per_sample(getattr(init, attr, None), len(poses), attr)
        if b is None:
            return np.tile(np.zeros(3) if default is None else default, (tb.shape[0], 1))
        b = np.asarray(b)[order]
        return np.column_stack([np.interp(tb, t_init, b[:, k]) for k in range(3)])

    keys = model.time_keys()
    prob = Problem()
    prob.add_parameter(ParameterBlock(POSITION, ctrl_p, time_key=keys[POSITION]))
    prob.add_parameter(ParameterBlock(ROTATION, ctrl_R, manifold="so3", time_key=keys[ROTATION]))
    prob.add_parameter(ParameterBlock(GYRO_BIAS, bias_init("gyro_bias", gyro_bias_prior(cfg.imu.gyro)[0]),
                                      time_key=keys[GYRO_BIAS]))
    prob.add_parameter(ParameterBlock(ACCEL_BIAS, bias_init("accel_bias"), time_key=keys[ACCEL_BIAS]))
    est_scale = bool(cfg.imu.estimate_scale)

    def start_value(attr: str, default: np.ndarray, estimated: bool) -> np.ndarray:
        """An estimate the initializer made (e.g. KalmanResult.gyro_scale) as the starting
        value of an estimated parameter; the prior stays at the configured value."""
        x = getattr(init, attr, None)
        if not estimated or x is None:
            return default
        x = np.asarray(x, dtype=float).reshape(default.shape)
        return x if np.all(np.isfinite(x)) else default

    # the configured gyro priors (kls-fusion calibrate's per-axis values; estimation.calibration.priors)
    gs_mean, gs_sigma = gyro_scale_prior(cfg.imu.gyro)
    gb_mean, gb_sigma = gyro_bias_prior(cfg.imu.gyro)
    prob.add_parameter(ParameterBlock(GYRO_SCALE, start_value("gyro_scale", gs_mean, est_scale), fixed=not est_scale))
    prob.add_parameter(ParameterBlock(ACCEL_SCALE, start_value("accel_scale", np.zeros(3), est_scale), fixed=not est_scale))
    prob.add_parameter(ParameterBlock(IMU_DELAY, np.array([delay0]), fixed=not cfg.imu.estimate_delay))
    l_g0 = np.array(cfg.extrinsics.l_gnss, float)
    prob.add_parameter(ParameterBlock(L_GNSS, start_value("lever_arm", l_g0, cfg.extrinsics.estimate_l_gnss),
                                      fixed=not cfg.extrinsics.estimate_l_gnss))

    sigma_g = cfg.imu.gyro.noise_density * np.sqrt(rate)
    sigma_a = cfg.imu.accel.noise_density * np.sqrt(rate)
    lat0 = np.radians(local_frame.origin_lla[0])
    prob.add_residual(ImuResidual(model, t_imu, imu.gyro, imu.accel, sigma_g, sigma_a, earth_rate_enu(lat0),
                                  local_frame.origin_lla))
    zupt = standstill_residual(model, standstill, cfg)
    if zupt is not None:
        prob.add_residual(zupt)
    bias = gnss_bias_model(cfg.gnss, t_g[use], epochs.cov[use], fixed) if frac > 0 else None
    if bias is not None:
        prob.add_parameter(bias.parameter())
        prob.add_residual(GaussMarkovPrior(bias))
    gnss_res = GnssResidual(model, t_g[use], epochs.enu[use], sqrt_info,
                            make_loss(cfg.gnss.robust.loss, cfg.gnss.robust.threshold), bias=bias)
    # the fix class of each epoch: its own variance component (solver.variance_components)
    gnss_res.fix_class = np.array([QUALITY_NAMES.get(int(q), "single") for q in np.asarray(epochs.quality)[use]])
    prob.add_residual(gnss_res)
    prob.add_residual(random_walk_prior("gyro_bias_random_walk", GYRO_BIAS, bgrid, bias_process_density(
        cfg.imu.gyro.bias_random_walk, cfg.imu.gyro.bias_instability)))
    prob.add_residual(random_walk_prior("accel_bias_random_walk", ACCEL_BIAS, bgrid, bias_process_density(
        cfg.imu.accel.bias_random_walk, cfg.imu.accel.bias_instability)))
    prob.add_residual(PriorResidual("gyro_bias_turn_on", GYRO_BIAS, np.arange(3), gb_mean, np.maximum(gb_sigma, 1e-30)))
    prob.add_residual(turn_on_prior("accel_bias_turn_on", ACCEL_BIAS, cfg.imu.accel.turn_on_bias_sigma))
    if est_scale:
        prob.add_residual(PriorResidual("gyro_scale_prior", GYRO_SCALE, np.arange(3), gs_mean,
                                        np.maximum(gs_sigma, 1e-9)))
        prob.add_residual(PriorResidual("accel_scale_prior", ACCEL_SCALE, np.arange(3), np.zeros(3),
                                        np.full(3, max(cfg.imu.accel.scale_sigma_ppm, 1e-3) * 1e-6)))
    if cfg.imu.estimate_delay:
        prob.add_residual(PriorResidual("imu_delay_prior", IMU_DELAY, np.arange(1), np.array([delay0]),
                                        np.array([max(cfg.imu.delay_sigma_s, 1e-9)])))
    if cfg.extrinsics.estimate_l_gnss:
        prob.add_residual(PriorResidual("l_gnss_prior", L_GNSS, np.arange(3), np.array(cfg.extrinsics.l_gnss, float),
                                        np.full(3, max(cfg.extrinsics.l_gnss_sigma, 1e-9))))
    if cfg.solver.jerk_prior_density > 0:
        prob.add_residual(JerkPrior(grid, cfg.solver.jerk_prior_density))
    if cfg.solver.angular_acceleration_prior_density > 0:
        prob.add_residual(AngularAccelerationPrior(grid, cfg.solver.angular_acceleration_prior_density))
    info = {
        "imu_rate_hz": rate,
        "imu_span_s": [float(t_imu[0]), float(t_imu[-1])],  # IMU clock (= spline time), s after t_ref
        "knot_spacing_s": dt,
        "n_imu": int(n_imu),
        "n_imu_outside_initial_trajectory": n_outside,
        "n_knots_position": int(grid.n_control(POSITION_ORDER)),
        "n_knots_rotation": int(grid.n_control(ROTATION_ORDER)),
        "n_bias_knots": int(bgrid.n_control(BIAS_ORDER)),
        "bias_knot_spacing_s": bgrid.dt_s,
        "n_gnss_used": int(np.count_nonzero(use)),
        "n_gnss_dropped_outside": int(np.count_nonzero(keep & ~inside)),
        "n_gnss_not_kept": int(np.count_nonzero(~keep)),
        "sigma_gyro_per_sample": sigma_g,
        "sigma_accel_per_sample": sigma_a,
        "initial_fit_s": t_fit,
    }
    return GnssImuSetup(prob, model, local_frame, info)


# ----------------------------------------------------------------- result


POSE_SIGMA_SEED = 20261218  # the posterior samples are reproducible


def time_range_ns(model: TrajectoryModel, params: Mapping[str, ParameterBlock],
                  span_s: tuple[float, float] | None = None) -> tuple[int, int]:
    """Physical time range (ns) where the trajectory of ``params`` is defined (the spline's
    grid), or of the spline-time span ``span_s`` (s after the reference epoch) when given."""
    lo, hi = (model.grid.t0_s, model.grid.t_end_s) if span_s is None else span_s
    off = model.spline_time(np.zeros(1), params)[0]
    return model.t_ref_ns + int(np.ceil((lo - off) * 1e9)), model.t_ref_ns + int(np.floor((hi - off) * 1e9))


def trajectory_poses(model: TrajectoryModel, params: Mapping[str, ParameterBlock], t_ns: np.ndarray) -> PoseSamples:
    """Poses of imu in map at physical times t_ns (n,) int64 for the parameters ``params``."""
    t = model.spline_time(model.seconds(t_ns), params)
    p = model.position(params).evaluate(t)
    R = model.rotation(params).evaluate(t, derivatives=0).R
    return PoseSamples(t_ns, p, so3.matrix_to_quat(R))


def trajectory_pose_map(model: TrajectoryModel, params: Mapping[str, ParameterBlock], order: Mapping[str, np.ndarray],
                        t_ns: np.ndarray) -> PoseMap | None:
    """The linearization of the poses at physical times t_ns w.r.t. the unknowns (None when the
    trajectory is held fixed)."""
    if params[POSITION].fixed or params[ROTATION].fixed:
        return None
    t = model.spline_time(model.seconds(t_ns), params)
    pos = model.position(params)
    start, w = pos.weights(t, 0)
    _, wv = pos.weights(t, 1)
    ev = model.rotation(params).evaluate(t, derivatives=1, jacobians=True)
    assert ev.J_R is not None and ev.omega is not None
    delay_free = IMU_DELAY in params and not params[IMU_DELAY].fixed
    return PoseMap(
        t_ns=np.asarray(t_ns, dtype=np.int64),
        p_cols=order[POSITION].reshape(-1, 3)[start[:, None] + np.arange(POSITION_ORDER)[None, :]],
        p_w=w, v_w=wv,
        r_cols=order[ROTATION][spline_columns(ev.start, ROTATION_ORDER)],
        r_J=np.concatenate([ev.J_R[:, l] for l in range(ROTATION_ORDER)], axis=2),
        R=ev.R,
        delay_col=int(order[IMU_DELAY][0]) if delay_free else None,
        v=pos.evaluate(t, 1), a=pos.evaluate(t, 2), omega=ev.omega,
        delay_rate=1.0 if model.time_base == "imu" else 0.0,
    )


@dataclass
class GnssImuResult:
    """The adjusted trajectory and calibration.

    model: grids and reference epoch; params: final parameter blocks; sigmas: 1-sigma of
    the globals ('gyro_scale', 'accel_scale' (unitless), 'imu_delay' s, 'l_gnss' m) and of
    the selected bias knots ('bias_knot_times_s', 'gyro_bias', 'accel_bias' (k, 3));
    covariance: joint covariance of the free globals (ordered as ``covariance_names``);
    stats: normalized residual statistics per sensor; lm: convergence summary; info.
    """

    model: TrajectoryModel
    params: dict[str, ParameterBlock]
    local_frame: Any
    sigmas: dict[str, Any]
    covariance: np.ndarray
    covariance_names: list[str]
    stats: dict[str, Any]
    lm: dict[str, Any]
    info: dict[str, Any]

    # -- trajectory
    def _t(self, t_ns: np.ndarray) -> np.ndarray:
        """Spline time of physical times t_ns; raises DataError outside the adjusted range."""
        t = self.model.spline_time(self.model.seconds(np.atleast_1d(np.asarray(t_ns, dtype=np.int64))), self.params)
        g = self.model.grid
        if t.size and (t.min() < g.t0_s - 1e-9 or t.max() > g.t_end_s + 1e-9):
            lo, hi = self.time_range_ns()
            raise DataError(f"trajectory requested at {int(np.min(t_ns) if t.min() < g.t0_s else np.max(t_ns))} ns, "
                            f"outside the adjusted range [{lo}, {hi}] ns")
        return t

    def time_range_ns(self) -> tuple[int, int]:
        """Physical time range (ns) where the trajectory is defined."""
        return time_range_ns(self.model, self.params)

    def data_range_ns(self) -> tuple[int, int]:
        """Physical time range (ns) of the IMU samples: the trajectory is measured there (the
        spline's margins beyond it, for the delay, are held by its priors alone)."""
        span = self.info.get("imu_span_s")
        return self.time_range_ns() if span is None else time_range_ns(self.model, self.params, tuple(span))

    def poses(self, t_ns: np.ndarray) -> PoseSamples:
        """Poses of imu in map at physical times t_ns (n,) int64 (rotation from the exact spline)."""
        t_ns = np.atleast_1d(np.asarray(t_ns, dtype=np.int64))
        self._t(t_ns)  # range check
        return trajectory_poses(self.model, self.params, t_ns)

    def rotation_matrices(self, t_ns: np.ndarray) -> np.ndarray:
        """(n, 3, 3) R imu -> map at t_ns."""
        return self.model.rotation(self.params).evaluate(self._t(t_ns), derivatives=0).R

    def velocity(self, t_ns: np.ndarray) -> np.ndarray:
        """(n, 3) velocity of the imu origin in map (m/s)."""
        return self.model.position(self.params).evaluate(self._t(t_ns), 1)

    def acceleration(self, t_ns: np.ndarray) -> np.ndarray:
        """(n, 3) kinematic acceleration of the imu origin in map (m/s^2, gravity not included)."""
        return self.model.position(self.params).evaluate(self._t(t_ns), 2)

    def angular_velocity(self, t_ns: np.ndarray) -> np.ndarray:
        """(n, 3) body angular velocity w.r.t. the map frame (rad/s, imu axes)."""
        omega = self.model.rotation(self.params).evaluate(self._t(t_ns)).omega
        assert omega is not None
        return omega

    def gyro_bias(self, t_ns: np.ndarray) -> np.ndarray:
        """(n, 3) gyro bias (rad/s) at physical times t_ns (the bias spline runs on the IMU clock)."""
        return self.model.bias(self.params, GYRO_BIAS).evaluate(self._t(t_ns))

    def accel_bias(self, t_ns: np.ndarray) -> np.ndarray:
        """(n, 3) accelerometer bias (m/s^2) at physical times t_ns."""
        return self.model.bias(self.params, ACCEL_BIAS).evaluate(self._t(t_ns))

    # -- calibration
    @property
    def gyro_scale(self) -> np.ndarray:
        return self.params[GYRO_SCALE].value.copy()

    @property
    def accel_scale(self) -> np.ndarray:
        return self.params[ACCEL_SCALE].value.copy()

    @property
    def delay_s(self) -> float:
        return float(self.params[IMU_DELAY].value[0])

    @property
    def l_gnss(self) -> np.ndarray:
        return self.params[L_GNSS].value.copy()

    @property
    def pose_spread(self) -> PoseSpread | None:
        """Posterior samples of the poses on a time grid (None when not computed)."""
        return self.sigmas.get("pose_spread")

    def _pose_sigma_report(self) -> dict[str, Any]:
        spread = self.pose_spread
        if spread is None:
            return {}
        return {"pose_sigma_times_s": ((spread.t_ns - self.model.t_ref_ns) * 1e-9).tolist(),
                "pose_sigma_samples": spread.n_samples,
                "position_sigma_m": spread.position_sigma().tolist(),
                "attitude_sigma_deg_about_map_enu": spread.attitude_sigma_deg().tolist(),
                "mean_attitude_sigma_deg_about_map_enu": spread.mean_attitude_sigma_deg().tolist()}

    def to_report(self) -> dict[str, Any]:
        """Plain-JSON dict: calibration with 1-sigma, statistics, convergence, info."""
        def arr(x: Any) -> Any:
            return None if x is None else np.asarray(x, dtype=float).tolist()

        s = self.sigmas
        quality = self.info.get("quality", {})
        obs = quality.get("observability")
        return {
            "calibration": {
                "gyro_scale_ppm": arr(self.gyro_scale * 1e6),
                "gyro_scale_sigma_ppm": arr(None if s.get(GYRO_SCALE) is None else s[GYRO_SCALE] * 1e6),
                "accel_scale_ppm": arr(self.accel_scale * 1e6),
                "accel_scale_sigma_ppm": arr(None if s.get(ACCEL_SCALE) is None else s[ACCEL_SCALE] * 1e6),
                "imu_delay_s": self.delay_s,
                "imu_delay_sigma_s": None if s.get(IMU_DELAY) is None else float(s[IMU_DELAY][0]),
                "l_gnss_m": arr(self.l_gnss),
                "l_gnss_sigma_m": arr(s.get(L_GNSS)),
                "bias_knot_times_s": arr(s.get("bias_knot_times_s")),
                "gyro_bias": arr(s.get("gyro_bias_at_knots")),
                "gyro_bias_sigma": arr(s.get(GYRO_BIAS)),
                "accel_bias": arr(s.get("accel_bias_at_knots")),
                "accel_bias_sigma": arr(s.get(ACCEL_BIAS)),
                **self._pose_sigma_report(),
                **_observability_report(obs),
            },
            "residuals": self.stats,
            "convergence": self.lm,
            "variance_factors": quality.get("variance_factors"),
            "checks": list(quality.get("checks", [])),
            "info": {k: v for k, v in self.info.items() if k != "quality"},
        }


def _observability_report(obs: Mapping[str, Any] | None) -> dict[str, Any]:
    """``<parameter>_observable`` / ``<parameter>_sigma_ratio`` per calibration parameter (lists per
    axis) and the whole screening under ``observability`` (see :mod:`kls_fusion.estimation.precision.observability`)."""
    if not obs:
        return {}
    out: dict[str, Any] = {}
    for e in obs["parameters"]:
        out.setdefault(f"{e['parameter']}_observable", []).append(bool(e["observable"]))
        out.setdefault(f"{e['parameter']}_sigma_ratio", []).append(float(e["sigma_ratio"]))
    out["observability"] = {"max_sigma_ratio": obs["max_sigma_ratio"],
                            "not_observable": [f"{e['parameter']}{('.' + e['axis']) if e['axis'] else ''}"
                                               for e in obs["parameters"] if not e["observable"]],
                            "parameters": obs["parameters"]}
    return out


def solve_gnss_imu(setup: GnssImuSetup, cfg: Config, *, global_names: tuple[str, ...] = GLOBALS,
                   on_iteration: Callable[[dict[str, Any]], None] | None = None, reuse_factor: bool = False,
                   factorizer: SpdFactorizer | None = None, two_level_steps: bool = True,
                   step: str = "gnss_imu") -> GnssImuResult:
    """Solve a (possibly extended) GNSS/IMU problem and compute sigmas, statistics and checks.

    global_names: the global parameter blocks whose marginal 1-sigma and joint covariance
    are reported (step 6 adds the scanner lever arm and boresight); on_iteration: passed to
    :func:`kls_fusion.estimation.solver.lm.solve` (progress); reuse_factor: see
    :class:`~kls_fusion.estimation.solver.lm.LmOptions`; factorizer: see :func:`kls_fusion.estimation.solver.lm.solve`;
    two_level_steps: precondition the steps with the coarse basis (``lm.solve``'s ``coarse``): what
    the GNSS/IMU problem needs (its factor misses the GNSS-held directions: 50 CG steps per
    iteration without it, 1-3 with it); the joint problem's planes hold those directions, its
    steps converge in one CG step, and the coarse products would only cost time;
    step: the name the checks carry (``gnss_imu``, ``joint``).

    With ``solver.variance_components`` the sigmas of the observation groups are re-estimated
    (:mod:`kls_fusion.estimation.precision.variance_components`) and the problem solved again until the
    factors settle.  Then every calibration component is screened
    (:mod:`kls_fusion.estimation.precision.observability`): those the data do not determine are held at
    their priors and the problem is solved once more; the reported covariances are those of the
    held estimate (:class:`~kls_fusion.estimation.precision.observability.HeldPosterior`).
    """
    prob = setup.problem
    t0 = time.perf_counter()
    # the coarse basis serves the steps' preconditioner and the covariances (any basis is exact there)
    coarse = coarse_space(prob, {POSITION: "euclidean", ROTATION: "so3"}, cfg.solver.covariance_coarse_spacing_s)
    opts = lm.LmOptions(max_iterations=cfg.solver.max_iterations, tolerance=cfg.solver.tolerance,
                        min_decrease=cfg.solver.min_cost_decrease, reuse_factor=reuse_factor)
    res = lm.solve(prob, opts, on_iteration, factorizer, coarse=coarse if two_level_steps else None)
    if not np.isfinite(res.cost):
        raise EstimationError("GNSS/IMU adjustment diverged (non-finite cost)")
    vce_report = None
    res_first = res
    if cfg.solver.variance_components:
        res, vce_report = _variance_components(prob, res, opts, coarse if two_level_steps else None, coarse, cfg)
    lm_first = res_first.summary() if res is not res_first else None
    del res_first
    t_solve = time.perf_counter() - t0
    t1 = time.perf_counter()
    # marginal covariances: free globals + a selection of bias knots
    order = prob.ordering()
    names: list[str] = []
    cols: list[np.ndarray] = []
    for name in global_names:
        if name in prob.params and not prob.params[name].fixed:
            names.append(name)
            cols.append(order[name])
    n_glob = int(sum(c.shape[0] for c in cols))
    mb = setup.model.bias_grid.n_control(BIAS_ORDER)
    kmax = max(int(cfg.solver.max_bias_sigma_knots), 0)
    knots = np.unique(np.linspace(0, mb - 1, min(kmax, mb)).round().astype(int)) if kmax else np.zeros(0, int)
    bias_cols = np.concatenate([order[GYRO_BIAS].reshape(-1, 3)[knots].ravel(), order[ACCEL_BIAS].reshape(-1, 3)[knots].ravel()])
    glob_cols = np.concatenate(cols) if cols else np.zeros(0, int)
    priors = obs_mod.calibration_priors(prob)
    prior_cols = obs_mod.prior_columns(priors, order)
    max_ratio = float(cfg.solver.observable_max_sigma_ratio)
    # the exact block: the globals and the calibration priors' components (the turn-on biases)
    cal_cols = np.unique(np.concatenate([glob_cols, prior_cols]))
    extra = np.setdiff1d(cal_cols, glob_cols)
    cal_cols = np.concatenate([glob_cols, extra]).astype(np.int64)
    n_pose = int(cfg.solver.pose_sigma.samples)
    # globals: exact marginals; trajectory and bias knots: from posterior samples (the bias knots
    # exactly when no samples are drawn)
    C = np.zeros((0, 0))
    spread = None
    bias_sig = np.zeros(bias_cols.shape[0])
    post: cov_mod.PosteriorLike | None = None
    timing: dict[str, float] = {}
    screening: list[dict[str, Any]] = []
    residual_factors: list[dict[str, Any]] = []
    held = np.zeros(prior_cols.shape[0], bool)
    warm_dx = None
    try:
        tc = time.perf_counter()
        post = cov_mod.factor_posterior(res.H, coarse=coarse, factorizer=res.factorizer, min_ridge=res.ridge,
                                        factor=res.factor)
        timing["covariance_factor_s"] = time.perf_counter() - tc
        timing["covariance_reused_lm_factor"] = float(res.factor is not None)
        tc = time.perf_counter()
        # the groups' variance factors at the solution (Helmert): the residual checks' figures
        residual_factors = vc_mod.estimate(prob, post, vc_mod.variance_groups(prob))
        timing["redundancy_s"] = time.perf_counter() - tc
        tc = time.perf_counter()
        C_cal = post.covariance(cal_cols) if cal_cols.size else np.zeros((0, 0))
        pos = {int(c): i for i, c in enumerate(cal_cols)}
        pi = np.array([pos[int(c)] for c in prior_cols], dtype=np.int64)
        C_prior = C_cal[np.ix_(pi, pi)]
        datum = None
        min_rho = float(cfg.solver.observable_min_datum_correlation)
        if 0.0 < max_ratio < 1.0 and min_rho > 0.0 and prior_cols.size:
            # the weak components' near-gauge partner: the trajectory's mean position (the GNSS datum)
            datum = obs_mod.datum_correlation(post, prior_cols, C_prior,
                                              obs_mod.datum_functional(post.n, order[POSITION]))
        screening = obs_mod.screen(priors, C_prior, max_ratio, datum, min_rho)
        held = np.array([not e["observable"] for e in screening], bool)
        if held.any():
            sig_h = np.concatenate([p.sigma for p in priors])[held]
            post = obs_mod.HeldPosterior(post, prior_cols[held], sig_h)
            C_cal = post.adjust(C_cal, cal_cols)
            dev_h = np.concatenate([p.deviation(prob.params) for p in priors])[held]
            warm_dx = post.warm_start(dev_h)
        timing["covariance_globals_s"] = time.perf_counter() - tc
        C = C_cal[:n_glob, :n_glob]
        lo, hi = time_range_ns(setup.model, prob.params, tuple(setup.info["imu_span_s"]))
        pmap = (trajectory_pose_map(setup.model, prob.params, order,
                                    sigma_times_ns(lo, hi, cfg.solver.pose_sigma.rate_hz)) if n_pose else None)
        tc = time.perf_counter()
        if pmap is not None and post.can_sample:
            spread, bias_sig = pose_spread(pmap, post, n_pose, np.random.default_rng(POSE_SIGMA_SEED), bias_cols)
            timing["pose_sigma_s"] = time.perf_counter() - tc
        elif bias_cols.size:
            bias_sig = cov_mod.sigmas(post.covariance(bias_cols))
    finally:
        if post is not None:
            post.release()
        if res.factorizer is not None:
            res.factorizer.release_factor()
    cal_sig = cov_mod.sigmas(C_cal) if cal_cols.size else np.zeros(0)
    lm_free = None
    if held.any():
        # the components the data do not determine go back to their priors: solve again with them held
        for r in obs_mod.hold_residuals(priors, held):
            prob.add_residual(r)
        lm_free = res.summary()
        t_held = time.perf_counter()
        if warm_dx is not None and np.all(np.isfinite(warm_dx)):
            # start from the free solution moved to the held values along the posterior regression
            start = prob.retract(warm_dx)
            try:
                warm_ok = bool(np.isfinite(prob.evaluate(params=start).cost))
            except EstimationError:
                warm_ok = False  # the step left the splines' range: start from the free solution
            if warm_ok:
                prob.set_params(start)
        res = lm.solve(prob, dataclasses.replace(opts, final_normal_equations=False), on_iteration, res.factorizer,
                       coarse=coarse if two_level_steps else None)
        if not np.isfinite(res.cost):
            raise EstimationError("GNSS/IMU adjustment diverged (non-finite cost) with the unobservable "
                                  "calibration held at its prior")
        timing["held_solve_s"] = time.perf_counter() - t_held
    sig = cal_sig[:n_glob]
    sigmas: dict[str, Any] = {}
    pos0 = 0
    for name, c in zip(names, cols):
        sigmas[name] = sig[pos0 : pos0 + c.shape[0]]
        pos0 += c.shape[0]
    nk = knots.shape[0]
    sigmas[GYRO_BIAS] = bias_sig[: 3 * nk].reshape(nk, 3)
    sigmas[ACCEL_BIAS] = bias_sig[3 * nk :].reshape(nk, 3)
    sigmas["bias_knot_times_s"] = setup.model.bias_grid.control_times(BIAS_ORDER)[knots]
    sigmas["gyro_bias_at_knots"] = prob.params[GYRO_BIAS].value[knots]
    sigmas["accel_bias_at_knots"] = prob.params[ACCEL_BIAS].value[knots]
    for key, blk in (("gyro_bias_turn_on", GYRO_BIAS), ("accel_bias_turn_on", ACCEL_BIAS)):
        c0 = order[blk][:3]
        if np.all(c0 >= 0):
            sigmas[key] = cal_sig[[int(np.flatnonzero(cal_cols == c)[0]) for c in c0]]
    if spread is not None:
        sigmas["pose_spread"] = spread
    t_cov = time.perf_counter() - t1 - timing.get("held_solve_s", 0.0)
    assert res.evaluation is not None
    stats = prob.statistics(res.evaluation)
    # each component's estimate against its prior, and what the screening found
    calibration = []
    pos0 = 0
    for p in priors:
        dev = p.deviation(prob.params)
        for j in range(p.index.shape[0]):
            e = dict(screening[pos0])
            e["deviation_prior_sigma"] = float(dev[j] / p.sigma[j])
            e["held_at_prior"] = bool(held[pos0])
            calibration.append(e)
            pos0 += 1
    info = dict(setup.info)
    info.update({"solve_s": t_solve, "covariance_s": t_cov, "n_unknowns": int(prob.n_free), **timing})
    summary = res.summary()
    if lm_free is not None:
        # one history: the free solve's iterations, then the held solve's (its cost includes the holds)
        summary["before_holding"] = {k: lm_free[k] for k in ("converged", "reason", "iterations", "final_cost")}
        summary["initial_cost"] = lm_free["initial_cost"]
        summary["iterations"] = lm_free["iterations"] + summary["iterations"]
        summary["history"] = list(lm_free["history"]) + [dict(h, held_at_prior=True) for h in summary["history"]]
    if lm_first is not None:
        # the first solve with the configured sigmas before the re-solves with the variance factors
        summary["before_variance_components"] = {k: lm_first[k] for k in ("converged", "reason", "iterations",
                                                                          "final_cost")}
        summary["initial_cost"] = lm_first["initial_cost"]
        summary["iterations"] = lm_first["iterations"] + summary["iterations"]
        summary["history"] = list(lm_first["history"]) + [dict(h, variance_factors=True) for h in summary["history"]]
    # convergence is judged on the solve whose solution is reported (held or free)
    checks = step_checks_mod.step_checks(step, lm_free if lm_free is not None and not lm_free["converged"] else summary,
                                         residual_factors, calibration, vce_report,
                                         max_iterations=cfg.solver.max_iterations, tolerance=cfg.solver.tolerance,
                                         max_ratio=max_ratio)
    info["quality"] = {"observability": {"max_sigma_ratio": max_ratio, "parameters": calibration},
                       "variance_factors": vce_report, "checks": checks}
    params = {k: ParameterBlock(v.name, v.value.copy(), v.manifold, v.time_key, v.fixed) for k, v in prob.params.items()}
    return GnssImuResult(setup.model, params, setup.local_frame, sigmas, C, names, stats, summary, info)


def _variance_components(prob: Problem, res: lm.LmResult, opts: lm.LmOptions, coarse_steps: sp.csc_matrix | None,
                         coarse: sp.csc_matrix | None, cfg: Config) -> tuple[lm.LmResult, dict[str, Any]]:
    """Re-estimate the variance factors of the observation groups and solve again until they settle
    (each factor within 5 % of 1, at most ``solver.variance_component_iterations`` re-solves)."""
    groups = vc_mod.variance_groups(prob)
    last = None
    converged = False
    it = 0
    for it in range(1, max(int(cfg.solver.variance_component_iterations), 0) + 1):  # noqa: B007 (reported after)
        post = cov_mod.factor_posterior(res.H, coarse=coarse, factorizer=res.factorizer, min_ridge=res.ridge,
                                        factor=res.factor)
        try:
            last = vc_mod.estimate(prob, post, groups)
        finally:
            post.release()
        f = vc_mod.bounded(groups, [e["factor"] for e in last])  # a group at its bound is settled
        if not all(e["valid"] for e in last):
            break  # the information matrix's inverse was not exact there: keep the factors so far
        if all(abs(x - 1.0) < 0.05 for x in f) and any(e["estimable"] for e in last):
            converged = True
            break
        # the dominant misfits first: a group far off (a 30x too small IMU density) biases the others'
        # estimates (the GNSS then looks worse than it is); groups within half its log factor wait
        top = max(abs(np.log(max(x, 1e-300))) for x in f)
        f = [x if abs(np.log(max(x, 1e-300))) >= 0.5 * top else 1.0 for x in f]
        vc_mod.apply(prob, groups, f)
        res = lm.solve(prob, opts, None, res.factorizer, coarse=coarse_steps)
        if not np.isfinite(res.cost):
            raise EstimationError("GNSS/IMU adjustment diverged (non-finite cost) with re-estimated variance factors")
    return res, vc_mod.report(groups, last, it, converged)


def adjust_gnss_imu(imu: ImuSamples, epochs: GnssEpochs, cfg: Config, local_frame: LocalFrame, init: Any,
                    on_iteration: Callable[[dict[str, Any]], None] | None = None,
                    standstill: Standstill | None = None) -> GnssImuResult:
    """Batch GNSS/IMU adjustment.

    Args:
        imu: prepared IMU samples (sorted, unique stamps; ``prepare_imu``), imu axes.
        epochs: ``GnssEpochs`` from ``prepare_gnss`` (t_ns, enu (n,3) antenna in map, cov
            (n,3,3) m^2, weight, keep).
        cfg: the configuration (imu, gnss, extrinsics, solver sections).
        local_frame: the map frame (``LocalFrame``; its ``origin_lla`` sets gravity and Earth rate).
        init: initial trajectory with ``poses`` (PoseSamples, imu in map, at PHYSICAL times
            = IMU stamp - imu.delay_s) and optionally ``velocity`` (n,3), ``gyro_bias``/
            ``accel_bias`` ((n,3) or (3,)), ``gyro_scale``/``accel_scale``/``lever_arm`` (3,)
            starting values -- e.g. a KalmanResult.  The adjustment covers the poses' time
            span; the control points are fitted to them by least squares.
        on_iteration: called with each LM iteration's history entry (progress display).
        standstill: the run's standstill intervals (zero-velocity residuals when ``standstill.enabled``).

    Returns:
        GnssImuResult.
    """
    setup = build_gnss_imu_problem(imu, epochs, cfg, local_frame, init, standstill)
    return solve_gnss_imu(setup, cfg, on_iteration=on_iteration)
