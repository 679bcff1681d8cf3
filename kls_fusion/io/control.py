"""Ground control: surveyed points and surfaces read from CSV or GeoJSON into the map frame.

Control items (``ControlSet``):

* **points**: signalised targets (a sphere's or a planar target's centre), ``id``, position, 1-sigma (m);
* **planes**: control surfaces (a facade or ground patch from a survey or a static TLS scan), ``id``, the
  patch outline (polygon vertices, >= 3), the fitted plane (unit normal, offset: ``n . x = d``) and the
  1-sigma of the plane along its normal (m).

CSV (header required; one item per row; ``#`` starts a comment line)::

    id,kind,x,y,z,sigma[,nx,ny,nz,radius]

``kind`` is ``point`` or ``plane``; a plane row gives its centre (x, y, z), its normal (nx, ny, nz) and
the radius (m) of its patch, written as a 16-gon outline.

GeoJSON (a FeatureCollection): ``Point`` features are control points, ``Polygon`` features (3-D
coordinates, the outer ring) control planes fitted to their vertices; ``properties``: ``id`` (else the
feature's index), ``sigma`` (m, required), and for points an optional ``kind``.

Coordinates are in ``crs`` (any CRS pyproj reads, with a height: geographic 3-D such as EPSG:4979, a
projected CRS with ellipsoidal height, or a compound CRS whose geoid grid PROJ has) and are transformed
to the map's local ENU frame.  Every error names the file, the line or feature and the field.
"""
from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from kls_fusion.errors import DataError
from kls_fusion.geometry.local_frame import LocalFrame


@dataclass(frozen=True)
class ControlPoints:
    """ids (n,); xyz (n, 3) m in map ENU; sigma (n,) m; kind (n,) e.g. "point", "sphere"."""

    ids: list[str]
    xyz: np.ndarray
    sigma: np.ndarray
    kind: list[str]


@dataclass(frozen=True)
class ControlPlanes:
    """ids (m,); outline: per plane (k, 3) vertices in map ENU; normal (m, 3) unit; d (m,) with
    n . x = d; centre (m, 3); sigma (m,) m along the normal."""

    ids: list[str]
    outline: list[np.ndarray]
    normal: np.ndarray
    d: np.ndarray
    centre: np.ndarray
    sigma: np.ndarray


@dataclass(frozen=True)
class ControlSet:
    points: ControlPoints
    planes: ControlPlanes

    def __len__(self) -> int:
        return len(self.points.ids) + len(self.planes.ids)

    def select(self, point_ids: set[str] | None = None, plane_ids: set[str] | None = None) -> ControlSet:
        """The items whose ids are listed (None keeps all of a kind): e.g. control vs check items."""
        p, q = self.points, self.planes
        ip = [i for i, k in enumerate(p.ids) if point_ids is None or k in point_ids]
        iq = [i for i, k in enumerate(q.ids) if plane_ids is None or k in plane_ids]
        return ControlSet(
            ControlPoints([p.ids[i] for i in ip], p.xyz[ip], p.sigma[ip], [p.kind[i] for i in ip]),
            ControlPlanes([q.ids[i] for i in iq], [q.outline[i] for i in iq], q.normal[iq], q.d[iq], q.centre[iq],
                          q.sigma[iq]))


def fit_plane(vertices: np.ndarray, towards: np.ndarray | None = None) -> tuple[np.ndarray, float, np.ndarray, float]:
    """(unit normal, d, centre, RMS of the vertices off the plane) of a ring of (k >= 3, 3) vertices.

    The normal's sense: towards ``towards`` when given, else the ring's own (right-hand rule, Newell's
    normal: a counter-clockwise ground ring, as GeoJSON writes exterior rings, points up)."""
    v = np.asarray(vertices, dtype=float)
    c = v.mean(axis=0)
    _, s, vt = np.linalg.svd(v - c)
    n = vt[2]
    ref = towards if towards is not None else np.cross(v - c, np.roll(v, -1, axis=0) - c).sum(axis=0)
    if n @ ref < 0:
        n = -n
    return n, float(n @ c), c, float(s[2] / np.sqrt(len(v)))


