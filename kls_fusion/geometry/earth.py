"""Earth model for a local ENU map frame: normal gravity (Somigliana), gravity direction, Earth rate.

All functions are vectorized; positions are map ENU metres relative to the origin
(lat0, lon0, h0) in degrees/metres.  See MATH.md, "Strapdown model in a local ENU frame".
"""
from __future__ import annotations

import numpy as np

A_WGS84 = 6378137.0
F_WGS84 = 1.0 / 298.257223563
E2_WGS84 = F_WGS84 * (2.0 - F_WGS84)
OMEGA_EARTH = 7.292115e-5  # rad/s
_M = 0.00344978600308


def normal_gravity(lat_rad: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Magnitude of normal gravity (m/s^2) at geodetic latitude (rad) and ellipsoidal height (m)."""
    s2 = np.sin(lat_rad) ** 2
    g0 = 9.7803253359 * (1.0 + 0.00193185265241 * s2) / np.sqrt(1.0 - 0.00669437999013 * s2)
    h = np.asarray(h, dtype=float)
    out: np.ndarray = g0 * (
        1.0 - 2.0 * h / A_WGS84 * (1.0 + F_WGS84 + _M - 2.0 * F_WGS84 * s2) + 3.0 * h * h / A_WGS84**2
    )
    return out


def radii(lat_rad: float) -> tuple[float, float]:
    """Meridian (M) and prime-vertical (N) radii of curvature (m) at latitude."""
    s2 = np.sin(lat_rad) ** 2
    w = np.sqrt(1.0 - E2_WGS84 * s2)
    return A_WGS84 * (1.0 - E2_WGS84) / w**3, A_WGS84 / w


def earth_rate_enu(lat0_rad: float) -> np.ndarray:
    """Earth rotation rate (3,) rad/s expressed in the ENU frame at latitude lat0."""
    out: np.ndarray = OMEGA_EARTH * np.array([0.0, np.cos(lat0_rad), np.sin(lat0_rad)])
    return out


def gravity_enu(p_map: np.ndarray, origin_lla: np.ndarray) -> np.ndarray:
    """Gravity vectors (n, 3) m/s^2 in the map ENU frame at map positions p_map (n, 3).

    Magnitude: normal gravity at the point's latitude and height; direction: minus the
    ellipsoid normal at the point (which tilts by about 1e-5 rad per 60 m), rotated into
    the map frame at the origin.  Accurate to well below 1e-6 m/s^2 over a few km.
    """
    p = np.atleast_2d(np.asarray(p_map, dtype=float))
    lat0 = np.radians(origin_lla[0])
    h0 = float(origin_lla[2])
    M, N = radii(lat0)
    dlat = p[:, 1] / (M + h0)  # north displacement -> latitude change
    dlon = p[:, 0] / ((N + h0) * np.cos(lat0))
    # height above ellipsoid: map up plus the drop of the tangent plane (curvature)
    h = h0 + p[:, 2] + 0.5 * (p[:, 0] ** 2 / (N + h0) + p[:, 1] ** 2 / (M + h0))
    g = normal_gravity(lat0 + dlat, h)
    # the ellipsoid normal at the point expressed in the origin's ENU frame (small angles)
    up = np.stack([dlon * np.cos(lat0), dlat, np.ones_like(dlat)], axis=1)
    # exact: rotate by the latitude/longitude difference
    clat, slat = np.cos(lat0 + dlat), np.sin(lat0 + dlat)
    up_ecef = np.stack([clat * np.cos(dlon), clat * np.sin(dlon), slat], axis=1)
    # ECEF (with lon0 = 0) -> ENU at origin
    sl0, cl0 = np.sin(lat0), np.cos(lat0)
    up[:, 0] = up_ecef[:, 1]
    up[:, 1] = -sl0 * up_ecef[:, 0] + cl0 * up_ecef[:, 2]
    up[:, 2] = cl0 * up_ecef[:, 0] + sl0 * up_ecef[:, 2]
    out: np.ndarray = -g[:, None] * up
    return out


def specific_force(
    R_map_imu: np.ndarray, v: np.ndarray, a: np.ndarray, g: np.ndarray, w_ie: np.ndarray
) -> np.ndarray:
    """f = R^T (a + 2 w_ie x v - g) in imu axes; R (n,3,3), v, a, g (n,3), w_ie (3,)."""
    rhs = a + 2.0 * np.cross(w_ie, v) - g
    out: np.ndarray = np.einsum("nji,nj->ni", R_map_imu, rhs)
    return out


def angular_rate(R_map_imu: np.ndarray, omega_body: np.ndarray, w_ie: np.ndarray) -> np.ndarray:
    """omega = omega_body + R^T w_ie in imu axes (rad/s); R (n,3,3), omega_body (n,3)."""
    out: np.ndarray = omega_body + np.einsum("nji,j->ni", R_map_imu, w_ie)
    return out


def ideal_imu(
    R_map_imu: np.ndarray, p_map: np.ndarray, v: np.ndarray, a: np.ndarray, omega_body: np.ndarray,
    origin_lla: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Error-free IMU readings of a known motion: (angular rate (n, 3) rad/s, specific force (n, 3) m/s^2)
    in imu axes.

    R_map_imu (n, 3, 3), position p_map, velocity v, acceleration a (n, 3) in the map ENU frame,
    omega_body (n, 3) the imu's rate relative to the map in imu axes; origin_lla (lat deg, lon deg,
    h m) of the map.  Normal gravity at the point and Earth rate (MATH.md, "Strapdown model"):
    ``omega = omega_body + R^T w_ie``, ``f = R^T (a + 2 w_ie x v - g(p))``.  The one IMU
    measurement model of the simulators and the analytic test runs.
    """
    origin = np.asarray(origin_lla, dtype=float)
    w_ie = earth_rate_enu(float(np.radians(origin[0])))
    g = gravity_enu(p_map, origin)
    return angular_rate(R_map_imu, omega_body, w_ie), specific_force(R_map_imu, v, a, g, w_ie)
