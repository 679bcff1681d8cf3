"""Final files appear under their name only when complete; a full disk is an OutputError naming the file;
the folder lock and the check of an earlier run's outputs (kls_fusion.io.output_folder)."""
from __future__ import annotations

import errno
import fcntl
import json
import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from kls_fusion.errors import OutputError
from kls_fusion.geometry.local_frame import LocalFrame
from kls_fusion.io.clouds import CloudCRS, CloudWriter, read_cloud
from kls_fusion.io.output_folder import LOCK_NAME, atomic_output, claim_folder, lock_folder, make_folder
from kls_fusion.io.trajectory_formats import read_sbet, write_geodetic_csv, write_sbet, write_smrmsg
from kls_fusion.io.tum import read_tum, write_tum
from kls_fusion.types import PoseSamples

ORIGIN = (48.1, 11.5, 520.0)


def _poses(n: int = 50) -> PoseSamples:
    t = 1_700_000_000_000_000_000 + np.arange(n, dtype=np.int64) * 10_000_000
    p = np.column_stack([np.linspace(0, 5, n), np.zeros(n), np.zeros(n)])
    q = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
    return PoseSamples(t_ns=t, p=p, q=q)


def _full(*args, **kwargs):
    raise OSError(errno.ENOSPC, "No space left on device")


class Explode:
    """Rows that fail after the first two (an error half-way through writing)."""

    def __init__(self, rows: np.ndarray) -> None:
        self.rows = rows

    def __iter__(self):
        for i, r in enumerate(self.rows):
            if i == 2:
                raise KeyboardInterrupt
            yield r


def test_an_interrupted_cloud_leaves_the_older_file_and_no_partial(tmp_path: Path) -> None:
    path = tmp_path / "cloud.laz"
    xyz = np.random.default_rng(1).uniform(-10, 10, (1000, 3))
    with CloudWriter(path, crs=CloudCRS(origin_lla=ORIGIN)) as w:
        w.write(xyz)
    with pytest.raises(KeyboardInterrupt):
        with CloudWriter(path, crs=CloudCRS(origin_lla=ORIGIN)) as w:
            w.write(xyz[:10] + 100.0)
            assert (tmp_path / "cloud.laz.partial").exists() and len(read_cloud(path)) == 1000
            raise KeyboardInterrupt
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cloud.laz"]
    np.testing.assert_allclose(read_cloud(path).xyz, xyz, atol=1e-4)