def _to_map(xyz: np.ndarray, crs: str | int | None, frame: LocalFrame, where: str) -> np.ndarray:
    if crs is None or str(crs).lower() in ("map", "enu", "local"):
        return xyz
    try:
        from pyproj import CRS, Transformer
        from pyproj.exceptions import CRSError, ProjError

        src = CRS.from_user_input(crs)
        tr = Transformer.from_crs(src, CRS.from_epsg(4979), always_xy=True)
        lon, lat, h = tr.transform(xyz[:, 0], xyz[:, 1], xyz[:, 2], errcheck=True)
    except (CRSError, ProjError) as exc:
        raise DataError(f"{where}: cannot transform from CRS {crs!r} to WGS84 ({exc}); give a 3-D CRS (with "
                        "ellipsoidal or geoid heights whose grid PROJ has)") from None
    lla = np.stack([lat, lon, h], axis=1)
    if not np.all(np.isfinite(lla)):
        raise DataError(f"{where}: coordinates outside the CRS {crs!r}'s area")
    out: np.ndarray = frame.lla_to_enu(lla)
    return out


def to_map(xyz: np.ndarray, crs: str | int | None, frame: LocalFrame, where: str) -> np.ndarray:
    """(n, 3) coordinates in ``crs`` (None / "map": the map frame already) to map ENU; errors name ``where``."""
    return _to_map(np.asarray(xyz, dtype=float).reshape(-1, 3), crs, frame, where)


def _geographic(crs: str | int) -> bool:
    if str(crs).lower() in ("map", "enu", "local"):
        return False
    from pyproj import CRS

    try:
        return bool(CRS.from_user_input(crs).is_geographic)
    except Exception:  # an unreadable CRS is reported by the transform with its own message
        return False


def _ring(centre: np.ndarray, normal: np.ndarray, radius: float, k: int = 16) -> np.ndarray:
    n = normal / np.linalg.norm(normal)
    a = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    ang = np.linspace(0, 2 * np.pi, k, endpoint=False)
    out: np.ndarray = centre + radius * (np.cos(ang)[:, None] * a + np.sin(ang)[:, None] * b)
    return out


def _num(row: dict[str, str], key: str, where: str) -> float:
    try:
        v = float(row[key])
    except (KeyError, TypeError, ValueError):
        raise DataError(f"{where}: field '{key}' must be a number, got {row.get(key)!r}") from None
    if not np.isfinite(v):
        raise DataError(f"{where}: field '{key}' is not finite")
    return v


def _read_csv(path: Path) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    points, planes = [], []
    with path.open(newline="") as f:
        numbered = [(k, ln) for k, ln in enumerate(f, start=1) if ln.strip() and not ln.lstrip().startswith("#")]
    line_no = [k for k, _ in numbered]  # the file's line of each kept line (comments and blank lines skipped)
    reader = csv.DictReader([ln for _, ln in numbered])
    need = {"id", "kind", "x", "y", "z", "sigma"}
    if reader.fieldnames is None or not need <= {h.strip() for h in reader.fieldnames}:
        raise DataError(f"{path}: the header must name {', '.join(sorted(need))} (got {reader.fieldnames})")
    for i, raw in enumerate(reader, start=1):
        row = {k.strip(): (v or "").strip() for k, v in raw.items() if k is not None}
        where = f"{path} line {line_no[min(i, len(line_no) - 1)]}"
        kind = row["kind"].lower()
        xyz = np.array([_num(row, k, where) for k in ("x", "y", "z")])
        sigma = _num(row, "sigma", where)
        if not sigma > 0:
            raise DataError(f"{where}: sigma must be > 0 m, got {sigma}")
        if kind in ("point", "sphere", "target"):
            points.append({"id": row["id"], "xyz": xyz, "sigma": sigma, "kind": kind, "where": where})
        elif kind == "plane":
            n = np.array([_num(row, k, where) for k in ("nx", "ny", "nz")])
            r = _num(row, "radius", where)
            if not np.linalg.norm(n) > 0 or not r > 0:
                raise DataError(f"{where}: a plane needs a non-zero normal and a radius > 0")
            planes.append({"id": row["id"], "centre": xyz, "normal": n / np.linalg.norm(n), "radius": r,
                           "sigma": sigma, "where": where})
        else:
            raise DataError(f"{where}: kind must be point, sphere, target or plane, got {row['kind']!r}")
    return points, planes


