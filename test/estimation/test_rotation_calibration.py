"""Rotation calibration (IMU delay, gyro z scale/bias, axis tilt, x/y bias) against synthetic truth.

The generator (kls_fusion.sim.rotation_synth) is independent of the estimator: the head rate is a smoothed square wave
with cosine ramps integrated analytically, the IMU is mounted on the head with a small
misalignment R_c (so the rotation axis in imu axes is a = R_c^T e_z), and the gyro measures
(I + S) R_c^T (theta_dot e_z + R_z(theta)^T omega_base) + b + noise at the physical time
stamp - delay.  Encoder: 100 Hz, 1e-5 rad noise, published wrapped.
"""
from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.signal import lfilter

from kls_fusion.errors import ConfigError, DataError
from kls_fusion.estimation.calibration import rotation_calibration as rc
from kls_fusion.estimation.residuals.numdiff import numerical_jacobian
from kls_fusion.sim.rotation_synth import DEG, W_E, make_recording
from kls_fusion.types import FrameAngles, GnssFixes, ImuSamples


def assert_consistent(res: rc.RotationCalibration, truth: dict) -> None:
    """Truth within the reported sigmas: every normalized error below 3.5 (many parameters and
    cases are checked, so single 3-sigma events occur) and their RMS below 2."""
    z = errors_in_sigma(res, truth)
    assert all(abs(v) < 3.5 for v in z.values()), z
    assert math.sqrt(np.mean(np.square(list(z.values())))) < 2.0, z


def errors_in_sigma(res: rc.RotationCalibration, truth: dict) -> dict[str, float]:
    """Normalized errors (estimate - truth) / sigma of every observable parameter."""
    out = {
        "delay_s": (res.delay_s - truth["delay"]) / res.delay_sigma_s,
        "gyro_scale_z": (res.gyro_scale_z - truth["scale_z"]) / res.gyro_scale_z_sigma,
        "axis_tilt_x": (res.axis_tilt[0] - truth["tilt"][0]) / res.axis_tilt_sigma[0],
        "axis_tilt_y": (res.axis_tilt[1] - truth["tilt"][1]) / res.axis_tilt_sigma[1],
        "gyro_bias_x": (res.gyro_bias[0] - truth["bias"][0]) / res.gyro_bias_sigma[0],
        "gyro_bias_y": (res.gyro_bias[1] - truth["bias"][1]) / res.gyro_bias_sigma[1],
    }
    if res.base_motion == "static":
        out["gyro_bias_z"] = (res.gyro_bias[2] - truth["bias"][2]) / res.gyro_bias_sigma[2]
    return out


# --------------------------------------------------------------------------- static base
@pytest.mark.parametrize("k, delay", list(enumerate([0.0, 0.001, 0.003, 0.005, 0.010])))
def test_static_base_recovers_delay_scale_bias(k: int, delay: float) -> None:
    imu, frames, truth = make_recording(delay=delay, seed=k)
    res = rc.calibrate_rotation(imu, frames, latitude_deg=48.0)
    assert res.base_motion == "static"
    assert res.n_reversals == 8
    assert abs(res.delay_s - delay) < 1e-4
    assert abs(res.gyro_scale_z - truth["scale_z"]) < 100e-6
    assert np.all(np.abs(res.gyro_bias - truth["bias"]) < 0.01 * DEG)
    assert np.all(np.abs(res.axis_tilt - truth["tilt"]) < 1e-4)
    assert all(res.observable.values()), res.warnings
    assert res.warnings == ()
    assert_consistent(res, truth)
    # the white noise density is recovered from the residuals (encoder noise adds on z)
    assert 0.9e-4 < res.gyro_noise_density[0] < 1.1e-4
    # the horizontal base rate on a static base is the Earth rate's horizontal part
    assert abs(math.hypot(*res.base_rate_h) - W_E * math.cos(48.0 * DEG)) < 3.0 * res.base_rate_h_sigma.max()


