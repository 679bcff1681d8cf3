"""Point clouds and meshes on disk: LAS/LAZ (laspy + lazrs), PLY and PCD.

Reading
    :func:`read_cloud` loads a whole file into a :class:`Cloud`;
    :func:`iter_cloud_chunks` streams a LAS/LAZ file in chunks (laspy's chunk iterator;
    PLY and PCD are loaded whole and then sliced); :func:`read_cloud_info` reads only the
    header (count, bounds, CRS).  :func:`read_mesh` reads a triangle mesh (PLY, numpy
    parser that keeps float64 vertices and per-face properties such as ``planar``; other
    formats through open3d).

Writing
    :class:`CloudWriter` appends chunks to a LAS 1.4 / LAZ file (point format 6, or 7 with
    RGB) or to a binary PLY, so clouds of 100 M points never have to be in memory.
    :func:`write_cloud` writes arrays in one call, the format from the suffix.

LAS conventions used here
    * Coordinates: scale 1e-4 m (0.1 mm) on all axes about an offset rounded to 1 m (the
      first chunk's bounding-box centre unless given), so int32 covers +-214 km about it.
    * ``gps_time``: Adjusted Standard GPS Time (GPS seconds - 1e9), the global-encoding
      bit set accordingly.  Pass ``t_ns`` (the project's int64 Unix/ROS nanoseconds) to have
      it converted with the GPS-UTC leap-second table; :meth:`Cloud.t_ns` converts back.
    * Rotation id: the extra-bytes dimension ``rotation_id`` (uint32) carries it exactly;
      ``point_source_id`` gets ``rotation_id % 65536`` so viewers that colour by source id
      (CloudCompare, LAStools) separate rotations too.
    * Intensity: stored as uint16 after rounding and clipping to 0..65535 (no scaling; scale
      reflectances yourself, or pass them as a float ``extra`` dimension).
    * CRS: an OGC WKT coordinate-system VLR (global-encoding WKT bit set).  For an EPSG code
      this is the EPSG CRS as WKT1.  For the map ENU frame (the choice made here) it is a
      WKT2 projected CRS whose conversion is the EPSG "Geographic/topocentric conversions"
      method (9837) at the origin lat/lon/h on WGS 84: that is exactly the map frame of
      :class:`kls_fusion.geometry.local_frame.LocalFrame` (topocentric ENU through ECEF), and PROJ
      >= 6 can transform it (``pyproj.Transformer.from_crs('EPSG:4979', wkt)``).  Because
      WKT1-only readers cannot parse it, a second VLR (user id ``kls_fusion``, record 1)
      holds the same origin as JSON ``{"frame": "map_enu", "origin_lla": [lat, lon, h]}``.

PLY files carry the CRS as ``comment kls_crs epsg <code>`` or
``comment kls_crs origin_lla <lat> <lon> <h>`` header lines.
"""
from __future__ import annotations

import json
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from kls_fusion.errors import ConfigError, DataError
from kls_fusion.io.gps_time import adjusted_gps_to_unix_ns, unix_ns_to_adjusted_gps
from kls_fusion.io.output_folder import commit, output_error, partial_path, remove_path, remove_path_quietly

LAS_SCALE = 1e-4  # m, 0.1 mm resolution
DEFAULT_CHUNK = 2_000_000
_KLS_VLR_USER = "kls_fusion"
_KLS_VLR_RECORD = 1
_INT32_LIMIT = 2**31 - 1

# ------------------------------------------------------------------------------ CRS


def enu_wkt(origin_lla: tuple[float, float, float]) -> str:
    """WKT2 of the map ENU frame: topocentric (EPSG method 9837) at origin lat, lon (deg), h (m) on WGS 84."""
    lat, lon, h = (float(v) for v in origin_lla)
    deg = 'ANGLEUNIT["degree",0.0174532925199433]'
    return (
        'PROJCRS["kls_fusion map ENU",'
        'BASEGEOGCRS["WGS 84",DATUM["World Geodetic System 1984",ELLIPSOID["WGS 84",6378137,298.257223563]],'
        f'PRIMEM["Greenwich",0],UNIT["degree",0.0174532925199433]],'
        'CONVERSION["map ENU topocentric",METHOD["Geographic/topocentric conversions",ID["EPSG",9837]],'
        f'PARAMETER["Latitude of topocentric origin",{lat!r},{deg},ID["EPSG",8834]],'
        f'PARAMETER["Longitude of topocentric origin",{lon!r},{deg},ID["EPSG",8835]],'
        f'PARAMETER["Ellipsoidal height of topocentric origin",{h!r},LENGTHUNIT["metre",1],ID["EPSG",8836]]],'
        'CS[Cartesian,3],AXIS["(E)",east],AXIS["(N)",north],AXIS["(U)",up],LENGTHUNIT["metre",1]]'
    )


