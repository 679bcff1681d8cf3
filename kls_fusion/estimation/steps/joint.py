"""Step 6: the holistic GNSS/IMU/LiDAR batch adjustment (paper eqs. 2.1-2.6).

The step-3 problem (:func:`~kls_fusion.estimation.steps.gnss_imu.build_gnss_imu_problem`: splines,
IMU, GNSS, bias random walks, scale factors, IMU delay, GNSS lever arm, motion priors) is
extended by

* the scanner lever arm ``l_scanner`` (3,) m in imu axes and the boresight ``M_imu_scanner``
  (SO(3), right perturbations), estimated when ``extrinsics.estimate_l_scanner`` /
  ``estimate_boresight`` say so, with priors ``l_scanner +- l_scanner_sigma`` and
  ``boresight_rpy_deg +- boresight_sigma_deg`` (fixed otherwise);
* one parameter triple ``(d, alpha, beta)`` per object plane relative to its initial plane,
  free (every plane is observed by >= 2 features of >= ``lidar.matching.min_segments`` segments);
* the plane constraints of eq. 2.5 (:class:`~kls_fusion.estimation.residuals.plane_block.PlaneBlock`)
  with the robust loss ``lidar.adjustment.robust_loss`` / ``plane_robust_threshold``.

Object planes come from :func:`~kls_fusion.lidar.correspondences.associate` at the current
state, cut into cubes of ``lidar.adjustment.max_extent`` (:func:`tile_planes`): the association's
cross-segment gate is the trajectory error (cm), so without the cut a gently curved road
becomes one "plane" off by centimetres at its ends, which the adjustment flattens by bending
the trajectory (measured on the simulator's car run: ground-plane chi^2 per dof 650 at the
TRUE trajectory and mount without the cut, 0.1 with 8 m cubes).

Gauge: GNSS fixes the datum (position, heading through the lever arm and the motion); the
planes are free, so a common translation or rotation of the whole scene is not something the
planes can observe -- such directions of l_scanner (along the head's rotation axis) and of the
boresight (about it) are held by their priors and by the GNSS/IMU heading; their marginal
1-sigma says so.

Swept features.  A feature's scanner-frame centre and normal come from points acquired while
the head turns (a 1 m ground patch near the scanner spans 0.1-0.3 rad of azimuth),
georeferenced with the extraction-time mount.  For such patches the map-frame plane moves with
the mount differently from a rigid scanner-frame feature; with the rigid model the tilt
residuals held the boresight roll at the value the features were extracted with (measured on
the simulator's 60 s car run: 0.48 deg off from a 0.5 deg wrong start).  Each feature therefore
carries its sensitivity (:mod:`kls_fusion.lidar.mount_sensitivity`), which the plane
constraints use; from that start the roll now ends 0.002 deg off.  The same sensitivity acts on
the trajectory's departure from the extraction trajectory -- its velocity and its map-fixed
rotation (each point turned about its own imu position) both shear the sweep -- so the swept
fit responds to every unknown as the points do, and a turn of the whole scene changes nothing
(:mod:`kls_fusion.estimation.residuals.plane_residuals`).

Outer loop (``lidar.adjustment.outer_iterations`` rounds; the last one only solves):
solve (sparse LM, at most ``lidar.adjustment.round_max_iterations`` iterations, each step's conjugate
gradients only to ``_ROUND_CG_TOLERANCE``: an inexact Newton step is enough for a state that only
feeds re-association) -> if the georeferenced feature centres moved by more than
``lidar.adjustment.reassociate_shift`` (95th percentile), re-associate with the updated trajectory
and mount -> whitened residuals at the new state -> :func:`reject_outliers` (``lidar.adjustment.reject_sigma``,
planes keep their parameters through the plane map) -> solve again (:class:`JointRound` carries a
round's correspondences, weights and problem; :meth:`JointRound.advance` makes the next round).  A
round that changes nothing ends the loop early.  The final solve reports the marginal 1-sigma of the calibration
(incl. l_scanner and boresight) from the information matrix at the solution; components the
data do not determine (posterior/prior sigma above ``solver.observable_max_sigma_ratio``; on the
simulator's car runs the scanner lever arm, 0.73-1.0) are held at their priors and solved again
(:func:`~kls_fusion.estimation.steps.gnss_imu.solve_gnss_imu`), and the step's checks report them.
"""
from __future__ import annotations

import dataclasses
import time
import warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from kls_fusion.config import Config
from kls_fusion.estimation.inertial.preprocess import GnssEpochs
from kls_fusion.estimation.inertial.standstill import Standstill
from kls_fusion.estimation.residuals.plane_block import BORESIGHT, L_SCANNER, PLANES, PlaneBlock, RotationPrior
from kls_fusion.estimation.residuals.plane_residuals import PlaneRows, evaluate_plane_rows, object_plane
from kls_fusion.estimation.solver import lm
from kls_fusion.estimation.solver.problem import ParameterBlock, PriorResidual, Problem, RobustLoss, make_loss
from kls_fusion.estimation.solver.sparse_solver import SpdFactorizer
from kls_fusion.estimation.spline.trajectory import IMU_DELAY, L_GNSS, TrajectoryModel
from kls_fusion.estimation.steps.gnss_imu import (
    GLOBALS,
    GnssImuResult,
    GnssImuSetup,
    build_gnss_imu_problem,
    solve_gnss_imu,
)
from kls_fusion.estimation.steps.joint_control import ControlInput, attach_control, control_report
from kls_fusion.geometry import so3
from kls_fusion.geometry.local_frame import LocalFrame
from kls_fusion.geometry.pose_interpolation import PoseInterpolator
from kls_fusion.lidar.correspondences import (
    ObjectPlanes,
    PlaneAssociation,
    associate,
    feature_weights,
    fit_planes,
    in_plane_axes,
    reject_outliers,
)
from kls_fusion.lidar.degeneracy import position_information, weak_directions
from kls_fusion.lidar.features import PlaneFeatures
from kls_fusion.lidar.georeference import ScannerMount
from kls_fusion.types import FrameAngles, ImuSamples, PoseSamples

