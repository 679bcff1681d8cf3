"""GTSAM Pose3 covariance <-> ROS PoseWithCovariance, checked by sampling through gtsam's retract."""
from __future__ import annotations

import gtsam
import numpy as np
import pytest

from kls_fusion.geometry import so3
from kls_fusion.live.covariance import pose3_cov_to_ros, propagate_pose_cov, ros_cov_to_pose3


def _random_cov(rng: np.random.Generator, n: int) -> np.ndarray:
    A = rng.normal(size=(n, n)) * np.array([0.02, 0.03, 0.05, 0.2, 0.1, 0.3, 0.1, 0.2, 0.05][:n])
    return A @ A.T + 1e-6 * np.eye(n)


@pytest.mark.parametrize("seed", [0, 1])
def test_pose3_to_ros_matches_sampled_perturbations(seed: int) -> None:
    rng = np.random.default_rng(seed)
    R = so3.exp(rng.normal(size=3))
    T = gtsam.Pose3(gtsam.Rot3(R), rng.normal(size=3) * 10)
    # small rotations (first-order regime of the conversion), correlated rotation/translation
    Bm = rng.normal(size=(6, 6))
    C = Bm @ Bm.T + 6.0 * np.eye(6)
    d = np.array([0.004, 0.006, 0.01, 0.05, 0.1, 0.2]) / np.sqrt(np.diag(C))
    cov_g = C * np.outer(d, d)
    xi = rng.multivariate_normal(np.zeros(6), cov_g, size=10000)
    # samples T Exp(xi) -> ROS errors: position in map, rotation about fixed map axes
    samples = [T.retract(x) for x in xi]
    err = np.empty((xi.shape[0], 6))
    err[:, 0:3] = np.array([Ti.translation() for Ti in samples]) - T.translation()
    err[:, 3:6] = so3.log(np.array([Ti.rotation().matrix() for Ti in samples]) @ R.T)
    sample = np.cov(err.T)
    ros = pose3_cov_to_ros(R, cov_g)
    # whitened by the predicted covariance the sample covariance is the identity (10000 samples)
    W = np.linalg.inv(np.linalg.cholesky(ros))
    assert np.max(np.abs(W @ sample @ W.T - np.eye(6))) < 0.07
    # the naive reading (GTSAM order taken as ROS order) is far off
    Wn = np.linalg.inv(np.linalg.cholesky(cov_g))
    assert np.max(np.abs(Wn @ sample @ Wn.T - np.eye(6))) > 1.0
    # position and rotation blocks really are swapped: rotation variance sits at 3:6
    assert np.allclose(np.trace(ros[3:6, 3:6]), np.trace(cov_g[0:3, 0:3]))


def test_round_trip_and_identity_rotation_permutation() -> None:
    rng = np.random.default_rng(5)
    R = so3.exp(np.array([0.3, -1.2, 2.0]))
    cov = _random_cov(rng, 6)
    assert np.allclose(ros_cov_to_pose3(R, pose3_cov_to_ros(R, cov)), cov)
    ros = pose3_cov_to_ros(np.eye(3), cov)
    assert np.allclose(ros[0:3, 0:3], cov[3:6, 3:6]) and np.allclose(ros[3:6, 3:6], cov[0:3, 0:3])


def test_propagation_matches_navstate_prediction_jacobian() -> None:
    """propagate_pose_cov's keyframe Jacobian equals the numerical one of NavState prediction."""
    rng = np.random.default_rng(3)
    params = gtsam.PreintegrationCombinedParams.MakeSharedU(9.81)
    params.setAccelerometerCovariance(1e-6 * np.eye(3))
    params.setGyroscopeCovariance(1e-8 * np.eye(3))
    params.setIntegrationCovariance(1e-10 * np.eye(3))
    bias = gtsam.imuBias.ConstantBias()
    pim = gtsam.PreintegratedCombinedMeasurements(params, bias)
    for _ in range(60):
        pim.integrateMeasurement(np.array([0.5, -0.3, 9.9]), np.array([0.05, -0.02, 2.6]), 0.0025)
    R_k = so3.exp(np.array([0.05, -0.1, 1.0]))
    pose = gtsam.Pose3(gtsam.Rot3(R_k), np.array([3.0, 4.0, 1.0]))
    vel = np.array([8.0, -2.0, 0.3])
    nav = pim.predict(gtsam.NavState(pose, vel), bias)
    R_t = nav.attitude().matrix()

    def ros_error(d: np.ndarray) -> np.ndarray:
        p2 = pose.retract(d[0:6])
        n2 = pim.predict(gtsam.NavState(p2, vel + d[6:9]), bias)
        e = np.empty(6)
        e[0:3] = n2.position() - nav.position()
        e[3:6] = so3.log(n2.attitude().matrix() @ R_t.T)
        return e

    J = np.stack([(ros_error(h) - ros_error(-h)) / 2e-6 for h in np.eye(9) * 1e-6], axis=1)
    cov_pose = _random_cov(rng, 6)
    cov_vel = _random_cov(rng, 3)
    S = np.zeros((9, 9))
    S[:6, :6], S[6:, 6:] = cov_pose, cov_vel
    zero_pre = np.zeros((15, 15))
    got = propagate_pose_cov(R_k, R_t, pim.deltaPij(), pim.deltaTij(), cov_pose, cov_vel, zero_pre)
    assert np.allclose(got, J @ S @ J.T, rtol=1e-4, atol=1e-10)
    # the preintegration noise adds on top, positive semi-definite
    with_pre = propagate_pose_cov(R_k, R_t, pim.deltaPij(), pim.deltaTij(), cov_pose, cov_vel, pim.preintMeasCov())
    assert np.all(np.linalg.eigvalsh(with_pre - got) > -1e-15)