@dataclass(frozen=True)
class CloudCRS:
    """Coordinate reference system of a cloud: an EPSG code, the map ENU frame at an origin, or foreign WKT.

    ``epsg``: e.g. 25832 (ETRS89 / UTM 32N); ``origin_lla``: (lat deg, lon deg, h m) of
    the map ENU frame; ``wkt``: only for CRSs read from files that are neither.
    """

    epsg: int | None = None
    origin_lla: tuple[float, float, float] | None = None
    wkt: str | None = None

    def __post_init__(self) -> None:
        if self.epsg is not None and self.origin_lla is not None:
            raise ConfigError("crs: give either epsg or origin_lla, not both")
        if self.origin_lla is not None:
            o = tuple(float(v) for v in self.origin_lla)
            if len(o) != 3 or not np.all(np.isfinite(o)) or abs(o[0]) > 90 or abs(o[1]) > 180:
                raise ConfigError(f"crs.origin_lla must be (lat_deg, lon_deg, h_m), got {self.origin_lla!r}")
            object.__setattr__(self, "origin_lla", o)
        if self.epsg is not None:
            object.__setattr__(self, "epsg", int(self.epsg))

    def to_wkt(self) -> str:
        """OGC WKT of this CRS (WKT2 for the map frame)."""
        if self.origin_lla is not None:
            return enu_wkt(self.origin_lla)
        return self.to_pyproj().to_wkt()

    def to_pyproj(self) -> Any:
        """The pyproj.CRS."""
        from pyproj import CRS
        from pyproj.exceptions import CRSError

        try:
            if self.epsg is not None:
                return CRS.from_epsg(self.epsg)
            if self.origin_lla is not None:
                return CRS.from_wkt(enu_wkt(self.origin_lla))
            if self.wkt:
                return CRS.from_wkt(self.wkt)
        except CRSError as exc:
            raise ConfigError(f"crs: {self.describe()} is not a valid CRS ({exc})") from exc
        raise ConfigError("crs: empty CloudCRS")

    @classmethod
    def from_pyproj(cls, crs: Any) -> CloudCRS:
        """Classify a pyproj.CRS: the map ENU (topocentric) frame, an EPSG code, or raw WKT."""
        op = getattr(crs, "coordinate_operation", None)
        if op is not None and op.method_code == "9837":
            vals = {p.code: p.value for p in op.params}
            if {"8834", "8835", "8836"} <= set(vals):
                return cls(origin_lla=(vals["8834"], vals["8835"], vals["8836"]))
        code = crs.to_epsg(min_confidence=90)
        if code is not None:
            return cls(epsg=int(code))
        return cls(wkt=crs.to_wkt())

    def same_as(self, other: CloudCRS, *, tol_deg: float = 1e-9, tol_m: float = 1e-4) -> bool:
        """True if both describe the same CRS (map origins equal within tol_deg / tol_m)."""
        if self.origin_lla is not None or other.origin_lla is not None:
            if self.origin_lla is None or other.origin_lla is None:
                return False
            a, b = np.asarray(self.origin_lla), np.asarray(other.origin_lla)
            return bool(np.all(np.abs(a[:2] - b[:2]) <= tol_deg) and abs(a[2] - b[2]) <= tol_m)
        if self.epsg is not None and other.epsg is not None:
            return self.epsg == other.epsg
        return bool(self.to_pyproj() == other.to_pyproj())

    def describe(self) -> str:
        """Short human-readable name."""
        if self.epsg is not None:
            return f"EPSG:{self.epsg}"
        if self.origin_lla is not None:
            lat, lon, h = self.origin_lla
            return f"map ENU at lat {lat:.9f} lon {lon:.9f} h {h:.4f}"
        return f"WKT {(self.wkt or '')[:60]}..."


# ------------------------------------------------------------------------------ containers


@dataclass(eq=False)
class Cloud:
    """A point cloud in memory.

    xyz: (n, 3) float64 m in the cloud's CRS; gps_time: (n,) float64 s (Adjusted Standard
    GPS Time for LAS written here) or None; intensity: (n,) or None (uint16 from LAS);
    source_id: (n,) uint32 per-point rotation id or None; rgb: (n, 3) uint16 or None;
    extra: other per-point arrays (n,) by name; crs: the CRS or None if the file has none.
    """

    xyz: np.ndarray
    gps_time: np.ndarray | None = None
    intensity: np.ndarray | None = None
    source_id: np.ndarray | None = None
    rgb: np.ndarray | None = None
    extra: dict[str, np.ndarray] = field(default_factory=dict)
    crs: CloudCRS | None = None

    def __post_init__(self) -> None:
        self.xyz = np.asarray(self.xyz, dtype=np.float64).reshape(-1, 3)
        n = len(self.xyz)
        for name in ("gps_time", "intensity", "source_id"):
            v = getattr(self, name)
            if v is not None and len(v) != n:
                raise DataError(f"cloud: {name} has {len(v)} values for {n} points")
        if self.rgb is not None and np.shape(self.rgb) != (n, 3):
            raise DataError(f"cloud: rgb has shape {np.shape(self.rgb)}, expected ({n}, 3)")
        for k, v in self.extra.items():
            if len(v) != n:
                raise DataError(f"cloud: extra dimension {k!r} has {len(v)} values for {n} points")

    def __len__(self) -> int:
        return len(self.xyz)

    def select(self, index: Any) -> Cloud:
        """Subset by boolean mask, index array or slice (arrays copied where numpy copies)."""

        def sel(a: np.ndarray | None) -> np.ndarray | None:
            return None if a is None else a[index]

        return Cloud(
            xyz=self.xyz[index],
            gps_time=sel(self.gps_time),
            intensity=sel(self.intensity),
            source_id=sel(self.source_id),
            rgb=sel(self.rgb),
            extra={k: v[index] for k, v in self.extra.items()},
            crs=self.crs,
        )

    def t_ns(self) -> np.ndarray:
        """Per-point int64 Unix ns from ``gps_time`` (assumed Adjusted Standard GPS Time)."""
        if self.gps_time is None:
            raise DataError("cloud has no gps_time")
        return adjusted_gps_to_unix_ns(self.gps_time)


@dataclass(frozen=True)
class CloudInfo:
    """Header facts of a cloud file: point count, bounds (2, 3) [min; max] m, CRS or None, field names."""

    path: Path
    count: int
    bounds: np.ndarray
    crs: CloudCRS | None
    fields: tuple[str, ...]


@dataclass(eq=False)
class Mesh:
    """A triangle mesh: vertices (nv, 3) float64 m, triangles (nt, 3) int64 (counter-clockwise =
    front), face_props: per-triangle arrays (nt,) by name (e.g. ``planar``), crs or None."""

    vertices: np.ndarray
    triangles: np.ndarray
    face_props: dict[str, np.ndarray] = field(default_factory=dict)
    crs: CloudCRS | None = None

    @property
    def planar(self) -> np.ndarray | None:
        """Per-triangle bool mask of planar surfaces, if the file labels them (``planar`` face property)."""
        v = self.face_props.get("planar")
        return None if v is None else np.asarray(v).astype(bool)


# ------------------------------------------------------------------------------ reading


def _suffix(path: Path) -> str:
    return path.suffix.lower()


def _check_exists(path: Path) -> None:
    if not path.is_file():
        raise DataError(f"cloud file {path} does not exist")


def read_cloud(path: str | Path, *, xyz_only: bool = False) -> Cloud:
    """Read a whole LAS/LAZ/PLY/PCD file.  ``xyz_only`` skips (and for LAZ does not decompress) other fields."""
    parts = list(iter_cloud_chunks(path, chunk=DEFAULT_CHUNK * 8, xyz_only=xyz_only))
    if len(parts) == 1:
        return parts[0]
    return _concat_clouds(parts)


def _concat_clouds(parts: list[Cloud]) -> Cloud:
    first = parts[0]

    def cat(name: str) -> np.ndarray | None:
        v = [getattr(p, name) for p in parts]
        return None if any(x is None for x in v) else np.concatenate(v)

    return Cloud(
        xyz=np.concatenate([p.xyz for p in parts]),
        gps_time=cat("gps_time"),
        intensity=cat("intensity"),
        source_id=cat("source_id"),
        rgb=cat("rgb"),
        extra={k: np.concatenate([p.extra[k] for p in parts]) for k in first.extra},
        crs=first.crs,
    )


