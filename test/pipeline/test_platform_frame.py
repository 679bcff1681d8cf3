"""base_link trajectory outputs (``frame.trajectory_frame``): the simulator's imu truth through the
head model equals its platform truth (a tilted imu, an encoder zero offset, a lever ``l_base_imu``);
without a head the fixed mount; the trajectory files carry base_link when configured."""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from kls_fusion.config import Config, replace
from kls_fusion.geometry import so3
from kls_fusion.geometry.head import head_model, platform_samples
from kls_fusion.geometry.local_frame import LocalFrame
from kls_fusion.io.trajectory_formats import read_sbet
from kls_fusion.io.tum import read_tum
from kls_fusion.pipeline.platform_frame import encoder_at
from kls_fusion.pipeline.writers import write_trajectory_outputs
from kls_fusion.sim.dataset import SimSettings, prepare_run
from kls_fusion.sim.trajectory import wrap_angle
from kls_fusion.types import FrameAngles


def _head_config(run) -> Config:
    """The true head geometry of a simulated run as config keys."""
    R_hi = np.eye(3) if run.truth.R_head_imu is None else np.asarray(run.truth.R_head_imu)
    tilt = so3.log(R_hi)
    assert abs(tilt[2]) < 1e-12  # a tilt, no turn about the axis
    return replace(Config(), extrinsics={"axis_tilt_deg": np.degrees(tilt[:2]).tolist(),
                                         "encoder_offset_deg": float(run.variation.encoder_offset_deg),
                                         "l_base_imu": np.asarray(run.truth.r_axis_imu, dtype=float).tolist()})


def _encoder(run, t_s: np.ndarray) -> FrameAngles:
    """The readings the simulator publishes (the head angle minus the encoder zero offset, wrapped)."""
    theta, _, _ = run.truth.head.angle(t_s)
    reading = theta - math.radians(run.variation.encoder_offset_deg)
    return FrameAngles(t_ns=np.round(t_s * 1e9).astype(np.int64), angle=wrap_angle(reading))


@pytest.fixture(scope="module")
def tilted_run():
    run = prepare_run(SimSettings(platform="car", variant="random-tilt", seed=4, duration=30.0), build_mesh=False)
    assert run.variation.axis_tilt_deg > 0.01 and run.truth.head.enabled
    return run


def test_base_link_of_the_imu_truth_is_the_platform_truth(tilted_run) -> None:
    run = tilted_run
    cfg = _head_config(run)
    t_s = np.arange(0.5, 29.5, 0.01)
    k = run.truth.kinematics(t_s)
    frames = _encoder(run, np.arange(0.0, 30.0, 0.01))  # 100 Hz encoder
    t_ns = np.round(t_s * 1e9).astype(np.int64)
    enc, rate = encoder_at(frames, t_ns)
    s = platform_samples(head_model(cfg.extrinsics), t_ns, k.p, k.R, k.v, k.omega, enc, rate)
    p_true, R_true = run.truth.base_pose(t_s)
    assert np.max(np.linalg.norm(s.p_map_base - p_true, axis=1)) < 1e-6
    assert np.max(np.linalg.norm(so3.log(np.swapaxes(R_true, 1, 2) @ s.R_map_base), axis=1)) < 1e-5
    # velocity and rate of the base: the truth's central differences
    h = 1e-4
    (pa, Ra), (pb, Rb) = run.truth.base_pose(t_s - h), run.truth.base_pose(t_s + h)
    v_true = (pb - pa) / (2 * h)
    w_true = so3.log(np.swapaxes(Ra, 1, 2) @ Rb) / (2 * h)  # base axes
    assert np.percentile(np.linalg.norm(s.v_map - v_true, axis=1), 99) < 1e-3
    # the encoder rate's linear interpolation: exact between reversals, a few mrad/s in the ramps
    assert np.median(np.linalg.norm(s.omega_base - w_true, axis=1)) < 1e-5
    assert np.percentile(np.linalg.norm(s.omega_base - w_true, axis=1), 99) < 0.05
    # ignoring the tilt turns the base by the tilt at the head's rate: the model is what matches
    plain = replace(cfg, extrinsics={"axis_tilt_deg": [0.0, 0.0]})
    s0 = platform_samples(head_model(plain.extrinsics), t_ns, k.p, k.R, k.v, k.omega, enc, rate)
    err0 = np.linalg.norm(so3.log(np.swapaxes(R_true, 1, 2) @ s0.R_map_base), axis=1)
    assert np.degrees(np.max(err0)) > 0.5 * run.variation.axis_tilt_deg


