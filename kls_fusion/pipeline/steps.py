"""The steps of the workflow (paper Fig. 4, :data:`~kls_fusion.pipeline.step_records.STEP_RECORDS`):
load -> Kalman/RTS -> GNSS/IMU adjustment -> georeference -> features -> GNSS/IMU/LiDAR
adjustment -> final cloud.

A step with a saved result (steps 2, 3, 5, 6) hands a :class:`StepJob` (compute, check a saved
result, write the step folder's files) to the driver's :class:`StepRunner`, which computes it or
reuses it (``--resume``, :func:`kls_fusion.pipeline.process.run_step`); the step then adds its
report entries and returns the result's typed view (:mod:`kls_fusion.pipeline.trajectories`).
Each step imports its estimator when it runs.
"""
from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import closing
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Generic, NamedTuple, Protocol, TypedDict, TypeVar

import numpy as np

from kls_fusion.pipeline.run_state import Inputs, Run
from kls_fusion.pipeline.standstill import run_standstill
from kls_fusion.pipeline.trajectories import AdjustedTrajectory, KalmanTrajectory, output_times, sample_rate

if TYPE_CHECKING:
    from kls_fusion.config import LidarConfig
    from kls_fusion.estimation.inertial.kalman import KalmanResult
    from kls_fusion.estimation.steps.gnss_imu import GnssImuResult
    from kls_fusion.estimation.steps.joint import JointResult
    from kls_fusion.geometry.local_frame import LocalFrame
    from kls_fusion.geometry.pose_interpolation import PoseInterpolator
    from kls_fusion.lidar.features import PlaneFeatures
    from kls_fusion.lidar.georeference import ScannerMount
    from kls_fusion.lidar.segments import Segments
    from kls_fusion.types import FrameAngles, Scan

S = TypeVar("S")


@dataclass(frozen=True)
class StepJob(Generic[S]):
    """What the driver needs to compute or reuse one step's result (an ``S``, pickled as it is).

    compute: the result; saved: an unpickled object as this step's result, None when it is not
    one (an unreadable saved result is recomputed); save: writes the step folder's files and
    returns the summary for its ``done.json``."""

    compute: Callable[[], S]
    saved: Callable[[object], S | None]
    save: Callable[[S, Path], dict[str, Any]]


class StepRunner(Protocol):
    """Computes or reuses the result of step ``step`` (a name of STEPS, ``<name>.<k>`` for outer round k)."""

    def __call__(self, step: str, job: StepJob[S]) -> S: ...


def _instance(cls: type[S]) -> Callable[[object], S | None]:
    """``saved`` of a step whose result is a ``cls``."""
    def saved(obj: object) -> S | None:
        return obj if isinstance(obj, cls) else None

    return saved


def lm_printer(run: Run, step: str) -> Callable[[dict[str, Any]], None]:
    """A callback for :func:`kls_fusion.estimation.solver.lm.solve` logging one line per iteration."""
    last: list[float] = []

    def show(h: dict[str, Any]) -> None:
        cost = float(h["cost"])
        change = f" ({100.0 * (cost - last[0]) / max(last[0], 1e-300):+.4f} %)" if last else ""
        last[:] = [cost]
        lam = h.get("lambda") or 0.0
        cg = f", {h['cg_iterations']} CG" if h.get("cg_iterations") is not None else ""
        cg += " (factor reused)" if h.get("reused_factor") else ""
        run.log(f"[{step}] LM iteration {h['iteration']}: cost {cost:.6g}{change}, lambda {lam:.1e}{cg}, "
                f"{h['time_s']:.1f} s")

    return show


def _jsonable(obj: object) -> Any:
    """:func:`kls_fusion.pipeline.process._jsonable` (imported when called: the driver imports this module)."""
    from kls_fusion.pipeline.process import _jsonable

    return _jsonable(obj)


# ------------------------------------------------------------------------ step 1: inputs


