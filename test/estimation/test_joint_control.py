"""Control surfaces in step 6 on synthetic data with known truth: the recording and street scene of
``test_joint_adjustment`` with every GNSS fix shifted by a known datum error (5 / -4 / 6 cm, what the
GNSS bias process carries).  Without control the trajectory keeps the datum error; with the ground and
the two long walls as control surfaces (2 mm survey sigma) step 6 removes it, the held-out oblique facade
(a check surface) agrees, and a control surface no feature sees is reported unmatched."""
from __future__ import annotations

import numpy as np
import pytest
from test_joint_adjustment import L_TRUE, RPY_TRUE_DEG, make_features

from kls_fusion.config import Config, replace
from kls_fusion.estimation.inertial.preprocess import GnssEpochs
from kls_fusion.estimation.steps.gnss_imu import GnssImuResult, adjust_gnss_imu
from kls_fusion.estimation.steps.joint import adjust_joint
from kls_fusion.estimation.steps.joint_control import ControlInput
from kls_fusion.geometry import so3
from kls_fusion.io.control import ControlPlanes, ControlPoints, ControlSet, fit_plane
from kls_fusion.sim.gnss_imu_truth import Dataset, make_dataset, perturbed_init

DATUM = np.array([0.05, -0.04, 0.06])  # m, common error of every GNSS fix


def _rect(c: tuple[float, ...], n: tuple[float, ...], u: tuple[float, ...], ulim: tuple[float, float],
          vlim: tuple[float, float]) -> np.ndarray:
    nn, uu = np.asarray(n, float), np.asarray(u, float)
    v = np.cross(nn, uu)
    return np.array([np.asarray(c) + a * uu + b * v for a, b in
                     ((ulim[0], vlim[0]), (ulim[1], vlim[0]), (ulim[1], vlim[1]), (ulim[0], vlim[1]))])


def _planes(items: list[tuple[str, np.ndarray, np.ndarray, float]]) -> ControlPlanes:
    fits = [fit_plane(ring, n) for _, ring, n, _ in items]
    return ControlPlanes([i[0] for i in items], [i[1] for i in items], np.array([f[0] for f in fits]).reshape(-1, 3),
                         np.array([f[1] for f in fits]), np.array([f[2] for f in fits]).reshape(-1, 3),
                         np.array([i[3] for i in items]))


def _set(planes: ControlPlanes) -> ControlSet:
    return ControlSet(ControlPoints([], np.zeros((0, 3)), np.zeros(0), []), planes)


def _control(seed: int) -> ControlInput:
    """Ground, wall left, wall right (the scene of test_joint_adjustment) with a 2 mm survey error
    drawn along each normal, a far patch nothing sees; check: the oblique facade (exact)."""
    rng = np.random.default_rng(seed)
    err = rng.normal(0.0, 0.002, 4)
    items = [("ground", _rect((40, 0, -1.9), (0, 0, 1), (1, 0, 0), (-45, 45), (-10, 10)), np.array([0, 0, 1.0]), 0.002),
             ("wall-left", _rect((40, 13, 2), (0, -1, 0), (1, 0, 0), (-45, 45), (-3, 3)), np.array([0, -1, 0.0]), 0.002),
             ("wall-right", _rect((40, -11, 2), (0, 1, 0), (1, 0, 0), (-45, 45), (-3, 3)), np.array([0, 1, 0.0]), 0.002),
             ("far", _rect((500, 500, 0), (0, 0, 1), (1, 0, 0), (-2, 2), (-2, 2)), np.array([0, 0, 1.0]), 0.002)]
    items = [(i, ring + e * n, n, s) for (i, ring, n, s), e in zip(items, err)]
    c, s = 0.5 * np.sqrt(3.0), 0.5
    check = [("facade", _rect((45, 11, 2), (-s, -c, 0), (c, -s, 0), (-9, 9), (-3, 3)), np.array([-s, -c, 0.0]), 0.002)]
    return ControlInput(_set(_planes(items)), _set(_planes(check)), max_distance=0.15)


