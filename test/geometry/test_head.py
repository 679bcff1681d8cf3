"""The head model (kls_fusion.geometry.head) against an independent construction of the simulator's
kinematics, round trips, the scanner-axes notation and the analytic Jacobian against numerical
differentiation."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from kls_fusion.estimation.residuals.numdiff import numerical_jacobian
from kls_fusion.geometry import so3
from kls_fusion.geometry.head import HeadModel, rz, scanner_axes_matrix, split_boresight


def _random_rotations(rng: np.random.Generator, n: int) -> np.ndarray:
    return so3.exp(rng.normal(size=(n, 3)))


def test_base_pose_recovers_the_simulated_base() -> None:
    # simulator convention (sim/trajectory.py): R_map_imu = R_map_base Rz(theta) R_head_imu, with the
    # tilt a rotation by `tilt` about the head-frame horizontal axis at azimuth `az`
    rng = np.random.default_rng(3)
    n = 50
    tilt, az = math.radians(0.4), math.radians(130.0)
    R_head_imu = so3.exp(tilt * np.array([math.cos(az), math.sin(az), 0.0]))
    offset = math.radians(0.7)
    enc = rng.uniform(-math.pi, math.pi, n)
    theta = -enc + offset  # an encoder counting the other way
    R_map_base = _random_rotations(rng, n)
    R_map_imu = R_map_base @ rz(theta) @ R_head_imu
    l_base_imu = np.array([0.05, -0.02, 0.3])
    p_map_base = rng.normal(size=(n, 3)) * 10
    p_map_imu = p_map_base + R_map_imu @ l_base_imu
    head = HeadModel(tilt=tilt * np.array([math.cos(az), math.sin(az)]), encoder_offset=offset,
                     encoder_sense=-1, l_base_imu=l_base_imu)
    R, p = head.base_from_imu(R_map_imu, p_map_imu, enc)
    np.testing.assert_allclose(R, R_map_base, atol=1e-12)
    np.testing.assert_allclose(p, p_map_base, atol=1e-12)
    np.testing.assert_allclose(head.R_head_imu @ head.axis_imu, [0, 0, 1], atol=1e-15)
    # first-order axis: (-tilt_y, tilt_x, 1)
    np.testing.assert_allclose(head.axis_imu[:2], [-head.tilt[1], head.tilt[0]], atol=1e-6)


def test_base_link_round_trip_and_static_base_rate() -> None:
    rng = np.random.default_rng(4)
    n = 40
    head = HeadModel(tilt=np.array([0.003, -0.006]), encoder_offset=0.01, l_base_imu=np.array([0.0, 0.04, 0.25]),
                     R_base_link_base=so3.exp(np.array([0.0, 0.0, math.pi / 2])),
                     t_base_link_base=np.array([0.6, 0.0, 1.75]))
    enc = rng.uniform(-3, 3, n)
    R_bl, p_bl = _random_rotations(rng, n), rng.normal(size=(n, 3))
    R_imu, p_imu = head.imu_from_base_link(R_bl, p_bl, enc)
    R2, p2 = head.base_link_from_imu(R_imu, p_imu, enc)
    np.testing.assert_allclose(R2, R_bl, atol=1e-12)
    np.testing.assert_allclose(p2, p_bl, atol=1e-12)
    # a static base: the imu turns only about the axis at the encoder rate
    rate = rng.uniform(-2.6, 2.6, n)
    omega_imu = np.einsum("nji,nj->ni", head.R_base_imu(enc), rate[:, None] * np.array([0.0, 0.0, 1.0]))
    np.testing.assert_allclose(head.base_rate(omega_imu, rate, enc), 0.0, atol=1e-14)


def test_base_rate_jacobian_matches_numerical_differentiation() -> None:
    rng = np.random.default_rng(5)
    n = 6
    enc, w = rng.uniform(-3, 3, n), rng.normal(size=(n, 3))
    base = HeadModel(tilt=np.array([0.02, -0.01]), encoder_offset=0.3)

    def f(x: np.ndarray) -> np.ndarray:
        h = HeadModel(tilt=x[:2], encoder_offset=float(x[2]))
        out: np.ndarray = h.base_rate(w, np.zeros(n), enc).ravel()
        return out

    J_num = numerical_jacobian(f, np.array([0.02, -0.01, 0.3]))
    J = base.base_rate_jacobian(w, enc).reshape(3 * n, 3)
    np.testing.assert_allclose(J, J_num, atol=1e-8)


def test_scanner_axes_notation() -> None:
    np.testing.assert_array_equal(scanner_axes_matrix("x,y,z"), np.eye(3))
    M = scanner_axes_matrix("y,-x,z")  # scanner x along imu y: turned +90 deg about z
    np.testing.assert_allclose(M, so3.exp(np.array([0.0, 0.0, math.pi / 2])), atol=1e-15)
    np.testing.assert_allclose(scanner_axes_matrix(["-x", "-y", "z"]), np.diag([-1.0, -1.0, 1.0]))
    for bad, what in [("x,x,z", "twice"), ("x,y,-z", "left-handed"), ("x,y", "three"), ("x,y,w", "one of")]:
        with pytest.raises(ValueError, match=what):
            scanner_axes_matrix(bad)


_NOMINAL_RPY = [(0, 0, 0), (0, 0, 90), (0, 0, -90), (0, 0, 180), (90, 0, 0), (-90, 0, 90), (180, 0, 90),
                (0, 90, 0), (0, -90, 0), (90, 90, 0)]


@settings(max_examples=60, deadline=None)
@given(st.sampled_from(_NOMINAL_RPY), st.lists(st.floats(-3.0, 3.0), min_size=3, max_size=3))
def test_split_boresight_separates_the_axes_from_the_small_angles(nominal: tuple[int, int, int],
                                                                   small: list[float]) -> None:
    """A mounting written as one rotation (nominal multiples of 90 deg plus a small boresight) splits into
    the signed axis permutation of the nominal and small angles that rebuild the same rotation."""
    rpy = np.array(nominal, dtype=float) + np.array(small)
    R = so3.euler_zyx_to_matrix(*np.radians(rpy))
    A_nom = np.round(so3.euler_zyx_to_matrix(*np.radians(np.array(nominal, dtype=float))))
    A, rest = split_boresight(list(rpy))
    np.testing.assert_array_equal(A, A_nom)
    assert np.all(np.abs(rest) < 10.0)
    np.testing.assert_allclose(A @ so3.euler_zyx_to_matrix(*np.radians(rest)), R, atol=1e-12)


def test_head_model_refuses_a_bad_sense() -> None:
    with pytest.raises(ValueError, match="sense"):
        HeadModel(encoder_sense=0)