def _read_geojson(path: Path) -> tuple[list[dict[str, Any]], list[dict[str, Any]], Any]:
    try:
        doc = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DataError(f"{path}: not a GeoJSON file ({exc})") from None
    if not isinstance(doc, dict) or doc.get("type") != "FeatureCollection":
        raise DataError(f"{path}: expected a GeoJSON FeatureCollection")
    crs = ((doc.get("crs") or {}).get("properties") or {}).get("name")
    points, planes = [], []
    for i, feat in enumerate(doc.get("features") or []):
        props = feat.get("properties") or {}
        geom = feat.get("geometry") or {}
        where = f"{path} feature {i}"
        fid = str(props.get("id", i))
        try:
            sigma = float(props["sigma"])
        except (KeyError, TypeError, ValueError):
            raise DataError(f"{where}: properties.sigma (m) is required") from None
        if not sigma > 0:
            raise DataError(f"{where}: sigma must be > 0 m, got {sigma}")
        kind = geom.get("type")
        coords = geom.get("coordinates")
        if kind == "Point":
            xyz = np.asarray(coords, dtype=float)
            if xyz.shape != (3,):
                raise DataError(f"{where}: a control point needs 3 coordinates (with height), got {coords!r}")
            points.append({"id": fid, "xyz": xyz, "sigma": sigma, "kind": str(props.get("kind", "point")),
                           "where": where})
        elif kind == "Polygon":
            ring = np.asarray(coords[0] if coords else [], dtype=float)
            if ring.ndim != 2 or ring.shape[1] != 3 or len(ring) < 4:
                raise DataError(f"{where}: a control surface needs a closed ring of >= 3 vertices with heights")
            planes.append({"id": fid, "ring": ring[:-1] if np.allclose(ring[0], ring[-1]) else ring, "sigma": sigma,
                           "where": where})
        else:
            raise DataError(f"{where}: geometry type must be Point or Polygon, got {kind!r}")
    return points, planes, crs


def read_control(path: str | Path, frame: LocalFrame, *, crs: str | int | None = None,
                 max_flatness: float = 0.05) -> ControlSet:
    """The control items of ``path`` (.csv or .geojson / .json) in map ENU (module docstring).

    crs: the file's CRS (a GeoJSON's own ``crs`` member is used when this is None); "map" or None for
    coordinates already in the map frame.  A polygon whose vertices lie further than ``max_flatness`` (m
    RMS) from their plane is refused: it is not a plane.
    """
    p = Path(path)
    if not p.is_file():
        raise DataError(f"control file {p} does not exist")
    if p.suffix.lower() == ".csv":
        pts, pls = _read_csv(p)
        file_crs = None
    elif p.suffix.lower() in (".geojson", ".json"):
        pts, pls, file_crs = _read_geojson(p)
    else:
        raise DataError(f"{p}: control files are .csv or .geojson, got {p.suffix!r}")
    use_crs = crs if crs is not None else file_crs
    ids = [q["id"] for q in pts] + [q["id"] for q in pls]
    dup = sorted({i for i in ids if ids.count(i) > 1})
    if dup:
        raise DataError(f"{p}: control ids must be unique; repeated: {', '.join(dup)}")
    xyz = np.array([q["xyz"] for q in pts]).reshape(-1, 3)
    points = ControlPoints([q["id"] for q in pts], _to_map(xyz, use_crs, frame, str(p)) if len(xyz) else xyz,
                           np.array([q["sigma"] for q in pts], dtype=float), [q["kind"] for q in pts])
    outlines, normals, ds, centres = [], [], [], []
    for q in pls:
        if "ring" in q:
            ring_map = _to_map(q["ring"], use_crs, frame, q["where"])
        else:  # centre and normal: the normal's tip 1 m away goes through the same transform (grid convergence)
            if use_crs is not None and _geographic(use_crs):
                raise DataError(f"{q['where']}: a plane given by centre and normal needs metric coordinates; "
                                f"CRS {use_crs!r} is geographic (use a projected CRS or a GeoJSON polygon)")
            ends = _to_map(np.stack([q["centre"], q["centre"] + q["normal"]]), use_crs, frame, q["where"])
            ring_map = _ring(ends[0], ends[1] - ends[0], q["radius"])
        n, d, c, flat = fit_plane(ring_map, None if "ring" in q else ends[1] - ends[0])
        if flat > max_flatness:
            raise DataError(f"{q['where']}: the surface's vertices lie {flat:.3f} m RMS off their plane "
                            f"(more than {max_flatness} m): not a planar control surface")
        outlines.append(ring_map)
        normals.append(n)
        ds.append(d)
        centres.append(c)
    planes = ControlPlanes([q["id"] for q in pls], outlines, np.array(normals).reshape(-1, 3), np.array(ds, dtype=float),
                           np.array(centres).reshape(-1, 3), np.array([q["sigma"] for q in pls], dtype=float))
    if not len(points.ids) + len(planes.ids):
        raise DataError(f"{p}: no control items")
    return ControlSet(points, planes)
