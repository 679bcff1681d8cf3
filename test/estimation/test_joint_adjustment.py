"""Step 6 end to end on synthetic data with known truth: the GNSS/IMU recording of
``gnss_imu_truth`` (car with turns, head at +-150 deg/s, IMU with scale/bias/delay) with
noisier GNSS (3 cm / 5 cm), and plane features of a small street scene (ground, two long
walls, an oblique facade, a slope, a box face) seen from 1.2 s segments, exact in the scanner
frame of a known mount and perturbed by the feature noise model (MATH.md "Planes").

Checks: planes improve the trajectory over GNSS/IMU alone; the scanner lever arm and
boresight started 5 cm / 0.5 deg wrong are recovered in the directions the planes observe
(horizontal lever arm, roll/pitch of the boresight) and lie within 3 sigma everywhere;
injected outlier features are rejected; the report carries what the pipeline needs.
"""
from __future__ import annotations

import pickle
import warnings

import numpy as np
import pytest

from kls_fusion.config import Config, replace
from kls_fusion.estimation.steps.gnss_imu import GnssImuResult, adjust_gnss_imu
from kls_fusion.estimation.steps.joint import JointResult, JointWarning, adjust_joint
from kls_fusion.geometry import so3
from kls_fusion.lidar.features import PlaneFeatures, footprint_sigma
from kls_fusion.sim.gnss_imu_truth import Dataset, make_dataset, perturbed_init

RPY_TRUE_DEG = np.array([0.3, -0.2, 0.8])
L_TRUE = np.array([0.05, -0.03, 0.15])
L_ERR = np.array([0.05, -0.04, 0.03])  # start error of the lever arm (m)
RPY_ERR_DEG = np.array([0.5, -0.4, 0.5])  # start error of the boresight (deg)
OUTLIER_FRACTION = 0.04  # features whose normal is tilted by 2 deg (inside the 3 deg match gate)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _scene() -> list[tuple[np.ndarray, np.ndarray]]:
    """Patch centres (k, 3) on each true plane and its unit normal (3,), map frame."""
    out = []

    def plane(c, n, u, ulim, vlim, step):  # type: ignore[no-untyped-def]
        n = _unit(np.asarray(n, float))
        u = _unit(np.asarray(u, float) - (np.asarray(u, float) @ n) * n)
        v = np.cross(n, u)
        A, B = np.meshgrid(np.arange(ulim[0], ulim[1] + 1e-9, step), np.arange(vlim[0], vlim[1] + 1e-9, step),
                           indexing="ij")
        out.append((np.asarray(c, float) + A.reshape(-1, 1) * u + B.reshape(-1, 1) * v, n))

    plane((0, 0, -1.9), (0, 0, 1), (1, 0, 0), (-10, 95), (-12, 12), 1.5)  # ground
    plane((0, 13, 0), (0, -1, 0), (1, 0, 0), (-10, 95), (-1.5, 6), 1.5)  # wall left
    plane((0, -11, 0), (0, 1, 0), (1, 0, 0), (-10, 95), (-1.5, 6), 1.5)  # wall right
    plane((45, 11, 0), (-0.5, -0.866, 0), (0.866, -0.5, 0), (-10, 10), (-1.5, 6), 1.5)  # oblique facade
    plane((20, -9, -1), (0, 0.5, 0.866), (1, 0, 0), (-12, 12), (-2, 2), 1.5)  # slope
    plane((62, 6, 0), (-1, 0, 0), (0, 1, 0), (-1.5, 1.5), (-1.5, 1.5), 1.0)  # box face
    return out