AXIS_HOLD_SIGMA = 1e-4  # m, the GNSS lever arm's vertical component is held at its step-3 value

JOINT_GLOBALS = GLOBALS + (L_SCANNER, BORESIGHT)
# relative accuracy (of the quadratic model's decrease) of the CG steps in the rounds before the
# last; the final round keeps the solver's own (1e-12), and its steps need one CG iteration anyway
_ROUND_CG_TOLERANCE = 1e-6
_KNOT_MARGIN = 0.05  # StickyWindows margin of the plane rows (fraction of a knot spacing)
_FIRST_ROUND_KNOT_MARGIN = 0.5  # ... in the first round, while the IMU delay moves
_PLANE_HOLD = "plane_hold"  # the prior holding planes that lost all their rows (see _without_rows)
_INIT_SAMPLE_RATE_HZ = 100.0  # initial-trajectory samples handed to build_gnss_imu_problem


class JointWarning(UserWarning):
    """Something in step 6 the user should know about (no correspondences, features dropped)."""


# ----------------------------------------------------------------- result


@dataclass
class JointResult(GnssImuResult):
    """The GNSS/IMU/LiDAR adjustment: the trajectory/calibration interface of
    :class:`GnssImuResult` (``poses``, ``velocity``, ``angular_velocity``, ``gyro_bias``,
    ``accel_bias``, ``time_range_ns``, ``to_report``) plus

    mount: the estimated :class:`ScannerMount` (boresight, lever arm);
    planes: the final object planes in map (c = c0 + d n0, rotated n, k1, k2);
    plane_params: (P, 3) (d m, alpha rad, beta rad) relative to ``association.planes``;
    association: the final correspondences, ``feature`` indexing the features passed to
        :func:`adjust_joint`, ``planes`` the initial planes the parameters refer to;
    lidar_report: feature/correspondence/rejection counts, plane residual RMS (mm, mrad),
        degeneracy (weak position directions of the plane constraints);
    outer: one dict per outer round (counts, cost, LM iterations, re-association).
    """

    mount: ScannerMount
    planes: ObjectPlanes
    plane_params: np.ndarray
    association: PlaneAssociation
    lidar_report: dict[str, Any]
    outer: list[dict[str, Any]] = field(default_factory=list)
    scanner_axes: str = "x,y,z"  # the configured nominal axes (extrinsics.scanner_axes)
    control: dict[str, object] = field(default_factory=dict)  # joint_control.control_report; {} without control

    @property
    def l_scanner(self) -> np.ndarray:
        """(3,) m, scanner origin in imu axes."""
        return self.mount.l_imu_scanner.copy()

    @property
    def boresight(self) -> np.ndarray:
        """(3, 3) M_imu_scanner (scanner -> imu)."""
        return self.mount.M_imu_scanner.copy()

    @property
    def boresight_rpy_deg(self) -> np.ndarray:
        """(3,) roll, pitch, yaw (deg) after the nominal axes A: M = A Rz(yaw) Ry(pitch) Rx(roll) (the config
        convention, ``extrinsics.scanner_axes`` and ``boresight_rpy_deg``)."""
        from kls_fusion.geometry.head import scanner_axes_matrix

        A = scanner_axes_matrix(self.scanner_axes)
        out: np.ndarray = np.degrees(np.array(so3.matrix_to_euler_zyx(A.T @ self.mount.M_imu_scanner)))
        return out

    def to_report(self) -> dict[str, Any]:
        """The GNSS/IMU report plus l_scanner / boresight with 1-sigma, LiDAR counts and outer rounds.

        ``boresight_sigma_deg`` is about the scanner axes (right perturbation M Exp(db)),
        which for a small mounting rotation are the roll/pitch/yaw axes.
        """
        rep = super().to_report()
        cal = rep["calibration"]
        s_l = self.sigmas.get(L_SCANNER)
        s_b = self.sigmas.get(BORESIGHT)
        cal["l_scanner_m"] = self.l_scanner.tolist()
        cal["l_scanner_sigma_m"] = None if s_l is None else np.asarray(s_l, float).tolist()
        cal["scanner_axes"] = self.scanner_axes
        cal["boresight_rpy_deg"] = self.boresight_rpy_deg.tolist()
        cal["boresight_sigma_deg"] = None if s_b is None else np.degrees(np.asarray(s_b, float)).tolist()
        if self.info.get("l_gnss_vertical_held_at_step3"):
            cal["l_gnss_note"] = "vertical component held at its step-3 value; its sigma is step 3's"
        rep["lidar"] = self.lidar_report
        if self.control:
            rep["control"] = self.control
        rep["convergence"] = dict(rep["convergence"], outer_rounds=self.outer)
        return rep


# ----------------------------------------------------------------- helpers


@dataclass
class _InitSamples:
    """The step-3 trajectory sampled for :func:`build_gnss_imu_problem` (which refits splines)."""

    poses: PoseSamples
    velocity: np.ndarray
    gyro_bias: np.ndarray
    accel_bias: np.ndarray