def test_without_latitude_the_earth_rate_goes_into_the_z_bias() -> None:
    imu, frames, truth = make_recording(delay=0.002, seed=11)
    with_lat = rc.calibrate_rotation(imu, frames, latitude_deg=48.0)
    without = rc.calibrate_rotation(imu, frames)
    diff = without.gyro_bias[2] - with_lat.gyro_bias[2]
    assert diff == pytest.approx(truth["earth_z"] * (1 + truth["scale_z"]), rel=1e-3)
    assert any("Earth rate" in n for n in without.notes)


# --------------------------------------------------------------------------- moving base
@pytest.mark.parametrize("delay", [0.0, 0.004, 0.010])
def test_moving_base_delay_and_scale_from_the_reversals(delay: float) -> None:
    imu, frames, truth = make_recording(delay=delay, base="moving", seed=3)
    res = rc.calibrate_rotation(imu, frames)
    assert res.base_motion == "moving"  # detected automatically
    assert abs(res.delay_s - delay) < 1e-4
    assert abs(res.gyro_scale_z - truth["scale_z"]) < 100e-6
    assert math.isnan(res.gyro_bias[2]) and not res.observable["gyro_bias_z"]
    assert any("gyro_bias_z is not observable on a moving base" in w for w in res.warnings)
    assert_consistent(res, truth)


# --------------------------------------------------------------------------- observability
def test_constant_rotation_warns_that_scale_and_bias_are_not_separable() -> None:
    imu, frames, truth = make_recording(constant=True, delay=0.003, seed=5)
    res = rc.calibrate_rotation(imu, frames, latitude_deg=48.0)
    assert res.n_reversals == 0
    for name in ("delay_s", "gyro_scale_z", "gyro_bias_z", "axis_tilt_x", "gyro_bias_x"):
        assert not res.observable[name], name
    text = "\n".join(res.warnings)
    assert "never reverses" in text
    assert "gyro_scale_z is not separable from gyro_bias_z" in text
    i, j = res.parameter_names.index("gyro_scale_z"), res.parameter_names.index("gyro_bias_z")
    # scale pinned at 0: b_z is conditional on it and its sigma carries rate x scale sigma
    assert res.gyro_bias_sigma[2] >= truth["rate"] * 1e-3 * 0.99
    assert abs(res.gyro_bias[2] - truth["bias"][2]) < 3.0 * res.gyro_bias_sigma[2]
    assert abs(res.correlation[i, j]) > 0.99
    # nothing unobservable goes into the config fragment
    imu_part = res.to_config_fragment()["kls_fusion"]["ros__parameters"]["imu"]
    assert "delay_s" not in imu_part
    assert imu_part["gyro"]["scale_prior_ppm"] == [0.0, 0.0, 0.0]


def test_moving_base_with_constant_rotation_has_nothing_observable_on_z() -> None:
    imu, frames, _ = make_recording(constant=True, base="moving", seed=6, duration=60.0)
    res = rc.calibrate_rotation(imu, frames, rc.RotationCalibrationOptions(base_motion="moving"))
    assert not res.observable["delay_s"] and not res.observable["gyro_scale_z"]
    assert any("delay_s is not separable from the base" in w for w in res.warnings)


# --------------------------------------------------------------------------- encoder handling
def test_wrapping_convention_does_not_matter() -> None:
    results = []
    for wrap in (None, "pi", "2pi"):
        imu, frames, truth = make_recording(delay=0.005, wrap=wrap, seed=7)
        results.append(rc.calibrate_rotation(imu, frames, latitude_deg=48.0))
    for r in results[1:]:
        assert r.delay_s == pytest.approx(results[0].delay_s, abs=1e-12)
        assert r.gyro_scale_z == pytest.approx(results[0].gyro_scale_z, abs=1e-12)
    assert abs(results[1].delay_s - 0.005) < 1e-4


def test_encoder_gap_longer_than_half_a_turn_is_unwrapped_with_the_gyro() -> None:
    imu, frames, truth = make_recording(delay=0.005, seed=8)
    t = (frames.t_ns - frames.t_ns[0]) * 1e-9
    gap = (t > 40.0) & (t < 42.5)  # 2.5 s at 150 deg/s: 375 deg missing
    res = rc.calibrate_rotation(imu, frames.select(~gap), latitude_deg=48.0)
    assert abs(res.delay_s - 0.005) < 1e-4
    assert abs(res.gyro_scale_z - truth["scale_z"]) < 100e-6
    assert_consistent(res, truth)


