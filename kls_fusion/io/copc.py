"""COPC (Cloud Optimized Point Cloud, LAZ 1.4) output through copclib.

:func:`write_copc` reads a LAS/LAZ file written by :class:`~kls_fusion.io.clouds.CloudWriter`,
moves its points (``transform``: (n, 3) -> (n, 3), e.g. into another CRS) and writes a COPC file:
an octree whose root cube holds the bounding box; level d holds at most one point per cell of a
128^3 grid of each node (the first in the file's order among the points no coarser level took),
the points left after level :data:`MAX_DEPTH` go to that level's nodes.  Every record field (time,
intensity, reflectance, scan angle, returns, rotation id) is copied unchanged.

copclib writes its extra-bytes VLR as one undocumented byte per extra byte; the VLR block is
rewritten afterwards, at the same size (so every offset stays valid), with the real extra-bytes
descriptors (``rotation_id`` uint32, ``reflectance`` float32, ...) and the kls_fusion CRS VLR in the
space this frees.  The whole cloud is held in memory (about 60 bytes a point).
"""
from __future__ import annotations

import json
import struct
from pathlib import Path
from typing import Any

import numpy as np

from kls_fusion.errors import DataError

MAX_DEPTH = 11
CELLS = 128  # grid cells per node edge
LAS_SCALE = 1e-4
_EB_TYPES = {"u1": 1, "i1": 2, "u2": 3, "i2": 4, "u4": 5, "i4": 6, "u8": 7, "i8": 8, "f4": 9, "f8": 10}


def octree_levels(xyz: np.ndarray, cube_min: np.ndarray, edge: float) -> tuple[np.ndarray, np.ndarray]:
    """(depth (n,), node (n, 3)) of every point in the octree described in the module doc."""
    n = len(xyz)
    depth = np.full(n, -1, dtype=np.int64)
    node = np.zeros((n, 3), dtype=np.int64)
    rel = (np.asarray(xyz, dtype=np.float64) - cube_min) / edge  # 0..1
    left = np.arange(n)
    for d in range(MAX_DEPTH + 1):
        if not len(left):
            break
        cells = CELLS * 2**d
        g = np.clip(np.floor(rel[left] * cells).astype(np.int64), 0, cells - 1)
        if d == MAX_DEPTH:
            take = np.arange(len(left))
        else:
            key = (g[:, 0] * cells + g[:, 1]) * cells + g[:, 2]
            _, take = np.unique(key, return_index=True)
        idx = left[take]
        depth[idx] = d
        node[idx] = g[take] // CELLS
        keep = np.ones(len(left), dtype=bool)
        keep[take] = False
        left = left[keep]
    return depth, node


def _eb_descriptor(name: str, dtype: np.dtype, description: str) -> bytes:
    """One 192-byte LAS 1.4 extra-bytes descriptor (no options)."""
    code = _EB_TYPES[np.dtype(dtype).str[1:]]
    return (struct.pack("<2sBB", b"\0\0", code, 0) + name.encode()[:32].ljust(32, b"\0") + b"\0" * 4
            + b"\0" * 24 * 3 + b"\0" * 24 + b"\0" * 24 + description.encode()[:32].ljust(32, b"\0"))


def _rewrite_vlrs(path: Path, extra: list[tuple[str, np.dtype, str]], kls_meta: dict[str, Any]) -> None:
    """Replace copclib's extra-bytes VLR by real descriptors and fill the freed bytes with the kls_fusion VLR."""
    with open(path, "r+b") as fh:
        head = fh.read(375)
        header_size, offset_to_points, n_vlrs = struct.unpack_from("<HIL", head, 94)
        fh.seek(header_size)
        block = fh.read(offset_to_points - header_size)
        vlrs, pos = [], 0
        for _ in range(n_vlrs):
            user = block[pos + 2:pos + 18].rstrip(b"\0").decode("ascii", "replace")
            record, length = struct.unpack_from("<HH", block, pos + 18)
            vlrs.append((user, record, block[pos:pos + 54 + length]))
            pos += 54 + length
        tail = block[pos:]
        out: list[bytes] = []
        freed = 0
        for user, record, raw in vlrs:
            if (user, record) == ("LASF_Spec", 4):
                payload = b"".join(_eb_descriptor(*e) for e in extra)
                freed = len(raw) - 54 - len(payload)
                out.append(raw[:20] + struct.pack("<H", len(payload)) + raw[22:54] + payload)
            else:
                out.append(raw)
        text = json.dumps(kls_meta).encode()
        if freed < 54 + len(text):
            raise DataError(f"{path}: no room for the kls_fusion CRS VLR in the COPC header ({freed} bytes)")
        payload = text.ljust(freed - 54, b" ")
        vlr = (struct.pack("<H", 0) + b"kls_fusion".ljust(16, b"\0") + struct.pack("<HH", 1, len(payload))
               + b"kls_fusion CRS".ljust(32, b"\0") + payload)
        out.append(vlr)
        new = b"".join(out) + tail
        assert len(new) == len(block)
        fh.seek(94 + 6)
        fh.write(struct.pack("<L", n_vlrs + 1))
        fh.seek(header_size)
        fh.write(new)


