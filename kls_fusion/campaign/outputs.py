"""The campaign's deliverables: corrected trajectories, one tiled cloud with a tile index.

* ``OUT/trajectories/<run>.tum``: each run's ``trajectory.tum`` through its campaign correction
  (``p' = R (p - o) + o + t``, ``R_map_imu' = R R_map_imu``).
* ``OUT/tiles/tile_<ix>_<iy>.laz``: every point of every adjusted run on a square grid of
  ``campaign.tiling.tile_size_m`` (tile (ix, iy) covers ``[ix s, (ix + 1) s) x [iy s, (iy + 1) s)``
  in the cloud's x, y), written by :class:`kls_fusion.io.clouds.CloudWriter` with ``rotation_id``
  = the run index (so ``point_source_id`` is the run index) and the extra dimension
  ``run_rotation`` = the point's rotation id in its run.
* ``OUT/tiles/index.csv`` and ``index.geojson``: per tile its file, bounds, point count and runs.

The tiles are built in two kinds of Dask task: one per run splits its corrected cloud into
per-tile parts (``tiles/.parts/<tile>/<run>.npz``), one per tile writes the LAZ from its parts.
With a projected output CRS the correction (map ENU) is applied along the CRS axes about the run
origin transformed into the CRS: the grid convergence (a few degrees at most) turns a centimetre
offset by well under a millimetre.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from kls_fusion.campaign.adjustment import RunCorrection
from kls_fusion.errors import DataError
from kls_fusion.geometry import so3
from kls_fusion.io.output_folder import atomic_output, write_text_atomic

PARTS = ".parts"


def correct_trajectory(src: Path, dst: Path, corr: RunCorrection) -> int:
    """Write ``src`` (TUM, map frame) through ``corr`` to ``dst``; returns the pose count."""
    from kls_fusion.io.tum import read_tum, write_tum
    from kls_fusion.types import PoseSamples

    poses = read_tum(src)
    q_corr = so3.matrix_to_quat(corr.R)
    q = so3.quat_normalize(so3.quat_multiply(np.broadcast_to(q_corr, poses.q.shape), poses.q))
    write_tum(dst, PoseSamples(t_ns=poses.t_ns, p=corr.apply(poses.p), q=q))
    return len(poses.t_ns)


def _tile_key(ix: int, iy: int) -> str:
    return f"{ix}_{iy}"


def split_run_cloud(cloud: Path, corr: RunCorrection, origin_out: np.ndarray, run_index: int,
                    tile_size: float, parts: Path) -> dict[str, int]:
    """A run's cloud (in the output CRS) corrected and cut into per-tile parts; {tile key: points}.

    ``origin_out``: the correction's origin in the output CRS (the run's map-frame origin transformed)."""
    from kls_fusion.io.clouds import iter_cloud_chunks

    if not cloud.exists():
        raise DataError(f"run {run_index}: its cloud {cloud} is missing (the run did not reach step 7)")
    shifted = RunCorrection(corr.offset, corr.rotvec, np.asarray(origin_out, float))
    pieces: dict[str, list[dict[str, np.ndarray]]] = {}
    for chunk in iter_cloud_chunks(cloud):
        xyz = shifted.apply(chunk.xyz)
        ij = np.floor(xyz[:, :2] / tile_size).astype(np.int64)
        keys, inverse = np.unique(ij, axis=0, return_inverse=True)
        inverse = inverse.ravel()
        order = np.argsort(inverse, kind="stable")
        bounds = np.searchsorted(inverse[order], np.arange(len(keys) + 1))
        gps = chunk.gps_time if chunk.gps_time is not None else np.zeros(len(xyz))
        inten = chunk.intensity if chunk.intensity is not None else np.zeros(len(xyz), np.uint16)
        rot = chunk.source_id if chunk.source_id is not None else np.zeros(len(xyz), np.uint32)
        for k, (ix, iy) in enumerate(keys):
            sel = order[bounds[k]:bounds[k + 1]]
            pieces.setdefault(_tile_key(int(ix), int(iy)), []).append(
                {"xyz": xyz[sel], "gps_time": gps[sel], "intensity": inten[sel], "rotation": rot[sel]})
    counts: dict[str, int] = {}
    for key, chunks in pieces.items():
        folder = parts / key
        folder.mkdir(parents=True, exist_ok=True)
        merged = {name: np.concatenate([c[name] for c in chunks]) for name in chunks[0]}
        with atomic_output(folder / f"{run_index}.npz") as tmp, open(tmp, "wb") as fh:
            np.savez(fh, **merged)
        counts[key] = int(len(merged["xyz"]))
    return counts


def write_tile(parts: Path, key: str, out: Path, crs_wkt_source: Path) -> dict[str, object]:
    """Tile ``key`` from its parts into ``out`` (LAZ); its index row."""
    from kls_fusion.io.clouds import CloudWriter, read_cloud_info

    crs = read_cloud_info(crs_wkt_source).crs
    files = sorted((parts / key).glob("*.npz"), key=lambda p: int(p.stem))
    runs: list[int] = []
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    n = 0
    with CloudWriter(out, crs=crs, rotation_id=True, extra_dims={"run_rotation": np.uint32}) as writer:
        for f in files:
            with np.load(f) as part:
                xyz = part["xyz"]
                run = int(f.stem)
                writer.write(xyz, gps_time=part["gps_time"], intensity=part["intensity"],
                             rotation_id=np.full(len(xyz), run, np.uint32),
                             extra={"run_rotation": part["rotation"].astype(np.uint32)})
            runs.append(run)
            lo, hi = np.minimum(lo, xyz.min(axis=0)), np.maximum(hi, xyz.max(axis=0))
            n += len(xyz)
    return {"tile": key, "file": out.name, "points": n, "runs": runs,
            "min": [float(v) for v in lo], "max": [float(v) for v in hi]}


def write_tile_index(rows: list[dict[str, object]], tiles: Path, tile_size: float, crs: str) -> None:
    """tiles/index.csv and tiles/index.geojson (one polygon per tile, in the cloud's x, y)."""
    lines = ["tile,file,points,runs,x_min,y_min,x_max,y_max"]
    features = []
    for row in sorted(rows, key=lambda r: str(r["tile"])):
        ix, iy = (int(v) for v in str(row["tile"]).split("_"))
        x0, y0, x1, y1 = ix * tile_size, iy * tile_size, (ix + 1) * tile_size, (iy + 1) * tile_size
        runs = row["runs"] if isinstance(row["runs"], list) else []
        lines.append(f"{row['tile']},{row['file']},{row['points']},{' '.join(map(str, runs))},{x0},{y0},{x1},{y1}")
        features.append({"type": "Feature", "properties": {k: v for k, v in row.items()},
                         "geometry": {"type": "Polygon",
                                      "coordinates": [[[x0, y0], [x1, y0], [x1, y1], [x0, y1], [x0, y0]]]}})
    write_text_atomic(tiles / "index.csv", "\n".join(lines) + "\n")
    write_text_atomic(tiles / "index.geojson", json.dumps(
        {"type": "FeatureCollection", "crs_description": crs, "tile_size_m": tile_size, "features": features}, indent=1))
