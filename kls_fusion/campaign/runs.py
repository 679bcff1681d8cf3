"""One run of a campaign as a Dask task: ``process`` into its own workspace, and the plane features
of its result for the campaign adjustment.

Each run's workspace is ``OUT/runs/<name>`` -- an ordinary ``kls-fusion process`` output folder
(lock, per-step results, ``--resume``; :mod:`kls_fusion.pipeline.process`).  The run's config is
its own file with the campaign's shared map frame (``frame.origin_lla``) and output CRS.
A run ends as one :class:`RunOutcome` whatever happens: complete with its quality verdict, or
failed with the error; a failed run never stops the others.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from kls_fusion.campaign.adjustment import RunFeatures
from kls_fusion.campaign.spec import CampaignSpec, RunSpec
from kls_fusion.config import Config, load_config, replace
from kls_fusion.errors import DataError, KlsError

RUNS_FOLDER = "runs"


@dataclass(frozen=True)
class RunOutcome:
    """How a run ended: status ``complete`` / ``failed``; quality ``pass`` / ``warn`` / ``fail``
    (None when it failed); ``reused``: a complete result found in its workspace (resume);
    timings_s: the run's step times; error: the message of a failed run."""

    name: str
    index: int
    out: Path
    status: str
    quality: str | None = None
    reasons: tuple[str, ...] = ()
    error: str | None = None
    seconds: float = 0.0
    reused: bool = False
    timings_s: dict[str, float] = field(default_factory=dict)

    @property
    def adjustable(self) -> bool:
        """Complete and not failed by quality control: the run takes part in the adjustment."""
        return self.status == "complete" and self.quality != "fail"


def run_folder(out: Path, run: RunSpec) -> Path:
    return out / RUNS_FOLDER / run.name


def run_config(spec: CampaignSpec, run: RunSpec) -> Config:
    """The run's config with the campaign's map frame and output CRS (errors name the run's file)."""
    cfg = load_config(run.config)
    frame: dict[str, object] = {"output_crs": spec.output_crs}
    if spec.origin_lla is not None:
        frame["origin_lla"] = list(spec.origin_lla)
    return replace(cfg, frame=frame)


def shared_origin(spec: CampaignSpec) -> tuple[float, float, float]:
    """campaign.origin_lla, else the first run's frame.origin_lla (every run must share one map frame)."""
    if spec.origin_lla is not None:
        return spec.origin_lla
    origin = load_config(spec.runs[0].config).frame.origin_lla
    if len(origin) != 3:
        raise DataError(f"campaign file {spec.source}: campaign.origin_lla is not given and the first run's config "
                        f"{spec.runs[0].config} has no frame.origin_lla: the runs need one shared map frame")
    lat, lon, h = (float(v) for v in origin)
    return lat, lon, h


def _outcome_of(report: dict[str, object], index: int, run: RunSpec, out: Path, seconds: float,
                reused: bool) -> RunOutcome:
    quality = report.get("quality")
    q = quality if isinstance(quality, dict) else {}
    checks = q.get("checks", [])
    reasons = tuple(f"{c.get('check')}: {c.get('reason')}" for c in checks
                    if isinstance(c, dict) and c.get("status") == "fail") if isinstance(checks, list) else ()
    timings = report.get("timings_s")
    return RunOutcome(run.name, index, out, "complete", str(q.get("status", "pass")), reasons, None, seconds, reused,
                      {str(k): float(v) for k, v in timings.items()} if isinstance(timings, dict) else {})


def completed_outcome(index: int, run: RunSpec, out: Path) -> RunOutcome | None:
    """The outcome of a run whose workspace says complete (``--resume`` skips it), else None."""
    from kls_fusion.pipeline.workspace import read_report

    report = read_report(run_folder(out, run))
    if not report or not isinstance(report.get("run"), dict) or report["run"].get("status") != "complete":
        return None
    return _outcome_of(report, index, run, run_folder(out, run), 0.0, True)


def process_run(spec: CampaignSpec, index: int, out: Path, resume: bool, overwrite: bool) -> RunOutcome:
    """Run ``spec.runs[index]`` through ``process`` into OUT/runs/<name> (a Dask task); ``resume``
    reuses the finished steps of its workspace, ``overwrite`` replaces another run's results there."""
    from kls_fusion.pipeline.process import process

    run = spec.runs[index]
    folder = run_folder(out, run)
    t0 = time.perf_counter()
    lines: list[str] = []
    try:
        cfg = run_config(spec, run)
        folder.parent.mkdir(parents=True, exist_ok=True)
        report = process(run.bag, cfg, folder, resume=resume, overwrite=overwrite, log=lines.append,
                         command=f"kls-fusion campaign {spec.source} (run {run.name})")
    except KlsError as exc:
        return RunOutcome(run.name, index, folder, "failed", error=f"{type(exc).__name__}: {exc}",
                          seconds=time.perf_counter() - t0)
    return _outcome_of(report, index, run, folder, time.perf_counter() - t0, False)


def _last_step(folder: Path, step: str) -> Path:
    """OUT/<step>.k with the largest k that is done (OUT/<step> for k = 1)."""
    found = sorted((int(p.name.partition(".")[2] or 1), p) for p in folder.glob(f"{step}*")
                   if p.name.partition(".")[0] == step and (p / "done.json").exists() and (p / "result.pkl").exists())
    if not found:
        raise DataError(f"{folder}: no finished {step} step (the run did not reach the joint adjustment)")
    return found[-1][1]


def run_features(outcome: RunOutcome, cfg: Config) -> RunFeatures:
    """The run's last plane features georeferenced through its final (step 6) trajectory, map frame."""
    import pickle

    from kls_fusion.geometry.pose_interpolation import PoseInterpolator
    from kls_fusion.lidar.georeference import georeference_vectors
    from kls_fusion.pipeline.trajectories import AdjustedTrajectory, sample_rate

    joint, feats = _last_step(outcome.out, "joint"), _last_step(outcome.out, "features")
    try:
        with open(joint / "result.pkl", "rb") as fh:
            res = pickle.load(fh)
        with open(feats / "result.pkl", "rb") as fh:
            features = pickle.load(fh)["features"]
    except Exception as exc:  # a truncated or foreign file: any unpickling error
        raise DataError(f"run {outcome.name}: cannot read its step results in {outcome.out} "
                        f"({type(exc).__name__}: {exc}); rerun the campaign without --resume") from exc
    traj = AdjustedTrajectory(res, res.mount)
    t0, t1 = traj.time_range_ns()
    step = int(round(1e9 / sample_rate(cfg.lidar.trajectory_sample_hz, "lidar.trajectory_sample_hz")))
    poses = PoseInterpolator(traj.poses(np.arange(t0, t1 + 1, step, dtype=np.int64)), out_of_range="nan")
    c, n = georeference_vectors(features.t_ns, features.c_scanner, features.n_scanner, poses, traj.scanner_mount(cfg))
    ok = np.all(np.isfinite(c), axis=1) & np.all(np.isfinite(n), axis=1)
    return RunFeatures(c=c[ok], n=n[ok], sigma_d=np.asarray(features.sigma_d)[ok],
                       segment=np.asarray(features.segment, np.int64)[ok])