def write_copc(src: str | Path, dst: str | Path, transform: Any, wkt: str, kls_meta: dict[str, Any] | None = None) -> int:
    """Write ``src`` (LAS/LAZ) as COPC ``dst`` with coordinates ``transform(xyz)`` and CRS ``wkt``; returns the count."""
    import copclib
    import laspy

    src, dst = Path(src), Path(dst)
    las = laspy.read(src)
    h = las.header
    if h.point_format.id not in (6, 7, 8):
        raise DataError(f"{src}: COPC needs LAS point format 6, 7 or 8, the file has {h.point_format.id}")
    n = len(las.points)
    if n == 0:
        raise DataError(f"{src} has no points: COPC needs at least one")
    xyz = transform(np.column_stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)]))
    lo, hi = xyz.min(axis=0), xyz.max(axis=0)
    offset = np.round(0.5 * (lo + hi))
    edge = float(np.max(hi - lo)) * (1 + 1e-9) + LAS_SCALE
    cube_min = 0.5 * (lo + hi) - 0.5 * edge
    rec = las.points.array.copy()
    ints = np.round((xyz - offset) / LAS_SCALE)
    if np.any(np.abs(ints) > 2**31 - 1):
        raise DataError(f"{dst}: points beyond the int32 range about the offset {offset.tolist()}")
    rec["X"], rec["Y"], rec["Z"] = (ints[:, i].astype(np.int32) for i in range(3))
    depth, node = octree_levels(xyz, cube_min, edge)
    extra = [(name, h.point_format.dimension_by_name(name).dtype,
              str(getattr(h.point_format.dimension_by_name(name), "description", "") or ""))
             for name in h.point_format.extra_dimension_names]
    eb_bytes = sum(np.dtype(e[1]).itemsize for e in extra)
    scale = copclib.Vector3(LAS_SCALE, LAS_SCALE, LAS_SCALE)
    cfg = copclib.CopcConfigWriter(h.point_format.id, scale, copclib.Vector3(*offset.tolist()), wkt,
                                   copclib.EbVlr(eb_bytes))
    info = cfg.copc_info
    centre = cube_min + 0.5 * edge
    info.center_x, info.center_y, info.center_z = (float(v) for v in centre)
    info.halfsize = 0.5 * edge
    info.spacing = edge / CELLS
    lh = cfg.las_header
    lh.min = copclib.Vector3(*lo.tolist())
    lh.max = copclib.Vector3(*hi.tolist())
    lh.generating_software = h.generating_software
    lh.system_identifier = h.system_identifier
    lh.SetGpsTimeBit()
    lh.points_by_return = [int(v) for v in np.bincount(np.asarray(las.return_number), minlength=16)[1:16]]
    writer = copclib.FileWriter(str(dst), cfg)
    order = np.lexsort((node[:, 2], node[:, 1], node[:, 0], depth))
    keys = np.column_stack([depth, node])[order]
    starts = np.flatnonzero(np.r_[True, np.any(np.diff(keys, axis=0) != 0, axis=1)])
    ends = np.r_[starts[1:], len(order)]
    raw = rec[order]
    for a, b in zip(starts, ends):
        d, x, y, z = (int(v) for v in keys[a])
        chunk = np.frombuffer(raw[a:b].tobytes(), dtype=np.int8)
        writer.AddNode(copclib.VoxelKey(d, x, y, z), copclib.VectorChar(chunk))
    writer.Close()
    _rewrite_vlrs(dst, extra, kls_meta or {})
    return n
