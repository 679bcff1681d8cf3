"""The driver of ``kls-fusion campaign``: the runs as Dask tasks, the campaign adjustment, the outputs.

1. Each run is one task (:func:`kls_fusion.campaign.runs.process_run`) on the cluster, at most one
   per worker at a time (memory stays that of one run per worker); inside it the run's
   per-segment and per-batch work are tasks of the same cluster (:mod:`kls_fusion.pipeline.workers`).  A task on a worker that dies is rescheduled by Dask
   (up to ``distributed.scheduler.allowed-failures`` times); a run that fails, or fails quality
   control, is reported and left out of the adjustment, the other runs go on.
2. With ``resume``, a run whose workspace OUT/runs/<name> says complete is not run again, and an
   unfinished one resumes from its finished steps: a campaign stopped with its scheduler picks up
   where it stopped.
3. The adjustable runs' plane features (one task per run) -> :func:`~kls_fusion.campaign.adjustment.adjust_campaign`.
4. Outputs (:mod:`kls_fusion.campaign.outputs`): OUT/trajectories/, OUT/tiles/ (tasks per run
   and per tile), OUT/campaign.json and OUT/campaign.html.
"""
from __future__ import annotations

import dataclasses
import html
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple, Protocol

import numpy as np

from kls_fusion.campaign.adjustment import CampaignAdjustment, RunCorrection, RunFeatures, adjust_campaign
from kls_fusion.campaign.runs import RunOutcome, completed_outcome, process_run, run_config, run_features, shared_origin
from kls_fusion.campaign.spec import CampaignSpec
from kls_fusion.config import Config
from kls_fusion.errors import ConfigError, OutputError
from kls_fusion.io.output_folder import lock_folder, make_folder, write_text_atomic

REPORT = "campaign.json"


class Future(Protocol):
    def result(self) -> object: ...


class Client(Protocol):
    """The part of ``distributed.Client`` the driver uses."""

    def submit(self, fn: Callable[..., object], *args: object, pure: bool = ...) -> Future: ...

    def scheduler_info(self) -> dict[str, dict[str, object]]: ...


class CampaignTasks(NamedTuple):
    """The per-run task functions (module-level, so Dask can ship them): process a run, read its features."""

    process: Callable[[CampaignSpec, int, Path, bool, bool], RunOutcome] = process_run
    features: Callable[[RunOutcome, Config], RunFeatures] = run_features


DEFAULT_TASKS = CampaignTasks()


def _stderr(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def start_client(scheduler: str | None, n_workers: int, log: Callable[[str], None] = _stderr,
                 processes: bool = True) -> tuple[Client, Callable[[], None]]:
    """A Dask client: on the scheduler at ``scheduler`` (an address), else on an embedded
    ``LocalCluster`` of ``n_workers`` one-thread workers; the dashboard address is logged.
    Returns the client and its close function."""
    try:
        import distributed
    except ImportError as exc:
        raise ConfigError("kls-fusion campaign runs on Dask: install the extra with "
                          "pip install 'kls_fusion[campaign]' (dask[distributed])") from exc
    if n_workers < 1:
        raise ConfigError(f"--workers must be at least 1, got {n_workers}")
    cluster = None
    if scheduler:
        try:
            client = distributed.Client(scheduler, timeout=30)
        except (OSError, TimeoutError) as exc:
            raise ConfigError(f"--scheduler {scheduler}: cannot connect ({exc})") from exc
    else:
        cluster = distributed.LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=processes,
                                           dashboard_address=":0")
        client = distributed.Client(cluster)
    log(f"[campaign] Dask scheduler {client.scheduler.address}; dashboard {client.dashboard_link}")

    def close() -> None:
        client.close()
        if cluster is not None:
            cluster.close()

    return client, close