def make_features(ds: Dataset, M: np.ndarray, lever: np.ndarray, *, seg_len: float = 1.2, per_seg: int = 80,
                  r_min: float = 2.5, r_max: float = 15.0, max_incidence_deg: float = 70.0, seed: int = 0,
                  outlier_fraction: float = 0.0, noise_scale: tuple[float, float] = (1.0, 1.0),
                  ) -> tuple[PlaneFeatures, np.ndarray]:
    """Features (scanner frame, physical times) of patches within range of each segment's
    mid pose; returns them and a bool mask of the injected outliers.  ``noise_scale``: the
    offset and tilt noise actually added, in units of the sigmas the features claim."""
    rng = np.random.default_rng(seed)
    T = (ds.imu.t_ns[-1] - ds.imu.t_ns[0]) * 1e-9 - ds.delay_s
    scene = _scene()
    pts = np.concatenate([s[0] for s in scene])
    nrm = np.concatenate([np.broadcast_to(s[1], s[0].shape) for s in scene])
    t_all, x_all, n_all, seg_all = [], [], [], []
    for s in range(int(np.floor((T - 0.2) / seg_len))):
        t0 = 0.1 + s * seg_len
        tm = np.array([t0 + 0.5 * seg_len])
        o = ds.truth.position(tm)[0] + ds.truth.rotation(tm)[0] @ lever
        d = pts - o
        r = np.linalg.norm(d, axis=1)
        ok = (r > r_min) & (r < r_max) & (np.abs(np.einsum("ij,ij->i", d, nrm)) / r > np.cos(np.radians(max_incidence_deg)))
        cand = np.flatnonzero(ok)
        pick = rng.choice(cand, size=min(per_seg, cand.size), replace=False)
        t_all.append(t0 + rng.uniform(0.0, seg_len, pick.size))
        x_all.append(pts[pick])
        n_all.append(nrm[pick])
        seg_all.append(np.full(pick.size, s, np.int64))
    t = np.concatenate(t_all)
    x, n, seg = np.concatenate(x_all), np.concatenate(n_all), np.concatenate(seg_all)
    m = t.shape[0]
    RT = np.swapaxes(ds.truth.rotation(t), 1, 2)
    c_s = (np.einsum("nij,nj->ni", RT, x - ds.truth.position(t)) - lever) @ M  # M^T (R^T (x - p) - l)
    n_s = np.einsum("nij,nj->ni", RT, n) @ M
    n_s *= np.where(np.einsum("ij,ij->i", n_s, c_s) > 0, -1.0, 1.0)[:, None]  # towards the scanner
    e1 = _unit(np.cross(n_s, rng.normal(size=(m, 3))))
    e2 = np.cross(n_s, e1)
    n_pts = rng.integers(150, 400, m)
    l3 = (0.003 * np.abs(np.einsum("ij,ij->i", n_s, _unit(c_s)))) ** 2 + 1e-8
    ev = np.column_stack([np.full(m, 0.08), np.full(m, 0.06), l3])
    fp = footprint_sigma(c_s, n_s, 0.35e-3)
    sigma_d = np.sqrt(l3 / n_pts + fp**2)
    sigma_t = np.sqrt(l3[:, None] / n_pts[:, None] / ev[:, :2])
    k_d, k_t = noise_scale
    c_s = c_s + n_s * (rng.normal(size=m) * k_d * sigma_d)[:, None]
    n_s = _unit(n_s + e1 * (rng.normal(size=m) * k_t * sigma_t[:, 0])[:, None]
                + e2 * (rng.normal(size=m) * k_t * sigma_t[:, 1])[:, None])
    outlier = np.zeros(m, bool)
    k = rng.choice(m, int(round(outlier_fraction * m)), replace=False)
    outlier[k] = True
    n_s[k] = _unit(n_s[k] + np.tan(np.radians(2.0)) * _unit(np.cross(n_s[k], rng.normal(size=(k.size, 3)))))
    t_ns = ds.t0_ns + np.round(t * 1e9).astype(np.int64)
    order = np.argsort(t_ns, kind="stable")
    F = PlaneFeatures(t_ns=t_ns, c_scanner=c_s, n_scanner=n_s, e1_scanner=e1, e2_scanner=e2, eigenvalues=ev,
                      n_points=n_pts.astype(np.int64), sigma_fp=fp, segment=seg, cell_size=np.ones(m),
                      thickness=np.sqrt(l3))
    return F.select(order), outlier[order]