def test_reversed_encoder_sense_is_detected() -> None:
    imu, frames, truth = make_recording(delay=0.002, enc_sign=-1, seed=9)
    res = rc.calibrate_rotation(imu, frames, latitude_deg=48.0)
    assert res.encoder_sign == -1
    assert any("negative rotation about imu z" in w for w in res.warnings)
    assert abs(res.delay_s - 0.002) < 1e-4
    assert abs(res.gyro_scale_z - truth["scale_z"]) < 100e-6


def test_unsorted_duplicated_and_saturated_samples() -> None:
    imu, frames, truth = make_recording(delay=0.003, seed=10, duration=60.0)
    rng = np.random.default_rng(0)
    order = rng.permutation(len(imu))
    dup = np.concatenate([order, order[:100]])
    gyro = imu.gyro[dup].copy()
    gyro[5, 2] = 20.0  # a clipped/saturated sample
    shuffled = ImuSamples(imu.t_ns[dup], gyro, imu.accel[dup])
    res = rc.calibrate_rotation(shuffled, frames.select(rng.permutation(len(frames))),
                                rc.RotationCalibrationOptions(gyro_saturation=8.7), latitude_deg=48.0)
    assert abs(res.delay_s - 0.003) < 1e-4
    assert abs(res.gyro_scale_z - truth["scale_z"]) < 100e-6


# --------------------------------------------------------------------------- bad input
def test_missing_encoder_topic_names_it() -> None:
    imu, frames, _ = make_recording(duration=20.0)
    with pytest.raises(DataError, match="/my/encoder"):
        rc.calibrate_rotation(imu, None, rc.RotationCalibrationOptions(frame_topic="/my/encoder"))
    with pytest.raises(DataError, match="/scanner/frame_angle"):
        rc.calibrate_rotation(imu, frames.select(np.zeros(len(frames), dtype=bool)))


def test_bad_options_name_the_setting() -> None:
    with pytest.raises(ConfigError, match="base_motion"):
        rc.RotationCalibrationOptions(base_motion="rolling")
    with pytest.raises(ConfigError, match="reference_sigma.*delay"):
        rc.RotationCalibrationOptions(reference_sigma={"delay": 1e-3})


def test_too_short_recording() -> None:
    imu, frames, _ = make_recording(duration=6.0)
    with pytest.raises(DataError, match="too short"):
        rc.calibrate_rotation(imu, frames)


def test_no_rotation() -> None:
    imu, frames, _ = make_recording(duration=30.0, rate_deg=0.0)
    with pytest.raises(DataError, match="no head rotation"):
        rc.calibrate_rotation(imu, frames)


