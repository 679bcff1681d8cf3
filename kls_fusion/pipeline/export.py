"""``kls-fusion export``: a finished output folder's cloud and trajectory in another CRS or format,
without re-processing.

The folder must hold a complete run (``report.json`` status ``complete``).  Its clouds
(``cloud.laz``, and ``cloud_gnss_imu.laz`` when present) are read in chunks; every point goes from
the file's CRS (the map ENU frame at the run's origin, or the CRS it was written in) through WGS 84
geographic 3-D to the target CRS (:class:`kls_fusion.io.crs.CrsTransform`: heights in 3-D, a
missing geoid grid refused before anything is written); every other point field (time,
intensity, reflectance, scan angle, returns, rotation id, extra bytes) is copied unchanged.  The
LAS header gets the target's WKT and kls_fusion VLR and a new offset.

Formats: ``laz`` (default), ``las``, ``copc`` (a COPC LAZ 1.4 file through copclib when installed;
refused with the install command otherwise).  The trajectory (``trajectory.tum``, map ENU) is
written as ``trajectory.csv``: GPS time, easting, northing, height in the target CRS and the
navigation angles (roll, pitch, heading from true north, degrees).

Outputs in ``DEST`` (default ``OUT/export_<crs>``): ``cloud.<ext>`` (and ``cloud_gnss_imu.<ext>``),
``trajectory.csv``, ``export.json``.
"""
from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from kls_fusion.errors import ConfigError, DataError, OutputError
from kls_fusion.io.clouds import LAS_SCALE, CloudCRS, read_cloud_info
from kls_fusion.io.crs import check_output_crs, crs_transform, describe_spec, spec_slug
from kls_fusion.io.output_folder import atomic_output, commit, partial_path, remove_path_quietly, write_text_atomic

FORMATS = {"laz": ".laz", "las": ".las", "copc": ".copc.laz"}
CLOUDS = ("cloud.laz", "cloud_gnss_imu.laz")
CHUNK = 1_000_000


class _Chain:
    """Points from one CRS to another through WGS 84 geographic 3-D."""

    def __init__(self, src: CloudCRS, dst_spec: str, origin: tuple[float, float, float]) -> None:
        from kls_fusion.geometry.local_frame import LocalFrame

        self.frame = LocalFrame(list(origin))
        self.src_spec = src.spec
        self.dst_spec = dst_spec
        self.origin = origin
        self._src = None if not self.src_spec else crs_transform(self.src_spec, origin)
        self._dst = None if not dst_spec else crs_transform(dst_spec, origin)
        if src.origin_lla is not None and not np.allclose(src.origin_lla, origin, atol=1e-9):
            self.frame = LocalFrame(list(src.origin_lla))

    def to_lla(self, xyz: np.ndarray) -> np.ndarray:
        return self.frame.enu_to_lla(xyz) if self._src is None else self._src.inverse(xyz)

    def __call__(self, xyz: np.ndarray) -> np.ndarray:
        lla = self.to_lla(xyz)
        if self._dst is None:
            from kls_fusion.geometry.local_frame import LocalFrame

            return LocalFrame(list(self.origin)).lla_to_enu(lla)
        return self._dst.forward(lla)

    def report(self) -> dict[str, Any]:
        return {"from": describe_spec(self.src_spec), "to": describe_spec(self.dst_spec),
                "transformation": None if self._dst is None else self._dst.description,
                "accuracy_m": None if self._dst is None else self._dst.accuracy_m}


def _finished_run(out: Path) -> dict[str, Any]:
    path = out / "report.json"
    try:
        report = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise DataError(f"{out} is not a finished kls-fusion process output folder ({path}: {exc})") from None
    status = (report.get("run") or {}).get("status")
    if status != "complete":
        raise DataError(f"{out}: the run is {status or 'of unknown status'}, not complete (report.json); finish it "
                        "with kls-fusion process --resume first")
    return dict(report)


def _target_crs(spec: str, origin: tuple[float, float, float]) -> CloudCRS:
    if not spec:
        return CloudCRS(origin_lla=origin)
    if spec.startswith("EPSG:") and spec[5:].isdigit():
        return CloudCRS(epsg=int(spec[5:]))
    return CloudCRS(wkt=spec)