def trajectory_errors(res: GnssImuResult, ds: Dataset) -> tuple[float, float]:
    """3-D position RMSE (m) and heading (about map z) RMSE (deg) against the truth."""
    tt = ds.imu.t_ns[40:-40:2] - int(round(ds.delay_s * 1e9))
    est, tru = res.poses(tt), ds.true_poses(tt)
    dp = est.p - tru.p
    dR = so3.log(so3.quat_to_matrix(est.q) @ np.swapaxes(so3.quat_to_matrix(tru.q), 1, 2))  # map-frame error
    return float(np.sqrt(np.mean(np.sum(dp**2, axis=1)))), float(np.degrees(np.sqrt(np.mean(dR[:, 2] ** 2))))


@pytest.fixture(scope="module")
def run() -> dict:
    ds = make_dataset(10.0, 200.0, 7.0, seed=4, gnss_sigma=(0.03, 0.03, 0.05))
    M_true = so3.euler_zyx_to_matrix(*np.radians(RPY_TRUE_DEG))
    F, outlier = make_features(ds, M_true, L_TRUE, outlier_fraction=OUTLIER_FRACTION)
    cfg = replace(
        Config(),
        imu={"rate_hz": 200.0},
        # the antenna lever's vertical part is held at its step-3 estimate in step 6 (a gauge mode there)
        extrinsics={"l_gnss": (ds.l_gnss + [0.02, -0.01, 0.0]).tolist(),
                    "l_scanner": (L_TRUE + L_ERR).tolist(), "estimate_l_scanner": True, "l_scanner_sigma": 0.05,
                    "boresight_rpy_deg": (RPY_TRUE_DEG + RPY_ERR_DEG).tolist(), "estimate_boresight": True,
                    "boresight_sigma_deg": 0.5},
        lidar={"matching.max_distance": 0.3},  # the gate must cover the initial error (0.5 deg at 15 m)
        solver={"max_bias_sigma_knots": 4, "variance_components": False},  # the configured sigmas are the true ones
        gnss={"correlated.fraction": 0.0},  # the synthetic fixes have white errors
    )
    step3 = adjust_gnss_imu(ds.imu, ds.epochs, cfg, ds.frame, perturbed_init(ds, pos_err=0.05, rot_err_deg=0.3))
    with warnings.catch_warnings():
        warnings.simplefilter("error", JointWarning)  # nothing to warn about here
        joint = adjust_joint(ds.imu, ds.epochs, F, cfg, ds.frame, step3)
    return {"ds": ds, "F": F, "outlier": outlier, "cfg": cfg, "step3": step3, "joint": joint, "M_true": M_true}


def test_planes_improve_the_trajectory_over_gnss_imu(run: dict) -> None:
    pos3, head3 = trajectory_errors(run["step3"], run["ds"])
    pos6, head6 = trajectory_errors(run["joint"], run["ds"])
    assert run["joint"].info["started_from_step3_params"]  # same knot grid: warm start from step 3
    # position: 10 s of GNSS at 3/3/5 cm; the planes sharpen the attitude, the GNSS noise stays
    assert pos6 < 0.95 * pos3, (pos3, pos6)
    assert head6 < 0.5 * head3, (head3, head6)  # 10 s without a head reversal: delay ~ heading in step 3
    assert pos6 < 0.02


