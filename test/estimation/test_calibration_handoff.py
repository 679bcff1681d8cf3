"""The calibrate -> process handoff: the config fragment ``kls-fusion calibrate`` writes (from
:meth:`RotationCalibration.to_config_fragment`) sets the gyro priors step 3 starts from and pulls its
estimate on a synthetic run with known truth (gnss_imu_truth.py: gyro z scale 450 ppm, barely
observable from 6 s of GNSS)."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import yaml

from kls_fusion.config import Config, load_config, replace
from kls_fusion.estimation.calibration.priors import gyro_bias_prior, gyro_scale_prior
from kls_fusion.estimation.calibration.rotation_calibration import RotationCalibration
from kls_fusion.estimation.steps.gnss_imu import adjust_gnss_imu
from kls_fusion.sim.gnss_imu_truth import make_dataset, perturbed_init


def _calibration(scale_z: float, scale_sigma: float, bias: np.ndarray, bias_sigma: float) -> RotationCalibration:
    """A calibrate result with gyro z scale, x/y/z bias and axis tilt observable."""
    names = ("delay_s", "gyro_scale_z", "gyro_bias_z", "gyro_bias_x", "gyro_bias_y", "axis_tilt_x", "axis_tilt_y")
    return RotationCalibration(
        delay_s=0.0, delay_sigma_s=1e-3, gyro_scale_z=scale_z, gyro_scale_z_sigma=scale_sigma,
        gyro_bias=np.asarray(bias, dtype=float), gyro_bias_sigma=np.full(3, bias_sigma),
        axis_imu=np.array([0.0, 0.0, 1.0]), axis_tilt=np.array([1e-3, -2e-3]), axis_tilt_sigma=np.full(2, 1e-5),
        base_rate_h=np.full(2, np.nan), base_rate_h_sigma=np.full(2, np.nan), base_motion="static",
        encoder_sign=1, n_reversals=4, duration_s=60.0, n_windows=3000, n_rejected=0,
        gyro_noise_density=np.full(3, 1e-4), parameter_names=names, correlation=np.eye(len(names)),
        observable={name: name != "delay_s" for name in names})


def _fragment_config(tmp_path: Path, base: Config, calib: RotationCalibration) -> Config:
    """The base config with calibrate's fragment merged in, as a user merges the YAML file."""
    path = tmp_path / "calibration_fragment.yaml"
    path.write_text(yaml.safe_dump(calib.to_config_fragment(base.imu)))
    with pytest.warns(UserWarning, match="no frame section"):  # a fragment, not a whole config
        frag = load_config(path)
    return replace(base, imu={"gyro": dataclasses.asdict(frag.imu.gyro)}, extrinsics={
        "axis_tilt_deg": list(frag.extrinsics.axis_tilt_deg), "encoder_sense": frag.extrinsics.encoder_sense})


@pytest.fixture(scope="module")
def dataset():
    ds = make_dataset(6.0, 200.0, 5.0, seed=0)
    cfg = replace(Config(), extrinsics={"l_gnss": ds.l_gnss.tolist()}, gnss={"correlated.fraction": 0.0})
    return ds, cfg


def test_fragment_sets_the_priors_of_steps_2_3_and_6(tmp_path: Path, dataset) -> None:
    _, base = dataset
    bias = np.array([1e-4, -2e-4, 3e-4])
    cfg = _fragment_config(tmp_path, base, _calibration(450e-6, 5e-6, bias, 1e-5))
    mean, sigma = gyro_scale_prior(cfg.imu.gyro)
    assert mean[2] == pytest.approx(450e-6) and sigma[2] == pytest.approx(5e-6)
    assert sigma[0] == pytest.approx(1e-6 * base.imu.gyro.scale_sigma_ppm)  # x, y: not observable, the config's
    b_mean, b_sigma = gyro_bias_prior(cfg.imu.gyro)
    assert np.allclose(b_mean, bias) and np.allclose(b_sigma, 1e-5)
    assert np.allclose(cfg.extrinsics.axis_tilt_deg, np.degrees([-2e-3, -1e-3]))  # (tilt x, y) = (a_y, -a_x)


def test_fragment_scale_prior_pulls_the_step3_estimate(tmp_path: Path, dataset) -> None:
    ds, base = dataset
    truth_z = float(ds.gyro_scale[2])
    free = adjust_gnss_imu(ds.imu, ds.epochs, base, ds.frame, perturbed_init(ds))
    assert abs(free.gyro_scale[2] - truth_z) > 100e-6  # 6 s of GNSS barely see the z scale
    assert free.sigmas["gyro_scale"][2] > 500e-6
    # calibrate's value (the truth within its 5 ppm) as the prior: the estimate follows it
    cfg = _fragment_config(tmp_path, base, _calibration(truth_z + 4e-6, 5e-6, np.zeros(3), 1e-3))
    res = adjust_gnss_imu(ds.imu, ds.epochs, cfg, ds.frame, perturbed_init(ds))
    assert abs(res.gyro_scale[2] - truth_z) < 3 * 5e-6
    assert res.sigmas["gyro_scale"][2] < 5.1e-6
    # a wrong prior pulls it just as far: the estimate is the prior's, not the data's
    wrong = _fragment_config(tmp_path, base, _calibration(truth_z + 2000e-6, 5e-6, np.zeros(3), 1e-3))
    res_w = adjust_gnss_imu(ds.imu, ds.epochs, wrong, ds.frame, perturbed_init(ds))
    assert abs(res_w.gyro_scale[2] - (truth_z + 2000e-6)) < 3 * 5e-6
