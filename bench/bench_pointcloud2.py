"""PointCloud2 <-> Scan throughput on a 1 M point cloud.

    .venv/bin/python bench/bench_pointcloud2.py [--points 1000000] [--repeat 5]

Builds a padded cloud as many drivers publish it (x, y, z float32, 4 pad bytes,
intensity float32, time float64 relative seconds, ring uint16, point_step 32, plus row
padding on a height-2 cloud), then times ``scan_from_msg`` and ``scan_to_msg`` (best of
``--repeat``) and prints ms and Mpoints/s.  CDR (de)serialization by rosbags is shown
for reference.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from kls_fusion.types import Scan  # noqa: E402
from msg_adapters.pointcloud2 import cloud_msg, scan_from_msg, scan_to_msg  # noqa: E402
from msg_adapters.typesys import jazzy_typestore  # noqa: E402

STAMP = 1_700_000_000_000_000_000


def padded_cloud(n: int, seed: int = 0) -> object:
    """A height-1 PointCloud2 of ``n`` points with per-point padding (point_step 32)."""
    rng = np.random.default_rng(seed)
    dt = np.dtype({"names": ["x", "y", "z", "intensity", "time", "ring"],
                   "formats": ["<f4", "<f4", "<f4", "<f4", "<f8", "<u2"],
                   "offsets": [0, 4, 8, 16, 20, 28], "itemsize": 32})
    pts = np.zeros(n, dtype=dt)
    pts["x"], pts["y"], pts["z"] = (rng.normal(size=(3, n)) * 30).astype(np.float32)
    pts["intensity"] = rng.random(n).astype(np.float32)
    pts["time"] = np.sort(rng.random(n)) * 0.05
    pts["ring"] = rng.integers(0, 128, n)
    return cloud_msg(pts, stamp_ns=STAMP, frame_id="scanner", height=2 if n % 2 == 0 else 1, is_dense=True)


def best_of(fn, repeat: int) -> tuple[float, object]:  # type: ignore[no-untyped-def]
    best, out = float("inf"), None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=1_000_000)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    n = args.points
    msg = padded_cloud(n)
    # row padding as well: rebuild the same cloud with 16 spare bytes per row
    row_step = msg.row_step + 16
    data = np.zeros(row_step * msg.height, dtype=np.uint8)
    rows = np.frombuffer(bytes(msg.data), dtype=np.uint8).reshape(msg.height, msg.row_step)
    data.reshape(msg.height, row_step)[:, : msg.row_step] = rows
    msg_rowpad = type(msg)(header=msg.header, height=msg.height, width=msg.width, fields=msg.fields,
                           is_bigendian=False, point_step=msg.point_step, row_step=row_step, data=data, is_dense=True)

    def report(label: str, seconds: float) -> None:
        print(f"{label:44s} {seconds * 1e3:9.1f} ms  {n / seconds * 1e-6:8.1f} Mpoints/s")

    print(f"{n} points, point_step {msg.point_step}, height {msg.height}, best of {args.repeat}")
    t, scan = best_of(lambda: scan_from_msg(msg), args.repeat)
    assert len(scan) == n and scan.time_source == "relative_s"
    report("scan_from_msg (point padding)", t)
    t, scan2 = best_of(lambda: scan_from_msg(msg_rowpad), args.repeat)
    assert np.array_equal(scan2.t_ns, scan.t_ns)
    report("scan_from_msg (point + row padding)", t)
    scan = Scan(t_ns=scan.t_ns, xyz=scan.xyz, intensity=scan.intensity, stamp_ns=STAMP)
    for conv in ("relative_s", "relative_ns", "absolute_s"):
        t, _ = best_of(lambda c=conv: scan_to_msg(scan, time_convention=c), args.repeat)
        report(f"scan_to_msg ({conv})", t)
    ts = jazzy_typestore()
    t, raw = best_of(lambda: ts.serialize_cdr(msg, "sensor_msgs/msg/PointCloud2"), args.repeat)
    report("reference: rosbags serialize_cdr", t)
    t, _ = best_of(lambda: ts.deserialize_cdr(raw, "sensor_msgs/msg/PointCloud2"), args.repeat)
    report("reference: rosbags deserialize_cdr", t)


if __name__ == "__main__":
    main()