def iter_cloud_chunks(path: str | Path, chunk: int = DEFAULT_CHUNK, *, xyz_only: bool = False) -> Iterator[Cloud]:
    """Yield consecutive :class:`Cloud` chunks of at most ``chunk`` points (LAS/LAZ streamed)."""
    path = Path(path)
    _check_exists(path)
    suffix = _suffix(path)
    if suffix in (".las", ".laz"):
        yield from _iter_las(path, chunk, xyz_only)
        return
    if suffix == ".ply":
        cloud = _read_ply(path).cloud
    elif suffix == ".pcd":
        cloud = _read_pcd(path)
    else:
        raise DataError(f"{path}: unknown cloud format {suffix!r} (use .las, .laz, .ply or .pcd)")
    if xyz_only:
        cloud = Cloud(xyz=cloud.xyz, crs=cloud.crs)
    for start in range(0, max(len(cloud), 1), chunk):
        yield cloud.select(slice(start, start + chunk))


def read_cloud_info(path: str | Path) -> CloudInfo:
    """Count, bounds and CRS; for LAS/LAZ from the header only, otherwise by reading the file."""
    path = Path(path)
    _check_exists(path)
    if _suffix(path) in (".las", ".laz"):
        import laspy

        try:
            with laspy.open(path) as reader:
                h = reader.header
                bounds = np.array([h.mins, h.maxs], dtype=float)
                names = tuple(h.point_format.dimension_names)
                return CloudInfo(path, int(h.point_count), bounds, _las_crs(h, path), names)
        except _las_errors() as exc:
            raise DataError(f"{path}: cannot read LAS header ({exc})") from exc
    cloud = read_cloud(path)
    finite = cloud.xyz[np.all(np.isfinite(cloud.xyz), axis=1)]
    bounds = (
        np.array([finite.min(axis=0), finite.max(axis=0)]) if len(finite) else np.full((2, 3), np.nan)
    )
    names = ("x", "y", "z") + tuple(
        n for n in ("gps_time", "intensity", "source_id", "rgb") if getattr(cloud, n) is not None
    ) + tuple(cloud.extra)
    return CloudInfo(path, len(cloud), bounds, cloud.crs, names)


def _las_crs(header: Any, path: Path) -> CloudCRS | None:
    for vlr in header.vlrs:
        if getattr(vlr, "user_id", "") == _KLS_VLR_USER and getattr(vlr, "record_id", -1) == _KLS_VLR_RECORD:
            try:
                meta = json.loads(bytes(vlr.record_data).decode("utf-8"))
                if meta.get("frame") == "map_enu":
                    return CloudCRS(origin_lla=tuple(meta["origin_lla"]))
                if meta.get("epsg"):
                    return CloudCRS(epsg=int(meta["epsg"]))
            except (ValueError, KeyError, TypeError) as exc:
                raise DataError(f"{path}: unreadable kls_fusion CRS VLR ({exc})") from exc
    try:
        crs = header.parse_crs()
    except Exception as exc:  # laspy/pyproj raise various types on foreign WKT/GeoTIFF keys
        raise DataError(f"{path}: unreadable CRS VLR ({exc})") from exc
    return None if crs is None else CloudCRS.from_pyproj(crs)


def _las_errors() -> tuple[type[BaseException], ...]:
    """What laspy and its LAZ backend raise on a truncated or corrupt file (lazrs has its own type;
    a short uncompressed record block surfaces as a ValueError from numpy)."""
    import laspy

    errors: tuple[type[BaseException], ...] = (OSError, ValueError, laspy.errors.LaspyException)
    try:
        import lazrs

        errors += (lazrs.LazrsError,)
    except (ImportError, AttributeError):
        pass
    return errors


def _iter_las(path: Path, chunk: int, xyz_only: bool) -> Iterator[Cloud]:
    import laspy

    sel = laspy.DecompressionSelection.base() | laspy.DecompressionSelection.Z if xyz_only else None
    kwargs = {"decompression_selection": sel} if sel is not None else {}
    try:
        reader = laspy.open(path, **kwargs)
    except _las_errors() as exc:
        raise DataError(f"{path}: cannot open LAS/LAZ ({exc}); the file may be truncated") from exc
    with reader:
        h = reader.header
        crs = _las_crs(h, path)
        names = set(h.point_format.dimension_names)
        extra_names = [d for d in h.point_format.extra_dimension_names]
        has_rgb = {"red", "green", "blue"} <= names
        if h.point_count == 0:
            yield Cloud(xyz=np.zeros((0, 3)), crs=crs)
            return
        try:
            for pts in reader.chunk_iterator(chunk):
                xyz = _las_xyz(pts, h)
                if xyz_only:
                    yield Cloud(xyz=xyz, crs=crs)
                    continue
                extra = {n: np.asarray(pts[n]) for n in extra_names if n != "rotation_id"}
                if "rotation_id" in extra_names:
                    source_id = np.asarray(pts["rotation_id"]).astype(np.uint32)
                else:
                    source_id = np.asarray(pts.point_source_id).astype(np.uint32)
                rgb = (
                    np.column_stack([np.asarray(pts.red), np.asarray(pts.green), np.asarray(pts.blue)])
                    if has_rgb
                    else None
                )
                yield Cloud(
                    xyz=xyz,
                    gps_time=np.asarray(pts.gps_time, dtype=np.float64) if "gps_time" in names else None,
                    intensity=np.asarray(pts.intensity),
                    source_id=source_id,
                    rgb=rgb,
                    extra=extra,
                    crs=crs,
                )
        except _las_errors() as exc:
            raise DataError(f"{path}: corrupt or truncated LAS/LAZ data ({exc})") from exc


def _las_xyz(pts: Any, h: Any) -> np.ndarray:
    """(n, 3) float64 coordinates from the integer records: X * scale + offset."""
    out = np.empty((len(pts), 3))
    for i, raw in enumerate((pts.X, pts.Y, pts.Z)):
        out[:, i] = np.asarray(raw, dtype=np.float64) * h.scales[i] + h.offsets[i]
    return out


# ---- PLY

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip
_NP_TO_PLY = {"i1": "char", "u1": "uchar", "i2": "short", "u2": "ushort", "i4": "int", "u4": "uint",
              "f4": "float", "f8": "double"}  # fmt: skip


@dataclass
class _PlyElement:
    name: str
    count: int
    props: list[tuple[str, str, str | None]]  # (name, dtype, list count dtype or None)


@dataclass
class _PlyData:
    cloud: Cloud
    faces: np.ndarray | None
    face_props: dict[str, np.ndarray]