# --------------------------------------------------------------------------- maths
@pytest.mark.parametrize("moving", [False, True])
def test_z_model_jacobian_matches_central_differences(moving: bool) -> None:
    imu, frames, _ = make_recording(duration=30.0, enc_noise=0.0, noise_density=0.0, ramp_s=0.4, half_period=10.0)
    data = rc._prepare(imu, frames, window_s=0.02, delay0_s=0.0, max_delay_s=0.05, min_duration_s=10.0,
                       min_rate=0.1, gyro_saturation=math.inf, imu_topic="i", frame_topic="f")
    grid = rc._base_grid(data, 1.0) if moving else None
    rng = np.random.default_rng(0)
    p = 2 + (grid.n_control(4) if moving else 1)
    x = np.concatenate([[0.004, 1.0003], rng.normal(0.0, 0.2, p - 2)])
    f, J = rc._z_model(x, data, moving=moving, earth_z=5e-5, grid=grid)
    Jn = numerical_jacobian(lambda v: rc._z_model(v, data, moving=moving, earth_z=5e-5, grid=grid)[0],
                            x, eps=1e-6)
    J = J.toarray()
    np.testing.assert_allclose(J[:, 1:], Jn[:, 1:], rtol=0, atol=1e-8 * np.abs(Jn[:, 1:]).max())
    scale = np.abs(Jn[:, 0]).max()
    assert scale > 0.1  # the ramps are in the data
    # the delay column in the solver uses a +-25 ms central difference of the encoder angle
    # (smoothing): close to the exact derivative (off by up to ~3 % where the ramp's jerk jumps)
    assert np.abs(J[:, 0] - Jn[:, 0]).max() < 0.04 * scale
    assert np.sqrt(np.mean((J[:, 0] - Jn[:, 0]) ** 2)) < 0.005 * scale
    # without smoothing the delay column is the exact derivative of the model
    data.smooth_half_s = 0.0
    J0 = rc._z_model(x, data, moving=moving, earth_z=5e-5, grid=grid)[1].toarray()
    Jn0 = numerical_jacobian(lambda v: rc._z_model(v, data, moving=moving, earth_z=5e-5, grid=grid)[0],
                             x, eps=1e-6)
    np.testing.assert_allclose(J0, Jn0, rtol=0, atol=1e-6 * np.abs(Jn0).max())


def test_core_imports_no_rclpy() -> None:
    code = ("import sys; sys.modules['rclpy'] = None; "
            "import kls_fusion.estimation.calibration.rotation_calibration, kls_fusion.estimation.calibration.allan; print('ok')")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=Path(__file__).parents[2])
    assert out.returncode == 0, out.stderr
    assert "rclpy" not in out.stderr


# --------------------------------------------------------------------------- config fragment and command
def test_config_fragment_round_trips_through_the_config_loader() -> None:
    from kls_fusion.config import config_from_dict

    imu, frames, truth = make_recording(delay=0.004, seed=12)
    res = rc.calibrate_rotation(imu, frames, latitude_deg=48.0)
    cfg = config_from_dict(res.to_config_fragment())
    assert cfg.imu.delay_s == pytest.approx(res.delay_s)
    assert cfg.imu.delay_sigma_s == pytest.approx(res.delay_sigma_s)
    assert cfg.imu.gyro.scale_prior_ppm[2] == pytest.approx(res.gyro_scale_z_ppm)
    assert cfg.imu.gyro.scale_prior_sigma_ppm[:2] == [cfg.imu.gyro.scale_sigma_ppm] * 2  # x, y untouched
    np.testing.assert_allclose(cfg.imu.gyro.bias_prior, res.gyro_bias)
    np.testing.assert_allclose(cfg.imu.gyro.bias_prior_sigma, res.gyro_bias_sigma)


def _write_bag(path: Path, imu: ImuSamples, frames: FrameAngles) -> None:
    from kls_fusion.io.bags import write_bag
    from msg_adapters.imu import imu_to_msgs
    from msg_adapters.joint_state import frame_angles_to_msgs
    from msg_adapters.navsatfix import gnss_to_msgs

    tg = np.arange(imu.t_ns[0], imu.t_ns[-1], int(1e9 / 7))
    m = tg.shape[0]
    gnss = GnssFixes(tg, np.tile([48.0, 11.0, 500.0], (m, 1)), np.tile(np.eye(3) * 1e-4, (m, 1, 1)),
                     np.full(m, 2, np.int8), np.full(m, 2, np.int8))
    msgs = [("/imu/data", int(t), x) for t, x in zip(imu.t_ns, imu_to_msgs(imu))]
    msgs += [("/scanner/frame_angle", int(t), x) for t, x in zip(frames.t_ns, frame_angles_to_msgs(frames))]
    msgs += [("/gnss/fix", int(t), x) for t, x in zip(gnss.t_ns, gnss_to_msgs(gnss))]
    write_bag(path, {"/imu/data": "sensor_msgs/msg/Imu", "/gnss/fix": "sensor_msgs/msg/NavSatFix",
                     "/scanner/frame_angle": "sensor_msgs/msg/JointState"}, msgs)