def test_without_a_head_base_link_is_the_imu_through_the_fixed_mount() -> None:
    run = prepare_run(SimSettings(platform="automotive", variant="random-tilt", seed=2, duration=20.0),
                      build_mesh=False)
    assert not run.encoder
    cfg = replace(_head_config(run), extrinsics={"encoder_offset_deg": math.degrees(run.truth.head.theta0)})
    t_s = np.arange(1.0, 19.0, 0.05)
    k = run.truth.kinematics(t_s)
    t_ns = np.round(t_s * 1e9).astype(np.int64)
    enc, rate = encoder_at(None, t_ns)  # no encoder: reading 0
    s = platform_samples(head_model(cfg.extrinsics), t_ns, k.p, k.R, k.v, k.omega, enc, rate)
    p_true, R_true = run.truth.base_pose(t_s)
    assert np.max(np.linalg.norm(s.p_map_base - p_true, axis=1)) < 1e-6
    assert np.max(np.linalg.norm(so3.log(np.swapaxes(R_true, 1, 2) @ s.R_map_base), axis=1)) < 1e-9
    # the same pose as composing the imu with the fixed rotation and lever arm by hand
    head = head_model(cfg.extrinsics)
    M = head.R_base_imu(np.zeros(1))[0]
    assert np.allclose(s.R_map_base, k.R @ M.T, atol=1e-12)
    assert np.allclose(s.p_map_base, k.p - k.R @ head.l_base_imu, atol=1e-12)


@dataclass(frozen=True)
class _TruthTrajectory:
    """The simulator's imu truth as an adjusted trajectory (what the writers read)."""

    run: object
    t0_ns: int
    t1_ns: int
    pose_spread: None = None

    def _k(self, t_ns: np.ndarray):
        return self.run.truth.kinematics(np.asarray(t_ns, dtype=np.int64) * 1e-9)

    def time_range_ns(self) -> tuple[int, int]:
        return self.t0_ns, self.t1_ns

    def trajectory_at(self, t_ns):
        k = self._k(t_ns)
        return k.p, k.R

    def poses(self, t_ns):
        from kls_fusion.types import PoseSamples

        k = self._k(t_ns)
        return PoseSamples(np.asarray(t_ns, dtype=np.int64), k.p, so3.matrix_to_quat(k.R))

    def velocity(self, t_ns):
        return self._k(t_ns).v

    def angular_velocity(self, t_ns):
        return self._k(t_ns).omega

    def acceleration(self, t_ns):
        return self._k(t_ns).a

    def rotation_matrices(self, t_ns):
        return self._k(t_ns).R

    def calibration(self) -> dict:
        return {}


