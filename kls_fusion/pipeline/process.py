"""The driver of ``kls-fusion process`` (paper Fig. 4): the step loop into one output folder, with
resume and the run's status on failure or interruption.

The steps are :mod:`kls_fusion.pipeline.steps` (their table: :mod:`kls_fusion.pipeline.step_records`),
the trajectory files :mod:`kls_fusion.pipeline.writers`, the quality section and summaries
:mod:`kls_fusion.pipeline.run_report`.  Each step writes its outputs into ``OUT/<step>/`` with a
``done.json`` stamp; ``--resume`` reuses a step whose inputs and settings are unchanged
(:mod:`kls_fusion.pipeline.workspace`).  The user-facing results go to ``OUT/`` itself:
trajectory.tum, calibration.yaml, cloud.laz, trajectory.csv, trajectory.sbet, trajectory_bag/,
report.json, report.html, config.yaml.
"""
from __future__ import annotations

import pickle
import sys
import time
import warnings
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from types import FrameType
from typing import Any, TypeVar

import numpy as np

from kls_fusion.config import Config, dump_config
from kls_fusion.errors import DataError, EstimationError, KlsError, OutputError
from kls_fusion.io.output_folder import atomic_output, output_error
from kls_fusion.pipeline import run_report, steps
from kls_fusion.pipeline.memory import peak_rss_mb, release_freed_memory, rss_mb
from kls_fusion.pipeline.run_state import Run
from kls_fusion.pipeline.step_records import STEPS, step_record
from kls_fusion.pipeline.steps import StepJob
from kls_fusion.pipeline.trajectories import AdjustedTrajectory, StepTrajectory, check_rates, output_times
from kls_fusion.pipeline.workspace import Workspace
from kls_fusion.pipeline.writers import write_trajectory_outputs

S = TypeVar("S")