def _gather_runs(client: Client, spec: CampaignSpec, out: Path, resume: bool, overwrite: bool,
                 log: Callable[[str], None], tasks: CampaignTasks = DEFAULT_TASKS) -> list[RunOutcome]:
    import distributed

    outcomes: dict[int, RunOutcome] = {}
    todo: list[int] = []
    for i, run in enumerate(spec.runs):
        done = completed_outcome(i, run, out) if resume else None
        if done is not None:
            outcomes[i] = done
            log(f"[campaign] run {run.name}: complete in {done.out}, reused")
        else:
            todo.append(i)
    # at most one run per worker at a time (a run task waiting on its sub-tasks leaves the worker's
    # thread pool, so the scheduler alone would start every run at once)
    limit = max(1, len(client.scheduler_info().get("workers", {})))
    futures: dict[object, int] = {}

    def submit(i: int) -> object:
        fut = client.submit(tasks.process, spec, i, out, resume, overwrite, pure=False)
        futures[fut] = i
        return fut

    running = distributed.as_completed([submit(i) for i in todo[:limit]])
    queue = todo[limit:]
    for fut in running:
        if queue:
            running.add(submit(queue.pop(0)))
        i = futures[fut]
        try:
            result = fut.result()
            assert isinstance(result, RunOutcome)
            outcomes[i] = result
        except Exception as exc:  # the task itself was lost (a worker died too often) or crashed
            outcomes[i] = RunOutcome(spec.runs[i].name, i, out / "runs" / spec.runs[i].name, "failed",
                                     error=f"{type(exc).__name__}: {exc}")
        o = outcomes[i]
        state = f"quality {o.quality}" if o.status == "complete" else f"failed: {o.error}"
        log(f"[campaign] run {o.name}: {o.status} in {o.seconds:.1f} s, {state}")
    return [outcomes[i] for i in range(len(spec.runs))]


def _features(client: Client, spec: CampaignSpec, outcomes: list[RunOutcome],
              tasks: CampaignTasks) -> dict[int, RunFeatures | str]:
    """Per adjustable run: its features, or why they cannot be read."""
    futures = {o.index: client.submit(tasks.features, o, run_config(spec, spec.runs[o.index]), pure=False)
               for o in outcomes if o.adjustable}
    out: dict[int, RunFeatures | str] = {}
    for i, fut in futures.items():
        try:
            res = fut.result()
            assert isinstance(res, RunFeatures)
            out[i] = res
        except Exception as exc:  # a run without a joint step, or unreadable step results
            out[i] = f"{type(exc).__name__}: {exc}"
    return out


def run_campaign(spec: CampaignSpec, out: Path, client: Client, *, resume: bool = False, overwrite: bool = False,
                 log: Callable[[str], None] = _stderr, tasks: CampaignTasks = DEFAULT_TASKS) -> dict[str, object]:
    """Process, adjust and tile the campaign ``spec`` into ``out``; returns the campaign report
    (also OUT/campaign.json).  ``out`` holding a campaign already needs ``resume`` or ``overwrite``.
    ``tasks``: the per-run task functions (tests replace them)."""
    from kls_fusion.geometry.local_frame import LocalFrame

    if resume and overwrite:
        raise ConfigError("--resume continues the campaign in --out, --overwrite replaces it: give one of them")
    folder = make_folder(out)
    if (folder / REPORT).exists() and not (resume or overwrite):
        raise OutputError(f"--out {folder} holds a campaign already: give --resume to continue it or --overwrite")
    t_start = time.perf_counter()
    spec = dataclasses.replace(spec, origin_lla=shared_origin(spec))
    for run in spec.runs:  # every config is checked before any task starts
        run_config(spec, run)
    frame = LocalFrame(list(spec.origin_lla or ()))
    control = None
    if spec.control is not None:
        from kls_fusion.io.control import read_control

        control = read_control(spec.control, frame, crs=spec.control_crs).planes
    with lock_folder(folder, f"kls-fusion campaign {spec.source}"):
        outcomes = _gather_runs(client, spec, folder, resume, overwrite, log, tasks)
        t_runs = time.perf_counter() - t_start
        feats = _features(client, spec, outcomes, tasks)
        used = [i for i, f in sorted(feats.items()) if isinstance(f, RunFeatures)]
        excluded = {o.name: (o.error or "; ".join(o.reasons) or f"quality {o.quality}") for o in outcomes
                    if not o.adjustable}
        excluded |= {spec.runs[i].name: str(f) for i, f in feats.items() if isinstance(f, str)}
        corrections: dict[int, RunCorrection] = {}
        adjustment: CampaignAdjustment | None = None
        if used:
            lidar = run_config(spec, spec.runs[used[0]]).lidar
            adjustment = adjust_campaign([feats[i] for i in used], spec.adjustment, lidar,  # type: ignore[misc]
                                         control)
            corrections = dict(zip(used, adjustment.corrections))
            log(f"[campaign] adjustment: {adjustment.n_planes} shared planes, inter-run discrepancy RMS "
                f"{1e3 * adjustment.rms('before'):.1f} mm before, {1e3 * adjustment.rms('after'):.1f} mm after")
        t_adjust = time.perf_counter() - t_start - t_runs
        tiles = _write_outputs(client, spec, folder, outcomes, corrections, frame, log)
        report = _report(spec, folder, outcomes, used, excluded, adjustment,
                         {"runs": t_runs, "adjustment": t_adjust, "total": time.perf_counter() - t_start}, tiles)
        write_text_atomic(folder / REPORT, json.dumps(report, indent=1))
        write_text_atomic(folder / "campaign.html", _html(report))
    log(f"[campaign] report {folder / REPORT}")
    return report


