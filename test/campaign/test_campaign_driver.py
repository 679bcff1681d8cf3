"""The campaign driver on a 2-worker LocalCluster with stand-in run tasks: a QC failure is
excluded without stopping the others, a killed worker's task is retried, a rerun resumes."""
from __future__ import annotations

import dataclasses
import json
import os
import sys
from pathlib import Path

import numpy as np
import pytest

from kls_fusion.campaign.adjustment import RunFeatures
from kls_fusion.campaign.driver import CampaignTasks, _gather_runs, run_campaign
from kls_fusion.campaign.runs import RunOutcome, completed_outcome, run_folder
from kls_fusion.campaign.spec import load_campaign
from kls_fusion.io.clouds import CloudCRS, read_cloud, write_cloud
from kls_fusion.io.tum import read_tum, write_tum
from kls_fusion.types import PoseSamples

distributed = pytest.importorskip("distributed")

ORIGIN = (48.1, 11.6, 520.0)
OFFSETS = np.array([[0.03, -0.02, 0.01], [-0.04, 0.01, -0.03], [0.0, 0.035, 0.02], [0.02, 0.0, -0.025]])
QC_FAIL = "c"  # the run whose quality control fails


def _planes() -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(11)
    c = np.column_stack([rng.uniform(-30, 30, 20), rng.uniform(-30, 30, 20), rng.uniform(0, 5, 20)])
    n = np.zeros((20, 3))
    n[np.arange(20) % 3 == 0] = [0, 0, 1]
    n[np.arange(20) % 3 == 1] = [1, 0, 0]
    n[np.arange(20) % 3 == 2] = [0, 1, 0]
    return c, n


def _features(index: int) -> RunFeatures:
    """Dense features on every plane, displaced by the run's datum offset."""
    from kls_fusion.lidar.correspondences import in_plane_axes

    c, n = _planes()
    rng = np.random.default_rng(index)
    k1, k2 = in_plane_axes(n)
    u = rng.uniform(-2.5, 2.5, (len(c), 30, 2))
    x = c[:, None] + u[..., :1] * k1[:, None] + u[..., 1:] * k2[:, None] + rng.normal(0, 0.002, (len(c), 30, 1)) * n[:, None]
    x = x.reshape(-1, 3) - OFFSETS[index]
    return RunFeatures(c=x, n=np.repeat(n, 30, axis=0), sigma_d=np.full(len(x), 0.002),
                       segment=np.arange(len(x)) // 10)


def _write_run(folder: Path, index: int, quality: str) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    t = 1_700_000_000_000_000_000 + np.arange(5) * 100_000_000
    write_tum(folder / "trajectory.tum", PoseSamples(t_ns=t, p=np.zeros((5, 3)) + [10.0 * index, 0, 0],
                                                     q=np.tile([0.0, 0.0, 0.0, 1.0], (5, 1))))
    xyz = np.array([[1.0, 1.0, 0.0], [60.0, 1.0, 0.0], [1.0, 60.0, 0.0]]) + [0.0, 0.5 * index, 0.0]
    write_cloud(folder / "cloud.laz", xyz, t_ns=t[:3], rotation_id=np.array([7, 8, 9], np.uint32),
                crs=CloudCRS(origin_lla=ORIGIN))
    report = {"run": {"status": "complete"}, "quality": {"status": quality, "checks": [
        {"check": "joint.residuals", "status": quality, "reason": "made up for the test"}]}, "timings_s": {"total": 1.0}}
    (folder / "report.json").write_text(json.dumps(report))


def fake_process(spec, index, out, resume, overwrite) -> RunOutcome:
    """A run task: counts its calls in OUT/calls; run 'd' fails on its first call."""
    run = spec.runs[index]
    calls = out / "calls"
    calls.mkdir(exist_ok=True)
    n = len(list(calls.glob(f"{run.name}-*")))
    (calls / f"{run.name}-{n}").touch()
    folder = run_folder(out, run)
    if run.name == "d" and n == 0:
        return RunOutcome(run.name, index, folder, "failed", error="DataError: topic /imu/data: no messages")
    _write_run(folder, index, "fail" if run.name == QC_FAIL else "pass")
    outcome = completed_outcome(index, run, out)
    assert outcome is not None
    return dataclasses.replace(outcome, reused=False)


def fake_features(outcome: RunOutcome, cfg) -> RunFeatures:
    return _features(outcome.index)


TASKS = CampaignTasks(fake_process, fake_features)


def _campaign(tmp_path: Path, names=("a", "b", "c", "d")) -> Path:
    cfg = tmp_path / "run.yaml"
    cfg.write_text(f"kls_fusion:\n  ros__parameters:\n    frame: {{origin_lla: {list(ORIGIN)}}}\n")
    runs = []
    for name in names:
        (tmp_path / "bags" / name).mkdir(parents=True)
        runs.append(f"  - {{name: {name}, bag: bags/{name}, config: run.yaml}}")
    path = tmp_path / "campaign.yaml"
    path.write_text("campaign:\n  tiling: {tile_size_m: 50}\n  adjustment: {model: offset}\nruns:\n" + "\n".join(runs) + "\n")
    return path


@pytest.fixture(scope="module")
def client():
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=False, dashboard_address=None) as cluster, \
            distributed.Client(cluster) as c:
        yield c


