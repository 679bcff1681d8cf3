"""The trajectory outputs of an adjusted trajectory (steps 3 and 6): TUM, calibration YAML,
geodetic CSV, SBET (+ SMRMSG 1-sigma) and a rosbag2 of nav_msgs/Odometry and /tf.

Every file appears under its name only when complete (:mod:`kls_fusion.io.output_folder`).
"""
from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from kls_fusion.io.output_folder import commit, output_error, partial_path, remove_path, remove_path_quietly, write_text_atomic

if TYPE_CHECKING:
    from kls_fusion.config import Config
    from kls_fusion.geometry.local_frame import LocalFrame
    from kls_fusion.pipeline.trajectories import AdjustedTrajectory
    from kls_fusion.types import FrameAngles, PoseSamples

_PER_KNOT = ("bias", "gyro_bias", "accel_bias")  # calibration keys of per-knot series (left out of the YAML)


def calibration_yaml(traj: AdjustedTrajectory) -> str:
    """calibration.yaml: the report's calibration section, per-knot bias series (> 3 values) left out."""
    import yaml  # type: ignore[import-untyped]  # (no stubs installed)

    from kls_fusion.pipeline.process import _jsonable

    calib = _jsonable(traj.calibration())
    calib = {k: v for k, v in calib.items() if not (isinstance(v, list) and len(v) > 3 and k.startswith(_PER_KNOT))}
    return str(yaml.safe_dump(calib, sort_keys=False))


def write_step_trajectory(folder: Path, traj: AdjustedTrajectory, t_ns: np.ndarray) -> PoseSamples:
    """folder/trajectory.tum (the poses at t_ns) and folder/calibration.yaml; returns the poses."""
    from kls_fusion.io.tum import write_tum

    poses = traj.poses(t_ns)
    write_tum(folder / "trajectory.tum", poses)
    write_text_atomic(folder / "calibration.yaml", calibration_yaml(traj))
    return poses


def write_trajectory_outputs(folder: Path, traj: AdjustedTrajectory, t_ns: np.ndarray, frame: LocalFrame,
                             sigma: np.ndarray | None, cfg: Config, frame_angles: FrameAngles | None) -> None:
    """The final trajectory files in ``folder``: trajectory.tum, calibration.yaml, trajectory.csv,
    trajectory.sbet, trajectory_bag/ and, with ``sigma`` ((n, 9) at t_ns,
    :meth:`AdjustedTrajectory.navigation_sigma`), the CSV's sigma columns and trajectory_smrmsg.out.

    TUM, CSV, SBET and SMRMSG are of ``frame.trajectory_frame``: the imu, or base_link
    (:mod:`kls_fusion.pipeline.platform_frame`); the bag holds both frames (its Odometry child is
    ``ros.odometry_child``)."""
    from kls_fusion.io.trajectory_formats import write_geodetic_csv, write_sbet, write_smrmsg
    from kls_fusion.io.tum import write_tum
    from kls_fusion.pipeline.platform_frame import TrajectoryFiles, platform_outputs

    poses = traj.poses(t_ns)
    velocity, omega = traj.velocity(t_ns), traj.angular_velocity(t_ns)
    accel = np.einsum("nji,nj->ni", traj.rotation_matrices(t_ns), traj.acceleration(t_ns))  # imu axes
    files = TrajectoryFiles(poses, velocity, omega, accel, sigma)
    if cfg.frame.trajectory_frame == "base_link":
        files = platform_outputs(traj, t_ns, frame, cfg, frame_angles)
    write_tum(folder / "trajectory.tum", files.poses)
    write_text_atomic(folder / "calibration.yaml", calibration_yaml(traj))
    write_geodetic_csv(folder / "trajectory.csv", files.poses, frame,
                       None if files.sigma is None else files.sigma[:, [0, 1, 2, 6, 7, 8]])
    write_sbet(folder / "trajectory.sbet", files.poses, frame, velocity_map=files.velocity_map,
               accel_body=files.accel_body, rate_body=files.rate_body)
    if files.sigma is not None:
        write_smrmsg(folder / "trajectory_smrmsg.out", t_ns, files.sigma)
    write_trajectory_bag(folder / "trajectory_bag", poses, velocity, omega, cfg, traj, frame_angles, sigma)


def write_trajectory_bag(path: Path, poses: PoseSamples, velocity_map: np.ndarray, omega_body: np.ndarray,
                         cfg: Config, traj: AdjustedTrajectory, frame_angles: FrameAngles | None,
                         sigma: np.ndarray | None) -> None:
    """rosbag2 (MCAP) for ROS consumers: /kls/odometry (pose and twist covariance), /tf (REP-105:
    map -> odom -> base_link -> imu) and /tf_static (the calibrated imu -> scanner, imu -> gnss), as
    :func:`kls_fusion.io.ros_frames.trajectory_bag_messages` makes them; written as
    ``trajectory_bag.partial`` and renamed when complete (an older bag is replaced then).

    velocity_map (n, 3) m/s in map; omega_body (n, 3) rad/s in imu axes; sigma (n, 9) or None."""
    from kls_fusion.io.bags import BagWriter
    from kls_fusion.io.ros_frames import TRAJECTORY_BAG_TOPICS, trajectory_bag_messages

    res = traj.result
    calib = {name: getattr(res, name, None) for name in ("l_gnss", "l_scanner", "boresight_rpy_deg")}
    messages = trajectory_bag_messages(cfg, poses, velocity_map, omega_body, frame_angles=frame_angles, sigma=sigma,
                                       **{k: (None if v is None else np.asarray(v, dtype=float))
                                          for k, v in calib.items()})
    # written as PATH.partial/NAME (the storage file inside is named after the bag folder), then moved
    stage = partial_path(path)
    remove_path(stage)
    try:
        stage.mkdir()
        with BagWriter(stage / path.name) as writer:
            for topic, msgtype in TRAJECTORY_BAG_TOPICS.items():
                writer.add_topic(topic, msgtype, latched=topic == "/tf_static")
            for topic, t, msg in messages:
                writer.write(topic, t, msg)
        commit(stage / path.name, path)
    except OSError as exc:
        raise output_error(exc, path) from exc
    finally:
        remove_path_quietly(stage)