def _parse_ply_header(fh: BinaryIO, path: Path) -> tuple[str, list[_PlyElement], list[str]]:
    if fh.readline().strip() != b"ply":
        raise DataError(f"{path}: not a PLY file")
    fmt = ""
    elements: list[_PlyElement] = []
    comments: list[str] = []
    while True:
        line = fh.readline()
        if not line:
            raise DataError(f"{path}: PLY header has no end_header")
        words = line.decode("ascii", errors="replace").split()
        if not words:
            continue
        if words[0] == "end_header":
            break
        if words[0] == "format":
            fmt = words[1]
        elif words[0] in ("comment", "obj_info"):
            comments.append(" ".join(words[1:]))
        elif words[0] == "element":
            elements.append(_PlyElement(words[1], int(words[2]), []))
        elif words[0] == "property":
            if not elements:
                raise DataError(f"{path}: PLY property before any element")
            try:
                if words[1] == "list":
                    elements[-1].props.append((words[4], _PLY_TYPES[words[3]], _PLY_TYPES[words[2]]))
                else:
                    elements[-1].props.append((words[2], _PLY_TYPES[words[1]], None))
            except (KeyError, IndexError) as exc:
                raise DataError(f"{path}: bad PLY property line {line!r}") from exc
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise DataError(f"{path}: unsupported PLY format {fmt!r}")
    return fmt, elements, comments


def _ply_crs(comments: list[str]) -> CloudCRS | None:
    for c in comments:
        w = c.split()
        if len(w) >= 3 and w[0] == "kls_crs" and w[1] == "epsg":
            return CloudCRS(epsg=int(w[2]))
        if len(w) >= 5 and w[0] == "kls_crs" and w[1] == "origin_lla":
            return CloudCRS(origin_lla=(float(w[2]), float(w[3]), float(w[4])))
    return None


def _read_ply(path: Path) -> _PlyData:
    with open(path, "rb") as fh:
        fmt, elements, comments = _parse_ply_header(fh, path)
        body = fh.read()
    endian = ">" if fmt == "binary_big_endian" else "<"
    arrays: dict[str, dict[str, np.ndarray]] = {}
    if fmt == "ascii":
        tokens = body.split()
        pos = 0
        for el in elements:
            lists = [p for p in el.props if p[2] is not None]
            if lists:
                if len(lists) != 1 or el.props[0][2] is None:
                    raise DataError(f"{path}: PLY element {el.name!r}: only a leading list property is supported")
                nfix = len(el.props) - 1
                width = 1 + int(tokens[pos]) + nfix if el.count else 0
            else:
                width = len(el.props)
            try:
                block = np.array(tokens[pos : pos + width * el.count], dtype=np.float64).reshape(el.count, width)
            except ValueError as exc:
                raise DataError(f"{path}: PLY ascii element {el.name!r} is not numeric or truncated") from exc
            pos += width * el.count
            cols: dict[str, np.ndarray] = {}
            if lists:
                k = width - 1 - (len(el.props) - 1)
                if el.count and not np.all(block[:, 0] == k):
                    raise DataError(f"{path}: PLY element {el.name!r} mixes list lengths (only triangles supported)")
                cols[el.props[0][0]] = block[:, 1 : 1 + k].astype(el.props[0][1])
                for j, (name, dt, _) in enumerate(el.props[1:]):
                    cols[name] = block[:, 1 + k + j].astype(dt)
            else:
                for j, (name, dt, _) in enumerate(el.props):
                    cols[name] = block[:, j].astype(dt)
            arrays[el.name] = cols
    else:
        pos = 0
        for el in elements:
            lists = [p for p in el.props if p[2] is not None]
            descr: list[tuple[Any, ...]] = []
            list_len = 0
            if lists:
                if len(lists) != 1 or el.props[0][2] is None:
                    raise DataError(f"{path}: PLY element {el.name!r}: only a leading list property is supported")
                cnt_dt = np.dtype(endian + el.props[0][2])
                list_len = int(np.frombuffer(body, dtype=cnt_dt, count=1, offset=pos)[0]) if el.count else 0
                descr.append(("__count", endian + el.props[0][2]))
                descr.append((el.props[0][0], endian + el.props[0][1], (list_len,)))
                rest = el.props[1:]
            else:
                rest = el.props
            descr += [(name, endian + dt) for name, dt, _ in rest]
            dtype = np.dtype(descr)
            if pos + dtype.itemsize * el.count > len(body):
                raise DataError(f"{path}: PLY element {el.name!r} truncated")
            rec = np.frombuffer(body, dtype=dtype, count=el.count, offset=pos)
            pos += dtype.itemsize * el.count
            if lists and el.count and not np.all(rec["__count"] == list_len):
                raise DataError(f"{path}: PLY element {el.name!r} mixes list lengths (only triangles supported)")
            arrays[el.name] = {n: rec[n].astype(rec[n].dtype.newbyteorder("=")) for n in dtype.names if n != "__count"}
    vert = arrays.get("vertex")
    if vert is None or not {"x", "y", "z"} <= set(vert):
        raise DataError(f"{path}: PLY has no vertex element with x, y, z")
    xyz = np.column_stack([vert.pop("x"), vert.pop("y"), vert.pop("z")]).astype(np.float64)
    gps_time = next((vert.pop(k).astype(np.float64) for k in ("gps_time", "time", "timestamp") if k in vert), None)
    intensity = next((vert.pop(k) for k in ("intensity", "scalar_intensity") if k in vert), None)
    source_id = next(
        (vert.pop(k).astype(np.uint32) for k in ("rotation_id", "point_source_id", "source_id") if k in vert), None
    )
    rgb = None
    if {"red", "green", "blue"} <= set(vert):
        c = np.column_stack([vert.pop("red"), vert.pop("green"), vert.pop("blue")])
        rgb = c.astype(np.uint16) * 257 if c.dtype == np.uint8 else c.astype(np.uint16)
    cloud = Cloud(xyz=xyz, gps_time=gps_time, intensity=intensity, source_id=source_id, rgb=rgb,
                  extra=dict(vert), crs=_ply_crs(comments))  # fmt: skip
    faces = None
    face_props: dict[str, np.ndarray] = {}
    face = arrays.get("face")
    if face is not None:
        idx_name = next((k for k in ("vertex_indices", "vertex_index") if k in face), None)
        if idx_name is None:
            raise DataError(f"{path}: PLY face element has no vertex_indices list")
        faces = face.pop(idx_name).astype(np.int64)
        if faces.ndim != 2 or (len(faces) and faces.shape[1] != 3):
            raise DataError(f"{path}: PLY faces must be triangles")
        face_props = dict(face)
    return _PlyData(cloud, faces, face_props)


