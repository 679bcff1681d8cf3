"""Output coordinate reference systems: parsing ``frame.output_crs``, 3-D transformation from the
geodetic frame, and the WKT written into LAS files.

Accepted forms of ``frame.output_crs`` (and of ``kls-fusion export --crs``):

* ``0`` (or ``""``, ``"map"``): the map ENU frame at the run's origin (no transformation);
* an EPSG integer (``25832``) or any CRS string PROJ reads: ``"EPSG:25832"``, a compound
  ``"EPSG:25832+7837"`` (ETRS89 / UTM 32N + DHHN2016 height), WKT1 / WKT2 or PROJ JSON.

The horizontal part must be projected with metre axes.  Coordinates are transformed in 3-D from
WGS 84 geographic 3-D (EPSG:4979: latitude, longitude, ellipsoidal height, the frame of the
adjustment) to the target:

* a projected CRS without a vertical part is used in its 3-D form (easting, northing,
  *ellipsoidal height*); the file says so (the WKT's vertical axis is "Ellipsoidal height");
* a compound CRS gets gravity-related heights through PROJ's height transformation.  When that
  needs a geoid grid that is not installed, or PROJ only knows a "ballpark" vertical
  transformation (heights passed through unchanged), :class:`CrsTransform` refuses with a
  :class:`~kls_fusion.errors.ConfigError` naming the grid and how to install it: heights are
  never written under a vertical datum they are not in.

LAS WKT (:func:`las_wkt`): WKT1 (OGC 01-009, what LAS 1.4 names) where the CRS has a WKT1 form; a
3-D projected CRS as GDAL writes it (``COMPD_CS`` of the projected CRS and an ellipsoidal
``VERT_CS``, datum type 2002; PROJ and GDAL read it back as the 3-D projected CRS); the map ENU
frame as a WKT1 ``LOCAL_CS`` named with its origin (readable by WKT1-only tools, which cannot place
a topocentric frame anyway); the exact topocentric WKT2 goes into the kls_fusion VLR beside it.
"""
from __future__ import annotations

from functools import lru_cache
from typing import Any

import numpy as np

from kls_fusion.errors import ConfigError, DataError

GEODETIC_3D = "EPSG:4979"  # WGS 84 latitude, longitude, ellipsoidal height
MAP_ENU_WORDS = ("", "0", "map", "map_enu", "enu")
_INSTALL_HINT = ("install it into the PROJ data directory {datadir} (download {url}, or run "
                 "`projsync --file {name}` with PROJ's network access, or install Debian's proj-data and set "
                 "PROJ_DATA=/usr/share/proj), or choose a CRS without that vertical datum (e.g. the projected "
                 "CRS alone: ellipsoidal heights)")


def _pyproj_crs(spec: str) -> Any:
    from pyproj import CRS

    return CRS.from_user_input(spec)


def normalize_spec(value: Any, key: str = "frame.output_crs") -> str:
    """The canonical text of an output CRS value: '' for the map frame, 'EPSG:n' for integers, else the string."""
    if isinstance(value, bool):
        raise ConfigError(f"config key '{key}': expected an EPSG code or a CRS string, got {value!r}")
    if isinstance(value, int):
        if value < 0:
            raise ConfigError(f"config key '{key}': EPSG code must be positive (0 = map ENU), got {value}")
        return "" if value == 0 else f"EPSG:{value}"
    if isinstance(value, str):
        text = value.strip()
        if text.lower() in MAP_ENU_WORDS:
            return ""
        if text.isdigit():
            return normalize_spec(int(text), key)
        return text
    raise ConfigError(f"config key '{key}': expected an EPSG code or a CRS string, got {value!r}")


def _short(spec: str) -> str:
    one = " ".join(spec.split())
    return one if len(one) <= 60 else one[:57] + "..."


@lru_cache(maxsize=32)
def target_crs(spec: str, key: str = "frame.output_crs") -> Any:
    """The 3-D pyproj CRS of a normalized spec (not the map frame); ConfigError naming ``key`` when it is
    not a projected (or compound projected + vertical) CRS in metres."""
    from pyproj.exceptions import CRSError

    try:
        crs = _pyproj_crs(spec)
    except (CRSError, OverflowError, ValueError, TypeError) as exc:
        raise ConfigError(f"config key '{key}': {_short(spec)} is not a coordinate reference system pyproj "
                          f"knows ({exc}); use e.g. 25832 (ETRS89 / UTM 32N), 'EPSG:25832+7837' or 0 for map "
                          "ENU") from None
    horizontal = crs.sub_crs_list[0] if crs.is_compound else crs
    if crs.is_compound and (len(crs.sub_crs_list) != 2 or not crs.sub_crs_list[1].is_vertical):
        raise ConfigError(f"config key '{key}': {_short(spec)} ({crs.name}) is a compound CRS without a vertical "
                          "part: use a projected CRS plus a vertical CRS")
    if not horizontal.is_projected:
        raise ConfigError(f"config key '{key}': {_short(spec)} ({crs.name}) is not a projected CRS; clouds are "
                          "written as easting, northing (m) and a height: use e.g. 25832 (ETRS89 / UTM 32N)")
    units = {a.unit_name for a in crs.axis_info}
    if not units <= {"metre", "meter"}:
        raise ConfigError(f"config key '{key}': {_short(spec)} ({crs.name}) has axes in "
                          f"{', '.join(sorted(units))}; clouds are written in metres (heights too): choose a CRS "
                          "with metre axes")
    if not crs.is_compound and len(crs.axis_info) == 2:
        crs = crs.to_3d()
    return crs


