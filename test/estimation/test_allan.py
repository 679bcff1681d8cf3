"""Allan deviation and the N/B/K fit against synthetic static IMU signals with known noise."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from kls_fusion.errors import DataError
from kls_fusion.estimation.calibration.allan import (
    B_FACTOR,
    allan_deviation,
    analyze_imu_noise,
    fit_noise_model,
)
from kls_fusion.types import ImuSamples

RATE = 100.0
T0 = 1_700_000_000_000_000_000


def white_plus_random_walk(rng: np.random.Generator, n: int, N: float, K: float, d: int = 3) -> np.ndarray:
    """Rate samples with white noise density N and rate random walk K (per axis)."""
    white = N * math.sqrt(RATE) * rng.standard_normal((n, d))
    walk = np.cumsum(K * math.sqrt(1.0 / RATE) * rng.standard_normal((n, d)), axis=0)
    return white + walk


def flicker(rng: np.random.Generator, n: int, B: float, d: int = 3) -> np.ndarray:
    """Rate flicker noise with one-sided PSD B^2 / (pi f) (IEEE 952 bias instability B), by FFT shaping."""
    spec = np.fft.rfft(rng.standard_normal((n, d)), axis=0)
    f = np.fft.rfftfreq(n, 1.0 / RATE)
    psd = np.zeros_like(f)
    psd[1:] = B**2 / (math.pi * f[1:])
    return np.fft.irfft(spec * np.sqrt(psd * RATE / 2.0)[:, None], n=n, axis=0)


def test_two_hours_recover_white_noise_and_rate_random_walk() -> None:
    N, K = 1e-3, 1e-3
    x = white_plus_random_walk(np.random.default_rng(1), 720_000, N, K)  # 2 h at 100 Hz
    curve = allan_deviation(x, RATE)
    p = fit_noise_model(curve)
    np.testing.assert_allclose(p.white, N, rtol=0.10)
    np.testing.assert_allclose(p.random_walk, K, rtol=0.10)
    assert np.all(p.bias_instability < 0.2 * p.model_adev(np.array([3.0]))[0] / B_FACTOR)
    # the graphical readings agree with the fit where the slopes exist
    np.testing.assert_allclose(p.white_slope, N, rtol=0.10)
    np.testing.assert_allclose(p.random_walk_slope, K, rtol=0.20)
    # log-spaced taus, up to a quarter of the record
    assert np.all(np.diff(np.log(curve.tau_s)) > 0)
    assert curve.tau_s[0] == pytest.approx(1.0 / RATE)
    assert curve.tau_s[-1] == pytest.approx(1800.0, rel=0.02)


def test_bias_instability_from_flicker_noise() -> None:
    N, B = 1e-4, 1e-4
    rng = np.random.default_rng(2)
    x = N * math.sqrt(RATE) * rng.standard_normal((720_000, 3)) + flicker(rng, 720_000, B)
    p = fit_noise_model(allan_deviation(x, RATE))
    np.testing.assert_allclose(p.white, N, rtol=0.05)
    np.testing.assert_allclose(p.bias_instability, B, rtol=0.10)
    # min / 0.664 is the classic reading: close but biased high by the white noise at the minimum
    assert np.all(p.bias_instability_min > 0.6 * B) and np.all(p.bias_instability_min < 1.5 * B)


def test_overlapping_estimator_matches_the_textbook_definition() -> None:
    """Cumulative-sum form vs. the definition with explicit averages over every cluster start."""
    rng = np.random.default_rng(3)
    x = rng.standard_normal(500) + np.cumsum(0.05 * rng.standard_normal(500))
    curve = allan_deviation(x, RATE, n_taus=12, max_tau_fraction=0.3)
    for tau, adev in zip(curve.tau_s, curve.adev[:, 0]):
        m = int(round(tau * RATE))
        means = np.lib.stride_tricks.sliding_window_view(x, m).mean(axis=1)  # every start j
        diffs = means[m:] - means[:-m]
        assert adev**2 == pytest.approx(0.5 * np.mean(diffs**2), rel=1e-9)


def test_white_noise_curve_follows_the_minus_half_slope() -> None:
    N = 2e-3
    x = N * math.sqrt(RATE) * np.random.default_rng(4).standard_normal((200_000, 1))
    c = allan_deviation(x, RATE)
    good = c.edf > 100
    ratio = c.adev[good, 0] / (N / np.sqrt(c.tau_s[good]))
    assert np.all(np.abs(ratio - 1.0) < 4.0 / np.sqrt(c.edf[good]))


def _imu(t_ns: np.ndarray, gyro: np.ndarray, accel: np.ndarray) -> ImuSamples:
    return ImuSamples(t_ns.astype(np.int64), gyro, accel)


def test_gaps_split_the_data_into_pooled_segments() -> None:
    rng = np.random.default_rng(5)
    n = 120_000
    gyro = 1e-3 * math.sqrt(RATE) * rng.standard_normal((n, 3))
    gyro[n // 2 :] += 0.05  # the bias jumps across a 10-s hole in the stamps
    t = T0 + np.round(np.arange(n) * 1e9 / RATE).astype(np.int64)
    t[n // 2 :] += 10_000_000_000
    report = analyze_imu_noise(_imu(t, gyro, gyro + [0, 0, 9.8]), topic="/imu/x")
    assert report.n_gaps == 1
    assert any("gaps" in w for w in report.warnings)
    np.testing.assert_allclose(report.gyro.white, 1e-3, rtol=0.05)
    # without splitting, the step would dominate the long taus
    assert np.all(report.gyro_curve.adev[-1] < 3.0 * 1e-3 / math.sqrt(report.gyro_curve.tau_s[-1]))


def test_report_fragment_and_warnings() -> None:
    rng = np.random.default_rng(6)
    n = 60_000  # 10 min
    t = T0 + np.round(np.arange(n) * 1e9 / RATE).astype(np.int64)
    gyro = white_plus_random_walk(rng, n, np.array([1e-4, 2e-4, 3e-4]), 0.0)
    gyro[:, 2] += 0.2  # a rotating head: not static
    accel = white_plus_random_walk(rng, n, 1e-3, 0.0) + [0.0, 0.0, 9.81]
    report = analyze_imu_noise(_imu(t, gyro, accel), topic="/imu/data")
    text = "\n".join(report.warnings)
    assert "not static" in text and "unreliable" in text
    imu = report.to_config_fragment()["kls_fusion"]["ros__parameters"]["imu"]
    assert imu["gyro"]["noise_density"] == pytest.approx(3e-4, rel=0.05)  # the largest axis
    assert imu["accel"]["noise_density"] == pytest.approx(1e-3, rel=0.05)
    assert all(v > 0 for part in imu.values() for v in part.values())  # unresolved (zero) parameters are left out
    from kls_fusion.config import config_from_dict

    cfg = config_from_dict(report.to_config_fragment())
    assert cfg.imu.gyro.noise_density == pytest.approx(imu["gyro"]["noise_density"])


def test_too_short_recording_names_the_topic() -> None:
    t = T0 + np.arange(500, dtype=np.int64) * 10_000_000
    z = np.zeros((500, 3))
    with pytest.raises(DataError, match="/imu/short"):
        analyze_imu_noise(_imu(t, z, z), topic="/imu/short")


@pytest.mark.slow  # fast loop: the estimator tests above and test_report_fragment_and_warnings
def test_allan_command_writes_plot_table_and_fragment(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from kls_fusion.cli import main
    from kls_fusion.config import load_config
    from kls_fusion.io.bags import write_bag
    from msg_adapters.imu import imu_to_msgs

    rng = np.random.default_rng(7)
    n = 8_000  # 80 s at 100 Hz
    t = T0 + np.round(np.arange(n) * 1e9 / RATE).astype(np.int64)
    imu = _imu(t, white_plus_random_walk(rng, n, 2e-4, 0.0), white_plus_random_walk(rng, n, 2e-3, 0.0) + [0, 0, 9.81])
    bag = tmp_path / "static"
    write_bag(bag, {"/imu/raw": "sensor_msgs/msg/Imu"}, [("/imu/raw", int(s), m) for s, m in zip(t, imu_to_msgs(imu))])
    out = tmp_path / "allan"
    assert main(["allan", str(bag), "--topic", "/imu/raw", "--out", str(out)]) == 0
    assert "gyro z: N" in capsys.readouterr().out
    assert (out / "allan.png").stat().st_size > 10_000
    table = np.loadtxt(out / "allan.csv", delimiter=",", skiprows=1)
    assert table.shape[1] == 8 and np.all(np.diff(table[:, 0]) > 0)
    cfg = load_config(out / "allan.yaml")
    assert cfg.imu.gyro.noise_density == pytest.approx(2e-4, rel=0.1)
    assert cfg.imu.accel.noise_density == pytest.approx(2e-3, rel=0.1)
    # a topic that is not in the bag: exit 1, the error names it
    assert main(["allan", str(bag), "--topic", "/imu/data"]) == 1
    assert "/imu/data" in capsys.readouterr().err