# ---- PCD

_PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4", ("I", 8): "i8",
              ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8"}  # fmt: skip


def _read_pcd(path: Path) -> Cloud:
    with open(path, "rb") as fh:
        head: dict[str, list[str]] = {}
        while True:
            line = fh.readline()
            if not line:
                raise DataError(f"{path}: PCD header has no DATA line")
            words = line.decode("ascii", errors="replace").split()
            if not words or words[0].startswith("#"):
                continue
            head[words[0].upper()] = words[1:]
            if words[0].upper() == "DATA":
                break
        body = fh.read()
    try:
        names = head["FIELDS"]
        sizes = [int(s) for s in head["SIZE"]]
        types = head["TYPE"]
        counts = [int(c) for c in head.get("COUNT", ["1"] * len(names))]
        npts = int(head["POINTS"][0]) if "POINTS" in head else int(head["WIDTH"][0]) * int(head["HEIGHT"][0])
        mode = head["DATA"][0].lower()
        descr = [(n, _PCD_TYPES[(t.upper(), s)], (c,) if c > 1 else ())
                 for n, s, t, c in zip(names, sizes, types, counts)]
    except (KeyError, ValueError, IndexError) as exc:
        raise DataError(f"{path}: bad PCD header ({exc})") from exc
    names_u = [n if n != "_" else f"_pad{i}" for i, n in enumerate(names)]
    descr = [(n, d[1], d[2]) for n, d in zip(names_u, descr)]
    dtype = np.dtype([(n, "<" + t, shp) for n, t, shp in descr])
    if mode == "binary":
        if len(body) < dtype.itemsize * npts:
            raise DataError(f"{path}: PCD binary data truncated")
        rec = np.frombuffer(body, dtype=dtype, count=npts)
        cols = {n: rec[n] for n in names_u}
    elif mode == "ascii":
        try:
            flat = np.array(body.split(), dtype=np.float64)
        except ValueError as exc:
            raise DataError(f"{path}: PCD ascii data is not numeric ({exc})") from exc
        width = sum(counts)
        if flat.size != width * npts:
            raise DataError(f"{path}: PCD ascii data has {flat.size} values, expected {width * npts}")
        flat = flat.reshape(npts, width)
        cols, j = {}, 0
        for n, t, shp in descr:
            c = int(np.prod(shp)) if shp else 1
            cols[n] = flat[:, j : j + c].astype(t) if shp else flat[:, j].astype(t)
            j += c
    elif mode == "binary_compressed":
        return _read_with_open3d(path)
    else:
        raise DataError(f"{path}: unsupported PCD DATA mode {mode!r}")
    if not {"x", "y", "z"} <= set(cols):
        raise DataError(f"{path}: PCD has no x, y, z fields")
    xyz = np.column_stack([cols.pop("x"), cols.pop("y"), cols.pop("z")]).astype(np.float64)
    for k in [k for k in cols if k.startswith("_pad")]:
        cols.pop(k)
    gps_time = next((cols.pop(k).astype(np.float64) for k in ("gps_time", "time", "timestamp", "t") if k in cols), None)
    intensity = cols.pop("intensity", None)
    source_id = next((cols.pop(k).astype(np.uint32) for k in ("rotation_id", "source_id", "ring") if k in cols), None)
    rgb = None
    if "rgb" in cols and cols["rgb"].ndim == 1:
        packed = np.ascontiguousarray(cols.pop("rgb")).view(np.uint32) if cols["rgb"].dtype.itemsize == 4 else None
        if packed is not None:
            rgb = (np.column_stack([(packed >> 16) & 255, (packed >> 8) & 255, packed & 255]) * 257).astype(np.uint16)
    extra = {k: v for k, v in cols.items() if v.ndim == 1}
    return Cloud(xyz=xyz, gps_time=gps_time, intensity=intensity, source_id=source_id, rgb=rgb, extra=extra)


def _read_with_open3d(path: Path) -> Cloud:
    import open3d as o3d

    pc = o3d.t.io.read_point_cloud(str(path))
    if "positions" not in pc.point:
        raise DataError(f"{path}: open3d found no points")
    xyz = pc.point["positions"].numpy().astype(np.float64)
    extra: dict[str, np.ndarray] = {}
    intensity = None
    for key in pc.point:
        if key == "positions":
            continue
        arr = pc.point[key].numpy()
        if key == "intensity":
            intensity = arr.reshape(-1)
        elif arr.ndim == 1 or arr.shape[1] == 1:
            extra[key] = arr.reshape(-1)
    return Cloud(xyz=xyz, intensity=intensity, extra=extra)


# ---- meshes


def read_mesh(path: str | Path) -> Mesh:
    """Read a triangle mesh.  PLY: float64 vertices, faces (nt, 3) and per-face properties
    (e.g. ``planar``) kept; other formats (.obj, .stl, .off, .glb) through open3d."""
    path = Path(path)
    _check_exists(path)
    if _suffix(path) == ".ply":
        data = _read_ply(path)
        if data.faces is None or len(data.faces) == 0:
            raise DataError(f"{path}: PLY has no triangles (not a mesh)")
        mesh = Mesh(data.cloud.xyz, data.faces, data.face_props, data.cloud.crs)
    else:
        import open3d as o3d

        m = o3d.io.read_triangle_mesh(str(path))
        if len(m.triangles) == 0:
            raise DataError(f"{path}: no triangles (not a mesh)")
        mesh = Mesh(np.asarray(m.vertices, dtype=np.float64), np.asarray(m.triangles, dtype=np.int64))
    nv = len(mesh.vertices)
    if mesh.triangles.min() < 0 or mesh.triangles.max() >= nv:
        raise DataError(f"{path}: triangle vertex index out of range 0..{nv - 1}")
    return mesh


def is_mesh_file(path: str | Path) -> bool:
    """True if ``path`` is a PLY with at least one face, or a mesh-only format (.obj, .stl, .off, .glb)."""
    path = Path(path)
    suffix = _suffix(path)
    if suffix in (".obj", ".stl", ".off", ".glb", ".gltf"):
        return True
    if suffix != ".ply" or not path.is_file():
        return False
    with open(path, "rb") as fh:
        try:
            _, elements, _ = _parse_ply_header(fh, path)
        except DataError:
            return False
    return any(el.name == "face" and el.count > 0 for el in elements)


# ------------------------------------------------------------------------------ writing