def _stderr(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def run_step(run: Run, step: str, job: StepJob[S]) -> S:
    """Run or reuse one step; its result object is pickled into OUT/<step>/result.pkl.

    A saved result that cannot be read (truncated, corrupt, not this step's result) is recomputed
    with a warning.  The step's stamp is removed before it is recomputed and written after its
    result: a step stopped half-way is never reused."""
    ws = run.ws
    ws.step = step
    record = step_record(step)
    fp = ws.fingerprint(step, record.sections, record.result_format, record.unused)
    folder = ws.step_dir(step)
    pkl = folder / "result.pkl"
    result: S | None = None
    if ws.is_done(step, fp) and pkl.exists():
        try:
            with open(pkl, "rb") as fh:
                result = job.saved(pickle.load(fh))
            if result is None:
                raise TypeError("not a result of this step")
        except Exception as exc:  # a truncated or corrupt file: any unpickling error
            run.warn(f"{step}: the saved result {pkl} cannot be read ({type(exc).__name__}: {exc}); "
                     "the step is recomputed")
            result = None
        else:
            ws.reused.append(step)
            run.log(f"[{step}] reused from {folder}")
            ws.timings[step] = 0.0
    if result is None:
        ws.forget(step)
        run.log(f"[{step}] running")
        t0 = time.perf_counter()
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            result = job.compute()
        for w in caught:
            run.warn(f"{step}: {w.message}")
        with atomic_output(pkl) as tmp, open(tmp, "wb") as fh:
            pickle.dump(result, fh, protocol=pickle.HIGHEST_PROTOCOL)
        summary = job.save(result, folder)
        seconds = time.perf_counter() - t0
        ws.timings[step] = seconds
        ws.mark_done(step, fp, seconds, summary)
        run.log(f"[{step}] done in {seconds:.1f} s")
    ws.advance(fp)
    ws.finished_steps.append(step)
    mark_memory(run, step)
    return result


def mark_memory(run: Run, step: str) -> None:
    """Record the peak RSS after ``step`` and hand the heap's freed pages back to the system."""
    run.peak_mb[step] = round(peak_rss_mb(), 1)
    release_freed_memory()


def _jsonable(obj: Any) -> Any:
    """Plain JSON types: numpy arrays to lists, numpy scalars to Python numbers."""
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


# ------------------------------------------------------------------------ driver


def process(bag: str | Path, cfg: Config, out: str | Path, *, until: str = "cloud", resume: bool = False,
            overwrite: bool = False, gnss_imu_cloud: bool = False,
            evaluate: Callable[[Path, Path], dict[str, Any]] | None = None,
            log: Callable[[str], None] = _stderr, command: str | None = None) -> dict[str, Any]:
    """Run the workflow up to step ``until``; returns the report dict (also in OUT/report.json).

    ``until='georeference'`` (or ``gnss_imu_cloud``) also writes OUT/cloud_gnss_imu.laz: the
    points through the step-3 (GNSS/IMU only) trajectory, for comparison with the final cloud.
    ``evaluate(cloud_path, trajectory_path) -> dict``: called on the final outputs when given
    (e.g. against a reference cloud); its result goes into the report under 'evaluation'.

    The folder is locked for the run and must be new, empty, or hold results of the same bag
    with ``resume``, or any run's results with ``overwrite`` (:mod:`kls_fusion.pipeline.workspace`).
    Every final file appears under its name only when complete; report.json is written last
    with ``run.status`` ``complete``.  A run that fails or is interrupted (Ctrl-C, SIGTERM)
    writes report.json with status ``failed`` / ``interrupted``, the step and the error, and
    says which steps are kept for ``--resume``.  ``command``: the command line recorded in the
    lock file and the report (default: this process's argv).
    """
    if until not in STEPS:
        raise DataError(f"--until must be one of {', '.join(STEPS)}, got {until!r}")
    check_rates(cfg)
    from kls_fusion.pipeline.deliverables import check_output_crs_early
    from kls_fusion.pipeline.run_log import RunLog

    check_output_crs_early(cfg.frame.output_crs, cfg.frame.origin_lla)  # a missing geoid grid: before any step
    bag = Path(bag)
    out = Path(out)
    ws = Workspace(out, bag, cfg, resume, overwrite=overwrite, until=until, command=command)
    runlog = RunLog(ws.out / "process.log", log)  # every terminal line and debug detail into OUT/process.log
    runlog.run_header(cfg, command, bag, ws.out)
    log = runlog.line
    run = Run(bag=bag, cfg=cfg, ws=ws, until=until, log=log)
    from kls_fusion.version import describe

    run.report["software"] = f"kls_fusion {describe()}"
    if ws.config_changes:
        log(f"[resume] config sections changed since the previous run: {', '.join(ws.config_changes)} "
            "(the steps reading them are recomputed)")
    restore = _terminate_as_interrupt()
    try:
        _process_steps(run, gnss_imu_cloud, evaluate)
    except BaseException as exc:
        runlog.failed(exc)
        with _signals_deferred():  # a second Ctrl-C waits until the status is recorded
            stopped = _stopped(run, exc)
        runlog.close(run.report)
        if stopped is exc:
            raise
        raise stopped from exc
    finally:
        restore()
        ws.release()
    run_report.print_summary(run.report, out)
    runlog.close(run.report)
    return run.report


def _process_steps(run: Run, gnss_imu_cloud: bool, evaluate: Callable[[Path, Path], dict[str, Any]] | None) -> None:
    """The steps of :func:`process` into the locked, claimed workspace ``run.ws``."""
    ws, cfg, out = run.ws, run.cfg, run.ws.out

    def execute(step: str, job: StepJob[S]) -> S:
        return run_step(run, step, job)

    ws.step = "load"
    with atomic_output(out / "config.yaml") as tmp:
        dump_config(cfg, tmp)
    t_start = time.perf_counter()
    until = steps.plan_lidar(run)
    ws.timings["load"] = steps.load_inputs(run)
    steps.apply_gnss_holdout(run)
    mark_memory(run, "load")
    kf = steps.step_kalman(run, execute)
    final: StepTrajectory = kf
    adjusted: AdjustedTrajectory | None = None
    if run.wants("gnss_imu"):
        adjusted = steps.step_gnss_imu(run, execute, kf)
    if adjusted is not None and run.wants("georeference") and (gnss_imu_cloud or until == "georeference"):
        t0 = time.perf_counter()
        steps.write_cloud(run, adjusted, "cloud_gnss_imu.laz")
        ws.timings["georeference"] = time.perf_counter() - t0
        mark_memory(run, "georeference")
    if adjusted is not None and run.wants("features"):
        features = steps.step_features(run, execute, adjusted)
        if run.wants("joint") and len(features):
            adjusted = steps.step_joint(run, execute, adjusted, features)
            # solver.outer_iterations > 1: steps 4-6 again through the adjusted trajectory and mount
            for k in range(2, run.cfg.solver.outer_iterations + 1):
                features = steps.step_features(run, execute, adjusted, f"features.{k}")
                if not len(features):
                    break
                adjusted = steps.step_joint(run, execute, adjusted, features, f"joint.{k}")
    if adjusted is not None:
        final = adjusted
        ws.step = "outputs"
        t = output_times(cfg, adjusted)
        sigma = adjusted.navigation_sigma(t, run.frame)
        if sigma is None:
            run.warn("no trajectory 1-sigma (solver.pose_sigma.samples is 0, or the result predates it): "
                     "trajectory.csv is written without sigma columns and no trajectory_smrmsg.out")
        write_trajectory_outputs(out, adjusted, t, run.frame, sigma, run.cfg, run.data.frame_angles)
        if run.wants("cloud"):
            t0 = time.perf_counter()
            steps.write_cloud(run, adjusted)
            ws.timings["cloud"] = time.perf_counter() - t0
            mark_memory(run, "cloud")
    run.report["timings_s"] = dict(ws.timings) | {"total": time.perf_counter() - t_start}
    run.report["memory_mb"] = {"peak": round(peak_rss_mb(), 1), "peak_workers": round(peak_rss_mb(children=True), 1),
                               "peak_after_step": dict(run.peak_mb)}
    run.report["reused_steps"] = ws.reused
    run.report["warnings"] = run.warnings
    if evaluate is not None and run.wants("cloud"):
        ws.step = "evaluation"
        t0 = time.perf_counter()
        run.report["memory_mb"]["before_evaluation"] = round(rss_mb(), 1)
        run.report["evaluation"] = _jsonable(evaluate(out / "cloud.laz", out / "trajectory.tum"))
        run.report["timings_s"]["evaluation"] = time.perf_counter() - t0
        run.report["memory_mb"]["peak_with_evaluation"] = round(peak_rss_mb(), 1)
    ws.step = "report"
    run.report["quality"] = run_report.assemble_quality(run, final)
    run_report.write_report(run, adjusted)
    run.report["timings_s"]["total"] = time.perf_counter() - t_start
    ws.write_status("complete", run.report)  # last: report.json says the folder is complete


def _stopped(run: Run, exc: BaseException) -> BaseException:
    """Record a failed or interrupted run in report.json; the exception to raise (an OSError while
    writing becomes an OutputError naming the file).  A run already recorded complete is left so."""
    ws = run.ws
    if ws.complete:  # report.json says complete (a later check raised)
        return exc
    interrupted = isinstance(exc, KeyboardInterrupt)
    raised = exc
    if isinstance(exc, OSError):
        raised = output_error(exc, exc.filename or ws.out)
    elif isinstance(exc, EstimationError):
        raised = _with_earlier_findings(run, exc)
    status = "interrupted" if interrupted else "failed"
    error = f"interrupted by {str(exc) or 'SIGINT (Ctrl-C)'}" if interrupted else (str(raised) or type(raised).__name__)
    run.report["reused_steps"] = ws.reused
    run.report["warnings"] = run.warnings
    run.report.setdefault("timings_s", dict(ws.timings))
    try:
        ws.write_status(status, run.report, error=error)
    except (OutputError, OSError, TypeError, ValueError) as exc2:  # a full disk: the message still says it
        run.log(f"warning: could not record the {status} run in {ws.out / 'report.json'}: {exc2}")
    if interrupted or isinstance(raised, KlsError):
        run.log(f"kls-fusion process: {ws.stopped_message(status)}")
    return raised


def _with_earlier_findings(run: Run, exc: EstimationError) -> EstimationError:
    """A step that could not be solved, with what the steps before it already found (their warn /
    fail checks): an estimation failure usually has its cause in the input (IMU axes, lever arm,
    time offset, noise), which step 2's statistics name first."""
    from kls_fusion.evaluation.quality import collect_checks
    from kls_fusion.types import PASS

    found = [c for c in collect_checks(run.report) if c.status != PASS]
    if not found:
        return exc
    listed = "; ".join(f"{c.status}: {c.name}: {c.reason}" for c in found[:4])
    return EstimationError(f"step {run.ws.step} could not be solved: {exc}. What the steps before it found: {listed}. "
                           "Check the IMU axes and noise, the lever arms and the GNSS/IMU time offset in the config")


@contextmanager
def _signals_deferred() -> Iterator[None]:
    """SIGINT and SIGTERM are held back while the block runs (then raised as KeyboardInterrupt)."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    pending: list[int] = []
    held = (signal.SIGINT, signal.SIGTERM)
    def hold(signum: int, frame: FrameType | None) -> None:
        pending.append(signum)

    previous = [signal.signal(sig, hold) for sig in held]
    try:
        yield
    finally:
        for sig, handler in zip(held, previous):
            signal.signal(sig, handler)
    if pending:
        raise KeyboardInterrupt(signal.Signals(pending[0]).name)


def _terminate_as_interrupt() -> Callable[[], None]:
    """SIGTERM raises KeyboardInterrupt('SIGTERM') in the main thread while a run lasts; returns the undo."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        return lambda: None

    def on_term(signum: int, frame: FrameType | None) -> None:
        raise KeyboardInterrupt("SIGTERM")

    previous = signal.signal(signal.SIGTERM, on_term)

    def restore() -> None:
        signal.signal(signal.SIGTERM, previous)

    return restore