def test_scanner_lever_arm_and_boresight_recovered(run: dict) -> None:
    j: JointResult = run["joint"]
    cal = j.to_report()["calibration"]
    s_l = np.array(cal["l_scanner_sigma_m"])
    s_b = np.radians(np.array(cal["boresight_sigma_deg"]))
    e_l = j.l_scanner - L_TRUE
    e_b = so3.log(run["M_true"].T @ j.boresight)  # right-perturbation error, same axes as the sigma
    # everything inside 3 sigma
    assert np.all(np.abs(e_l) < 3 * s_l), (e_l, s_l)
    assert np.all(np.abs(e_b) < 3 * s_b), (np.degrees(e_b), np.degrees(s_b))
    # what the planes observe (the head turns the lever arm and the scan plane's tilt): tight
    assert np.all(np.abs(e_l[:2]) < 0.005) and np.all(s_l[:2] < 0.002), (e_l, s_l)
    assert np.all(np.degrees(np.abs(e_b[:2])) < 0.01) and np.all(np.degrees(s_b[:2]) < 0.01), (np.degrees(e_b), np.degrees(s_b))
    # the gauge: a shift along the rotation axis is absorbed by the free plane offsets, a turn
    # about it is the GNSS/IMU heading -- the marginal sigma says they are weak
    assert s_l[2] > 5 * s_l[:2].max() and s_b[2] > 5 * s_b[:2].max()
    # moved from the 5 cm / 0.5 deg start towards the truth in every observed direction
    assert np.all(np.abs(e_l[:2]) < 0.1 * np.abs(L_ERR[:2]))
    np.testing.assert_allclose(cal["l_scanner_m"], j.l_scanner)
    # the GNSS lever's height is held at step 3's value: step 6 reports step 3's sigma for it, not the hold's
    cal3 = run["step3"].to_report()["calibration"]
    assert cal["l_gnss_m"][2] == pytest.approx(cal3["l_gnss_m"][2], abs=1e-3)
    assert cal["l_gnss_sigma_m"][2] == cal3["l_gnss_sigma_m"][2] > 1e-3 and "held" in cal["l_gnss_note"]
    assert max(cal["l_gnss_sigma_m"][:2]) < cal3["l_gnss_sigma_m"][2]
    np.testing.assert_allclose(np.radians(cal["boresight_rpy_deg"]), so3.matrix_to_euler_zyx(j.boresight), atol=1e-12)


def test_outliers_rejected_and_lidar_report(run: dict) -> None:
    j: JointResult = run["joint"]
    F, outlier = run["F"], run["outlier"]
    lr = j.lidar_report
    used = np.zeros(len(F), bool)
    used[j.association.feature] = True
    assert not np.any(used & outlier)  # every tilted feature is out
    assert lr["n_rejected"] >= 1 and lr["n_above_reject_sigma"] == 0
    assert lr["n_correspondences"] == len(j.association) == lr["n_features_associated"]
    assert lr["n_planes"] == len(j.planes) == j.plane_params.shape[0]
    assert 0.5 < lr["whitened_chi2_per_dof"] < 1.5  # the noise model of the generator
    assert lr["offset_rms_mm"] < 5.0 and lr["tilt_rms_mrad"] < 2.0
    assert lr["degeneracy"]["weak_directions"] == []  # ground, walls, facade: 3-D
    # the final object planes are the true ones: every plane's normal is one of the scene's
    # (pieces of <= lidar.adjustment.max_extent, a few features each: ~1 mrad normal noise)
    true_normals = np.array([s[1] for s in _scene()])
    ang = np.degrees(np.arccos(np.clip(np.abs(j.planes.n0 @ true_normals.T).max(axis=1), 0.0, 1.0)))
    assert ang.max() < 0.25 and np.sqrt(np.mean(ang**2)) < 0.05, (ang.max(), np.sqrt(np.mean(ang**2)))
    # every object plane fits in one cube of lidar.adjustment.max_extent (the scene's walls are 105 m long)
    f = j.association.feature
    ps = j.poses(F.t_ns[f])
    c_map = np.einsum("nij,nj->ni", so3.quat_to_matrix(ps.q), F.c_scanner[f] @ j.boresight.T + j.l_scanner) + ps.p
    extent = run["cfg"].lidar.adjustment.max_extent
    for k in range(len(j.planes)):
        assert np.all(np.ptp(c_map[j.association.plane == k], axis=0) < extent), k
    # the report: calibration, residual statistics per sensor, outer rounds
    rep = j.to_report()
    assert {"gnss", "plane", "plane_offset", "plane_tilt"} <= set(rep["residuals"])
    assert rep["residuals"]["plane"]["n"] == len(j.association)
    rounds = rep["convergence"]["outer_rounds"]
    assert len(rounds) >= 2 and rounds[-1]["converged"]
    # a round after one that only rejected rows keeps the unknowns (and the symbolic analysis)
    assert all(r["same_unknowns"] == (not prev["reassociated"]) for prev, r in zip(rounds, rounds[1:]))
    assert rounds[0]["n_rejected"] + sum(r.get("n_rejected", 0) for r in rounds[1:]) == lr["n_rejected"]
    # pickles (the pipeline stores step results) and keeps the trajectory interface
    j2 = pickle.loads(pickle.dumps(j))
    t = np.array([j.time_range_ns()[0] + 2_000_000_000])
    np.testing.assert_array_equal(j2.poses(t).p, j.poses(t).p)
    assert j.velocity(t).shape == (1, 3) and j.angular_velocity(t).shape == (1, 3)


