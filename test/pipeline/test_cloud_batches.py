"""Step 7 in batches: the batched, packed path gives the single-batch cloud, and the batch size
bounds the arrays of a worker task."""
from __future__ import annotations

import numpy as np
import pytest

from kls_fusion.geometry import so3
from kls_fusion.geometry.pose_interpolation import PoseInterpolator
from kls_fusion.io.clouds import CloudCRS, CloudWriter, read_cloud
from kls_fusion.lidar.georeference import ScannerMount
from kls_fusion.lidar.segments import Segments
from kls_fusion.pipeline import steps
from kls_fusion.types import PoseSamples, Scan

T0 = 1_700_000_000_000_000_000
ORIGIN = (48.1, 11.6, 520.0)


def _context(batch_packer: object = None) -> steps.CloudContext:
    t = T0 + np.arange(0, 4001, dtype=np.int64) * 1_000_000  # 4 s at 1 kHz
    s = (t - T0) * 1e-9
    p = np.stack([8.0 * s + 1000.0, 2.0 * np.sin(0.3 * s) - 500.0, 0.1 * s + 30.0], axis=1)
    phi = np.stack([0.01 * np.sin(s), 0.02 * np.cos(s), 0.4 * s], axis=1)
    traj = PoseInterpolator(PoseSamples(t, p, so3.matrix_to_quat(so3.exp(phi))), out_of_range="nan")
    mount = ScannerMount(so3.exp(np.array([0.01, -0.02, 0.03])), np.array([0.1, 0.0, 0.3]))
    starts = T0 + np.arange(0, 4, dtype=np.int64) * 1_000_000_000
    segs = Segments(starts, starts + 1_000_000_000, np.ones(4, np.int8), np.full(4, np.pi))
    return steps.CloudContext(traj, mount, 1.0, 60.0, int(t[0]) + 50_000_000, int(t[-1]) - 50_000_000,
                              segs, None, None, batch_packer)  # type: ignore[arg-type]


def _messages(rng: np.random.Generator) -> list[Scan]:
    """Messages of varied sizes (one larger than the batch), some points out of range or time."""
    sizes = [700, 3100, 10, 0, 5000, 2200, 1900]
    out, t = [], T0
    for n in sizes:
        tt = t + np.sort(rng.integers(0, 500_000_000, n)).astype(np.int64)
        x = rng.normal(size=(n, 3)) * 25.0
        x[::37] *= 0.01  # inside the minimum range
        out.append(Scan(tt, x, rng.random(n).astype(np.float32) * 300.0, stamp_ns=t))
        t += 500_000_000
    return out


def test_batches_split_messages_and_keep_the_order() -> None:
    msgs = _messages(np.random.default_rng(1))
    batches = list(steps.cloud_batches(msgs, 1000))
    sizes = [sum(len(s) for s in b) for b in batches]
    assert max(sizes) <= 1000  # a 5000-point message is split: the batch size bounds every task
    assert sum(sizes) == sum(len(m) for m in msgs) and all(n == 1000 for n in sizes[:-1])
    t = np.concatenate([s.t_ns for b in batches for s in b])
    assert np.array_equal(t, np.concatenate([m.t_ns for m in msgs]))


def test_batched_cloud_equals_single_batch(tmp_path: pytest.TempPathFactory) -> None:
    msgs = _messages(np.random.default_rng(2))
    ctx = _context()
    # reference: every point at once, filtered as the step's rule says (np.linalg.norm range)
    whole = Scan.concat(msgs)
    rng = np.linalg.norm(whole.xyz, axis=1)
    keep = (whole.t_ns >= ctx.t0) & (whole.t_ns <= ctx.t1) & (rng >= ctx.min_range) & (rng <= ctx.max_range)
    assert 0 < keep.sum() < len(whole)
    ref = ctx.traj.imu_to_map(whole.t_ns[keep], whole.xyz[keep], ctx.mount)
    xyz1, t1, i1, r1 = steps.georeference_points(ctx, msgs)
    assert np.abs(xyz1 - ref).max() < 1e-9 and np.array_equal(t1, whole.t_ns[keep])

    parts = [steps.georeference_points(ctx, b) for b in steps.cloud_batches(msgs, 1000)]
    xyz2 = np.concatenate([p[0] for p in parts])
    assert np.abs(xyz2 - xyz1).max() < 1e-9
    assert np.array_equal(np.concatenate([p[1] for p in parts]), t1)
    assert np.array_equal(np.concatenate([p[2] for p in parts]), i1)
    assert np.array_equal(np.concatenate([p[3] for p in parts]), r1)
    assert set(np.unique(r1)) <= {0, 1, 2, 3}

    # the LAZ file of the packed batches (what the workers send) equals a single write of the arrays
    crs = CloudCRS(origin_lla=ORIGIN)
    offset = steps.cloud_offset(ctx.traj)
    with CloudWriter(tmp_path / "one.laz", crs=crs, rotation_id=True, offset=offset) as w:
        w.write(xyz1, t_ns=t1, intensity=i1, rotation_id=r1)
    with CloudWriter(tmp_path / "batched.laz", crs=crs, rotation_id=True, offset=offset) as w:
        bctx = ctx._replace(packer=w.packer())
        for b in steps.cloud_batches(msgs, 1000):
            records, sample_xyz, sample_t = steps._georeference_batch(bctx, b)
            assert len(records) <= 1000 and records.dtype.itemsize == 34  # format 6 + uint32 rotation id
            assert len(sample_xyz) == len(sample_t) == -(-len(records) // steps.CLOUD_SAMPLE_EVERY)
            w.write_packed(records)
    a, b = read_cloud(tmp_path / "one.laz"), read_cloud(tmp_path / "batched.laz")
    assert len(a) == len(b) == len(xyz1)
    assert np.array_equal(a.xyz, b.xyz) and np.array_equal(a.gps_time, b.gps_time)
    assert np.array_equal(a.source_id, b.source_id) and np.array_equal(a.intensity, b.intensity)
    assert np.abs(a.xyz - xyz1).max() <= 0.5e-4 + 1e-9  # 0.1 mm integers


def test_offset_is_the_trajectory_centre() -> None:
    ctx = _context()
    off = steps.cloud_offset(ctx.traj)
    p = ctx.traj.poses.p
    assert np.array_equal(off, np.round(0.5 * (p.min(axis=0) + p.max(axis=0))))


def test_write_packed_refuses_foreign_records(tmp_path: pytest.TempPathFactory) -> None:
    from kls_fusion.errors import DataError

    with CloudWriter(tmp_path / "a.laz", rotation_id=True, offset=np.zeros(3)) as w:
        other = np.zeros(3, dtype=[("X", "<i4")])
        with pytest.raises(DataError, match="layout"):
            w.write_packed(other)
    with pytest.raises(DataError, match="offset"):
        CloudWriter(tmp_path / "b.laz").packer()