def test_calibrate_command_on_a_bag(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from kls_fusion.cli import main
    from kls_fusion.config import load_config

    imu, frames, truth = make_recording(duration=40.0, half_period=10.0, delay=0.006, seed=13)
    bag = tmp_path / "bag"
    _write_bag(bag, imu, frames)
    cfg_path = tmp_path / "cfg.yaml"
    cfg_path.write_text("kls_fusion:\n  ros__parameters:\n    imu:\n      gyro:\n        noise_density: 1.0e-4\n")
    frag = tmp_path / "calib.yaml"
    assert main(["calibrate", str(bag), "--config", str(cfg_path), "--out", str(frag)]) == 0
    printed = capsys.readouterr().out
    assert "IMU delay" in printed and "latitude 48.0000" in printed
    cfg = load_config(frag)
    assert abs(cfg.imu.delay_s - 0.006) < 1e-4
    assert abs(cfg.imu.gyro.scale_prior_ppm[2] - 1e6 * truth["scale_z"]) < 100.0
    assert abs(cfg.imu.gyro.bias_prior[2] - truth["bias"][2]) < 0.01 * DEG
    assert "# kls-fusion calibrate" in frag.read_text()

    # the same bag without the encoder topic: one-paragraph error naming the topic, exit 1
    cfg_path.write_text("kls_fusion:\n  ros__parameters:\n    topics:\n      frame_angle: /absent/angle\n")
    assert main(["calibrate", str(bag), "--config", str(cfg_path)]) == 1
    assert "/absent/angle" in capsys.readouterr().err


def test_correlated_noise_widens_the_reported_sigmas() -> None:
    """Gauss-Markov noise (tau 0.2 s, 3e-3 rad/s) on top of the white noise: the model
    covariance (white residuals) would be far too optimistic; the reported one follows the
    residuals' autocorrelation and still covers the truth."""
    imu, frames, truth = make_recording(delay=0.004, seed=14)
    rng = np.random.default_rng(1)
    n, dt, tau, sd = len(imu), 1.0 / 400.0, 0.2, 3e-3
    phi = math.exp(-dt / tau)
    e = rng.normal(0.0, sd * math.sqrt(1 - phi**2), (n, 3))
    gm = lfilter([1.0], [1.0, -phi], e, axis=0)  # x_k = phi x_{k-1} + e_k
    noisy = ImuSamples(imu.t_ns, imu.gyro + gm, imu.accel)
    res = rc.calibrate_rotation(noisy, frames, rc.RotationCalibrationOptions(base_motion="static"), latitude_deg=48.0)
    model_sigma = np.sqrt(np.diag(res.extra["model_covariance_z"]))
    assert res.delay_sigma_s > 3.0 * model_sigma[0]
    assert abs(res.delay_s - truth["delay"]) < 3.0 * res.delay_sigma_s
    assert abs(res.gyro_scale_z - truth["scale_z"]) < 3.0 * res.gyro_scale_z_sigma
    assert abs(res.gyro_bias[2] - truth["bias"][2]) < 3.0 * res.gyro_bias_sigma[2]


def test_the_axis_tilt_reaches_the_head_model_through_the_config_fragment() -> None:
    """calibrate -> process / live handoff: the fragment's extrinsics.axis_tilt_deg and encoder_sense,
    loaded as a config, give a head model whose rotation axis is the simulated one (within 0.01 deg)."""
    from kls_fusion.config import config_from_dict
    from kls_fusion.geometry.head import head_model

    imu, frames, truth = make_recording(delay=0.002, seed=3)
    res = rc.calibrate_rotation(imu, frames, latitude_deg=48.0)
    frag = res.to_config_fragment()
    ext = frag["kls_fusion"]["ros__parameters"]["extrinsics"]
    assert ext["encoder_sense"] == res.encoder_sign
    cfg = config_from_dict(frag)
    axis = head_model(cfg.extrinsics).axis_imu
    err_deg = np.degrees(np.abs(axis[:2] - np.asarray(truth["tilt"])))
    assert np.all(err_deg < 0.01), err_deg
    assert cfg.extrinsics.axis_tilt_deg != [0.0, 0.0]
