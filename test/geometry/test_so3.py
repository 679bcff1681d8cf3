"""SO(3) maps against their definitions: exp / log round trips (also near 0 and pi), the Jacobians
against central differences, quaternion and Euler conversions against each other."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from kls_fusion.estimation.residuals.numdiff import numerical_jacobian, so3_local
from kls_fusion.geometry import so3

finite = st.floats(-1.0, 1.0, allow_nan=False)
axes = st.tuples(finite, finite, finite).filter(lambda v: np.linalg.norm(v) > 1e-3)


def _rotvec(axis: tuple[float, float, float], angle: float) -> np.ndarray:
    a = np.asarray(axis, dtype=float)
    return a / np.linalg.norm(a) * angle


@settings(max_examples=200, deadline=None)
@given(axis=axes, angle=st.floats(0.0, np.pi - 1e-6))
def test_log_inverts_exp_over_the_whole_angle_range(axis: tuple[float, float, float], angle: float) -> None:
    phi = _rotvec(axis, angle)
    R = so3.exp(phi)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(so3.exp(so3.log(R)), R, atol=1e-9)
    if angle < np.pi - 1e-3:  # below pi the rotation vector itself is unique
        np.testing.assert_allclose(so3.log(R), phi, atol=1e-9)


@pytest.mark.parametrize("eps", [0.0, 1e-12, 1e-9, 1e-6, 1e-4])
def test_log_near_pi_returns_an_angle_of_pi_and_the_axis_up_to_sign(eps: float) -> None:
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    R = so3.exp(axis * (np.pi - eps))
    phi = so3.log(R)
    assert np.linalg.norm(phi) == pytest.approx(np.pi - eps, abs=1e-7)
    assert abs(abs(phi @ axis) / np.linalg.norm(phi) - 1.0) < 1e-9
    np.testing.assert_allclose(so3.exp(phi), R, atol=1e-9)


@pytest.mark.parametrize("angle", [0.0, 1e-9, 1e-5, 1e-3, 0.5, 2.0, 3.0])
def test_small_angle_branches_are_continuous(angle: float) -> None:
    phi = np.array([0.6, -0.48, 0.64]) * angle
    R = so3.exp(phi)
    # Rodrigues in closed form where it is well conditioned, the identity plus hat at 0
    t = np.linalg.norm(phi)
    K = so3.hat(phi)
    expected = np.eye(3) + K if t < 1e-6 else np.eye(3) + np.sin(t) / t * K + (1 - np.cos(t)) / t**2 * K @ K
    np.testing.assert_allclose(R, expected, atol=1e-12)
    np.testing.assert_allclose(so3.log(R), phi, atol=1e-12)


@settings(max_examples=50, deadline=None)
@given(axis=axes, angle=st.floats(0.0, 3.0))
def test_right_jacobian_matches_central_differences(axis: tuple[float, float, float], angle: float) -> None:
    phi = _rotvec(axis, angle)
    R0 = so3.exp(phi)
    # Exp(phi + d) = Exp(phi) Exp(Jr d): d local / d d of Exp(phi + d) relative to R0 is Jr
    J = numerical_jacobian(lambda p: so3.exp(p), phi, local=lambda _y0, y: so3_local(R0, y))
    np.testing.assert_allclose(so3.right_jacobian(phi), J, atol=1e-7)
    np.testing.assert_allclose(so3.right_jacobian_inv(phi) @ so3.right_jacobian(phi), np.eye(3), atol=1e-9)
    Jl = numerical_jacobian(lambda p: so3.exp(p), phi,
                            local=lambda _y0, y: so3.log(y @ R0.T).reshape(-1))
    np.testing.assert_allclose(so3.left_jacobian(phi), Jl, atol=1e-7)


def test_hat_is_the_cross_product_and_vee_its_inverse() -> None:
    rng = np.random.default_rng(3)
    a, b = rng.normal(size=(2, 50, 3))
    np.testing.assert_allclose(np.einsum("nij,nj->ni", so3.hat(a), b), np.cross(a, b), atol=1e-14)
    np.testing.assert_allclose(so3.vee(so3.hat(a)), a, atol=1e-15)


def test_quaternions_agree_with_matrices_and_rotation_vectors() -> None:
    rng = np.random.default_rng(5)
    phi = rng.normal(size=(200, 3))
    phi *= (rng.uniform(0, np.pi, 200) / np.linalg.norm(phi, axis=1))[:, None]
    q = so3.rotvec_to_quat(phi)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-14)
    R = so3.exp(phi)
    np.testing.assert_allclose(so3.quat_to_matrix(q), R, atol=1e-12)
    np.testing.assert_allclose(so3.matrix_to_quat(R), so3.quat_normalize(q), atol=1e-12)
    np.testing.assert_allclose(so3.quat_to_rotvec(q), phi, atol=1e-9)
    # the product of quaternions is the product of matrices; the conjugate the inverse
    q2 = q[::-1]
    np.testing.assert_allclose(so3.quat_to_matrix(so3.quat_multiply(q, q2)), R @ R[::-1], atol=1e-12)
    np.testing.assert_allclose(so3.quat_multiply(q, so3.quat_conjugate(q))[:, 3], 1.0, atol=1e-14)


def test_slerp_moves_along_the_geodesic_at_constant_rate() -> None:
    q0 = so3.rotvec_to_quat(np.array([0.1, 0.2, -0.3]))
    q1 = so3.rotvec_to_quat(np.array([-0.4, 0.5, 1.2]))
    s = np.linspace(0.0, 1.0, 11)
    qs = so3.quat_slerp(np.broadcast_to(q0, (11, 4)), np.broadcast_to(q1, (11, 4)), s)
    steps = so3.quat_to_rotvec(so3.quat_multiply(so3.quat_conjugate(qs[:-1]), qs[1:]))
    np.testing.assert_allclose(np.linalg.norm(steps, axis=1), np.linalg.norm(steps[0]), rtol=1e-9)
    np.testing.assert_allclose(so3.quat_to_matrix(qs[-1]), so3.quat_to_matrix(q1), atol=1e-12)
    # the short way round: -q1 is the same rotation and gives the same path
    qn = so3.quat_slerp(np.broadcast_to(q0, (11, 4)), -np.broadcast_to(q1, (11, 4)), s)
    np.testing.assert_allclose(so3.quat_to_matrix(qn), so3.quat_to_matrix(qs), atol=1e-12)


def test_euler_zyx_round_trip_and_axis_order() -> None:
    rng = np.random.default_rng(7)
    roll, yaw = rng.uniform(-np.pi, np.pi, (2, 100))
    pitch = rng.uniform(-1.5, 1.5, 100)
    R = so3.euler_zyx_to_matrix(roll, pitch, yaw)
    np.testing.assert_allclose(np.stack(so3.matrix_to_euler_zyx(R)), np.stack([roll, pitch, yaw]), atol=1e-10)
    ex, ey, ez = np.eye(3)
    expected = so3.exp(ez * yaw[0]) @ so3.exp(ey * pitch[0]) @ so3.exp(ex * roll[0])
    np.testing.assert_allclose(R[0], expected, atol=1e-12)


def test_one_rotation_gives_the_batched_result() -> None:
    """exp and matrix_to_quat of a single rotation (scalar arithmetic) equal the batched maps, also
    near 0 and pi and at each of the four cases of the quaternion extraction."""
    rng = np.random.default_rng(3)
    unit = rng.normal(size=(400, 3))
    unit /= np.linalg.norm(unit, axis=1, keepdims=True)
    angles = np.concatenate([rng.uniform(0.0, np.pi, 360), [0.0, 1e-9, 1e-5, 1e-4, np.pi - 1e-9, np.pi] * 6, [2.0] * 4])
    phi = unit * angles[:, None]
    phi[-3:] = np.diag([np.pi, np.pi, np.pi])  # x, y, z largest on the diagonal
    R = so3.exp(phi)
    q = so3.matrix_to_quat(R)
    for i in range(len(phi)):
        np.testing.assert_allclose(so3.exp(phi[i]), R[i], rtol=0, atol=1e-15)
        np.testing.assert_allclose(so3.matrix_to_quat(R[i]), q[i], rtol=0, atol=1e-15)
    assert so3.matrix_to_quat(R[0]).shape == (4,) and so3.exp(phi[0]).shape == (3, 3)
