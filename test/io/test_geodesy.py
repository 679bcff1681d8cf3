"""Geodesy: lla <-> map ENU <-> EPSG:25832 round trips and known points from closed-form formulas."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import quad

from kls_fusion.errors import ConfigError
from kls_fusion.geometry.local_frame import LocalFrame

A = 6378137.0
F_WGS84 = 1 / 298.257223563
F_GRS80 = 1 / 298.257222101
ORIGIN = [48.1500, 11.5700, 520.0]  # Munich, UTM zone 32


def _ecef(lat_deg: np.ndarray, lon_deg: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Closed-form geodetic -> ECEF on WGS84 (independent of pyproj)."""
    e2 = F_WGS84 * (2 - F_WGS84)
    lat, lon = np.radians(lat_deg), np.radians(lon_deg)
    n = A / np.sqrt(1 - e2 * np.sin(lat) ** 2)
    return np.stack([(n + h) * np.cos(lat) * np.cos(lon), (n + h) * np.cos(lat) * np.sin(lon),
                     (n * (1 - e2) + h) * np.sin(lat)], axis=-1)


@pytest.fixture(scope="module")
def frame() -> LocalFrame:
    return LocalFrame(ORIGIN)


@pytest.fixture(scope="module")
def enu_points() -> np.ndarray:
    rng = np.random.default_rng(7)
    pts = np.c_[rng.uniform(-5000, 5000, (400, 2)), rng.uniform(-200, 300, 400)]
    return np.vstack([pts, [[5000, 5000, 0], [-5000, -5000, 0], [0, 0, 0]]])


def test_enu_lla_roundtrip_mm(frame: LocalFrame, enu_points: np.ndarray) -> None:
    back = frame.lla_to_enu(frame.enu_to_lla(enu_points))
    assert np.abs(back - enu_points).max() < 1e-3


def test_enu_crs_roundtrip_mm(frame: LocalFrame, enu_points: np.ndarray) -> None:
    xyh = frame.enu_to_crs(enu_points, 25832)
    assert np.abs(frame.crs_to_enu(xyh, 25832) - enu_points).max() < 1e-3
    # heights stay ellipsoidal: a pure-up offset changes h by about the same amount
    assert np.abs(xyh[:, 2] - (ORIGIN[2] + enu_points[:, 2])).max() < 5.0


def test_known_enu_points_against_closed_form(frame: LocalFrame) -> None:
    np.testing.assert_allclose(frame.lla_to_enu(np.array([ORIGIN])), [[0, 0, 0]], atol=1e-6)
    np.testing.assert_allclose(frame.lla_to_enu(np.array([[ORIGIN[0], ORIGIN[1], ORIGIN[2] + 100.0]])),
                               [[0, 0, 100.0]], atol=1e-6)
    lat, lon, h = np.array([48.16, 48.13, 48.2]), np.array([11.57, 11.60, 11.50]), np.array([520.0, 600.0, 400.0])
    lat0, lon0 = np.radians(ORIGIN[0]), np.radians(ORIGIN[1])
    rot = np.array([[-np.sin(lon0), np.cos(lon0), 0],
                    [-np.sin(lat0) * np.cos(lon0), -np.sin(lat0) * np.sin(lon0), np.cos(lat0)],
                    [np.cos(lat0) * np.cos(lon0), np.cos(lat0) * np.sin(lon0), np.sin(lat0)]])
    expect = (_ecef(lat, lon, h) - _ecef(np.array(ORIGIN[0]), np.array(ORIGIN[1]), np.array(ORIGIN[2]))) @ rot.T
    np.testing.assert_allclose(frame.lla_to_enu(np.c_[lat, lon, h]), expect, atol=1e-6)
    assert abs(expect[0, 0]) < 1e-6 and 1100 < expect[0, 1] < 1115  # 0.01 deg north is ~1.11 km


def test_utm_on_central_meridian_is_the_meridian_arc() -> None:
    """On 9 deg E (zone 32's central meridian): easting 500 km, northing 0.9996 x meridian arc (GRS80)."""
    lat = 48.0
    e2 = F_GRS80 * (2 - F_GRS80)
    arc, _ = quad(lambda p: A * (1 - e2) / (1 - e2 * np.sin(p) ** 2) ** 1.5, 0.0, np.radians(lat))
    frame = LocalFrame([lat, 9.0, 0.0])
    xyh = frame.enu_to_crs(np.zeros((1, 3)), 25832)[0]
    assert abs(xyh[0] - 500000.0) < 1e-3
    assert abs(xyh[1] - 0.9996 * arc) < 1e-3
    assert abs(xyh[2]) < 1e-6
    assert abs(frame.meridian_convergence(25832)) < 1e-9


def test_meridian_convergence(frame: LocalFrame) -> None:
    approx = np.radians(ORIGIN[1] - 9.0) * np.sin(np.radians(ORIGIN[0]))  # first-order formula
    assert frame.meridian_convergence(25832) == pytest.approx(approx, rel=2e-3)


def test_bad_crs_and_origin(frame: LocalFrame) -> None:
    with pytest.raises(ConfigError, match="not a projected CRS"):
        frame.enu_to_crs(np.zeros((1, 3)), 4326)
    with pytest.raises(ConfigError, match="EPSG:999999"):
        frame.enu_to_crs(np.zeros((1, 3)), 999999)
    for bad in ([91.0, 0.0, 0.0], [48.0, 11.0], [np.nan, 1.0, 2.0]):
        with pytest.raises(ConfigError, match="origin_lla"):
            LocalFrame(bad)
