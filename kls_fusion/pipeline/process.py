"""The workflow (paper Fig. 4): load -> Kalman/RTS -> GNSS/IMU adjustment -> georeference ->
features and correspondences -> GNSS/IMU/LiDAR adjustment -> final cloud.

Each step writes its outputs into ``OUT/<step>/`` with a ``done.json`` stamp; ``--resume``
reuses a step whose inputs and settings are unchanged (:mod:`kls_fusion.pipeline.workspace`).
The user-facing results go to ``OUT/`` itself: trajectory.tum, calibration.yaml, cloud.laz,
trajectory.csv, trajectory.sbet, trajectory_bag/, report.json, report.html, config.yaml.
"""
from __future__ import annotations

import itertools
import pickle
import sys
import time
import warnings
from collections.abc import Callable, Iterator
from contextlib import closing, contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from kls_fusion.config import Config, dump_config
from kls_fusion.errors import ConfigError, DataError, EstimationError, KlsError, OutputError
from kls_fusion.io.output_folder import (
    atomic_output,
    commit,
    output_error,
    partial_path,
    remove_path,
    remove_path_quietly,
    write_text_atomic,
)
from kls_fusion.pipeline.memory import peak_rss_mb, release_freed_memory, rss_mb
from kls_fusion.pipeline.workspace import Workspace

STEPS = ("kalman", "gnss_imu", "georeference", "features", "joint", "cloud")

# config sections each step's result depends on (beyond the steps before it)
STEP_SECTIONS: dict[str, tuple[str, ...]] = {
    "kalman": ("topics", "frame", "extrinsics", "imu", "gnss"),
    "gnss_imu": ("extrinsics", "imu", "gnss", "solver"),
    "georeference": ("lidar",),
    "features": ("lidar",),
    "joint": ("lidar", "solver", "extrinsics"),  # "features.2", "joint.2": outer iterations
    "cloud": ("lidar", "frame", "solver"),
}
# result formats beyond the first (features 2: with the extraction trajectory rotation)
STEP_FORMATS: dict[str, int] = {"features": 2}
# keys of a step's sections that only later steps read (association, plane rounds)
STEP_UNUSED: dict[str, tuple[str, ...]] = {"features": ("lidar.matching", "lidar.adjustment")}


@dataclass
class Run:
    """State shared by the steps of one ``process`` run."""

    bag: Path
    cfg: Config
    ws: Workspace
    until: str
    log: Callable[[str], None]
    report: dict[str, Any] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    data: Any = None
    frame: Any = None
    imu: Any = None
    epochs: Any = None
    results: dict[str, Any] = field(default_factory=dict)
    peak_mb: dict[str, float] = field(default_factory=dict)  # the process's peak RSS after each step

    def wants(self, step: str) -> bool:
        return STEPS.index(step) <= STEPS.index(self.until)

    def warn(self, text: str) -> None:
        self.warnings.append(text)
        self.log(f"warning: {text}")