def test_trajectory_files_of_base_link(tilted_run, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import kls_fusion.pipeline.writers as writers

    run = tilted_run
    monkeypatch.setattr(writers, "write_trajectory_bag", lambda *a, **k: None)  # the bag: test_nodes_ros
    cfg = replace(_head_config(run), frame={"trajectory_frame": "base_link"}, extrinsics={"estimate_axis_tilt": False})
    traj = _TruthTrajectory(run, int(0.2e9), int(29.8e9))
    t_ns = np.arange(int(1e9), int(29e9), int(0.02e9), dtype=np.int64)
    frames = _encoder(run, np.arange(0.0, 30.0, 0.01))
    frame = LocalFrame(np.array([48.0, 11.0, 500.0]))
    write_trajectory_outputs(tmp_path, traj, t_ns, frame, None, cfg, frames)  # type: ignore[arg-type]
    tum = read_tum(tmp_path / "trajectory.tum")
    p_true, R_true = run.truth.base_pose(t_ns * 1e-9)
    assert np.max(np.linalg.norm(tum.p - p_true, axis=1)) < 1e-4  # TUM's printed digits
    dR = so3.log(np.swapaxes(R_true, 1, 2) @ so3.quat_to_matrix(tum.q))
    assert np.degrees(np.max(np.linalg.norm(dR, axis=1))) < 1e-3
    # the SBET's heading and rates are the platform's (the head turns the imu's through 360 deg at 150 deg/s)
    (tmp_path / "imu").mkdir()
    write_trajectory_outputs(tmp_path / "imu", traj, t_ns, frame, None, replace(cfg, frame={"trajectory_frame": "imu"}),
                             frames)  # type: ignore[arg-type]
    sbet, sbet_imu = read_sbet(tmp_path / "trajectory.sbet"), read_sbet(tmp_path / "imu" / "trajectory.sbet")
    assert np.ptp(np.unwrap(sbet[:, 9])) < 0.25 * np.ptp(np.unwrap(sbet_imu[:, 9]))
    assert np.percentile(np.abs(sbet[:, 16]), 99) < 0.5 < np.percentile(np.abs(sbet_imu[:, 16]), 50)
    # the imu files are the imu truth
    tum_imu = read_tum(tmp_path / "imu" / "trajectory.tum")
    assert np.max(np.linalg.norm(tum_imu.p - run.truth.pose(t_ns * 1e-9)[0], axis=1)) < 1e-4


def test_outputs_take_the_tilt_fitted_to_the_trajectory(tilted_run) -> None:
    from kls_fusion.pipeline.platform_frame import platform_outputs, tilt_estimate

    run = tilted_run
    true_tilt = np.degrees(so3.log(np.asarray(run.truth.R_head_imu))[:2])
    untilted = replace(_head_config(run), frame={"trajectory_frame": "base_link"}, extrinsics={"axis_tilt_deg": [0.0, 0.0]})
    traj = _TruthTrajectory(run, int(0.2e9), int(29.8e9))
    frames = _encoder(run, np.arange(0.0, 30.0, 0.01))
    head, rep = tilt_estimate(traj, untilted, frames)  # type: ignore[arg-type]
    assert rep["fitted"] and rep["observable"] and rep["used_by_outputs"]
    err = np.abs(np.asarray(rep["axis_tilt_deg"]) - true_tilt)
    assert np.all(err < 3 * np.asarray(rep["axis_tilt_sigma_deg"]) + 1e-3) and np.all(err < 0.05)
    assert np.all(np.asarray(rep["axis_tilt_sigma_deg"]) < 0.05)
    t_ns = np.arange(int(1e9), int(29e9), int(0.05e9), dtype=np.int64)
    frame = LocalFrame(np.array([48.0, 11.0, 500.0]))
    _, R_true = run.truth.base_pose(t_ns * 1e-9)

    def attitude_error_deg(cfg: Config) -> float:
        poses = platform_outputs(traj, t_ns, frame, cfg, frames).poses  # type: ignore[arg-type]
        dR = so3.log(np.swapaxes(R_true, 1, 2) @ so3.quat_to_matrix(poses.q))
        return float(np.degrees(np.sqrt(np.mean(np.sum(dR**2, axis=1)))))

    fitted = attitude_error_deg(untilted)
    held = attitude_error_deg(replace(untilted, extrinsics={"estimate_axis_tilt": False}))
    assert held > 0.5 * float(np.hypot(*true_tilt)) and fitted < 0.25 * held
    # a prior far tighter than the fit: the tilt is not observable from this run, the prior stays
    tight = replace(untilted, extrinsics={"axis_tilt_sigma_deg": 1e-4})
    _, rep_t = tilt_estimate(traj, tight, frames)  # type: ignore[arg-type]
    assert not rep_t["observable"] and rep_t["reason"] == "not observable from this run" and not rep_t["used_by_outputs"]
    # no encoder: nothing to fit
    assert tilt_estimate(traj, untilted, None)[1] == {"fitted": False, "reason": "no encoder"}  # type: ignore[arg-type]