def plan_lidar(run: Run) -> str:
    """The last step this run can reach with its LiDAR data; returns ``run.until`` (set).

    ``topics.points: ""`` says the system has no LiDAR: steps 2-3 run and every trajectory output is
    written (a note says so).  A points topic the config names but the bag lacks or leaves empty is
    refused by the load (:func:`kls_fusion.io.sensor_data.load_sensor_data`), listing the bag's topics."""
    if not run.cfg.topics.points:
        run.report.setdefault("notes", []).append(
            "no LiDAR (topics.points is empty): a GNSS/IMU-only run, steps 2-3; the trajectory outputs "
            "(trajectory.tum, .csv, .sbet, trajectory_bag) come from the GNSS/IMU adjustment and no cloud is written")
        run.log(f"[plan] {run.report['notes'][-1]}")
        if run.wants("georeference"):
            run.until = "gnss_imu"
    return run.until


def load_inputs(run: Run) -> float:
    """Step 1: sensor data from the bag, cleaned (rules in estimation.inertial.preprocess) into
    ``run.loaded``; returns the seconds it took."""
    import time

    from kls_fusion.estimation.inertial.preprocess import choose_origin, prepare_gnss, prepare_imu
    from kls_fusion.io.sensor_data import load_sensor_data

    t0 = time.perf_counter()
    data = load_sensor_data(run.bag, run.cfg, points=bool(run.cfg.topics.points) and run.wants("georeference"))
    for w in data.warnings:
        run.warn(w)
    imu, imu_report = prepare_imu(data.imu, run.cfg)
    frame = choose_origin(data.gnss, run.cfg)
    epochs = prepare_gnss(data.gnss, run.cfg, frame)
    run.loaded = Inputs(data=data, imu=imu, frame=frame, epochs=epochs)
    run.report["inputs"] = {
        "bag": str(run.bag),
        "imu": imu_report,
        "gnss": epochs.report,
        "encoder_samples": 0 if data.frame_angles is None else len(data.frame_angles),
        "map_origin_lla": frame.origin_lla.tolist(),
        "load": data.report,
    }
    seconds = time.perf_counter() - t0
    run.log(f"[load] {len(imu)} IMU samples, {len(epochs)} GNSS epochs "
            f"({epochs.report['classes']}), origin {frame.origin_lla.round(7).tolist()}")
    return seconds


def apply_gnss_holdout(run: Run) -> None:
    """``gnss.holdout_every`` K > 0: every K-th used fix is kept out of steps 2, 3 and 6 (its
    ``keep`` set to False in ``run.epochs``) for the cross-validation in the quality section."""
    from kls_fusion.evaluation.holdout import apply_holdout

    every = int(run.cfg.gnss.holdout_every)
    if not every:
        return
    epochs, held = apply_holdout(run.epochs, every)
    run.loaded = replace(run.inputs, epochs=epochs)
    run.holdout = held
    run.report.setdefault("inputs", {})["gnss"] = epochs.report
    run.log(f"[load] GNSS hold-out: every {every}th used fix ({len(held)} epochs) is kept out of the adjustment")


# ------------------------------------------------------------------------ steps 2, 3: Kalman, GNSS/IMU


def step_kalman(run: Run, execute: StepRunner) -> KalmanTrajectory:
    """Step 2: the GNSS/INS filter and RTS smoother (the initial trajectory)."""
    from kls_fusion.estimation.inertial.kalman import KalmanResult, kalman_initialise
    from kls_fusion.io.tum import write_tum

    def compute() -> KalmanResult:
        return kalman_initialise(run.imu, run.epochs, run.data.frame_angles, run.cfg, run.frame,
                                 standstill=run_standstill(run))

    def save(res: KalmanResult, folder: Path) -> dict[str, Any]:
        write_tum(folder / "trajectory.tum", res.poses)
        return {"alignment": _jsonable(res.alignment), "stats": _jsonable(res.stats)}

    res = execute("kalman", StepJob(compute, _instance(KalmanResult), save))
    run.report["kalman"] = {"alignment": _jsonable(res.alignment), "stats": _jsonable(res.stats)}
    traj = KalmanTrajectory(res)
    run.trajectories["kalman"] = traj
    return traj