def _stderr(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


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


def run_step(run: Run, step: str, compute: Callable[[], Any], save: Callable[[Any, Path], dict[str, Any]]) -> Any:
    """Run or reuse one step; its result object is pickled into OUT/<step>/result.pkl.

    A saved result that cannot be read (truncated, corrupt) is recomputed with a warning.  The
    step's stamp is removed before it is recomputed and written after its result: a step
    stopped half-way is never reused."""
    ws = run.ws
    ws.step = step
    kind = step.split(".")[0]
    fp = ws.fingerprint(step, STEP_SECTIONS[kind], STEP_FORMATS.get(kind, 1), STEP_UNUSED.get(kind, ()))
    folder = ws.step_dir(step)
    pkl = folder / "result.pkl"
    result: Any = _NO_RESULT
    if ws.is_done(step, fp) and pkl.exists():
        try:
            with open(pkl, "rb") as fh:
                result = pickle.load(fh)
        except Exception as exc:  # a truncated or corrupt file: any unpickling error
            run.warn(f"{step}: the saved result {pkl} cannot be read ({type(exc).__name__}: {exc}); "
                     "the step is recomputed")
        else:
            ws.reused.append(step)
            run.log(f"[{step}] reused from {folder}")
            ws.timings[step] = 0.0
    if result is _NO_RESULT:
        ws.forget(step)
        run.log(f"[{step}] running")
        t0 = time.perf_counter()
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            result = compute()
        for w in caught:
            run.warn(f"{step}: {w.message}")
        with atomic_output(pkl) as tmp, open(tmp, "wb") as fh:
            pickle.dump(result, fh, protocol=pickle.HIGHEST_PROTOCOL)
        summary = save(result, folder)
        seconds = time.perf_counter() - t0
        ws.timings[step] = seconds
        ws.mark_done(step, fp, seconds, summary)
        run.log(f"[{step}] done in {seconds:.1f} s")
    ws.advance(fp)
    ws.finished_steps.append(step)
    run.results[step] = result
    mark_memory(run, step)
    return result


_NO_RESULT = object()


def mark_memory(run: Run, step: str) -> None:
    """Record the peak RSS after ``step`` and hand the heap's freed pages back to the system."""
    run.peak_mb[step] = round(peak_rss_mb(), 1)
    release_freed_memory()


# ------------------------------------------------------------------------ steps


def load_inputs(run: Run) -> None:
    """Step 1: sensor data from the bag, cleaned (rules in estimation.preprocess)."""
    from kls_fusion.estimation.inertial.preprocess import choose_origin, prepare_gnss, prepare_imu
    from kls_fusion.io.sensor_data import load_sensor_data

    t0 = time.perf_counter()
    data = load_sensor_data(run.bag, run.cfg, points=bool(run.cfg.topics.points) and run.wants("georeference"))
    for w in data.warnings:
        run.warn(w)
    run.imu, imu_report = prepare_imu(data.imu, run.cfg)
    run.frame = choose_origin(data.gnss, run.cfg)
    run.epochs = prepare_gnss(data.gnss, run.cfg, run.frame)
    run.data = data
    run.report["inputs"] = {
        "bag": str(run.bag),
        "imu": imu_report,
        "gnss": run.epochs.report,
        "encoder_samples": 0 if data.frame_angles is None else len(data.frame_angles),
        "map_origin_lla": run.frame.origin_lla.tolist(),
        "load": data.report,
    }
    run.ws.timings["load"] = time.perf_counter() - t0
    run.log(f"[load] {len(run.imu)} IMU samples, {len(run.epochs)} GNSS epochs "
            f"({run.epochs.report['classes']}), origin {run.frame.origin_lla.round(7).tolist()}")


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


def apply_gnss_holdout(run: Run) -> None:
    """``gnss.holdout_every`` K > 0: every K-th used fix is kept out of steps 2, 3 and 6 (its
    ``keep`` set to False in ``run.epochs``) for the cross-validation in the quality section."""
    from kls_fusion.evaluation.holdout import apply_holdout

    every = int(run.cfg.gnss.holdout_every)
    if not every:
        return
    run.epochs, held = apply_holdout(run.epochs, every)
    run.results["gnss_holdout"] = held
    run.report.setdefault("inputs", {})["gnss"] = run.epochs.report
    run.log(f"[load] GNSS hold-out: every {every}th used fix ({len(held)} epochs) is kept out of the adjustment")


def step_kalman(run: Run) -> Any:
    from kls_fusion.estimation.inertial.kalman import kalman_initialise
    from kls_fusion.io.tum import write_tum

    def compute() -> Any:
        return kalman_initialise(run.imu, run.epochs, run.data.frame_angles, run.cfg, run.frame)

    def save(res: Any, folder: Path) -> dict[str, Any]:
        write_tum(folder / "trajectory.tum", res.poses)
        return {"alignment": _jsonable(res.alignment), "stats": _jsonable(res.stats)}

    res = run_step(run, "kalman", compute, save)
    run.report["kalman"] = {"alignment": _jsonable(res.alignment), "stats": _jsonable(res.stats)}
    return res


def step_gnss_imu(run: Run, kf: Any) -> Any:
    from kls_fusion.estimation.steps.gnss_imu import adjust_gnss_imu

    def compute() -> Any:
        return adjust_gnss_imu(run.imu, run.epochs, run.cfg, run.frame, kf, lm_printer(run, "gnss_imu"))

    def save(res: Any, folder: Path) -> dict[str, Any]:
        write_trajectory_outputs(run, res, folder, full=False)
        return {"lm": _jsonable(res.lm)}

    res = run_step(run, "gnss_imu", compute, save)
    run.report["gnss_imu"] = _jsonable(res.to_report())
    return res


def pose_grid(run: Run, res: Any) -> Any:
    """A PoseInterpolator over ``res`` sampled at lidar.trajectory_sample_hz (step 4's dense grid)."""
    from kls_fusion.geometry.pose_interpolation import PoseInterpolator

    t0, t1 = res.time_range_ns()
    step = int(round(1e9 / _rate(run.cfg.lidar.trajectory_sample_hz, "lidar.trajectory_sample_hz")))
    t = np.arange(t0, t1 + 1, step, dtype=np.int64)
    return PoseInterpolator(res.poses(t), out_of_range="nan")


def _scans_in(run: Run, res: Any) -> Any:
    """Streaming scans of the points topic within the trajectory's time range."""
    from kls_fusion.io.sensor_data import iter_scans

    return iter_scans(run.bag, run.cfg)


def _bag_point_count(run: Run) -> int:
    from kls_fusion.io.bags import BagReader

    with BagReader(run.bag) as reader:
        info = reader.topics.get(run.cfg.topics.points)
        return 0 if info is None else int(info.count)


def step_features(run: Run, traj_res: Any, name: str = "features") -> Any:
    """Steps 4-5: georeference each segment's points through ``traj_res`` (step 3, or the previous
    step 6 with its scanner mount), extract plane features."""
    from kls_fusion.lidar.features import PlaneFeatures
    from kls_fusion.lidar.segments import make_segments, split_by_segment
    from kls_fusion.pipeline.progress import Progress
    from kls_fusion.pipeline.workers import ordered_map

    def compute() -> Any:
        cfg = run.cfg
        traj = pose_grid(run, traj_res)
        mount = mount_of(run, traj_res)
        t0, t1 = traj_res.time_range_ns()
        segments = make_segments(run.data.frame_angles, cfg.lidar, t_start_ns=t0, t_end_ns=t1)
        scans = _scans_in(run, traj_res)
        parts = []
        n_points = 0
        with Progress("features", total=max(_bag_point_count(run), 1), unit="msg") as bar:
            def segment_scans() -> Any:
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

            with closing(ordered_map(_segment_features, segment_scans(), (traj, mount, cfg.lidar),
                                     cfg.lidar.workers)) as results:  # an interrupt stops the pool at once
                for n_used, feats in results:
                    n_points += n_used
                    if len(feats):
                        parts.append(feats)
        for w in scans.warnings:
            run.warn(w)
        features = PlaneFeatures.concat(parts) if parts else PlaneFeatures.empty()
        return {"features": features, "n_segments": len(segments), "n_points": n_points,
                "time_source": scans.time_source}

    def save(res: Any, folder: Path) -> dict[str, Any]:
        return {"n_features": len(res["features"]), "n_segments": res["n_segments"]}

    res = run_step(run, name, compute, save)
    run.report[name] = {"n_features": len(res["features"]), "n_segments": res["n_segments"],
                              "points_used": res["n_points"], "point_time_source": res["time_source"]}
    if len(res["features"]) == 0:
        run.warn("no plane features were found: the LiDAR cannot constrain the trajectory (open field?)")
    return res["features"]


def _segment_features(context: Any, item: tuple[int, Any]) -> tuple[int, Any]:
    """(points used, plane features) of one segment (a worker task of step 5)."""
    from kls_fusion.lidar.features import extract_features

    traj, mount, lcfg = context
    sid, scan = item
    return len(scan), extract_features(scan, traj, mount, lcfg, segment=sid)[0]


def step_joint(run: Run, traj_res: Any, features: Any, name: str = "joint") -> Any:
    """Step 6: GNSS, IMU and plane constraints in one adjustment (from step 3 or a previous step 6)."""
    from kls_fusion.estimation.steps.joint import adjust_joint

    def compute() -> Any:
        return adjust_joint(run.imu, run.epochs, features, run.cfg, run.frame, traj_res,
                            frame_angles=run.data.frame_angles, on_iteration=lm_printer(run, name))

    def save(res: Any, folder: Path) -> dict[str, Any]:
        write_trajectory_outputs(run, res, folder, full=False)
        return {"lidar": _jsonable(res.lidar_report)}

    res = run_step(run, name, compute, save)
    run.report[name] = _jsonable(res.to_report())
    run.report["lidar"] = _jsonable(res.lidar_report)
    return res


def mount_of(run: Run, res: Any) -> Any:
    """The scanner mount of a result (estimated in step 6) or from the config."""
    from kls_fusion.lidar.georeference import ScannerMount

    return getattr(res, "mount", None) or ScannerMount.from_config(run.cfg)


def step_cloud(run: Run, res: Any, name: str = "cloud.laz") -> Path:
    """Step 7: every point through the final trajectory into a LAS 1.4 / LAZ file with time, intensity, rotation id."""
    from kls_fusion.io.clouds import CloudCRS, CloudWriter
    from kls_fusion.lidar.segments import make_segments
    from kls_fusion.pipeline.progress import Progress
    from kls_fusion.pipeline.workers import ordered_map

    cfg = run.cfg
    traj = pose_grid(run, res)
    mount = mount_of(run, res)
    t0, t1 = res.time_range_ns()
    segments = make_segments(run.data.frame_angles, cfg.lidar, t_start_ns=t0, t_end_ns=t1)
    epsg = cfg.frame.output_crs
    crs = CloudCRS(epsg=epsg) if epsg else CloudCRS(origin_lla=tuple(run.frame.origin_lla))
    path = run.ws.out / name
    run.ws.step = "cloud" if name == "cloud.laz" else "georeference"
    run.log(f"[cloud] writing {path}")
    n = 0
    t_start = time.perf_counter()
    scans = _scans_in(run, res)
    sample_xyz, sample_t = [], []
    every = 997  # a prime stride: about 0.1 % of the points for the report's top view
    context = (traj, mount, cfg.lidar.min_range, cfg.lidar.max_range, t0, t1, segments,
               run.frame if epsg else None, epsg)
    with CloudWriter(path, crs=crs, rotation_id=True) as writer, \
            Progress("cloud", total=max(_bag_point_count(run), 1), unit="msg") as bar:
        def batches() -> Any:  # consecutive messages, about CLOUD_BATCH_POINTS points each
            group: list[Any] = []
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
            for xyz, t_ns, intensity, rotation_id in results:
                if len(xyz) == 0:
                    continue
                writer.write(xyz, t_ns=t_ns, intensity=intensity, rotation_id=rotation_id)
                pick = slice((-n) % every, None, every)
                sample_xyz.append(xyz[pick])
                sample_t.append(t_ns[pick])
                n += len(xyz)
    if sample_xyz:
        run.results["cloud_sample"] = (np.concatenate(sample_xyz), np.concatenate(sample_t))
    run.report.setdefault("cloud", {})[name] = {"points": n, "crs": crs.describe(),
                                                "seconds": time.perf_counter() - t_start}
    run.log(f"[cloud] {n} points -> {path}")
    return path


CLOUD_BATCH_POINTS = 500_000  # points per worker task of step 7 (and per LAZ write: chunks compress in parallel)


def _georeference_batch(context: Any, scans: list[Any]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(xyz, t_ns, intensity, rotation id) of a batch of messages in the output frame (a worker task of
    step 7): points outside the trajectory's time range or the range limits are dropped."""
    from kls_fusion.lidar.georeference import georeference
    from kls_fusion.lidar.segments import assign_segments

    traj, mount, min_range, max_range, t0, t1, segments, frame, epsg = context
    scan = scans[0] if len(scans) == 1 else type(scans[0]).concat(scans)
    rng = np.linalg.norm(scan.xyz, axis=1)
    keep = (scan.t_ns >= t0) & (scan.t_ns <= t1) & (rng >= min_range) & (rng <= max_range)
    scan = scan.select(keep)
    xyz = np.ascontiguousarray(georeference(scan.t_ns, scan.xyz, traj, mount))
    if epsg:
        xyz = frame.enu_to_crs(xyz, epsg)
    return xyz, scan.t_ns, scan.intensity, assign_segments(scan.t_ns, segments).astype(np.uint32)


def _rate(hz: Any, key: str) -> float:
    """A sample rate from the config: ConfigError naming ``key`` unless finite and positive."""
    try:
        value = float(hz)
    except (TypeError, ValueError):
        value = float("nan")
    if not (np.isfinite(value) and value > 0):
        raise ConfigError(f"{key} must be a positive rate in Hz, got {hz!r}")
    return value


def check_rates(cfg: Config) -> None:
    """The sample rates of the outputs (before anything runs: no step can fail on them later)."""
    _rate(cfg.solver.output_rate_hz, "solver.output_rate_hz")
    _rate(cfg.lidar.trajectory_sample_hz, "lidar.trajectory_sample_hz")


def output_times(run: Run, res: Any) -> np.ndarray:
    """Sample times of trajectory outputs: solver.output_rate_hz over the IMU data's range."""
    t0, t1 = res.data_range_ns()
    step = int(round(1e9 / _rate(run.cfg.solver.output_rate_hz, "solver.output_rate_hz")))
    return np.arange(t0, t1 + 1, step, dtype=np.int64)


def write_trajectory_outputs(run: Run, res: Any, folder: Path, *, full: bool) -> None:
    """trajectory.tum and calibration.yaml (and, with ``full``, CSV, SBET, trajectory_bag)."""
    import yaml

    from kls_fusion.io.trajectory_formats import write_geodetic_csv, write_sbet, write_smrmsg
    from kls_fusion.io.tum import write_tum

    t = output_times(run, res)
    poses = res.poses(t)
    write_tum(folder / "trajectory.tum", poses)
    calib = _jsonable(res.to_report()["calibration"])
    calib = {k: v for k, v in calib.items() if not (isinstance(v, list) and len(v) > 3 and k.startswith(("bias", "gyro_bias", "accel_bias")))}
    write_text_atomic(folder / "calibration.yaml", yaml.safe_dump(calib, sort_keys=False))
    if not full:
        return
    sigma = trajectory_sigma(run, res, t)
    write_geodetic_csv(folder / "trajectory.csv", poses, run.frame, None if sigma is None else sigma[:, [0, 1, 2, 6, 7, 8]])
    velocity, omega = res.velocity(t), res.angular_velocity(t)
    write_sbet(folder / "trajectory.sbet", poses, run.frame, velocity_map=velocity, rate_body=omega)
    if sigma is not None:
        write_smrmsg(folder / "trajectory_smrmsg.out", t, sigma)
    write_trajectory_bag(folder / "trajectory_bag", poses, velocity, omega, run)


def trajectory_sigma(run: Run, res: Any, t_ns: np.ndarray, *, quiet: bool = False) -> np.ndarray | None:
    """(n, 9) 1-sigma at t_ns (see :func:`~kls_fusion.io.trajectory_formats.navigation_sigma`),
    interpolated from the result's posterior samples; None (with a warning unless ``quiet``) without them."""
    from kls_fusion.io.trajectory_formats import navigation_sigma

    spread = getattr(res, "pose_spread", None)
    if spread is None:
        if quiet:
            return None
        run.warn("no trajectory 1-sigma (solver.pose_sigma.samples is 0, or the result predates it): "
                 "trajectory.csv is written without sigma columns and no trajectory_smrmsg.out")
        return None
    sig = navigation_sigma(res.poses(spread.t_ns), spread.dp, spread.dv, spread.dtheta, run.frame)
    tq, ts = (t_ns - spread.t_ns[0]) * 1e-9, (spread.t_ns - spread.t_ns[0]) * 1e-9
    return np.stack([np.interp(tq, ts, sig[:, j]) for j in range(sig.shape[1])], axis=1)


def write_trajectory_bag(path: Path, poses: Any, velocity_map: np.ndarray, omega_body: np.ndarray, run: Run) -> None:
    """rosbag2 (MCAP) with nav_msgs/Odometry on /kls/odometry and /tf (map -> imu) for ROS consumers;
    written as ``trajectory_bag.partial`` and renamed when complete (an older bag is replaced then)."""
    from kls_fusion.geometry.so3 import quat_to_matrix
    from kls_fusion.io.bags import BagWriter
    from msg_adapters.builders import odometry_msg, tf_message

    R = quat_to_matrix(poses.q)
    v_body = np.einsum("nji,nj->ni", R, velocity_map)
    # written as PATH.partial/NAME (the storage file inside is named after the bag folder), then moved
    stage = partial_path(path)
    remove_path(stage)
    try:
        stage.mkdir()
        with BagWriter(stage / path.name) as writer:
            writer.add_topic("/kls/odometry", "nav_msgs/msg/Odometry")
            writer.add_topic("/tf", "tf2_msgs/msg/TFMessage")
            for i in range(len(poses)):
                t = int(poses.t_ns[i])
                writer.write("/kls/odometry", t, odometry_msg(t, poses.p[i], poses.q[i], v=v_body[i],
                                                               w=omega_body[i], frame_id="map", child_frame_id="imu"))
                writer.write("/tf", t, tf_message([(t, "map", "imu", poses.p[i], poses.q[i])]))
        commit(stage / path.name, path)
    except OSError as exc:
        raise output_error(exc, path) from exc
    finally:
        remove_path_quietly(stage)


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


# ------------------------------------------------------------------------ report


def _used_epochs(run: Run, res: Any) -> np.ndarray:
    """Mask (n,) of the GNSS epochs the adjustment used within the time range of ``res``."""
    ep = run.epochs
    t0, t1 = res.time_range_ns()
    return ep.keep & (ep.weight > 0) & (ep.t_ns >= t0) & (ep.t_ns <= t1)


def gnss_residuals(run: Run, res: Any) -> tuple[np.ndarray, np.ndarray]:
    """(t_s, residual (n,3) ENU m) of the used GNSS epochs within the trajectory: measured - modelled antenna."""
    ep = run.epochs
    m = _used_epochs(run, res)
    t = ep.t_ns[m]
    return (t - run.imu.t_ns[0]) * 1e-9, ep.enu[m] - antenna_at(res, t)


def antenna_at(res: Any, t_ns: np.ndarray) -> np.ndarray:
    """(m, 3) modelled antenna p + R l_gnss (map ENU m) of a step result at t_ns; NaN outside its range.

    Steps 3 and 6: the spline and the estimated lever arm; step 2 (a KalmanResult): its poses at
    the IMU samples (position interpolated linearly, rotation of the nearest sample)."""
    t_ns = np.asarray(t_ns, dtype=np.int64)
    out = np.full((t_ns.shape[0], 3), np.nan)
    if hasattr(res, "time_range_ns"):
        t0, t1 = res.time_range_ns()
        m = (t_ns >= t0) & (t_ns <= t1)
        if np.any(m):
            out[m] = res.poses(t_ns[m]).p + res.rotation_matrices(t_ns[m]) @ np.asarray(res.l_gnss, dtype=float)
        return out
    from kls_fusion.geometry.so3 import quat_to_matrix

    poses = res.poses
    tp = np.asarray(poses.t_ns, dtype=np.int64)
    m = (t_ns >= tp[0]) & (t_ns <= tp[-1])
    if np.any(m):
        tq = (t_ns[m] - tp[0]) * 1e-9
        ts = (tp - tp[0]) * 1e-9
        p = np.stack([np.interp(tq, ts, poses.p[:, k]) for k in range(3)], axis=1)
        near = np.clip(np.searchsorted(tp, t_ns[m]), 1, len(tp) - 1)
        near -= (t_ns[m] - tp[near - 1]) < (tp[near] - t_ns[m])
        out[m] = p + quat_to_matrix(poses.q[near]) @ np.asarray(res.lever_arm, dtype=float)
    return out


def _adjustment_steps(run: Run) -> list[str]:
    """Step 3 and the last step-6 round this run has (in run order)."""
    steps = [s for s in run.results if s == "gnss_imu"]
    joints = [s for s in run.results if s == "joint" or s.startswith("joint.")]
    return steps + joints[-1:]


def map_sigma(res: Any, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """(position 1-sigma (n, 3) m about map E/N/U, attitude 1-sigma (n, 3) rad about the map axes)
    of a step result at t_ns: step 2's own, steps 3 / 6 from their posterior samples
    (interpolated); None without them."""
    t_ns = np.asarray(t_ns, dtype=np.int64)
    if not hasattr(res, "time_range_ns"):  # a KalmanResult
        tp = np.asarray(res.poses.t_ns, dtype=np.int64)
        k = np.clip(np.searchsorted(tp, t_ns), 0, len(tp) - 1)
        return np.asarray(res.sigma_position)[k], np.asarray(res.sigma_attitude)[k]
    spread = getattr(res, "pose_spread", None)
    if spread is None:
        return None
    tq, ts = (t_ns - spread.t_ns[0]) * 1e-9, (spread.t_ns - spread.t_ns[0]) * 1e-9

    def sig(x: np.ndarray) -> np.ndarray:
        s = np.sqrt(np.mean(np.square(x), axis=0))  # (m, 3)
        return np.stack([np.interp(tq, ts, s[:, j]) for j in range(3)], axis=1)

    return sig(spread.dp), sig(spread.dtheta)


def _pose_at(res: Any, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(p (n, 3), R (n, 3, 3)) of a step result at t_ns (step 2: its nearest IMU-sample pose)."""
    from kls_fusion.geometry.so3 import quat_to_matrix

    if hasattr(res, "time_range_ns"):
        return res.poses(t_ns).p, res.rotation_matrices(t_ns)
    tp = np.asarray(res.poses.t_ns, dtype=np.int64)
    k = np.clip(np.searchsorted(tp, t_ns), 0, len(tp) - 1)
    return res.poses.p[k], quat_to_matrix(res.poses.q[k])


def _time_range(res: Any) -> tuple[int, int]:
    if hasattr(res, "time_range_ns"):
        return res.time_range_ns()
    return int(res.poses.t_ns[0]), int(res.poses.t_ns[-1])


def _step_agreement(run: Run, first: str, second: str) -> list[Any]:
    """Position and attitude of two steps' trajectories compared against their combined 1-sigma
    (at every 20th output time both cover)."""
    from kls_fusion.evaluation.quality import agreement_check, step_words
    from kls_fusion.geometry import so3

    a, b = run.results[first], run.results[second]
    (a0, a1), (b0, b1) = _time_range(a), _time_range(b)
    t = output_times(run, b)
    t = t[(t >= max(a0, b0)) & (t <= min(a1, b1))][::20]
    sig_a, sig_b = map_sigma(a, t), map_sigma(b, t)
    if len(t) < 2 or sig_a is None or sig_b is None:
        return []
    (p_a, R_a), (p_b, R_b) = _pose_at(a, t), _pose_at(b, t)
    dth = so3.log(np.einsum("nij,nkj->nik", R_a, R_b))  # about the map axes
    sp = np.sqrt(sig_a[0] ** 2 + sig_b[0] ** 2)
    sa = np.sqrt(sig_a[1] ** 2 + sig_b[1] ** 2)
    name = f"agreement.{first}_{second}"
    words = step_words(first), step_words(second)
    checks = [agreement_check(f"{name}.position", *words, "positions", p_a - p_b, sp, scale=100.0, unit="cm"),
              agreement_check(f"{name}.attitude", *words, "attitudes (about E/N/U)", dth, sa, scale=180.0 / np.pi,
                              unit="deg")]
    return [c for c in checks if c is not None]


def assemble_quality(run: Run, final: Any) -> dict[str, Any]:
    """The ``quality`` section (:func:`kls_fusion.evaluation.quality.verdict`): every ``"checks"``
    list the steps put into the report (step 2's filter statistics; steps 3 and 6: convergence,
    normalized residuals, calibration against the priors, observability, variance factors), and
    what only the run as a whole shows: the share of outliers the robust loss downweighted and the
    GNSS residuals against the reported covariances of steps 3 and 6, the agreement of steps 2, 3
    and 6, the GNSS hold-out (also into ``run.report["holdout"]``); with the run's key figures."""
    from kls_fusion.evaluation import quality as q

    checks: list[Any] = []
    steps = _adjustment_steps(run)
    huber = [g for g, loss in (("gnss", run.cfg.gnss.robust.loss), ("plane", run.cfg.lidar.adjustment.robust_loss))
             if loss == "huber"]
    for step in steps:
        checks += q.robust_loss_checks(step, run.report.get(step, {}).get("residuals"), huber=huber)
        r, C = _gnss_fit(run, run.results[step])
        c = q.gnss_covariance_check(step, r, C)
        if c is not None:
            checks.append(c)
    chain = [s for s in ("kalman", *steps) if s in run.results]
    for first, second in itertools.pairwise(chain):
        checks += _step_agreement(run, first, second)
    figures: dict[str, Any] = {}
    held = run.results.get("gnss_holdout")
    if held is not None and len(held):
        from kls_fusion.evaluation.holdout import holdout_checks, holdout_report

        rep = holdout_report(held, {s: antenna_at(run.results[s], held.t_ns) for s in chain})
        run.report["holdout"] = rep
        if chain:
            checks += holdout_checks(rep, chain[-1])
            r = rep["steps"][chain[-1]]
            if r.get("3d_m") is not None:
                floor = rep["fix_sigma_m"]
                figures["GNSS hold-out RMSE 3D"] = (
                    f"{100 * r['3d_m']:.1f} cm at {r['n']} held-out fixes (cubic interpolation of the kept fixes "
                    f"{100 * rep['interpolation']['3d_m']:.1f} cm, ratio {r['ratio_3d']:.2f}; the fixes' reported "
                    f"1-sigma h / v {100 * floor['horizontal_m']:.1f} / {100 * floor['vertical_m']:.1f} cm)")
    if final is not None and hasattr(final, "time_range_ns"):
        r, _ = _gnss_fit(run, final)
        if len(r):
            rms = 100 * np.sqrt(np.mean(r * r, axis=0))
            figures["GNSS residual RMS E/N/U"] = f"{rms[0]:.1f} / {rms[1]:.1f} / {rms[2]:.1f} cm ({len(r)} fixes)"
        sig = trajectory_sigma(run, final, output_times(run, final)[::10], quiet=True)
        if sig is not None and len(sig):
            med = np.median(sig, axis=0)
            figures["trajectory 1-sigma median"] = (
                f"E/N/U {1e3 * med[0]:.1f} / {1e3 * med[1]:.1f} / {1e3 * med[2]:.1f} mm, roll / pitch / heading "
                f"{med[6]:.4f} / {med[7]:.4f} / {med[8]:.4f} deg")
    lidar = run.report.get("lidar", {})
    if "n_planes" in lidar:
        figures["planes"] = f"{lidar['n_planes']} planes from {run.report.get('features', {}).get('n_features')} features"
    return q.verdict(q.merge_checks(checks, q.collect_checks(run.report)), figures)


def _gnss_fit(run: Run, res: Any) -> tuple[np.ndarray, np.ndarray]:
    """(residual (n, 3) m, covariance / weight (n, 3, 3) m^2) of the used GNSS epochs within ``res``."""
    ep = run.epochs
    m = _used_epochs(run, res)
    _, r = gnss_residuals(run, res)
    return r, ep.cov[m] / ep.weight[m][:, None, None]


def write_report(run: Run, final: Any) -> None:
    """report.json and the self-contained report.html with the figures of the run."""
    from kls_fusion.pipeline.report import Figures, render_html

    figs = Figures()
    t_ref = run.imu.t_ns[0]
    if final is not None and hasattr(final, "time_range_ns"):
        t = output_times(run, final)[::10]
        traj = final.poses(t).p
        sample = run.results.get("cloud_sample")
        if sample is not None:
            figs.trajectory_topview(traj, sample[0], (sample[1] - t_ref) * 1e-9)
        else:
            figs.trajectory_topview(traj, None, None)
        tg, rg = gnss_residuals(run, final)
        ep = run.epochs
        figs.gnss((ep.t_ns - t_ref) * 1e-9, ep.quality, None)
        figs.series("GNSS residuals (measured - modelled antenna)", tg, 100 * rg, ["E", "N", "U"], "cm")
        t_s = (t - t_ref) * 1e-9
        calib = final.to_report()["calibration"]
        figs.series("Gyroscope bias", t_s, np.degrees(final.gyro_bias(t)) * 3600, ["x", "y", "z"], "deg/h")
        figs.series("Accelerometer bias", t_s, final.accel_bias(t) * 1e3, ["x", "y", "z"], "mm/s^2")
        kt = calib.get("bias_knot_times_s")
        if kt is not None and calib.get("gyro_bias_sigma") is not None:
            kt = np.asarray(kt) - (t_ref - getattr(final.model, "t_ref_ns", t_ref)) * 1e-9
            figs.series("Gyroscope bias at knots with 1-sigma", kt, np.degrees(np.asarray(calib["gyro_bias"])) * 3600,
                        ["x", "y", "z"], "deg/h", sigma=np.degrees(np.asarray(calib["gyro_bias_sigma"])) * 3600)
        run.report["summary"] = final_summary(run, final)
    write_text_atomic(run.ws.out / "report.html", render_html(run.report, figs))


def final_summary(run: Run, final: Any) -> dict[str, Any]:
    """The one-screen summary: calibration with 1-sigma, residual RMS, counts, time."""
    rep = final.to_report()
    cal = rep["calibration"]
    out: dict[str, Any] = {
        "imu_delay_ms": _pm(cal.get("imu_delay_s"), cal.get("imu_delay_sigma_s"), 1e3),
        "gyro_scale_ppm": _pm(cal.get("gyro_scale_ppm"), cal.get("gyro_scale_sigma_ppm")),
        "accel_scale_ppm": _pm(cal.get("accel_scale_ppm"), cal.get("accel_scale_sigma_ppm")),
        "l_gnss_mm": _pm(cal.get("l_gnss_m"), cal.get("l_gnss_sigma_m"), 1e3),
    }
    for key in ("l_scanner_m", "boresight_deg"):
        if key in cal:
            scale = 1e3 if key.endswith("_m") else 1.0
            out[key.replace("_m", "_mm") if scale == 1e3 else key] = _pm(cal[key], cal.get(key.replace("_m", "_sigma_m").replace("_deg", "_sigma_deg")), scale)
    if cal.get("position_sigma_m") is not None:
        med_p = np.median(np.asarray(cal["position_sigma_m"]), axis=0) * 1e3
        med_a = np.median(np.asarray(cal["attitude_sigma_deg_about_map_enu"]), axis=0)
        out["trajectory_sigma_median"] = (f"E/N/U {med_p[0]:.1f} / {med_p[1]:.1f} / {med_p[2]:.1f} mm, about "
                                          f"E/N/U {med_a[0]:.4f} / {med_a[1]:.4f} / {med_a[2]:.4f} deg")
    for sensor, st in rep.get("residuals", {}).items():
        if sensor in ("gyro", "accel", "gnss", "plane") and isinstance(st, dict) and "rms" in st:
            rms = ", ".join(f"{x:.3f}" for x in np.atleast_1d(np.asarray(st["rms"], dtype=float)))
            out[f"normalized_residual_rms_{sensor}"] = rms
    feats = run.report.get("features", {})
    if feats:
        out["plane_features"] = feats.get("n_features")
    lidar = run.report.get("lidar", {})
    for k in ("n_planes", "n_correspondences", "n_rejected"):
        if k in lidar:
            out[k] = lidar[k]
    return out


def _pm(value: Any, sigma: Any, scale: float = 1.0) -> str:
    """'v +- s' text (element-wise for vectors)."""
    if value is None:
        return "n/a"
    v = np.atleast_1d(np.asarray(value, dtype=float)) * scale
    s = None if sigma is None else np.atleast_1d(np.asarray(sigma, dtype=float)) * scale
    if s is None:
        return ", ".join(f"{x:.3f} (fixed)" for x in v)
    return ", ".join(f"{x:.3f} +- {e:.3f}" for x, e in zip(v, s))


def print_summary(report: dict[str, Any], out: Path) -> None:
    """The one-screen summary at the end of a run."""
    lines = ["", "kls-fusion process summary", "-" * 60]
    if report.get("software"):
        lines.append(f"  {'software':<28} {report['software']}")
    for k, v in report.get("summary", {}).items():
        lines.append(f"  {k:<28} {v}")
    lines.append(f"  {'timings (s)':<28} " + ", ".join(f"{k} {v:.1f}" for k, v in report.get("timings_s", {}).items()))
    mem = report.get("memory_mb", {})
    if mem:
        evaluation = f", with the evaluation {mem['peak_with_evaluation']:.0f}" if "peak_with_evaluation" in mem else ""
        lines.append(f"  {'peak memory (MB)':<28} {mem['peak']:.0f} (largest worker {mem['peak_workers']:.0f}){evaluation}")
    for w in report.get("warnings", [])[:10]:
        lines.append(f"  warning: {w}")
    for n in report.get("notes", []):
        lines.append(f"  note: {n}")
    if "quality" in report:
        from kls_fusion.evaluation.quality import format_verdict

        lines.append("-" * 60)
        lines += ["  " + line for line in format_verdict(report["quality"]).splitlines()]
    lines.append(f"  results in {out} (report.html, report.json)")
    print("\n".join(lines), file=sys.stderr)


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
    bag = Path(bag)
    out = Path(out)
    ws = Workspace(out, bag, cfg, resume, overwrite=overwrite, until=until, command=command)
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
        with _signals_deferred():  # a second Ctrl-C waits until the status is recorded
            stopped = _stopped(run, exc)
        if stopped is exc:
            raise
        raise stopped from exc
    finally:
        restore()
        ws.release()
    print_summary(run.report, out)
    return run.report


def _process_steps(run: Run, gnss_imu_cloud: bool, evaluate: Callable[[Path, Path], dict[str, Any]] | None) -> None:
    """The steps of :func:`process` into the locked, claimed workspace ``run.ws``."""
    ws, cfg, until, out = run.ws, run.cfg, run.until, run.ws.out
    ws.step = "load"
    with atomic_output(out / "config.yaml") as tmp:
        dump_config(cfg, tmp)
    t_start = time.perf_counter()
    until = plan_lidar(run)
    load_inputs(run)
    apply_gnss_holdout(run)
    mark_memory(run, "load")
    kf = step_kalman(run)
    final = kf
    if run.wants("gnss_imu"):
        final = step_gnss_imu(run, kf)
    if run.wants("georeference") and (gnss_imu_cloud or until == "georeference"):
        t0 = time.perf_counter()
        step_cloud(run, final, "cloud_gnss_imu.laz")
        ws.timings["georeference"] = time.perf_counter() - t0
        mark_memory(run, "georeference")
    if run.wants("features"):
        features = step_features(run, final)
        if run.wants("joint") and len(features):
            final = step_joint(run, final, features)
            # solver.outer_iterations > 1: steps 4-6 again through the adjusted trajectory and mount
            for k in range(2, run.cfg.solver.outer_iterations + 1):
                features = step_features(run, final, f"features.{k}")
                if not len(features):
                    break
                final = step_joint(run, final, features, f"joint.{k}")
    if run.wants("gnss_imu"):
        ws.step = "outputs"
        write_trajectory_outputs(run, final, out, full=True)
    if run.wants("cloud"):
        t0 = time.perf_counter()
        step_cloud(run, final)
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
    run.report["quality"] = assemble_quality(run, final)
    write_report(run, final if run.wants("gnss_imu") else None)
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
    from kls_fusion.evaluation.quality import PASS, collect_checks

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
    previous = [signal.signal(sig, lambda signum, frame: pending.append(signum)) for sig in held]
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

    def on_term(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt("SIGTERM")

    previous = signal.signal(signal.SIGTERM, on_term)

    def restore() -> None:
        signal.signal(signal.SIGTERM, previous)

    return restore