def _init_samples(init: GnssImuResult, imu: ImuSamples, cfg: Config) -> _InitSamples:
    """The step-3 trajectory at (a subsample of) the IMU stamps step 3 used, mapped to physical
    time with the configured delay: :func:`build_gnss_imu_problem` keeps the IMU samples the
    initial trajectory covers, so this reproduces step 3's sample span and knot grid (and its
    parameter values can be copied).  Falls back to the step-3 time range, clear of its ends."""
    lo, hi = init.time_range_ns()
    delay_ns = int(round(cfg.imu.delay_s * 1e9))
    t_ref = int(init.model.t_ref_ns)
    n = int(init.info.get("n_imu", 0) or 0)
    i0 = int(np.searchsorted(imu.t_ns, t_ref))
    if n >= 2 and i0 + n <= len(imu) and int(imu.t_ns[i0]) == t_ref:
        stride = max(1, int(round(init.info.get("imu_rate_hz", 400.0) / _INIT_SAMPLE_RATE_HZ)))
        idx = np.unique(np.concatenate([np.arange(0, n, stride), [n - 1]]))
        t = np.clip(imu.t_ns[i0 + idx] - np.int64(delay_ns), lo, hi)
    else:
        guard = int(np.ceil((abs(init.delay_s - cfg.imu.delay_s) + 2.0 * init.model.grid.dt_s) * 1e9))
        t = np.arange(lo + guard, hi - guard + 1, int(round(1e9 / _INIT_SAMPLE_RATE_HZ)), dtype=np.int64)
    t = np.unique(t)
    return _InitSamples(init.poses(t), init.velocity(t), init.gyro_bias(t), init.accel_bias(t))


def _start_from(setup: GnssImuSetup, init: GnssImuResult) -> bool:
    """Copy the step-3 parameter values into the new problem when the grids agree (the usual
    case: same IMU data and config); returns whether they did."""
    m, mi = setup.model, init.model
    if not (m.grid == mi.grid and m.bias_grid == mi.bias_grid and m.time_base == mi.time_base
            and m.t_ref_ns == mi.t_ref_ns):
        return False
    for name, blk in setup.problem.params.items():
        src = init.params.get(name)
        if src is not None and src.value.shape == blk.value.shape:
            blk.value = np.array(src.value, dtype=float)
    return True


def _mount(params: Mapping[str, ParameterBlock]) -> ScannerMount:
    M, lever = PlaneBlock.mount(params)
    return ScannerMount(M, lever)