def step_gnss_imu(run: Run, execute: StepRunner, kf: KalmanTrajectory) -> AdjustedTrajectory:
    """Step 3: the GNSS/IMU adjustment started from step 2."""
    from kls_fusion.estimation.steps.gnss_imu import GnssImuResult, adjust_gnss_imu
    from kls_fusion.pipeline.writers import write_step_trajectory

    def compute() -> GnssImuResult:
        return adjust_gnss_imu(run.imu, run.epochs, run.cfg, run.frame, kf.result, lm_printer(run, "gnss_imu"),
                               standstill=run_standstill(run))

    def save(res: GnssImuResult, folder: Path) -> dict[str, Any]:
        traj = AdjustedTrajectory(res)
        write_step_trajectory(folder, traj, output_times(run.cfg, traj))
        return {"lm": _jsonable(res.lm)}

    res = execute("gnss_imu", StepJob(compute, _instance(GnssImuResult), save))
    traj = AdjustedTrajectory(res)
    run.report["gnss_imu"] = _jsonable(traj.report())
    run.trajectories["gnss_imu"] = traj
    return traj


# ------------------------------------------------------------------------ steps 4-6: features, joint


def pose_grid(run: Run, traj: AdjustedTrajectory) -> PoseInterpolator:
    """A PoseInterpolator over ``traj`` sampled at lidar.trajectory_sample_hz (step 4's dense grid)."""
    from kls_fusion.geometry.pose_interpolation import PoseInterpolator

    t0, t1 = traj.time_range_ns()
    step = int(round(1e9 / sample_rate(run.cfg.lidar.trajectory_sample_hz, "lidar.trajectory_sample_hz")))
    t = np.arange(t0, t1 + 1, step, dtype=np.int64)
    return PoseInterpolator(traj.poses(t), out_of_range="nan")


def _bag_point_count(run: Run) -> int:
    from kls_fusion.io.bags import BagReader

    with BagReader(run.bag) as reader:
        info = reader.topics.get(run.cfg.topics.points)
        return 0 if info is None else int(info.count)


class FeatureStepResult(TypedDict):
    """The saved result of steps 4-5 (a dict in result.pkl): the plane features of all segments,
    the number of segments, the points used and the resolved per-point time source."""

    features: PlaneFeatures
    n_segments: int
    n_points: int
    time_source: str


def _feature_result(obj: object) -> FeatureStepResult | None:
    keys = FeatureStepResult.__annotations__
    if isinstance(obj, dict) and all(k in obj for k in keys):
        return FeatureStepResult(features=obj["features"], n_segments=int(obj["n_segments"]),
                                 n_points=int(obj["n_points"]), time_source=str(obj["time_source"]))
    return None


class FeatureContext(NamedTuple):
    """What a worker of step 5 needs besides its segment."""

    traj: PoseInterpolator
    mount: ScannerMount
    lidar: LidarConfig