def test_a_failed_run_and_a_qc_failure_are_excluded_and_a_rerun_resumes(tmp_path: Path, client) -> None:
    spec = load_campaign(_campaign(tmp_path))
    out = tmp_path / "out"
    report = run_campaign(spec, out, client, tasks=TASKS, log=lambda s: None)
    runs = {r["name"]: r for r in report["runs"]}
    assert runs["d"]["status"] == "failed" and "no messages" in runs["d"]["error"]
    assert "made up for the test" in report["excluded"]["c"]
    assert set(report["excluded"]) == {"c", "d"}
    assert report["adjustment"]["runs"] == ["a", "b"]
    adj = report["adjustment"]
    assert adj["discrepancy_rms_mm"]["before"] > 20 and adj["discrepancy_rms_mm"]["after"] < 2  # pair noise
    dt = np.subtract(runs["a"]["correction"]["offset_m"], runs["b"]["correction"]["offset_m"])
    np.testing.assert_allclose(dt, OFFSETS[0] - OFFSETS[1], atol=1e-3)
    # outputs: only the adjusted runs, their points tagged with the run index
    assert sorted(p.name for p in (out / "trajectories").iterdir()) == ["a.tum", "b.tum"]
    moved = read_tum(out / "trajectories" / "b.tum").p - read_tum(run_folder(out, spec.runs[1]) / "trajectory.tum").p
    np.testing.assert_allclose(moved, np.broadcast_to(runs["b"]["correction"]["offset_m"], moved.shape), atol=2e-5)  # the report rounds to 10 um
    index = (out / "tiles" / "index.csv").read_text().splitlines()
    assert index[0].startswith("tile,file,points,runs") and len(index) == 4  # three tiles of 50 m
    tiles = [read_cloud(out / "tiles" / line.split(",")[1]) for line in index[1:]]
    assert sum(len(t) for t in tiles) == 6
    assert set(np.concatenate([t.source_id for t in tiles]).tolist()) == {0, 1}
    assert json.loads((out / "campaign.json").read_text())["tiles"]["count"] == 3
    assert "Inter-run discrepancy" in (out / "campaign.html").read_text()
    # a rerun without --resume is refused; with it, only the failed run runs again
    from kls_fusion.errors import OutputError

    with pytest.raises(OutputError, match="holds a campaign already"):
        run_campaign(spec, out, client, tasks=TASKS, log=lambda s: None)
    report = run_campaign(spec, out, client, tasks=TASKS, resume=True, log=lambda s: None)
    calls = sorted(p.name for p in (out / "calls").iterdir())
    assert calls == ["a-0", "b-0", "c-0", "d-0", "d-1"]
    assert [r["reused"] for r in report["runs"]] == [True, True, True, False]
    assert report["adjustment"]["runs"] == ["a", "b", "d"]


def dying_process(spec, index, out, resume, overwrite) -> RunOutcome:
    """A run task whose first attempt kills the worker process it runs in."""
    marker = out / f"attempt-{index}"
    if not marker.exists():
        marker.touch()
        os._exit(1)
    return RunOutcome(spec.runs[index].name, index, out, "complete", quality="pass")


@pytest.mark.slow  # two worker processes, one killed and restarted by its nanny
def test_a_task_on_a_killed_worker_is_run_again(tmp_path: Path) -> None:
    import cloudpickle

    cloudpickle.register_pickle_by_value(sys.modules[__name__])  # the worker processes cannot import this module
    spec = load_campaign(_campaign(tmp_path, names=("a",)))
    out = tmp_path / "out"
    out.mkdir()
    environ = dict(os.environ)  # the nannies set their workers' variables (OMP_NUM_THREADS, ...) in this process
    try:
        with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                                      silence_logs=50) as cluster, distributed.Client(cluster) as c:
            [outcome] = _gather_runs(c, spec, out, False, False, lambda s: None,
                                     CampaignTasks(dying_process, fake_features))
    finally:
        cloudpickle.unregister_pickle_by_value(sys.modules[__name__])
        os.environ.clear()
        os.environ.update(environ)
    assert (out / "attempt-0").exists()
    assert outcome.status == "complete"