def _spline_pose(model: TrajectoryModel, params: Mapping[str, ParameterBlock],
                 t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """R_map_imu (n, 3, 3) and p_map_imu (n, 3) at physical times t_ns (exact splines)."""
    t = model.spline_time(model.seconds(t_ns), params)
    return model.rotation(params).evaluate(t, derivatives=0).R, model.position(params).evaluate(t)


def _interpolator(model: TrajectoryModel, params: Mapping[str, ParameterBlock], t_ns: np.ndarray) -> PoseInterpolator:
    """PoseInterpolator through the exact spline poses at the (unique) times t_ns."""
    t = np.unique(np.asarray(t_ns, dtype=np.int64))
    if t.shape[0] < 2:
        t = np.array([t[0] if t.size else 0, (t[0] if t.size else 0) + 1], np.int64)
    R, p = _spline_pose(model, params, t)
    return PoseInterpolator(PoseSamples(t, p, so3.matrix_to_quat(R)))


def _georeferenced(model: TrajectoryModel, params: Mapping[str, ParameterBlock],
                   feats: PlaneFeatures) -> tuple[np.ndarray, np.ndarray]:
    """(m, 3) georeferenced feature centres and (m, 3) normals (eq. 2.6) at the current state."""
    R, p = _spline_pose(model, params, feats.t_ns)
    M, lever = PlaneBlock.mount(params)
    c = np.einsum("nij,nj->ni", R, feats.c_scanner @ M.T + lever) + p
    return c, np.einsum("nij,nj->ni", R, feats.n_scanner @ M.T)


def _centres(model: TrajectoryModel, params: Mapping[str, ParameterBlock], feats: PlaneFeatures) -> np.ndarray:
    """(m, 3) georeferenced feature centres (eq. 2.6) at the current state."""
    return _georeferenced(model, params, feats)[0]


def tile_planes(assoc: PlaneAssociation, features: PlaneFeatures, c_map: np.ndarray, n_map: np.ndarray,
                extent: float, min_segments: int) -> PlaneAssociation:
    """Cut every object plane into the cubes of an ``extent`` (m) grid in map axes that its
    features' centres fall in; keep the pieces seen from >= ``min_segments`` segments with
    >= 2 features and refit their (c0, n0, k1, k2) (weighted, like the association).

    The association groups features across segments within ``lidar.matching.max_distance``
    (the trajectory error, several cm), so a gently curved road joins into one plane that is
    off by centimetres at its ends -- far above the millimetre sigma of the features; the
    adjustment would bend the trajectory to flatten it.  Terrain is planar only locally
    (< 1 mm over 5 m in the simulator), walls are planar at any size; cutting everything at
    ``lidar.adjustment.max_extent`` keeps every object plane a plane.

    Args:
        assoc: the association (K rows); features: the features it indexes;
        c_map, n_map: (m, 3) georeferenced centres / normals of all features (current state);
        extent: cube size, m (<= 0: ``assoc`` unchanged).
    """
    if extent <= 0 or len(assoc) == 0:
        return assoc
    f = assoc.feature
    cell = np.floor(c_map[f] / extent).astype(np.int64)
    _, lab = np.unique(np.column_stack([assoc.plane, cell]), axis=0, return_inverse=True)
    lab = lab.reshape(-1).astype(np.int64)
    G = int(lab.max()) + 1
    seg_pairs = np.unique(np.column_stack([lab, features.segment[f]]), axis=0)
    n_seg = np.bincount(seg_pairs[:, 0], minlength=G)
    n_feat = np.bincount(lab, minlength=G)
    keep = (n_seg >= max(min_segments, 1)) & (n_feat >= 2)
    new_index = np.full(G, -1, np.int64)
    new_index[keep] = np.arange(int(keep.sum()))
    rows = keep[lab]
    feat, plane = f[rows], new_index[lab[rows]]
    order = np.argsort(plane, kind="stable")
    feat, plane = feat[order], plane[order]
    P = int(keep.sum())
    if P == 0:
        return _empty_association()
    w_d, w_n = feature_weights(features.select(feat))
    c0, n0 = fit_planes(c_map[feat], n_map[feat], w_d, w_n, plane, P)
    k1, k2 = in_plane_axes(n0)
    planes = ObjectPlanes(c0, n0, k1, k2, n_feat[keep].astype(np.int64), n_seg[keep].astype(np.int64))
    return PlaneAssociation(planes, feat.astype(np.int64), plane.astype(np.int64))


def _associate(model: TrajectoryModel, params: Mapping[str, ParameterBlock], feats: PlaneFeatures,
               cfg: Config) -> PlaneAssociation:
    """Association at the current state (exact spline poses at the feature times), planes cut
    at ``lidar.adjustment.max_extent``."""
    lcfg = cfg.lidar
    assoc = associate(feats, _interpolator(model, params, feats.t_ns), _mount(params), lcfg)
    c_map, n_map = _georeferenced(model, params, feats)
    return tile_planes(assoc, feats, c_map, n_map, lcfg.adjustment.max_extent, lcfg.matching.min_segments)


def _features_in_range(features: PlaneFeatures, model: TrajectoryModel, params: Mapping[str, ParameterBlock],
                       cfg: Config) -> np.ndarray:
    """(m,) bool: features whose spline time stays inside the grid (with room for delay updates)."""
    g = model.grid
    guard = g.dt_s
    if IMU_DELAY in params and not params[IMU_DELAY].fixed:
        guard += min(4.0 * cfg.imu.delay_sigma_s, 0.05)
    t = model.spline_time(model.seconds(features.t_ns), params)
    return (t >= g.t0_s + guard) & (t <= g.t_end_s - guard)


def _problem_of(params: Any, residuals: Any) -> Problem:
    """A problem of these parameter and residual blocks (shared objects)."""
    prob = Problem()
    for blk in params:
        prob.add_parameter(blk)
    for res in residuals:
        prob.add_residual(res)
    return prob


def _with_planes(base: Problem, model: TrajectoryModel, feats: PlaneFeatures, assoc: PlaneAssociation,
                 plane_prm: np.ndarray, loss: RobustLoss | None,
                 knot_margin: float = 0.05, factors: tuple[float, float] = (1.0, 1.0)) -> tuple[Problem, PlaneBlock | None]:
    """A problem with base's blocks (shared objects) plus the planes and plane constraints of ``assoc``
    (``knot_margin``: see :class:`~kls_fusion.estimation.spline.trajectory.StickyWindows`; ``factors``: the
    offset and tilt sigmas' variance factors)."""
    prob = _problem_of(base.params.values(), base.residuals)
    if len(assoc) == 0:
        return prob, None
    rows = PlaneRows.from_association(feats, assoc).scaled(*factors)
    P = len(assoc.planes)
    t = model.spline_time(model.seconds(rows.t_ns), base.params)
    t_plane = np.bincount(rows.plane, weights=t, minlength=P) / np.maximum(np.bincount(rows.plane, minlength=P), 1)
    planes = ParameterBlock(PLANES, np.asarray(plane_prm, float).reshape(P, 3),
                            time_key=np.repeat(t_plane, 3) + np.tile([0.0, 1e-9, 2e-9], P))
    prob.add_parameter(planes)
    W = PlaneBlock.whitening_at(model, rows, prob.params)
    block = PlaneBlock(model, rows, W, loss, knot_margin=knot_margin)
    prob.add_residual(block)
    return prob, block


def _without_rows(prob: Problem, block: PlaneBlock, alive: np.ndarray) -> Problem:
    """``prob`` with its plane block replaced by ``block`` (fewer rows) and the planes not ``alive``
    held at their values by a weak prior (1 m / 1 rad: they have no rows left; the others are
    untouched by it).  Same parameter blocks, so the same unknowns and ordering."""
    out = _problem_of(prob.params.values(), [res for res in prob.residuals if not isinstance(res, PlaneBlock)
                                             and getattr(res, "name", "") != _PLANE_HOLD] + [block])
    dead = np.flatnonzero(~alive)
    if dead.size:
        idx = (3 * dead[:, None] + np.arange(3)[None, :]).ravel()
        out.add_residual(PriorResidual(_PLANE_HOLD, PLANES, idx, prob.params[PLANES].value.reshape(-1)[idx].copy(),
                                       np.ones(idx.size)))
    return out


def _whitened(model: TrajectoryModel, params: Mapping[str, ParameterBlock], rows: PlaneRows,
              plane_prm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Whitened (K, 3) and raw (K, 3) plane residuals of ``rows`` at the state (whitening of that state)."""
    R, p = _spline_pose(model, params, rows.t_ns)
    v = model.position(params).evaluate(model.spline_time(model.seconds(rows.t_ns), params), 1)
    M, lever = PlaneBlock.mount(params)
    rw = evaluate_plane_rows(rows, R, p, M, lever, plane_prm, whiten=True, jacobians=False, v_map_imu=v).r
    raw = evaluate_plane_rows(rows, R, p, M, lever, plane_prm, whiten=False, jacobians=False, v_map_imu=v).r
    return rw, raw


def _variance_factors(rw: np.ndarray, k_sigma: float) -> tuple[float, float]:
    """(offset, tilt) sigma factors from whitened plane residuals (K, 3): the root mean square of
    each component over the rows whose components are all within ``k_sigma`` (the inliers)."""
    inl = np.all(np.abs(rw) < k_sigma, axis=1)
    if np.count_nonzero(inl) < 10:
        return 1.0, 1.0
    return float(np.sqrt(np.mean(rw[inl, 0] ** 2))), float(np.sqrt(np.mean(rw[inl, 1:] ** 2)))


def _carry(plane_prm: np.ndarray, plane_map: np.ndarray, n_new: int) -> np.ndarray:
    out = np.zeros((n_new, 3))
    keep = plane_map >= 0
    out[plane_map[keep]] = plane_prm[keep]
    return out


def _lidar_summary(model: TrajectoryModel, params: Mapping[str, ParameterBlock], feats: PlaneFeatures,
                   assoc: PlaneAssociation, plane_prm: np.ndarray, k_sigma: float) -> tuple[dict[str, Any], ObjectPlanes]:
    """Final residual statistics, degeneracy and the final object planes."""
    if len(assoc) == 0:
        z3 = np.zeros((0, 3))
        return {"n_correspondences": 0}, ObjectPlanes(z3, z3, z3, z3, np.zeros(0, np.int64), np.zeros(0, np.int64))
    rows = PlaneRows.from_association(feats, assoc)
    rw, raw = _whitened(model, params, rows, plane_prm)
    P0 = assoc.planes
    c, n, k1, k2 = object_plane(plane_prm, P0.c0, P0.n0, P0.k1, P0.k2)
    planes = ObjectPlanes(c, n, k1, k2, P0.n_features, P0.n_segments)
    seg = feats.segment[assoc.feature]
    _, seg_idx = np.unique(seg, return_inverse=True)
    n_map = n[rows.plane]
    overall = weak_directions(position_information(n_map, rows.sigma_d))
    per_seg = weak_directions(position_information(n_map, rows.sigma_d, seg_idx.astype(np.int64)))
    weak_seg = per_seg.weak.any(axis=1)
    e = np.sqrt(np.sum(rw * rw, axis=1))
    report = {
        "n_correspondences": int(len(assoc)),
        "n_planes": int(len(planes)),
        "n_segments_with_planes": int(seg_idx.max() + 1),
        "offset_rms_mm": float(np.sqrt(np.mean(raw[:, 0] ** 2)) * 1e3),
        "offset_median_abs_mm": float(np.median(np.abs(raw[:, 0])) * 1e3),
        "tilt_rms_mrad": float(np.sqrt(np.mean(raw[:, 1:] ** 2)) * 1e3),
        "whitened_chi2_per_dof": float(np.mean(rw * rw)),
        "n_above_reject_sigma": int(np.count_nonzero(e > k_sigma)),
        "degeneracy": overall.as_dict(0),
        "n_segments_with_weak_direction": int(np.count_nonzero(weak_seg)),
    }
    return report, planes


# ----------------------------------------------------------------- the outer rounds


@dataclass
class _RoundInputs:
    """What every outer round of step 6 shares: the GNSS/IMU setup (its ``problem`` is the current
    round's), the base problem (step 3's blocks plus the scanner mount, priors and holds), the
    in-range features, the configuration and the planes' robust loss."""

    setup: GnssImuSetup
    base: Problem
    feats: PlaneFeatures
    cfg: Config
    loss: RobustLoss | None


@dataclass
class JointRound:
    """The current outer round of step 6: its correspondences and their weights, its problem, and the
    re-association and outlier rejection that turn it into the next round (:meth:`advance`).

    index: the round (0 first); assoc: the correspondences (``feature`` indexing the in-range features);
    c_assoc: (m, 3) m, the georeferenced feature centres the association was made at; plane_prm: (P, 3)
    (d m, alpha rad, beta rad) relative to ``assoc.planes``; factors: the variance factors of the offset
    and tilt sigmas (``lidar.adjustment.variance_components``); problem, block: the round's problem and its
    plane block (None before :meth:`prepare` builds them; block None without correspondences); alive:
    (P0,) bool, the problem's planes still in the association; factorizer: the factorizer of the
    previous round when this round continues its problem (same unknowns), else None.

    A round that only rejected correspondences is followed by one on the same problem: the rows
    dropped, the planes left without support held by a weak prior, the unknowns (and with them the
    normal matrix's pattern and its symbolic analysis) unchanged.
    """

    assoc: PlaneAssociation
    c_assoc: np.ndarray
    plane_prm: np.ndarray
    index: int = 0
    factors: tuple[float, float] = (1.0, 1.0)
    problem: Problem | None = None
    block: PlaneBlock | None = None
    alive: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    factorizer: SpdFactorizer | None = None
    association_s: float = 0.0

    def prepare(self, inp: _RoundInputs) -> tuple[Problem, bool]:
        """The round's problem (built unless continued from the previous round) as the setup's problem;
        returns it and whether it is the previous round's (same unknowns)."""
        continued = self.problem is not None
        if self.problem is None:
            # the first round moves the IMU delay from step 3's estimate to the planes' one (0.5 ms, a fifth
            # of a knot spacing, on the full car run): its plane rows hold the neighbour on their nearer side
            # so that the pattern survives the move (each new pattern costs a symbolic analysis, ~15 s
            # there); later rounds move it by microseconds
            margin = _FIRST_ROUND_KNOT_MARGIN if self.index == 0 else _KNOT_MARGIN
            self.problem, self.block = _with_planes(inp.base, inp.setup.model, inp.feats, self.assoc, self.plane_prm,
                                                    inp.loss, knot_margin=margin, factors=self.factors)
            self.alive = np.ones(len(self.assoc.planes), bool)
            self.factorizer = None
        inp.setup.problem = self.problem
        return self.problem, continued

    def entry(self, continued: bool) -> dict[str, Any]:
        """The round's report entry before its solve."""
        return {"round": self.index, "n_correspondences": int(len(self.assoc)), "n_planes": int(len(self.assoc.planes)),
                "same_unknowns": continued}

    def advance(self, inp: _RoundInputs, res: lm.LmResult, entry: dict[str, Any]) -> bool:
        """From this round's solution to the next round: re-associate if the georeferenced feature centres
        moved by more than ``lidar.adjustment.reassociate_shift`` (95th percentile), reject outliers in the
        whitened residuals at the new state (:func:`reject_outliers`, planes keep their parameters through
        the plane map), and keep the problem for the next round when only rejection changed it.  Fills
        ``entry``; returns whether the correspondences changed."""
        lcfg = inp.cfg.lidar
        assert self.problem is not None
        if len(self.assoc):
            self.plane_prm = self.problem.params[PLANES].value[self.alive].copy()
        c_now = _centres(inp.setup.model, inp.base.params, inp.feats)
        shift = float(np.percentile(np.linalg.norm(c_now - self.c_assoc, axis=1), 95))
        entry["feature_shift_m"] = shift
        reassociated = bool(lcfg.adjustment.reassociate_shift > 0 and shift > lcfg.adjustment.reassociate_shift)
        if reassociated:
            t0 = time.perf_counter()
            self.assoc = _associate(inp.setup.model, inp.base.params, inp.feats, inp.cfg)
            self.association_s += time.perf_counter() - t0
            self.plane_prm = np.zeros((len(self.assoc.planes), 3))
            self.c_assoc = c_now
        entry["reassociated"] = reassociated
        n_before = len(self.assoc)
        continued = bool(n_before) and self._reject(inp, entry, res, can_continue=not reassociated)
        entry["n_rejected"] = int(n_before - len(self.assoc))
        if not continued:
            # what the next round does not need goes before it builds and solves its problem (with it alive
            # the second round's peak was 1.5x the first's)
            self.problem = self.block = None
            inp.setup.problem = inp.base
        self.index += 1
        return reassociated or entry["n_rejected"] != 0

    def _reject(self, inp: _RoundInputs, entry: dict[str, Any], res: lm.LmResult, *, can_continue: bool) -> bool:
        """Outlier rejection (and, in round 0, the variance factors); returns whether the problem continues
        with the rejected rows dropped."""
        lcfg = inp.cfg.lidar
        rows = PlaneRows.from_association(inp.feats, self.assoc).scaled(*self.factors)
        rw, _ = _whitened(inp.setup.model, inp.base.params, rows, self.plane_prm)
        self.assoc, plane_map, kept = reject_outliers(self.assoc, inp.feats, rw, k_sigma=lcfg.adjustment.reject_sigma,
                                                      min_segments=lcfg.matching.min_segments)
        self.plane_prm = _carry(self.plane_prm, plane_map, len(self.assoc.planes))
        rescale = (1.0, 1.0)  # of the continued block's rows (a new problem takes ``factors``)
        if lcfg.adjustment.variance_components and self.index == 0:  # once: later changes leave the final round a linear tail
            self.factors = rescale = _variance_factors(rw, lcfg.adjustment.reject_sigma)  # rw whitened with factors 1
            entry["variance_factors"] = list(self.factors)
        if not (can_continue and self.block is not None and len(self.assoc)):
            return False
        assert self.problem is not None
        self.alive[np.flatnonzero(self.alive)[plane_map < 0]] = False
        self.block = self.block.select(kept).scaled(*rescale)
        self.problem = _without_rows(self.problem, self.block, self.alive)
        self.factorizer = res.factorizer
        return True


# ----------------------------------------------------------------- the adjustment


def adjust_joint(
    imu: ImuSamples,
    epochs: GnssEpochs,
    features: PlaneFeatures,
    cfg: Config,
    local_frame: LocalFrame,
    init: GnssImuResult,
    *,
    frame_angles: FrameAngles | None = None,
    on_iteration: Callable[[dict[str, Any]], None] | None = None,
    standstill: Standstill | None = None,
    control: ControlInput | None = None,
) -> JointResult:
    """GNSS/IMU/LiDAR batch adjustment (step 6).

    Args:
        imu: prepared IMU samples (as for step 3), imu axes.
        epochs: ``GnssEpochs`` (as for step 3).
        features: plane features of all segments (scanner frame, physical times;
            ``lidar.features.extract_features`` per segment, concatenated).
        cfg: configuration (imu, gnss, extrinsics, lidar, solver sections).
        local_frame: the map frame (``LocalFrame``).
        init: the step-3 result (or the JointResult of a previous pass); its parameter values
            are the starting point (copied when the knot grids agree, otherwise its trajectory
            is refitted), its trajectory and mount (``init.mount`` of a previous pass, else
            the configured one) give the first association.  The priors of l_scanner and the
            boresight are always the configured values.
        on_iteration: called with each LM iteration's history entry (progress display).

    Features must be extracted through the trajectory and mount they are adjusted with to
    better than their noise: the points of a feature are acquired while the head turns
    (~0.05 rad per patch), so a mount or rotation error during extraction does not cancel
    in the scanner-frame normal (measured on the simulator's car run: a 0.023 deg boresight
    roll error at extraction biases the estimated roll by 0.022 deg, 48 sigma).  Run
    extraction -> :func:`adjust_joint` in passes (the pipeline's ``solver.outer_iterations``),
    re-extracting with the previous pass's ``poses`` and ``mount`` and passing it as ``init``.
        frame_angles: the encoder angles; not needed by the adjustment (features carry
            their segment index), accepted so that callers can pass what they have.
        standstill: the run's standstill intervals (zero-velocity residuals when ``standstill.enabled``).
        control: control surfaces (and check surfaces) as observations
            (:mod:`~kls_fusion.estimation.steps.joint_control`); their residuals in ``control``.

    Returns:
        JointResult.  Features outside the adjusted time range are ignored (counted in
        ``lidar_report``); without any correspondence the result is a GNSS/IMU adjustment
        with the scanner calibration at its prior (a :class:`JointWarning` says so).
    """
    del frame_angles  # see the docstring
    t_start = time.perf_counter()
    lcfg = cfg.lidar
    setup = build_gnss_imu_problem(imu, epochs, cfg, local_frame, _init_samples(init, imu, cfg), standstill)
    copied = _start_from(setup, init)
    model = setup.model
    base = setup.problem

    # The GNSS lever arm's vertical component stays at its step-3 estimate (held to 0.1 mm): the
    # planes carry no information on it, and estimating it again leaves a vertical gauge mode -- the
    # whole trajectory up, the antenna lever down, every ground plane's offset along -- that only
    # its prior holds; in Jacobi-scaled coordinates that mode's eigenvalue is ~1e-16 (one prior
    # against ~1e5 control points), so rounding in each step moves along it (measured on the
    # simulator's full car run: 0.3-3 m).  Its horizontal components rotate with the head and
    # stay estimated.
    hold_l_gnss_z = L_GNSS in base.params and not base.params[L_GNSS].fixed
    if hold_l_gnss_z:
        base.add_residual(PriorResidual("l_gnss_vertical_hold", L_GNSS, np.array([2]),
                                        base.params[L_GNSS].value[2:3].copy(), np.array([AXIS_HOLD_SIGMA])))
    ext = cfg.extrinsics
    mount0 = ScannerMount.from_config(cfg)  # the prior
    prev_mount = getattr(init, "mount", None)  # a previous pass's (JointResult)
    start = prev_mount if isinstance(prev_mount, ScannerMount) else mount0
    base.add_parameter(ParameterBlock(
        L_SCANNER, (start if ext.estimate_l_scanner else mount0).l_imu_scanner.copy(), fixed=not ext.estimate_l_scanner))
    base.add_parameter(ParameterBlock(
        BORESIGHT, (start if ext.estimate_boresight else mount0).M_imu_scanner[None].copy(), manifold="so3",
        fixed=not ext.estimate_boresight))
    if ext.estimate_l_scanner:
        base.add_residual(PriorResidual("l_scanner_prior", L_SCANNER, np.arange(3), mount0.l_imu_scanner.copy(),
                                        np.full(3, max(ext.l_scanner_sigma, 1e-9))))
    if ext.estimate_boresight:
        base.add_residual(RotationPrior("boresight_prior", BORESIGHT, mount0.M_imu_scanner,
                                        np.full(3, np.radians(max(ext.boresight_sigma_deg, 1e-9)))))
    params = base.params

    in_range = _features_in_range(features, model, params, cfg) if len(features) else np.zeros(0, bool)
    kept_idx = np.flatnonzero(in_range)
    feats = features.select(in_range)
    n_outside = int(len(features) - len(feats))
    if n_outside > 0.01 * len(features):  # a few at the run's ends are normal; they are counted in the report
        warnings.warn(f"step 6: {n_outside} of {len(features)} plane features lie outside the adjusted time range "
                      "and are ignored", JointWarning, stacklevel=2)

    loss = make_loss(lcfg.adjustment.robust_loss, lcfg.adjustment.robust_threshold)
    ctrl_state = (attach_control(base, model, feats, *_georeferenced(model, params, feats), control, loss)
                  if control is not None else None)
    lm_opts = lm.LmOptions(max_iterations=min(cfg.solver.max_iterations, max(1, lcfg.adjustment.round_max_iterations)),
                           tolerance=cfg.solver.tolerance, min_decrease=cfg.solver.min_cost_decrease,
                           cg_tolerance=_ROUND_CG_TOLERANCE, reuse_factor=True,
                           final_normal_equations=False)  # intermediate rounds need no information matrix
    t0 = time.perf_counter()
    assoc = _associate(model, params, feats, cfg) if len(feats) else _empty_association()
    t_assoc = time.perf_counter() - t0
    n_corr0, n_planes0 = len(assoc), len(assoc.planes)
    if n_corr0 == 0:
        warnings.warn("step 6: no plane correspondences; the result is a GNSS/IMU adjustment with the scanner "
                      "calibration at its prior", JointWarning, stacklevel=2)
    inputs = _RoundInputs(setup, base, feats, cfg, loss)
    rnd = JointRound(assoc, _centres(model, params, feats) if len(feats) else np.zeros((0, 3)),
                     np.zeros((n_planes0, 3)), association_s=t_assoc)
    n_rounds = max(1, int(lcfg.adjustment.outer_iterations)) if n_corr0 else 1
    outer: list[dict[str, Any]] = []
    total_rejected = 0
    while rnd.index < n_rounds - 1:  # solve -> re-associate / reject; the last round only solves
        prob, continued = rnd.prepare(inputs)
        entry = rnd.entry(continued)
        res_k = lm.solve(prob, lm_opts, on_iteration, rnd.factorizer)
        entry.update(_round_summary(res_k.summary()))
        del prob  # the round keeps its problem only when the next round continues it
        changed = rnd.advance(inputs, res_k, entry)
        del res_k  # this round's evaluation (Jacobian) goes before the next round's problem is built
        total_rejected += entry["n_rejected"]
        outer.append(entry)
        if not changed:
            n_rounds = rnd.index + 1  # nothing changed: the next solve is the last
    _, continued = rnd.prepare(inputs)
    entry = rnd.entry(continued)
    gres = solve_gnss_imu(setup, cfg, global_names=JOINT_GLOBALS, on_iteration=on_iteration,
                          reuse_factor=True, factorizer=rnd.factorizer, two_level_steps=False, step="joint")
    entry.update(_round_summary(gres.lm))
    outer.append(entry)
    assoc, plane_prm, factors, t_assoc = rnd.assoc, rnd.plane_prm, rnd.factors, rnd.association_s
    final = gres.params
    if len(assoc):
        plane_prm = final[PLANES].value[rnd.alive].copy()
    summary_l, planes = _lidar_summary(model, final, feats, assoc, plane_prm, lcfg.adjustment.reject_sigma)
    lidar_report = {
        "variance_factors": {"offset": factors[0], "tilt": factors[1]},
        "n_features": int(len(features)),
        "n_features_outside_range": n_outside,
        "n_features_associated": int(np.unique(assoc.feature).shape[0]),
        "n_correspondences_initial": int(n_corr0),
        "n_planes_initial": int(n_planes0),
        "plane_max_extent_m": float(lcfg.adjustment.max_extent),
        "n_rejected": int(total_rejected),
        "association_s": t_assoc,
        **summary_l,
    }
    out_assoc = PlaneAssociation(assoc.planes, kept_idx[assoc.feature], assoc.plane)
    info = dict(gres.info)
    info.update({"joint_total_s": time.perf_counter() - t_start, "started_from_step3_params": copied,
                 "outer_rounds": len(outer)})
    base_fields = {f.name: getattr(gres, f.name) for f in dataclasses.fields(GnssImuResult)}
    base_fields["info"] = info
    if hold_l_gnss_z:
        base_fields["sigmas"] = _held_l_gnss_sigma(gres.sigmas, getattr(init, "sigmas", {}))
        info["l_gnss_vertical_held_at_step3"] = True
        info["quality"] = _with_step3_l_gnss_z(info.get("quality"), getattr(init, "info", {}).get("quality"))
    ctrl_rep = control_report(ctrl_state, final, *_georeferenced(model, final, feats)) if ctrl_state else {}
    return JointResult(**base_fields, mount=_mount(final), planes=planes, plane_params=plane_prm,
                       association=out_assoc, lidar_report=lidar_report, outer=outer,
                       scanner_axes=cfg.extrinsics.scanner_axes, control=ctrl_rep)


def _round_summary(summary: Mapping[str, Any]) -> dict[str, Any]:
    """A round's report fields from its solver summary."""
    return {"cost": summary["final_cost"], "initial_cost": summary["initial_cost"],
            "lm_iterations": summary["iterations"], "converged": summary["converged"]}


def _held_l_gnss_sigma(sigmas: dict[str, Any], step3_sigmas: dict[str, Any]) -> dict[str, Any]:
    """The sigmas of step 6 with the GNSS lever's vertical 1-sigma replaced by step 3's: step 6 holds
    that component at its step-3 value (to AXIS_HOLD_SIGMA), so its uncertainty is the one step 3
    left, not the hold's 0.1 mm (NaN if step 3 reported none)."""
    out = dict(sigmas)
    if out.get(L_GNSS) is not None:
        s = np.array(out[L_GNSS], dtype=float)
        s3 = step3_sigmas.get(L_GNSS)
        s[2] = float(np.asarray(s3, dtype=float)[2]) if s3 is not None else np.nan
        out[L_GNSS] = s
    return out


def _with_step3_l_gnss_z(quality: dict[str, Any] | None, step3: dict[str, Any] | None) -> dict[str, Any] | None:
    """Step 6's screening with the GNSS lever's vertical entry of step 3 (step 6 holds that
    component at its step-3 value, so step 3 decided whether it was observable)."""
    if not quality or not step3:
        return quality
    entries = [e for e in step3.get("observability", {}).get("parameters", [])
               if e["parameter"] == "l_gnss" and e["axis"] == "z"]
    if not entries:
        return quality
    out = dict(quality)
    obs = dict(out.get("observability", {}))
    obs["parameters"] = list(obs.get("parameters", [])) + [dict(entries[0], decided_in="gnss_imu")]
    out["observability"] = obs
    return out


def _empty_association() -> PlaneAssociation:
    z3 = np.zeros((0, 3))
    zi = np.zeros(0, np.int64)
    return PlaneAssociation(ObjectPlanes(z3, z3, z3, z3, zi, zi), zi, zi.copy())