def step_features(run: Run, execute: StepRunner, traj: AdjustedTrajectory, name: str = "features") -> PlaneFeatures:
    """Steps 4-5: georeference each segment's points through ``traj`` (step 3, or the previous
    step 6 with its scanner mount), extract plane features."""
    from kls_fusion.io.progress import Progress
    from kls_fusion.io.sensor_data import iter_scans
    from kls_fusion.lidar.features import PlaneFeatures
    from kls_fusion.lidar.segments import make_segments, split_by_segment
    from kls_fusion.pipeline.workers import ordered_map

    def compute() -> FeatureStepResult:
        cfg = run.cfg
        context = FeatureContext(pose_grid(run, traj), traj.scanner_mount(cfg), cfg.lidar)
        t0, t1 = traj.time_range_ns()
        segments = make_segments(run.data.frame_angles, cfg.lidar, t_start_ns=t0, t_end_ns=t1)
        scans = iter_scans(run.bag, cfg)
        parts: list[PlaneFeatures] = []
        n_points = 0
        with Progress("features", total=max(_bag_point_count(run), 1), unit="msg") as bar:
            def segment_scans() -> Iterator[tuple[int, Scan]]:
                last = 0
                for sid, scan in split_by_segment(scans, segments):
                    bar.update(scans.n_messages - last)
                    last = scans.n_messages
                    inside = (scan.t_ns >= t0) & (scan.t_ns <= t1)
                    stride = -(-int(np.count_nonzero(inside)) // max(cfg.lidar.features.max_points, 1))
                    if stride > 1:
                        inside[np.arange(len(scan)) % stride != 0] = False
                    if np.count_nonzero(inside) >= cfg.lidar.features.min_points:
                        yield sid, scan.select(inside)

            with closing(ordered_map(_segment_features, segment_scans(), context,
                                     cfg.lidar.workers)) as results:  # an interrupt stops the pool at once
                for n_used, feats in results:
                    n_points += n_used
                    if len(feats):
                        parts.append(feats)
        for w in scans.warnings:
            run.warn(w)
        features = PlaneFeatures.concat(parts) if parts else PlaneFeatures.empty()
        return FeatureStepResult(features=features, n_segments=len(segments), n_points=n_points,
                                 time_source=str(scans.time_source))

    def save(res: FeatureStepResult, folder: Path) -> dict[str, Any]:
        return {"n_features": len(res["features"]), "n_segments": res["n_segments"]}

    res = execute(name, StepJob(compute, _feature_result, save))
    run.report[name] = {"n_features": len(res["features"]), "n_segments": res["n_segments"],
                        "points_used": res["n_points"], "point_time_source": res["time_source"]}
    if len(res["features"]) == 0:
        run.warn("no plane features were found: the LiDAR cannot constrain the trajectory (open field?)")
    return res["features"]


def _segment_features(context: FeatureContext, item: tuple[int, Scan]) -> tuple[int, PlaneFeatures]:
    """(points used, plane features) of one segment (a worker task of step 5)."""
    from kls_fusion.lidar.features import extract_features

    sid, scan = item
    return len(scan), extract_features(scan, context.traj, context.mount, context.lidar, segment=sid)[0]


def step_joint(run: Run, execute: StepRunner, traj: AdjustedTrajectory, features: PlaneFeatures,
               name: str = "joint") -> AdjustedTrajectory:
    """Step 6: GNSS, IMU and plane constraints in one adjustment (from step 3 or a previous step 6)."""
    from kls_fusion.estimation.steps.joint import JointResult, adjust_joint
    from kls_fusion.pipeline.control_input import control_input
    from kls_fusion.pipeline.writers import write_step_trajectory

    def compute() -> JointResult:
        return adjust_joint(run.imu, run.epochs, features, run.cfg, run.frame, traj.result,
                            frame_angles=run.data.frame_angles, on_iteration=lm_printer(run, name),
                            standstill=run_standstill(run), control=control_input(run.cfg, run.frame))

    def save(res: JointResult, folder: Path) -> dict[str, Any]:
        adjusted = AdjustedTrajectory(res, res.mount)
        write_step_trajectory(folder, adjusted, output_times(run.cfg, adjusted))
        return {"lidar": _jsonable(res.lidar_report)}

    res = execute(name, StepJob(compute, _instance(JointResult), save))
    adjusted = AdjustedTrajectory(res, res.mount)
    run.report[name] = _jsonable(adjusted.report())
    run.report["lidar"] = _jsonable(res.lidar_report)
    if res.control:  # ground control (joint_control.control_report): the last step 6's
        run.report["control"] = _jsonable(res.control)
    run.trajectories[name] = adjusted
    return adjusted


# ------------------------------------------------------------------------ step 7: the cloud


CLOUD_BATCH_POINTS = 500_000  # points per worker task of step 7 (and per LAZ write: chunks compress in parallel)
CLOUD_SAMPLE_EVERY = 997  # a prime stride: about 0.1 % of the points for the report's top view


class CloudContext(NamedTuple):
    """What a worker of step 7 needs besides its messages: the trajectory and mount, the range
    limits (m), the trajectory's time range (ns), the segments (rotation ids), the map frame and the
    output CRS plan (:func:`kls_fusion.pipeline.deliverables.output_crs_plan`), and the encoder
    angles with their zero offset (deg) for the scan angle."""

    traj: PoseInterpolator
    mount: ScannerMount
    min_range: float
    max_range: float
    t0: int
    t1: int
    segments: Segments
    frame: LocalFrame
    spec: Any
    frame_angles: FrameAngles | None
    encoder_offset_deg: float


def write_cloud(run: Run, traj: AdjustedTrajectory, name: str = "cloud.laz") -> Path:
    """Step 7 (and, as ``cloud_gnss_imu.laz``, step 4 alone): every point through ``traj`` into a
    LAS 1.4 / LAZ file OUT/``name`` with time, intensity, rotation id."""
    import time

    from kls_fusion.io.clouds import CloudWriter
    from kls_fusion.io.progress import Progress
    from kls_fusion.io.sensor_data import iter_scans
    from kls_fusion.lidar.segments import make_segments
    from kls_fusion.pipeline.deliverables import output_crs_plan
    from kls_fusion.pipeline.workers import ordered_map

    cfg = run.cfg
    t0, t1 = traj.time_range_ns()
    segments = make_segments(run.data.frame_angles, cfg.lidar, t_start_ns=t0, t_end_ns=t1)
    spec, crs, crs_report = output_crs_plan(cfg.frame.output_crs, run.frame.origin_lla)
    context = CloudContext(pose_grid(run, traj), traj.scanner_mount(cfg), cfg.lidar.min_range, cfg.lidar.max_range,
                           t0, t1, segments, run.frame, spec, run.data.frame_angles, cfg.extrinsics.encoder_offset_deg)
    path = run.ws.out / name
    run.ws.step = "cloud" if name == "cloud.laz" else "georeference"
    run.log(f"[cloud] writing {path}")
    n = 0
    t_start = time.perf_counter()
    scans = iter_scans(run.bag, cfg)
    sample_xyz: list[np.ndarray] = []
    sample_t: list[np.ndarray] = []
    every = CLOUD_SAMPLE_EVERY
    with CloudWriter(path, crs=crs, rotation_id=True, reflectance=True) as writer, \
            Progress("cloud", total=max(_bag_point_count(run), 1), unit="msg") as bar:
        def batches() -> Iterator[list[Scan]]:  # consecutive messages, about CLOUD_BATCH_POINTS points each
            group: list[Scan] = []
            size = 0
            for scan in scans:
                bar.update(1)
                group.append(scan)
                size += len(scan)
                if size >= CLOUD_BATCH_POINTS:
                    yield group
                    group, size = [], 0
            if group:
                yield group

        with closing(ordered_map(_georeference_batch, batches(), context, cfg.lidar.workers)) as results:
            for xyz, t_ns, intensity, rotation_id, scan_angle, xyz_map in results:
                if len(xyz) == 0:
                    continue
                writer.write(xyz, t_ns=t_ns, intensity=intensity, rotation_id=rotation_id, scan_angle_deg=scan_angle)
                pick = slice((-n) % every, None, every)
                sample_xyz.append(xyz_map[pick])
                sample_t.append(t_ns[pick])
                n += len(xyz)
    if sample_xyz:
        run.cloud_sample = (np.concatenate(sample_xyz), np.concatenate(sample_t))
    run.report.setdefault("cloud", {})[name] = {"points": n, "crs": crs.describe(), "coordinates": crs_report,
                                                "intensity_from_reflectance": writer.intensity_range,
                                                "seconds": time.perf_counter() - t_start}
    run.log(f"[cloud] {n} points -> {path}")
    return path


def _georeference_batch(context: CloudContext, scans: list[Scan]) -> tuple[np.ndarray, ...]:
    """(xyz, t_ns, intensity, rotation id, scan angle deg, xyz map ENU) of a batch of messages, xyz in
    the output CRS (a worker task of step 7): points outside the trajectory's time range or the range
    limits are dropped."""
    from kls_fusion.lidar.georeference import georeference
    from kls_fusion.lidar.segments import assign_segments
    from kls_fusion.pipeline.deliverables import map_to_output, point_scan_angles
    from kls_fusion.types import Scan

    c = context
    scan = scans[0] if len(scans) == 1 else Scan.concat(scans)
    rng = np.linalg.norm(scan.xyz, axis=1)
    keep = (scan.t_ns >= c.t0) & (scan.t_ns <= c.t1) & (rng >= c.min_range) & (rng <= c.max_range)
    scan = scan.select(keep)
    xyz_map = np.ascontiguousarray(georeference(scan.t_ns, scan.xyz, c.traj, c.mount))
    angle = point_scan_angles(scan.t_ns, scan.xyz, c.mount, c.frame_angles, c.encoder_offset_deg)
    return (map_to_output(xyz_map, c.frame, c.spec), scan.t_ns, scan.intensity,
            assign_segments(scan.t_ns, c.segments).astype(np.uint32), angle, xyz_map)
