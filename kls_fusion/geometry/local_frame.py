"""WGS84 geodetic <-> local ENU map frame <-> projected CRS, via pyproj.

``LocalFrame(origin_lla)`` converts between geodetic coordinates (lat deg, lon deg,
ellipsoidal height m) and the map ENU frame (metres) at that origin, exactly (through
ECEF, no flat-earth approximation).  ``to_crs``/``from_crs`` go from map ENU to a
projected CRS given by an EPSG code (e.g. 25832 for ETRS89 / UTM 32N) and back.
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np

from kls_fusion.errors import ConfigError


@lru_cache(maxsize=8)
def _transformer(src: str, dst: str):  # type: ignore[no-untyped-def]
    from pyproj import Transformer

    return Transformer.from_crs(src, dst, always_xy=True)


def lla_to_ecef(lla: np.ndarray) -> np.ndarray:
    """(n, 3) lat deg, lon deg, h m -> (n, 3) ECEF m (WGS84)."""
    lla = np.atleast_2d(np.asarray(lla, dtype=float))
    x, y, z = _transformer("EPSG:4979", "EPSG:4978").transform(lla[:, 1], lla[:, 0], lla[:, 2])
    return np.stack([x, y, z], axis=1)


def ecef_to_lla(xyz: np.ndarray) -> np.ndarray:
    """(n, 3) ECEF m -> (n, 3) lat deg, lon deg, h m (WGS84)."""
    xyz = np.atleast_2d(np.asarray(xyz, dtype=float))
    lon, lat, h = _transformer("EPSG:4978", "EPSG:4979").transform(xyz[:, 0], xyz[:, 1], xyz[:, 2])
    return np.stack([lat, lon, h], axis=1)


def enu_rotation(lat_deg: float, lon_deg: float) -> np.ndarray:
    """R (3, 3) with rows e, n, u in ECEF: x_enu = R (x_ecef - x0)."""
    lat, lon = np.radians(lat_deg), np.radians(lon_deg)
    sl, cl, so, co = np.sin(lat), np.cos(lat), np.sin(lon), np.cos(lon)
    return np.array([[-so, co, 0.0], [-sl * co, -sl * so, cl], [cl * co, cl * so, sl]])


class LocalFrame:
    """The map frame: East-North-Up at ``origin_lla`` (lat deg, lon deg, h m)."""

    def __init__(self, origin_lla: np.ndarray | list[float]) -> None:
        o = np.asarray(origin_lla, dtype=float).reshape(-1)
        if o.shape != (3,) or not np.all(np.isfinite(o)) or abs(o[0]) > 90 or abs(o[1]) > 180:
            raise ConfigError(f"frame.origin_lla must be [lat_deg, lon_deg, h_m], got {origin_lla!r}")
        self.origin_lla = o
        self._x0 = lla_to_ecef(o[None])[0]
        self._R = enu_rotation(o[0], o[1])

    @property
    def lat0_rad(self) -> float:
        return float(np.radians(self.origin_lla[0]))

    def lla_to_enu(self, lla: np.ndarray) -> np.ndarray:
        """(n, 3) geodetic -> (n, 3) map ENU metres."""
        enu: np.ndarray = (lla_to_ecef(lla) - self._x0) @ self._R.T
        return enu

    def enu_to_lla(self, enu: np.ndarray) -> np.ndarray:
        """(n, 3) map ENU metres -> (n, 3) geodetic."""
        enu = np.atleast_2d(np.asarray(enu, dtype=float))
        return ecef_to_lla(enu @ self._R + self._x0)

    def enu_to_crs(self, enu: np.ndarray, epsg: int) -> np.ndarray:
        """(n, 3) map ENU -> (n, 3) easting, northing, ellipsoidal height in EPSG ``epsg``."""
        lla = self.enu_to_lla(enu)
        t = _crs_transformer(epsg, forward=True)
        e, n = t.transform(lla[:, 1], lla[:, 0])
        return np.stack([e, n, lla[:, 2]], axis=1)

    def crs_to_enu(self, xyh: np.ndarray, epsg: int) -> np.ndarray:
        """Inverse of :meth:`enu_to_crs`."""
        xyh = np.atleast_2d(np.asarray(xyh, dtype=float))
        t = _crs_transformer(epsg, forward=False)
        lon, lat = t.transform(xyh[:, 0], xyh[:, 1])
        return self.lla_to_enu(np.stack([lat, lon, xyh[:, 2]], axis=1))

    def meridian_convergence(self, epsg: int) -> float:
        """Grid convergence (rad) of EPSG ``epsg`` at the origin: grid north minus true north."""
        from pyproj import CRS, Proj

        factors = Proj(CRS.from_epsg(epsg)).get_factors(self.origin_lla[1], self.origin_lla[0])
        return float(np.radians(factors.meridian_convergence))


def _crs_transformer(epsg: int, forward: bool):  # type: ignore[no-untyped-def]
    from pyproj import CRS
    from pyproj.exceptions import CRSError

    try:
        crs = CRS.from_epsg(int(epsg))
    except CRSError as exc:
        raise ConfigError(f"frame.output_crs: EPSG:{epsg} is not a known CRS ({exc})") from exc
    if not crs.is_projected:
        raise ConfigError(f"frame.output_crs: EPSG:{epsg} is not a projected CRS")
    src, dst = ("EPSG:4326", f"EPSG:{int(epsg)}") if forward else (f"EPSG:{int(epsg)}", "EPSG:4326")
    return _transformer(src, dst)