def check_output_crs(value: Any, key: str = "frame.output_crs") -> str:
    """Validate an output CRS value (ConfigError naming ``key``); returns its normalized spec."""
    spec = normalize_spec(value, key)
    if spec:
        target_crs(spec, key)
    return spec


def height_kind(crs: Any) -> str:
    """'ellipsoidal height' or the vertical CRS's name (e.g. 'DHHN2016 height')."""
    if crs.is_compound:
        return str(crs.sub_crs_list[1].name)
    return "ellipsoidal height"


def _grid_message(spec: str, crs: Any, grids: list[Any]) -> str:
    from pyproj.datadir import get_data_dir

    g = grids[0]
    hint = _INSTALL_HINT.format(datadir=get_data_dir(), url=g.url or g.short_name, name=g.short_name)
    names = ", ".join(sorted({x.short_name for x in grids}))
    return (f"output CRS {_short(spec)} ({crs.name}): the height transformation needs the grid {names}, "
            f"which is not installed; {hint}")


def _ballpark_vertical(description: str) -> bool:
    return "ballpark vertical" in description.lower()


class CrsTransform:
    """3-D transformation between WGS 84 geographic 3-D and an output CRS (see the module doc).

    ``forward(lla)`` (n, 3) lat deg, lon deg, ellipsoidal height m -> (n, 3) E, N, height m;
    ``inverse`` back.  ``origin_lla`` narrows PROJ's choice to the run's area.  Construction
    raises ConfigError when the heights cannot be transformed (missing grid, ballpark only).
    """

    def __init__(self, spec: str, origin_lla: Any = None, *, key: str = "frame.output_crs") -> None:
        if not spec:
            raise ConfigError(f"{key}: the map ENU frame needs no transformation")
        self.spec = spec
        self.crs = target_crs(spec, key)
        self.height = height_kind(self.crs)
        self._fwd = self._choose(GEODETIC_3D, self.crs, origin_lla)
        self._inv = self._choose(self.crs, GEODETIC_3D, origin_lla)
        self.description = str(self._fwd.description)
        self.accuracy_m = float(self._fwd.accuracy)

    def _choose(self, src: Any, dst: Any, origin_lla: Any) -> Any:
        import warnings

        from pyproj import CRS
        from pyproj.aoi import AreaOfInterest
        from pyproj.transformer import TransformerGroup

        aoi = None
        if origin_lla is not None:
            lat, lon = float(origin_lla[0]), float(origin_lla[1])
            aoi = AreaOfInterest(max(lon - 0.05, -180.0), max(lat - 0.05, -90.0), min(lon + 0.05, 180.0),
                                 min(lat + 0.05, 90.0))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # pyproj warns about missing grids: the message below names them
            group = TransformerGroup(CRS.from_user_input(src), CRS.from_user_input(dst), always_xy=True,
                                     area_of_interest=aoi)  # type: ignore[arg-type]  # pyproj.aoi vs its stub's class
        usable = [t for t in group.transformers if not _ballpark_vertical(t.description)]
        if usable and (group.best_available or not group.unavailable_operations):
            return usable[0]
        missing = [g for op in group.unavailable_operations for g in op.grids if not g.available]
        if missing:
            raise ConfigError(_grid_message(self.spec, self.crs, missing))
        if usable:
            return usable[0]
        raise ConfigError(
            f"output CRS {_short(self.spec)} ({self.crs.name}): PROJ knows no transformation from ellipsoidal heights "
            f"to {self.height} (only a 'ballpark' one that would leave the heights unchanged); choose a vertical "
            "CRS with a geoid model in PROJ (e.g. 'EPSG:25832+7837', DHHN2016 with the grid de_bkg_gcg2016.tif) or "
            "the projected CRS alone (ellipsoidal heights)")

    @staticmethod
    def _apply(t: Any, a: np.ndarray, b: np.ndarray, c: np.ndarray, what: str) -> np.ndarray:
        x, y, z = t.transform(a, b, c)
        out = np.stack([np.asarray(x, float), np.asarray(y, float), np.asarray(z, float)], axis=1)
        bad = ~np.all(np.isfinite(out), axis=1)
        if np.any(bad):
            raise DataError(f"{what}: {int(bad.sum())} of {len(out)} points cannot be transformed (outside the "
                            "CRS's or the grid's area?)")
        return out

    def forward(self, lla: np.ndarray) -> np.ndarray:
        """(n, 3) lat deg, lon deg, ellipsoidal h m -> (n, 3) easting, northing, height m."""
        lla = np.atleast_2d(np.asarray(lla, dtype=float))
        return self._apply(self._fwd, lla[:, 1], lla[:, 0], lla[:, 2], f"transformation to {_short(self.spec)}")

    def inverse(self, xyz: np.ndarray) -> np.ndarray:
        """(n, 3) easting, northing, height m -> (n, 3) lat deg, lon deg, ellipsoidal h m."""
        xyz = np.atleast_2d(np.asarray(xyz, dtype=float))
        lon_lat_h = self._apply(self._inv, xyz[:, 0], xyz[:, 1], xyz[:, 2],
                                f"transformation from {_short(self.spec)}")
        return lon_lat_h[:, [1, 0, 2]]

    def report(self) -> dict[str, Any]:
        """What the cloud's coordinates are: the CRS, its height and the transformation PROJ applied."""
        return {"crs": self.spec, "name": str(self.crs.name), "height": self.height,
                "transformation": self.description, "accuracy_m": self.accuracy_m}