def _las_wkt(crs: CloudCRS) -> str:
    """WKT for the LAS VLR: WKT1 (OGC 2001, what LAS 1.4 names) where it can express the CRS,
    WKT2 otherwise (the map ENU topocentric frame has no WKT1 form)."""
    if crs.origin_lla is not None:
        return enu_wkt(crs.origin_lla)
    pc = crs.to_pyproj()
    try:
        wkt1 = pc.to_wkt("WKT1_GDAL")
    except Exception:  # pyproj raises CRSError or returns None for CRSs without a WKT1 form
        wkt1 = None
    return wkt1 or pc.to_wkt()


def _as_rgb16(rgb: np.ndarray) -> np.ndarray:
    rgb = np.asarray(rgb)
    if rgb.ndim != 2 or rgb.shape[1] != 3:
        raise DataError(f"rgb must be (n, 3), got {rgb.shape}")
    if rgb.dtype == np.uint8:
        return rgb.astype(np.uint16) * 257
    if np.issubdtype(rgb.dtype, np.floating) and rgb.size and np.nanmax(rgb) <= 1.0:
        return np.round(np.clip(rgb, 0.0, 1.0) * 65535).astype(np.uint16)
    return np.clip(rgb, 0, 65535).astype(np.uint16)


@dataclass(frozen=True)
class LasPacker:
    """Points -> LAS point records (a structured (n,) array of the file's point format) with the
    conventions of the module doc: 0.1 mm integers about ``offset``, Adjusted Standard GPS time,
    intensity rounded and clipped to uint16, ``rotation_id`` exact and modulo 65536 as the point
    source id.  Made by :meth:`CloudWriter.packer`; picklable, so worker processes can pack the
    points they produce and the writer only compresses and writes them."""

    path: str
    dtype: np.dtype
    offset: np.ndarray
    rotation_id: bool
    rgb: bool
    extra: dict[str, np.dtype]

    def pack(self, xyz: np.ndarray, *, gps_time: np.ndarray | None = None, t_ns: np.ndarray | None = None,
             intensity: np.ndarray | None = None, rotation_id: np.ndarray | None = None,
             rgb: np.ndarray | None = None, extra: Mapping[str, np.ndarray] | None = None) -> np.ndarray:
        """Records of (n, 3) m points (any memory order: column-major input is read column by
        column); the other arrays as in :meth:`CloudWriter.write`.  Non-finite coordinates or
        points beyond the int32 range about the offset are a DataError."""
        xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
        n = xyz.shape[0]
        rec = np.zeros(n, dtype=self.dtype)
        if n == 0:
            return rec
        for i, name in enumerate("XYZ"):
            v = np.subtract(xyz[:, i], self.offset[i])
            np.divide(v, LAS_SCALE, out=v)
            np.round(v, out=v)
            lo, hi = float(v.min()), float(v.max())
            if not (np.isfinite(lo) and np.isfinite(hi)):
                bad = int(np.sum(~np.all(np.isfinite(xyz), axis=1)))
                raise DataError(f"{self.path}: {bad} points with NaN/inf coordinates cannot be stored in LAS")
            if max(hi, -lo) > _INT32_LIMIT:
                far = np.max(np.abs(xyz - self.offset))
                raise DataError(
                    f"{self.path}: points up to {far:.0f} m from the LAS offset {self.offset.tolist()} exceed the "
                    f"+-{_INT32_LIMIT * LAS_SCALE:.0f} m range of 0.1 mm integers; pass offset= nearer the data"
                )
            rec[name] = v
        if t_ns is not None:
            gps_time = unix_ns_to_adjusted_gps(t_ns)
        if gps_time is not None:
            rec["gps_time"] = np.asarray(gps_time, dtype=np.float64)
        if intensity is not None:
            v = np.array(intensity, dtype=np.float64)
            np.round(v, out=v)
            np.clip(v, 0, 65535, out=v)
            rec["intensity"] = v.astype(np.uint16)
        if self.rotation_id and rotation_id is not None:
            rid = np.asarray(rotation_id).astype(np.uint32, copy=False)
            rec["rotation_id"] = rid
            rec["point_source_id"] = (rid % 65536).astype(np.uint16)
        if self.rgb and rgb is not None:
            c = _as_rgb16(rgb)
            rec["red"], rec["green"], rec["blue"] = c[:, 0], c[:, 1], c[:, 2]
        for k, v in (extra or {}).items():
            rec[k] = np.asarray(v).astype(self.extra[k])
        return rec