def test_without_correspondences_the_calibration_stays_at_its_prior() -> None:
    ds = make_dataset(4.0, 100.0, 7.0, seed=5)
    cfg = replace(Config(), imu={"rate_hz": 100.0}, solver={"max_bias_sigma_knots": 2},
                  extrinsics={"l_gnss": ds.l_gnss.tolist(), "estimate_l_scanner": True, "estimate_boresight": True})
    step3 = adjust_gnss_imu(ds.imu, ds.epochs, cfg, ds.frame, perturbed_init(ds))
    F, _ = make_features(ds, np.eye(3), np.zeros(3), per_seg=5)
    late = F.select(np.arange(len(F)))
    late = PlaneFeatures(**{**{f: getattr(late, f) for f in late.__dataclass_fields__},
                            "t_ns": late.t_ns + int(60e9)})  # a minute after the IMU data
    with pytest.warns(JointWarning) as caught:
        j = adjust_joint(ds.imu, ds.epochs, late, cfg, ds.frame, step3)
    msgs = " ".join(str(w.message) for w in caught)
    assert "outside the adjusted time range" in msgs and "no plane correspondences" in msgs
    assert j.lidar_report["n_features_outside_range"] == len(F) and len(j.association) == 0
    cal = j.to_report()["calibration"]
    np.testing.assert_allclose(cal["l_scanner_m"], cfg.extrinsics.l_scanner, atol=1e-9)
    np.testing.assert_allclose(cal["l_scanner_sigma_m"], cfg.extrinsics.l_scanner_sigma, rtol=1e-3)
    np.testing.assert_allclose(cal["boresight_sigma_deg"], cfg.extrinsics.boresight_sigma_deg, rtol=1e-3)
    # the trajectory is the GNSS/IMU one
    t = np.array([j.time_range_ns()[0] + 1_000_000_000])
    np.testing.assert_allclose(j.poses(t).p, step3.poses(t).p, atol=2e-3)


def test_variance_components_find_misstated_feature_sigmas(run: dict) -> None:
    """Features whose offsets are twice as good and whose tilts 1.6x worse than they claim: with
    lidar.adjustment.variance_components the rounds estimate both factors, the fit's whitened residuals
    come out near 1 and the default run reports the factors as 1."""
    ds, cfg = run["ds"], run["cfg"]
    F, _ = make_features(ds, run["M_true"], L_TRUE, seed=3, noise_scale=(0.5, 1.6))
    vcfg = replace(cfg, lidar={"adjustment.variance_components": True, "adjustment.reassociate_shift": 0.0})
    res = adjust_joint(ds.imu, ds.epochs, F, vcfg, ds.frame, run["step3"])
    f = res.lidar_report["variance_factors"]
    assert 0.35 < f["offset"] < 0.6 and 1.3 < f["tilt"] < 1.75, f  # below 0.5 and 1.6: the fit absorbs a part
    assert run["joint"].lidar_report["variance_factors"] == {"offset": 1.0, "tilt": 1.0}
    rounds = [r for r in res.outer if "variance_factors" in r]
    assert rounds and rounds[-1]["variance_factors"] == [f["offset"], f["tilt"]]


def test_joint_report_has_checks_and_the_observability_of_every_component(run: dict) -> None:
    rep = run["joint"].to_report()
    names = {c["check"]: c for c in rep["checks"]}
    assert names["joint.convergence"]["status"] == "pass"
    for comp in ("l_scanner.x", "l_scanner.y", "boresight.x", "boresight.y", "l_gnss.x", "imu_delay"):
        assert f"joint.prior.{comp}" in names
    assert "l_gnss.z" not in {f"{e['parameter']}.{e['axis']}" for e in rep["calibration"]["observability"]["parameters"]
                              if e.get("decided_in") is None}  # step 6 holds it at step 3's value
    cal = rep["calibration"]
    assert cal["l_scanner_observable"][:2] == [True, True] and cal["boresight_observable"][:2] == [True, True]
    assert len(cal["l_gnss_observable"]) == 3  # x, y from step 6, z from step 3
    assert {"joint.residuals.plane_offset", "joint.residuals.plane_tilt", "joint.residuals.gnss_none"} <= set(names)
    # the generator's feature noise is the claimed one: the normalized plane residuals are ~1
    assert 0.7 < names["joint.residuals.plane_offset"]["value"] < 1.3
    assert 0.7 < names["joint.residuals.plane_tilt"]["value"] < 1.3