def _datum_error(res: GnssImuResult, ds: Dataset) -> np.ndarray:
    """(3,) m mean position error against the truth."""
    tt = ds.imu.t_ns[40:-40:2] - int(round(ds.delay_s * 1e9))
    out: np.ndarray = np.mean(res.poses(tt).p - ds.true_poses(tt).p, axis=0)
    return out


@pytest.fixture(scope="module")
def runs() -> dict:  # type: ignore[type-arg]
    ds = make_dataset(10.0, 200.0, 7.0, seed=4, gnss_sigma=(0.01, 0.01, 0.02))
    e = ds.epochs
    shifted = GnssEpochs(e.t_ns, e.enu + DATUM, e.cov, e.quality, e.weight, e.keep, e.report)
    M_true = so3.euler_zyx_to_matrix(*np.radians(RPY_TRUE_DEG))
    F, _ = make_features(ds, M_true, L_TRUE)
    cfg = replace(Config(), imu={"rate_hz": 200.0},
                  extrinsics={"l_gnss": ds.l_gnss.tolist(), "l_scanner": L_TRUE.tolist(),
                              "boresight_rpy_deg": RPY_TRUE_DEG.tolist(), "l_scanner_sigma": 0.005,
                              "boresight_sigma_deg": 0.05},
                  solver={"max_bias_sigma_knots": 4, "variance_components": False,
                          "pose_sigma.samples": 0},
                  gnss={"correlated.fraction": 0.9, "correlated.time_s": 600.0})
    step3 = adjust_gnss_imu(ds.imu, shifted, cfg, ds.frame, perturbed_init(ds, pos_err=0.05, rot_err_deg=0.3))
    plain = adjust_joint(ds.imu, shifted, F, cfg, ds.frame, step3)
    ctrl = adjust_joint(ds.imu, shifted, F, cfg, ds.frame, step3, control=_control(5))
    return {"ds": ds, "plain": plain, "ctrl": ctrl}


def test_control_surfaces_remove_the_gnss_datum_error(runs: dict) -> None:  # type: ignore[type-arg]
    e_plain = _datum_error(runs["plain"], runs["ds"])
    e_ctrl = _datum_error(runs["ctrl"], runs["ds"])
    assert np.linalg.norm(e_plain - DATUM) < 0.02, e_plain  # without control the datum error stays
    # ground + walls fix up and the across-street axis (both walls face it); along the street only
    # the GNSS holds the position
    assert np.all(np.abs(e_ctrl[1:]) < 0.01), e_ctrl
    assert abs(e_ctrl[0] - e_plain[0]) < 0.02, (e_plain, e_ctrl)


def test_control_report_lists_every_item(runs: dict) -> None:  # type: ignore[type-arg]
    rep = runs["ctrl"].control
    assert runs["plain"].control == {}
    per = rep["control_surfaces"]
    assert set(per) == {"ground", "wall-left", "wall-right", "far"}
    assert per["far"]["status"] == "unmatched" and per["far"]["features"] == 0
    for k in ("ground", "wall-left", "wall-right"):
        assert per[k]["status"] == "used" and per[k]["features"] > 20
        assert abs(per[k]["mean_m"]) < 0.006, (k, per[k])
    chk = rep["check_surfaces"]["facade"]
    assert chk["status"] == "evaluated" and chk["features"] > 5
    # the facade faces the along-street axis in part, which the control leaves to the GNSS: the check
    # surface shows the trajectory's remaining error along its normal
    n = np.array([-0.5, -0.5 * np.sqrt(3.0), 0.0])
    assert abs(chk["mean_m"] - n @ _datum_error(runs["ctrl"], runs["ds"])) < 0.005, chk
    tot = rep["total"]
    assert tot["control_surfaces_used"] == 3 and tot["check_surfaces_matched"] == 1
    assert "control" in runs["ctrl"].to_report()
    checks = {c["check"]: c for c in rep["checks"]}
    assert checks["control.unmatched"]["status"] == "warn" and "far" in checks["control.unmatched"]["reason"]
    # the facade sees the along-street error the control leaves: the check surface disagrees
    assert checks["control.check_agreement"]["status"] in ("warn", "fail")