class CloudWriter:
    """Append chunks to a LAS 1.4 / LAZ (format 6, or 7 with ``rgb=True``) or binary PLY file.

    The schema is fixed at construction: ``rotation_id``, ``rgb``, ``extra_dims`` (name ->
    numpy dtype) say which per-point arrays every :meth:`write` call passes.  ``gps_time``
    and ``intensity`` are optional per call (zeros where absent).  ``offset`` (3,) m is the
    LAS offset; default: the first chunk's bounding-box centre rounded to 1 m.

    The points go to ``NAME.partial`` beside ``path``; :meth:`close` finishes the header and
    renames it to ``path``, so a file under the final name is always complete.  Leaving the
    ``with`` block by an exception (or :meth:`abort`) removes the partial file and leaves an
    older file at ``path`` untouched.  An ``OSError`` while writing (a full disk) is an
    :class:`~kls_fusion.errors.OutputError` naming ``path``.

    >>> with CloudWriter("cloud.laz", crs=CloudCRS(origin_lla=(48.1, 11.5, 520.0)), rotation_id=True) as w:
    ...     for part in parts:
    ...         w.write(part.xyz, t_ns=part.t_ns, rotation_id=part.rotation)  # doctest: +SKIP
    """

    def __init__(
        self,
        path: str | Path,
        *,
        crs: CloudCRS | None = None,
        offset: np.ndarray | None = None,
        rotation_id: bool = False,
        rgb: bool = False,
        extra_dims: Mapping[str, Any] | None = None,
    ) -> None:
        self.path = Path(path)
        self.crs = crs
        self.count = 0
        self._suffix = _suffix(self.path)
        if self._suffix not in (".las", ".laz", ".ply"):
            raise DataError(f"{self.path}: cannot write cloud format {self._suffix!r} (use .las, .laz or .ply)")
        self._rotation_id = rotation_id
        self._rgb = rgb
        self._extra = {k: np.dtype(v) for k, v in (extra_dims or {}).items()}
        reserved = {"x", "y", "z", "gps_time", "intensity", "rotation_id", "red", "green", "blue", "point_source_id"}
        bad = reserved & set(self._extra)
        if bad:
            raise ConfigError(f"{self.path}: extra dimension names {sorted(bad)} clash with standard fields")
        self._offset = None if offset is None else np.asarray(offset, dtype=float).reshape(3)
        self._las: Any = None
        self._header: Any = None
        self._ply: BinaryIO | None = None
        self._ply_dtype: np.dtype | None = None
        self._ply_count_pos = 0
        self._closed = False
        self._tmp = partial_path(self.path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            remove_path(self._tmp)
            if self._suffix == ".ply":
                self._open_ply()
        except OSError as exc:
            raise output_error(exc, self.path) from exc

    # -- context manager
    def __enter__(self) -> CloudWriter:
        return self

    def __exit__(self, et: type[BaseException] | None, *exc: object) -> None:
        if et is None:
            self.close()
        else:
            self.abort()

    # -- LAS
    def _open_las(self, xyz: np.ndarray) -> None:
        import laspy

        header = laspy.LasHeader(point_format=7 if self._rgb else 6, version="1.4")
        if self._offset is None:
            finite = xyz[np.all(np.isfinite(xyz), axis=1)]
            centre = 0.5 * (finite.min(axis=0) + finite.max(axis=0)) if len(finite) else np.zeros(3)
            self._offset = np.round(centre)
        header.offsets = self._offset
        header.scales = np.full(3, LAS_SCALE)
        header.global_encoding.gps_time_type = laspy.header.GpsTimeType.STANDARD
        header.generating_software = "kls_fusion"
        header.system_identifier = "kls_fusion"
        if self._rotation_id:
            header.add_extra_dim(laspy.ExtraBytesParams(name="rotation_id", type=np.uint32,
                                                        description="head rotation id"))  # fmt: skip
        for name, dt in self._extra.items():
            header.add_extra_dim(laspy.ExtraBytesParams(name=name, type=dt))
        if self.crs is not None:
            from laspy.vlrs.known import WktCoordinateSystemVlr

            header.vlrs.append(WktCoordinateSystemVlr(_las_wkt(self.crs)))
            header.global_encoding.wkt = True
            if self.crs.origin_lla is not None:
                meta = {"frame": "map_enu", "origin_lla": list(self.crs.origin_lla)}
            else:
                meta = {"epsg": self.crs.epsg, "wkt": self.crs.wkt}
            header.vlrs.append(
                laspy.VLR(user_id=_KLS_VLR_USER, record_id=_KLS_VLR_RECORD, description="kls_fusion CRS",
                          record_data=json.dumps(meta).encode("utf-8"))  # fmt: skip
            )
        self._header = header
        try:
            self._las = laspy.open(self._tmp, mode="w", header=header, do_compress=self._suffix == ".laz")
        except OSError as exc:
            raise output_error(exc, self.path) from exc
        except laspy.errors.LaspyException as exc:
            raise DataError(f"{self.path}: cannot create LAS/LAZ ({exc})") from exc

    # -- PLY
    def _open_ply(self) -> None:
        fields: list[tuple[str, str]] = [("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("gps_time", "<f8"),
                                         ("intensity", "<f4")]  # fmt: skip
        if self._rotation_id:
            fields.append(("rotation_id", "<u4"))
        if self._rgb:
            fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
        fields += [(k, "<" + v.str[1:]) for k, v in self._extra.items()]
        self._ply_dtype = np.dtype(fields)
        lines = ["ply", "format binary_little_endian 1.0", "comment written by kls_fusion"]
        if self.crs is not None and self.crs.epsg is not None:
            lines.append(f"comment kls_crs epsg {self.crs.epsg}")
        elif self.crs is not None and self.crs.origin_lla is not None:
            lat, lon, h = self.crs.origin_lla
            lines.append(f"comment kls_crs origin_lla {lat!r} {lon!r} {h!r}")
        head = "\n".join(lines) + "\nelement vertex "
        tail = "".join(
            f"property {_NP_TO_PLY[np.dtype(dt).str[1:]]} {name}\n" for name, dt in fields
        ) + "end_header\n"
        self._ply = open(self._tmp, "wb")
        self._ply.write(head.encode("ascii"))
        self._ply_count_pos = self._ply.tell()
        self._ply.write(b"%015d\n" % 0 + tail.encode("ascii"))

    def write(
        self,
        xyz: np.ndarray,
        *,
        gps_time: np.ndarray | None = None,
        t_ns: np.ndarray | None = None,
        intensity: np.ndarray | None = None,
        rotation_id: np.ndarray | None = None,
        rgb: np.ndarray | None = None,
        extra: Mapping[str, np.ndarray] | None = None,
    ) -> None:
        """Append points: xyz (n, 3) m; gps_time (n,) Adjusted Standard GPS s or t_ns (n,) int64 Unix ns;
        intensity (n,); rotation_id (n,) uint32; rgb (n, 3) uint8/uint16/float 0..1; extra by name (n,).
        NaN coordinates are a DataError for LAS/LAZ (integers), kept as NaN in PLY."""
        if self._closed:
            raise DataError(f"{self.path}: write after close")
        xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
        n = len(xyz)
        if n == 0:
            return
        # non-finite coordinates in LAS/LAZ: refused by LasPacker.pack
        if gps_time is not None and t_ns is not None:
            raise ConfigError("CloudWriter.write: give gps_time or t_ns, not both")
        if t_ns is not None:
            gps_time = unix_ns_to_adjusted_gps(t_ns)
        extra = dict(extra or {})

        def check(name: str, a: np.ndarray | None, want: bool) -> None:
            if want and a is None:
                raise DataError(f"{self.path}: the writer was opened with {name}; this chunk has none")
            if not want and a is not None:
                raise DataError(f"{self.path}: {name} given but the writer was opened without it")
            if a is not None and len(a) != n:
                raise DataError(f"{self.path}: {name} has {len(a)} values for {n} points")

        check("rotation_id", rotation_id, self._rotation_id)
        check("rgb", rgb, self._rgb)
        for a, name in ((gps_time, "gps_time"), (intensity, "intensity")):
            if a is not None and len(a) != n:
                raise DataError(f"{self.path}: {name} has {len(a)} values for {n} points")
        if set(extra) != set(self._extra):
            raise DataError(
                f"{self.path}: extra dimensions {sorted(extra)} differ from the declared {sorted(self._extra)}")
        for k, v in extra.items():
            check(k, v, True)
        try:
            if self._suffix == ".ply":
                self._write_ply(xyz, gps_time, intensity, rotation_id, rgb, extra)
            else:
                self._write_las(xyz, gps_time, intensity, rotation_id, rgb, extra)
        except OSError as exc:
            raise output_error(exc, self.path) from exc
        self.count += n

    def _write_las(self, xyz: np.ndarray, gps_time: Any, intensity: Any, rotation_id: Any, rgb: Any,
                   extra: dict[str, np.ndarray]) -> None:  # fmt: skip
        if self._las is None:
            self._open_las(xyz)
        self._write_records(self.packer().pack(xyz, gps_time=gps_time, intensity=intensity, rotation_id=rotation_id,
                                               rgb=rgb, extra=extra))

    def packer(self) -> LasPacker:
        """The :class:`LasPacker` of this LAS/LAZ file: points -> its point records, e.g. in worker
        processes, for :meth:`write_packed`.  Opens the file: the offset must be known (given as
        ``offset=`` or set by a first :meth:`write`)."""
        if self._suffix == ".ply":
            raise DataError(f"{self.path}: a PLY file has no LAS point records")
        if self._las is None:
            if self._offset is None:
                raise DataError(f"{self.path}: a packer needs the LAS offset (pass offset= or write a first chunk)")
            self._open_las(np.zeros((0, 3)))
        assert self._offset is not None
        return LasPacker(str(self.path), self._header.point_format.dtype(), self._offset.copy(), self._rotation_id,
                         self._rgb, dict(self._extra))

    def write_packed(self, records: np.ndarray) -> None:
        """Append point records made by this writer's :meth:`packer` (a structured (n,) array)."""
        if self._closed:
            raise DataError(f"{self.path}: write after close")
        if self._las is None or records.dtype != self._header.point_format.dtype():
            raise DataError(f"{self.path}: point records of another layout than this file's")
        if len(records) == 0:
            return
        try:
            self._write_records(records)
        except OSError as exc:
            raise output_error(exc, self.path) from exc
        self.count += len(records)

    def _write_records(self, records: np.ndarray) -> None:
        import laspy

        try:
            self._las.write_points(laspy.PackedPointRecord(records, self._header.point_format))
        except laspy.errors.LaspyException as exc:
            raise DataError(f"{self.path}: write failed ({exc})") from exc

    def _write_ply(self, xyz: np.ndarray, gps_time: Any, intensity: Any, rotation_id: Any, rgb: Any,
                   extra: dict[str, np.ndarray]) -> None:  # fmt: skip
        assert self._ply is not None and self._ply_dtype is not None
        rec = np.zeros(len(xyz), dtype=self._ply_dtype)
        rec["x"], rec["y"], rec["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
        if gps_time is not None:
            rec["gps_time"] = gps_time
        if intensity is not None:
            rec["intensity"] = intensity
        if rotation_id is not None:
            rec["rotation_id"] = rotation_id
        if rgb is not None:
            c = (_as_rgb16(rgb) >> 8).astype(np.uint8)
            rec["red"], rec["green"], rec["blue"] = c[:, 0], c[:, 1], c[:, 2]
        for k, v in extra.items():
            rec[k] = v
        self._ply.write(rec.tobytes())

    def close(self) -> None:
        """Finish the file (header counts and bounds) and give it its name.  An empty LAS still
        gets a valid header."""
        if self._closed:
            return
        self._closed = True
        try:
            if self._suffix == ".ply":
                assert self._ply is not None
                self._ply.seek(self._ply_count_pos)
                self._ply.write(b"%015d" % self.count)
                self._ply.close()
            else:
                if self._las is None:
                    self._open_las(np.zeros((0, 3)))
                self._las.close()
            commit(self._tmp, self.path)
        except BaseException as exc:
            self._discard()
            if isinstance(exc, OSError):
                raise output_error(exc, self.path) from exc
            raise

    def abort(self) -> None:
        """Stop writing: the partial file is removed, ``path`` is left as it was."""
        if self._closed:
            return
        self._closed = True
        self._discard()

    def _discard(self) -> None:
        for handle in (self._ply, self._las):
            if handle is not None:
                try:
                    handle.close()
                except Exception:  # a full disk or a broken stream: the file is removed anyway
                    pass
        self._ply = self._las = None
        remove_path_quietly(self._tmp)


def write_cloud(
    path: str | Path,
    xyz: np.ndarray,
    *,
    gps_time: np.ndarray | None = None,
    t_ns: np.ndarray | None = None,
    intensity: np.ndarray | None = None,
    rotation_id: np.ndarray | None = None,
    rgb: np.ndarray | None = None,
    crs: CloudCRS | None = None,
    extra: Mapping[str, np.ndarray] | None = None,
    offset: np.ndarray | None = None,
) -> None:
    """Write a cloud in one call; format from the suffix (.las, .laz, .ply).  See :class:`CloudWriter`.

    xyz (n, 3) m; gps_time (n,) Adjusted Standard GPS Time s, or t_ns (n,) int64 Unix ns
    (converted); intensity (n,) -> uint16; rotation_id (n,) -> uint32 ``rotation_id`` (+
    point_source_id); rgb (n, 3); crs: ``CloudCRS(epsg=...)`` or ``CloudCRS(origin_lla=...)``.
    """
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    extra = dict(extra or {})
    if offset is None and len(xyz):
        finite = xyz[np.all(np.isfinite(xyz), axis=1)]
        if len(finite):
            offset = np.round(0.5 * (finite.min(axis=0) + finite.max(axis=0)))
    with CloudWriter(
        path,
        crs=crs,
        offset=offset,
        rotation_id=rotation_id is not None,
        rgb=rgb is not None,
        extra_dims={k: np.asarray(v).dtype for k, v in extra.items()},
    ) as writer:
        for s in range(0, len(xyz), DEFAULT_CHUNK):
            sl = slice(s, s + DEFAULT_CHUNK)
            writer.write(
                xyz[sl],
                gps_time=None if gps_time is None else np.asarray(gps_time)[sl],
                t_ns=None if t_ns is None else np.asarray(t_ns)[sl],
                intensity=None if intensity is None else np.asarray(intensity)[sl],
                rotation_id=None if rotation_id is None else np.asarray(rotation_id)[sl],
                rgb=None if rgb is None else np.asarray(rgb)[sl],
                extra={k: np.asarray(v)[sl] for k, v in extra.items()},
            )


__all__ = [
    "LAS_SCALE",
    "Cloud",
    "CloudCRS",
    "CloudInfo",
    "CloudWriter",
    "LasPacker",
    "Mesh",
    "adjusted_gps_to_unix_ns",
    "enu_wkt",
    "is_mesh_file",
    "iter_cloud_chunks",
    "read_cloud",
    "read_cloud_info",
    "read_mesh",
    "unix_ns_to_adjusted_gps",
    "write_cloud",
]
