"""Earth model against published values: Somigliana normal gravity (GRS80 / WGS84), its height
reduction, the radii of curvature, the Earth rate and the gravity direction in a local ENU frame."""
from __future__ import annotations

import numpy as np
import pytest

from kls_fusion.geometry import earth


def test_normal_gravity_at_equator_and_poles() -> None:
    # WGS84 (NIMA TR8350.2): gamma_e = 9.7803253359, gamma_p = 9.8321849378 m/s^2
    g = earth.normal_gravity(np.radians([0.0, 90.0, -90.0]), np.zeros(3))
    np.testing.assert_allclose(g, [9.7803253359, 9.8321849378, 9.8321849378], atol=1e-9)


def test_normal_gravity_at_mid_latitude_and_its_free_air_gradient() -> None:
    lat = np.radians(45.0)
    # the series expansion of Somigliana's formula (Moritz, Geodetic Reference System 1980) at 45 deg
    s2 = 0.5
    series = 9.7803253359 * (1 + 0.0052790414 * s2 + 0.0000232718 * s2**2 + 0.0000001262 * s2**3 + 7e-10 * s2**4)
    assert earth.normal_gravity(lat, 0.0) == pytest.approx(series, abs=2e-8)
    # free-air gradient about -0.3086 mGal/m near the surface
    dg = (earth.normal_gravity(lat, 100.0) - earth.normal_gravity(lat, 0.0)) / 100.0
    assert dg == pytest.approx(-3.086e-6, rel=3e-3)


def test_radii_of_curvature() -> None:
    M, N = earth.radii(0.0)
    assert N == pytest.approx(earth.A_WGS84, abs=1e-6)
    assert M == pytest.approx(earth.A_WGS84 * (1 - earth.E2_WGS84), abs=1e-6)
    Mp, Np = earth.radii(np.pi / 2)
    assert Mp == pytest.approx(Np, rel=1e-12)  # at the pole both equal a / sqrt(1 - e^2)
    assert Np == pytest.approx(earth.A_WGS84 / np.sqrt(1 - earth.E2_WGS84), rel=1e-12)


def test_earth_rate_in_enu() -> None:
    w = earth.earth_rate_enu(np.radians(48.0))
    assert np.linalg.norm(w) == pytest.approx(7.292115e-5, rel=1e-12)
    assert w[0] == 0.0
    assert np.degrees(np.arctan2(w[2], w[1])) == pytest.approx(48.0, abs=1e-12)


def test_gravity_enu_at_the_origin_and_its_tilt_away_from_it() -> None:
    origin = np.array([48.0, 11.0, 500.0])
    g = earth.gravity_enu(np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 100.0], [1000.0, 0.0, 0.0], [0.0, 1000.0, 0.0]]),
                          origin)
    g0 = earth.normal_gravity(np.radians(48.0), 500.0)
    np.testing.assert_allclose(g[0], [0.0, 0.0, -g0], atol=1e-12)
    assert -g[1, 2] < -g[0, 2]  # weaker higher up
    # 1 km east / north the ellipsoid normal tilts by about 1000 m / R away from the origin's, so
    # gravity gains a component back towards the origin
    M, N = earth.radii(np.radians(48.0))
    assert -g[2, 0] / -g[2, 2] == pytest.approx(1000.0 / (N + 500.0), rel=1e-3)
    assert -g[3, 1] / -g[3, 2] == pytest.approx(1000.0 / (M + 500.0), rel=1e-2)


def test_specific_force_of_a_level_imu_at_rest_reads_plus_g_on_z() -> None:
    g = earth.gravity_enu(np.zeros((1, 3)), np.array([48.0, 11.0, 500.0]))
    f = earth.specific_force(np.eye(3)[None], np.zeros((1, 3)), np.zeros((1, 3)), g, np.zeros(3))
    np.testing.assert_allclose(f[0], [0.0, 0.0, -g[0, 2]], atol=1e-12)
    w = earth.earth_rate_enu(np.radians(48.0))
    omega = earth.angular_rate(np.eye(3)[None], np.zeros((1, 3)), w)
    np.testing.assert_allclose(omega[0], w, atol=1e-18)