@lru_cache(maxsize=16)
def crs_transform(spec: str, origin_lla: tuple[float, float, float] | None = None) -> CrsTransform:
    """A cached :class:`CrsTransform` (the workers of the cloud step share one per process)."""
    return CrsTransform(spec, origin_lla)


# ------------------------------------------------------------------------------ WKT


_LOCAL_CS_PREFIX = "kls_fusion map ENU, topocentric at WGS 84"


def local_cs_wkt(origin_lla: tuple[float, float, float]) -> str:
    """WKT1 LOCAL_CS of the map ENU frame, its origin in the name (exact form: the topocentric WKT2)."""
    lat, lon, h = (float(v) for v in origin_lla)
    return (f'LOCAL_CS["{_LOCAL_CS_PREFIX} lat {lat:.12f} lon {lon:.12f} h {h:.6f}",'
            'LOCAL_DATUM["kls_fusion map ENU",0],UNIT["metre",1,AUTHORITY["EPSG","9001"]],'
            'AXIS["Easting",EAST],AXIS["Northing",NORTH],AXIS["Up",UP]]')


def origin_from_local_cs(crs: Any) -> tuple[float, float, float] | None:
    """The origin (lat, lon, h) named by a :func:`local_cs_wkt` CRS, else None."""
    import re

    name = str(getattr(crs, "name", ""))
    m = re.fullmatch(re.escape(_LOCAL_CS_PREFIX) + r" lat (\S+) lon (\S+) h (\S+)", name)
    if m is None:
        return None
    try:
        return (float(m.group(1)), float(m.group(2)), float(m.group(3)))
    except ValueError:
        return None


_ELLIPSOIDAL_VERT_CS = ('VERT_CS["Ellipsoid (metre)",VERT_DATUM["Ellipsoid",2002],UNIT["metre",1,AUTHORITY["EPSG",'
                        '"9001"]],AXIS["Ellipsoidal height (h)",UP]]')


def las_wkt(crs: Any) -> str:
    """WKT for a LAS coordinate-system VLR: WKT1 (GDAL flavour) where possible, WKT2 otherwise.

    A 3-D projected CRS (ellipsoidal height) is written as GDAL writes it: ``COMPD_CS`` of the
    2-D projected CRS and an ellipsoidal ``VERT_CS`` (datum type 2002)."""
    from pyproj.exceptions import CRSError

    try:
        return str(crs.to_wkt("WKT1_GDAL"))
    except CRSError:
        pass
    if crs.is_projected and not crs.is_compound and len(crs.axis_info) == 3:
        try:
            proj2d = crs.to_2d().to_wkt("WKT1_GDAL")
            return f'COMPD_CS["{crs.name} + ellipsoidal height",{proj2d},{_ELLIPSOIDAL_VERT_CS}]'
        except CRSError:
            pass
    return str(crs.to_wkt())


def crs_json_meta(spec: str) -> dict[str, Any]:
    """The kls_fusion VLR's description of a (non-map) output CRS: spec, WKT2, height."""
    import re

    crs = target_crs(spec)
    code = int(spec.split(":")[1]) if re.fullmatch(r"EPSG:[0-9]+", spec) else None
    return {"crs": spec, "epsg": code, "wkt": crs.to_wkt(), "height": height_kind(crs)}


def describe_spec(spec: str) -> str:
    """'map ENU' or 'EPSG:25832+7837 (ETRS89 / UTM zone 32N + DHHN2016 height)'."""
    if not spec:
        return "map ENU"
    crs = target_crs(spec)
    return f"{_short(spec)} ({crs.name}, {height_kind(crs)})"


def spec_slug(spec: str) -> str:
    """A folder-name form of a spec ('EPSG_25832_7837', 'map_enu', 'crs_<hash>' for WKT/JSON)."""
    import hashlib
    import re

    if not spec:
        return "map_enu"
    if re.fullmatch(r"[A-Za-z]+:[0-9+:A-Za-z]+", spec):
        return re.sub(r"[^0-9A-Za-z]+", "_", spec)
    return "crs_" + hashlib.sha256(spec.encode()).hexdigest()[:8]