def _write_outputs(client: Client, spec: CampaignSpec, out: Path, outcomes: list[RunOutcome],
                   corrections: dict[int, RunCorrection], frame: object, log: Callable[[str], None]) -> list[dict[str, object]]:
    """Corrected trajectories (here) and tiles (tasks) of every adjusted run."""
    import shutil

    from kls_fusion.campaign.outputs import PARTS, correct_trajectory, split_run_cloud, write_tile, write_tile_index
    from kls_fusion.pipeline.deliverables import map_to_output, output_crs_plan

    trajectories = out / "trajectories"
    trajectories.mkdir(exist_ok=True)
    for i, corr in corrections.items():
        correct_trajectory(outcomes[i].out / "trajectory.tum", trajectories / f"{outcomes[i].name}.tum", corr)
    tiles = out / "tiles"
    if tiles.exists():
        shutil.rmtree(tiles)
    parts = tiles / PARTS
    parts.mkdir(parents=True)
    crs_spec, _, _ = output_crs_plan(spec.output_crs, list(spec.origin_lla or ()), "campaign.output_crs")
    split = {i: client.submit(split_run_cloud, outcomes[i].out / "cloud.laz", corr,
                              map_to_output(corr.origin[None, :], frame, crs_spec)[0], i, spec.tile_size_m, parts,
                              pure=False)
             for i, corr in corrections.items()}
    keys: set[str] = set()
    for fut in split.values():
        counts = fut.result()
        assert isinstance(counts, dict)
        keys |= set(counts)
    if not corrections:
        return []
    source = outcomes[next(iter(corrections))].out / "cloud.laz"
    rows = [fut.result() for fut in [client.submit(write_tile, parts, k, tiles / f"tile_{k}.laz", source, pure=False)
                                     for k in sorted(keys)]]
    shutil.rmtree(parts)
    index = [r for r in rows if isinstance(r, dict)]
    write_tile_index(index, tiles, spec.tile_size_m, str(spec.output_crs))
    log(f"[campaign] {len(index)} tiles, {sum(int(str(r['points'])) for r in index)} points -> {tiles}")
    return index