@pytest.mark.parametrize("suffix", [".laz", ".ply"])
def test_a_full_disk_while_writing_a_cloud_is_an_output_error_naming_it(tmp_path: Path, suffix: str,
                                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    import laspy

    path = tmp_path / f"cloud{suffix}"
    if suffix == ".laz":
        monkeypatch.setattr(laspy.LasWriter, "write_points", _full)
    else:
        monkeypatch.setattr(CloudWriter, "_write_ply", _full)
    with pytest.raises(OutputError, match=f"cannot write {path}: the disk is full"):
        with CloudWriter(path) as w:
            w.write(np.zeros((5, 3)))
    assert list(tmp_path.iterdir()) == []


def test_a_cloud_is_named_only_when_closed(tmp_path: Path) -> None:
    path = tmp_path / "cloud.las"
    w = CloudWriter(path, rotation_id=True)
    w.write(np.ones((3, 3)), rotation_id=np.arange(3))
    assert not path.exists()
    w.close()
    assert len(read_cloud(path)) == 3 and not (tmp_path / "cloud.las.partial").exists()


def test_trajectory_writers_are_atomic(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    poses = _poses()
    tum = tmp_path / "trajectory.tum"
    write_tum(tum, poses)
    before = tum.read_text()
    broken = SimpleNamespace(t_ns=poses.t_ns, p=Explode(poses.p + 1.0), q=poses.q)
    with pytest.raises(KeyboardInterrupt):
        write_tum(tum, broken)
    assert tum.read_text() == before and len(read_tum(tum)) == len(poses)

    frame = LocalFrame(np.array(ORIGIN))
    sbet = tmp_path / "trajectory.sbet"
    write_sbet(sbet, poses, frame)
    assert read_sbet(sbet).shape == (len(poses), 17)
    monkeypatch.setattr(np, "savetxt", _full)
    with pytest.raises(OutputError, match="trajectory.csv: the disk is full"):
        write_geodetic_csv(tmp_path / "trajectory.csv", poses, frame)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["trajectory.sbet", "trajectory.tum", "trajectory_sbet.json"]


def test_smrmsg_is_written_whole(tmp_path: Path) -> None:
    t = _poses(4).t_ns
    write_smrmsg(tmp_path / "s.out", t, np.full((4, 9), 0.01))
    assert (tmp_path / "s.out").stat().st_size == 4 * 10 * 8
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.out"]


def test_atomic_output_renames_a_folder_over_an_older_one(tmp_path: Path) -> None:
    target = tmp_path / "trajectory_bag"
    target.mkdir()
    (target / "old").write_text("old")
    with atomic_output(target) as tmp:
        tmp.mkdir()
        (tmp / "new").write_text("new")
        assert (target / "old").exists()
    assert sorted(p.name for p in target.iterdir()) == ["new"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["trajectory_bag"]


def test_make_folder_names_what_is_wrong(tmp_path: Path) -> None:
    f = tmp_path / "f"
    f.write_text("")
    with pytest.raises(OutputError, match="is a file, not a folder"):
        make_folder(f)
    with pytest.raises(OutputError, match=f"{f} is a file"):
        make_folder(f / "a" / "b")
    assert make_folder(tmp_path / "new" / "deep").is_dir()


def test_the_lock_is_exclusive_names_the_holder_and_dies_with_it(tmp_path: Path) -> None:
    lock = lock_folder(tmp_path, command="kls-fusion process A")
    info = json.loads((tmp_path / LOCK_NAME).read_text())
    assert info["pid"] == os.getpid() and info["command"] == "kls-fusion process A"
    # another process cannot take it (flock locks conflict between open files, also in one process)
    code = ("import fcntl, sys; fh = open(sys.argv[1], 'r+');\n"
            "try:\n    fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)\nexcept OSError:\n    sys.exit(7)\n")
    assert subprocess.run([sys.executable, "-c", code, str(tmp_path / LOCK_NAME)]).returncode == 7
    with pytest.raises(OutputError, match=f"pid {os.getpid()} on .*kls-fusion process A"):
        lock_folder(tmp_path)
    lock.release()
    assert subprocess.run([sys.executable, "-c", code, str(tmp_path / LOCK_NAME)]).returncode == 0
    # a killed holder leaves no stale lock
    holder = subprocess.Popen([sys.executable, "-c",
                               "import sys, time; from kls_fusion.io.output_folder import lock_folder; "
                               "lock = lock_folder(sys.argv[1]); print('locked', flush=True); time.sleep(60)",
                               str(tmp_path)], stdout=subprocess.PIPE, text=True)
    assert holder.stdout is not None and holder.stdout.readline().strip() == "locked"
    with pytest.raises(OutputError, match=f"pid {holder.pid}"):
        lock_folder(tmp_path)
    holder.kill()
    holder.wait()
    lock_folder(tmp_path).release()


def test_claim_folder_refuses_earlier_outputs_unless_overwrite(tmp_path: Path) -> None:
    out = tmp_path / "eval"
    out.mkdir()
    (out / "evaluation.json").write_text("{}")
    (out / "notes.txt").write_text("mine")
    with pytest.raises(OutputError, match="holds the outputs of an earlier run .*evaluation.json.*--overwrite"):
        claim_folder(out, ("evaluation.json", "plot.png"), overwrite=False)
    claim_folder(out, ("evaluation.json", "plot.png"), overwrite=True).release()
    assert sorted(p.name for p in out.iterdir()) == sorted([LOCK_NAME, "notes.txt"])


def test_a_held_lock_is_not_inherited_by_forked_workers(tmp_path: Path) -> None:
    """The worker pool forks while the run holds the lock: after the parent releases it, no child keeps it."""
    from kls_fusion.pipeline.workers import ordered_map

    lock = lock_folder(tmp_path)
    results = ordered_map(_sleepy, range(4), None, 2)
    assert next(results) == 0  # workers are alive now
    lock.release()
    with open(tmp_path / LOCK_NAME) as fh:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)  # free although the workers still run
    assert list(results) == [1, 2, 3]


def _sleepy(context, item):
    return item