def _offset(src_bounds: np.ndarray, chain: _Chain) -> np.ndarray:
    corners = np.array([[src_bounds[i, 0], src_bounds[j, 1], src_bounds[k, 2]]
                        for i in (0, 1) for j in (0, 1) for k in (0, 1)])
    moved = chain(corners)
    offset: np.ndarray = np.round(0.5 * (moved.min(axis=0) + moved.max(axis=0)))
    return offset


def _las_header(src_header: Any, crs: CloudCRS, offset: np.ndarray) -> Any:
    import laspy
    from laspy.vlrs.known import WktCoordinateSystemVlr

    from kls_fusion.io.clouds import _KLS_VLR_RECORD, _KLS_VLR_USER, _crs_meta, _las_wkt

    header = laspy.LasHeader(point_format=src_header.point_format, version=src_header.version)
    header.offsets = offset
    header.scales = np.full(3, LAS_SCALE)
    header.global_encoding.gps_time_type = src_header.global_encoding.gps_time_type
    header.generating_software = src_header.generating_software
    header.system_identifier = src_header.system_identifier
    old_meta: dict[str, Any] = {}
    for vlr in src_header.vlrs:
        if getattr(vlr, "user_id", "") == _KLS_VLR_USER and getattr(vlr, "record_id", -1) == _KLS_VLR_RECORD:
            try:
                old_meta = json.loads(bytes(vlr.record_data).decode("utf-8"))
            except ValueError:
                old_meta = {}
    header.vlrs.append(WktCoordinateSystemVlr(_las_wkt(crs)))
    header.global_encoding.wkt = True
    meta = _crs_meta(crs)
    for key in ("intensity_from_reflectance",):
        if key in old_meta:
            meta[key] = old_meta[key]
    header.vlrs.append(laspy.VLR(user_id=_KLS_VLR_USER, record_id=_KLS_VLR_RECORD, description="kls_fusion CRS",
                                 record_data=json.dumps(meta).encode("utf-8")))
    return header


def _export_las(src: Path, dst: Path, chain: _Chain, crs: CloudCRS, compress: bool) -> int:
    import laspy

    info = read_cloud_info(src)
    offset = _offset(info.bounds, chain) if info.count else np.zeros(3)
    tmp = partial_path(dst)
    n = 0
    try:
        with laspy.open(src) as reader:
            header = _las_header(reader.header, crs, offset)
            with laspy.open(tmp, mode="w", header=header, do_compress=compress) as writer:
                for pts in reader.chunk_iterator(CHUNK):
                    xyz = np.column_stack([np.asarray(pts.x), np.asarray(pts.y), np.asarray(pts.z)])
                    moved = chain(xyz)
                    rec = laspy.ScaleAwarePointRecord(pts.array.copy(), header.point_format, header.scales,
                                                      header.offsets)
                    ints = np.round((moved - offset) / LAS_SCALE)
                    if np.any(np.abs(ints) > 2**31 - 1):
                        raise DataError(f"{dst}: points beyond the int32 range about the offset {offset.tolist()}")
                    rec.X, rec.Y, rec.Z = (ints[:, i].astype(np.int32) for i in range(3))
                    writer.write_points(rec)
                    n += len(xyz)
        commit(tmp, dst)
    except BaseException:
        remove_path_quietly(tmp)
        raise
    return n


def copc_available() -> bool:
    """True when copclib (the COPC writer) is importable."""
    try:
        import copclib  # noqa: F401
    except ImportError:
        return False
    return True


def _export_copc(src: Path, dst: Path, chain: _Chain, crs: CloudCRS) -> int:
    from kls_fusion.io.clouds import _crs_meta, _las_wkt
    from kls_fusion.io.copc import write_copc

    meta = {k: v for k, v in _crs_meta(crs).items() if k not in ("wkt", "wkt2")}  # the WKT VLR has it
    tmp = partial_path(dst)
    try:
        n = write_copc(src, tmp, chain, _las_wkt(crs), meta)
        commit(tmp, dst)
    except BaseException:
        remove_path_quietly(tmp)
        raise
    return n