@pytest.mark.slow  # fast loop: test_variance_components_find_misstated_feature_sigmas
def test_helmert_variance_components_find_misstated_feature_sigmas(run: dict) -> None:
    """The same misstated features with solver.variance_components: the Helmert factors account for
    the redundancy (the fit's share of the residuals), so the tilt factor comes out at 1.6 times the
    honest features' normalized RMS (0.85 in the default run: the generator's noise is a little below
    the features' claimed sigmas) and the final normalized tilt residuals at 1; the offsets, twice as
    good as they claim, keep their sigmas (the plane factors' lower bound 1: never below the
    features' own point noise) and their residual check says they are pessimistic."""
    ds, cfg = run["ds"], run["cfg"]
    ref = {c["check"]: c["value"] for c in run["joint"].to_report()["checks"] if "residuals.plane" in c["check"]}
    F, _ = make_features(ds, run["M_true"], L_TRUE, seed=3, noise_scale=(0.5, 1.6))
    vcfg = replace(cfg, lidar={"adjustment.reassociate_shift": 0.0}, solver={"variance_components": True})
    res = adjust_joint(ds.imu, ds.epochs, F, vcfg, ds.frame, run["step3"])
    rep = res.to_report()
    g = rep["variance_factors"]["groups"]
    assert rep["variance_factors"]["converged"]
    assert g["plane_offset"]["sigma_factor"] == pytest.approx(1.0), g
    assert g["plane_tilt"]["sigma_factor"] == pytest.approx(1.6 * ref["joint.residuals.plane_tilt"], rel=0.12), g
    assert 1.0 <= g["gnss_none"]["sigma_factor"] < 1.25, g
    after = {c["check"]: c["value"] for c in rep["checks"] if "residuals.plane" in c["check"]}
    assert 0.9 < after["joint.residuals.plane_tilt"] < 1.1, after
    assert after["joint.residuals.plane_offset"] < 0.65 * ref["joint.residuals.plane_offset"], after


def test_correlation_inflation_leaves_independent_features_alone(run: dict) -> None:
    """lidar.adjustment.correlation_inflation on features whose errors are independent (the generator
    draws each feature's noise on its own): the measured inflation is near 1, the rounds report it, and
    the calibration stays within 3 sigma of the truth with sigmas within 15 % of the default run's."""
    ds, cfg = run["ds"], run["cfg"]
    icfg = replace(cfg, lidar={"adjustment.correlation_inflation": True})
    res = adjust_joint(ds.imu, ds.epochs, run["F"], icfg, ds.frame, run["step3"])
    infl = res.lidar_report["correlation_inflation"]
    assert 1.0 <= infl["offset"] < 1.3 and 1.0 <= infl["tilt"] < 1.3, infl
    assert run["joint"].lidar_report["correlation_inflation"] == {"offset": 1.0, "tilt": 1.0}
    assert [r["correlation_inflation"] for r in res.outer if "correlation_inflation" in r] == [
        [infl["offset"], infl["tilt"]]]
    cal, cal0 = res.to_report()["calibration"], run["joint"].to_report()["calibration"]
    s_l, s_b = np.array(cal["l_scanner_sigma_m"]), np.radians(np.array(cal["boresight_sigma_deg"]))
    assert np.all(np.abs(res.l_scanner - L_TRUE) < 3 * s_l)
    assert np.all(np.abs(so3.log(run["M_true"].T @ res.boresight)) < 3 * s_b)
    np.testing.assert_allclose(s_l, cal0["l_scanner_sigma_m"], rtol=0.15)