def _report(spec: CampaignSpec, out: Path, outcomes: list[RunOutcome], used: list[int], excluded: dict[str, str],
            adjustment: CampaignAdjustment | None, timings: dict[str, float],
            tiles: list[dict[str, object]]) -> dict[str, object]:
    names = [spec.runs[i].name for i in used]
    runs: list[dict[str, object]] = []
    for o in outcomes:
        row: dict[str, object] = {"name": o.name, "status": o.status, "quality": o.quality, "reused": o.reused,
                                  "seconds": round(o.seconds, 2), "timings_s": o.timings_s, "folder": str(o.out)}
        if o.error:
            row["error"] = o.error
        if o.name in excluded:
            row["excluded"] = excluded[o.name]
        if adjustment is not None and o.index in used:
            k = used.index(o.index)
            c = adjustment.corrections[k]
            row["correction"] = {"offset_m": [round(float(v), 5) for v in c.offset],
                                 "rotation_deg": [round(float(np.rad2deg(v)), 5) for v in c.rotvec],
                                 "origin_m": [round(float(v), 3) for v in c.origin],
                                 "offset_sigma_m": [round(float(v), 5) for v in adjustment.sigma_offset_m[k]],
                                 "shared_planes": int(adjustment.n_shared[k])}
        runs.append(row)
    adj: dict[str, object] = {"model": spec.adjustment.model, "runs": names}
    if adjustment is not None:
        adj |= {"shared_planes": adjustment.n_planes, "control_planes": adjustment.n_control,
                "iterations": adjustment.iterations,
                "discrepancy_rms_mm": {"before": round(1e3 * adjustment.rms("before"), 2),
                                       "after": round(1e3 * adjustment.rms("after"), 2)},
                "pairs": [{"runs": [names[p.a], names[p.b]], "shared_planes": p.n_planes,
                           "rms_before_mm": round(1e3 * p.rms_before_m, 2), "rms_after_mm": round(1e3 * p.rms_after_m, 2),
                           "median_before_mm": round(1e3 * p.median_before_m, 2),
                           "median_after_mm": round(1e3 * p.median_after_m, 2)}
                          for p in adjustment.pairs]}
    return {"campaign": str(spec.source), "out": str(out), "origin_lla": list(spec.origin_lla or ()),
            "output_crs": spec.output_crs, "runs": runs, "excluded": excluded, "adjustment": adj,
            "tiles": {"size_m": spec.tile_size_m, "count": len(tiles),
                      "points": sum(int(str(t["points"])) for t in tiles)},
            "timings_s": {k: round(v, 2) for k, v in timings.items()}}


def _html(report: dict[str, object]) -> str:
    """A short HTML page of the campaign report: runs, pairs, tiles."""
    def table(header: list[str], rows: list[list[object]]) -> str:
        head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
        body = "".join("<tr>" + "".join(f"<td>{html.escape(str(v))}</td>" for v in r) + "</tr>" for r in rows)
        return f"<table><tr>{head}</tr>{body}</table>"

    runs = report["runs"] if isinstance(report["runs"], list) else []
    adj = report["adjustment"] if isinstance(report["adjustment"], dict) else {}
    pairs = adj.get("pairs", [])
    run_rows = [[r["name"], r["status"], r["quality"], r.get("excluded", ""),
                 (r.get("correction") or {}).get("offset_m", "")] for r in runs]
    pair_rows = [[" / ".join(p["runs"]), p["shared_planes"], p["rms_before_mm"], p["rms_after_mm"],
                  p["median_before_mm"], p["median_after_mm"]] for p in pairs]
    return ("<!DOCTYPE html><html><head><meta charset='utf-8'><title>kls-fusion campaign</title>"
            "<style>td,th{padding:2px 8px;border:1px solid #ccc}table{border-collapse:collapse}</style></head><body>"
            f"<h1>Campaign {html.escape(str(report['campaign']))}</h1><h2>Runs</h2>"
            + table(["run", "status", "quality", "excluded", "offset (m)"], run_rows)
            + f"<h2>Inter-run discrepancy on shared planes ({html.escape(str(adj.get('discrepancy_rms_mm', '')))} mm)</h2>"
            + table(["runs", "shared planes", "RMS before (mm)", "RMS after (mm)", "median |d| before (mm)",
                     "median |d| after (mm)"], pair_rows)
            + f"<h2>Tiles</h2><p>{html.escape(json.dumps(report['tiles']))}: tiles/index.csv, tiles/index.geojson</p>"
            "</body></html>")