def _export_trajectory(out: Path, dst: Path, chain: _Chain) -> int:
    from kls_fusion.io.gps_time import unix_ns_to_gps_seconds
    from kls_fusion.io.trajectory_formats import navigation_angles
    from kls_fusion.io.tum import read_tum

    poses = read_tum(out / "trajectory.tum")
    lla, ang, _ = navigation_angles(poses, chain.frame)
    xyz = chain(poses.p)
    unit = "m"
    header = (f"gps_time_s,x_{unit},y_{unit},z_{unit},roll_deg,pitch_deg,heading_deg\n"
              f"# x, y, z: {describe_spec(chain.dst_spec)}; GPS seconds since 1980-01-06 (leap-second table of "
              "kls_fusion.io.gps_time); heading from true north")
    table = np.column_stack([unix_ns_to_gps_seconds(poses.t_ns), xyz, np.degrees(ang)])
    with atomic_output(dst) as tmp, open(tmp, "wb") as fh:
        np.savetxt(fh, table, delimiter=",", header=header, comments="",
                   fmt=["%.6f", "%.4f", "%.4f", "%.4f", "%.5f", "%.5f", "%.5f"])
    return len(poses)


def export(out: str | Path, crs: Any, *, fmt: str = "laz", dest: str | Path | None = None,
           overwrite: bool = False, log: Callable[[str], None] = print) -> dict[str, Any]:
    """Re-write a finished run's clouds and trajectory in CRS ``crs`` (as ``frame.output_crs``) and
    format ``fmt``; returns what export.json says.  See the module doc."""
    out = Path(out)
    fmt = fmt.lower()
    if fmt not in FORMATS:
        raise ConfigError(f"--format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    if fmt == "copc" and not copc_available():
        raise ConfigError("--format copc needs the copclib package (pip install copclib); use laz or las")
    report = _finished_run(out)
    origin_list = (report.get("inputs") or {}).get("map_origin_lla")
    if not origin_list or len(origin_list) != 3:
        raise DataError(f"{out}/report.json has no inputs.map_origin_lla: cannot place the map frame")
    origin = (float(origin_list[0]), float(origin_list[1]), float(origin_list[2]))
    spec = check_output_crs(crs, "--crs")
    target = _target_crs(spec, origin)
    if spec:
        crs_transform(spec, origin)  # a missing geoid grid is refused before any file is written
    dest = Path(dest) if dest is not None else out / f"export_{spec_slug(spec)}"
    if dest.exists() and any(dest.iterdir()) and not overwrite:
        raise OutputError(f"{dest} exists and is not empty; pass --overwrite to replace its files or choose --dest")
    dest.mkdir(parents=True, exist_ok=True)
    done: dict[str, Any] = {"source": str(out), "crs": spec or "map ENU", "format": fmt, "files": {}}
    for name in CLOUDS:
        src = out / name
        if not src.exists():
            continue
        info = read_cloud_info(src)
        if info.crs is None:
            raise DataError(f"{src} has no CRS: cannot transform it")
        chain = _Chain(info.crs, spec, origin)
        target_file = dest / (Path(name).stem + FORMATS[fmt])
        log(f"[export] {src} -> {target_file} ({describe_spec(spec)})")
        n = _export_copc(src, target_file, chain, target) if fmt == "copc" else \
            _export_las(src, target_file, chain, target, compress=fmt == "laz")
        done["files"][target_file.name] = {"points": n, **chain.report()}
    if (out / "trajectory.tum").exists():
        chain = _Chain(CloudCRS(origin_lla=origin), spec, origin)
        n = _export_trajectory(out, dest / "trajectory.csv", chain)
        done["files"]["trajectory.csv"] = {"poses": n, **chain.report()}
        log(f"[export] {out / 'trajectory.tum'} -> {dest / 'trajectory.csv'}")
    if not done["files"]:
        raise DataError(f"{out} holds no cloud.laz or trajectory.tum to export")
    write_text_atomic(dest / "export.json", json.dumps(done, indent=2))
    return done
