"""CPU cost per point of the parts of step 7 (the cloud) on the clouds of a bag.

    .venv/bin/python bench/bench_cloud_step.py BAG --config CONFIG [--points 3000000]

Reads the first ``--points`` points of ``topics.points`` (decode), then runs each batch of
:data:`kls_fusion.pipeline.steps.CLOUD_BATCH_POINTS` through what a worker does
(:func:`~kls_fusion.pipeline.steps._georeference_batch`: range filter, georeference through a
smooth 1 kHz trajectory over the bag's times, LAS record packing), the pickling both ways
that the fork pool adds (ipc) and the writer (LAZ compression, header bounds), all in this
process.  Prints CPU microseconds per point of each part (user + system of all threads, so
the figures hold on a loaded machine) and the points/s one core and two cores would reach
when the step is CPU-bound.
"""
from __future__ import annotations

import argparse
import pickle
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from kls_fusion.config import load_config  # noqa: E402
from kls_fusion.geometry import so3  # noqa: E402
from kls_fusion.geometry.pose_interpolation import PoseInterpolator  # noqa: E402
from kls_fusion.io.clouds import CloudCRS, CloudWriter  # noqa: E402
from kls_fusion.io.sensor_data import iter_scans  # noqa: E402
from kls_fusion.lidar.georeference import ScannerMount  # noqa: E402
from kls_fusion.lidar.segments import Segments  # noqa: E402
from kls_fusion.pipeline import steps  # noqa: E402
from kls_fusion.types import PoseSamples, Scan  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("bag", type=Path)
    ap.add_argument("--config", type=Path, required=True)
    ap.add_argument("--points", type=int, default=3_000_000)
    args = ap.parse_args()
    cfg = load_config(args.config)
    c = time.process_time()
    msgs: list[Scan] = []
    n_read = 0
    for scan in iter_scans(args.bag, cfg):
        msgs.append(scan)
        n_read += len(scan)
        if n_read >= args.points:
            break
    t_decode = time.process_time() - c
    ta = min(int(m.t_ns.min()) for m in msgs if len(m))
    tb = max(int(m.t_ns.max()) for m in msgs if len(m))
    t = np.arange(ta - 10**9, tb + 10**9, 1_000_000, dtype=np.int64)
    s = (t - ta) * 1e-9
    p = np.stack([8.0 * s, np.sin(s), 0.1 * s], axis=1)
    phi = np.stack([0.01 * np.sin(s), 0.02 * np.cos(s), 0.3 * s], axis=1)
    traj = PoseInterpolator(PoseSamples(t, p, so3.matrix_to_quat(so3.exp(phi))), out_of_range="nan")
    mount = ScannerMount(so3.exp(np.array([0.01, -0.02, 0.03])), np.array([0.1, 0.0, 0.3]))
    starts = np.arange(ta, tb + 1, 10**9, dtype=np.int64)
    segs = Segments(starts, starts + 10**9, np.ones(len(starts), np.int8), np.full(len(starts), np.pi))
    parts = {"georeference + pack": 0.0, "ipc (pickle both ways)": 0.0, "write (LAZ compression)": 0.0}
    with tempfile.TemporaryDirectory() as tmp, \
            CloudWriter(Path(tmp) / "c.laz", crs=CloudCRS(origin_lla=(48.1, 11.6, 520.0)), rotation_id=True,
                        offset=steps.cloud_offset(traj)) as writer:
        ctx = steps.CloudContext(traj, mount, cfg.lidar.min_range, cfg.lidar.max_range, ta, tb, segs, None, None,
                                 writer.packer())
        for batch in steps.cloud_batches(msgs, steps.CLOUD_BATCH_POINTS):
            c = time.process_time()
            batch = pickle.loads(pickle.dumps(batch))
            parts["ipc (pickle both ways)"] += time.process_time() - c
            c = time.process_time()
            res = steps._georeference_batch(ctx, batch)
            parts["georeference + pack"] += time.process_time() - c
            c = time.process_time()
            res = pickle.loads(pickle.dumps(res))
            parts["ipc (pickle both ways)"] += time.process_time() - c
            c = time.process_time()
            writer.write_packed(res[0])
            parts["write (LAZ compression)"] += time.process_time() - c
        n = writer.count
    total = t_decode + sum(parts.values())
    print(f"{n_read} points decoded, {n} written ({len(msgs)} messages, batches of {steps.CLOUD_BATCH_POINTS})")
    print(f"  {'decode (bag read + PointCloud2)':<34} {t_decode / n_read * 1e6:6.3f} us/point CPU")
    for k, v in parts.items():
        print(f"  {k:<34} {v / n * 1e6:6.3f} us/point CPU")
    print(f"  {'total':<34} {total / n * 1e6:6.3f} us/point CPU -> {n / total / 1e6:.2f} M points/s per core, "
          f"{2 * n / total / 1e6:.2f} on 2 cores when CPU-bound")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
