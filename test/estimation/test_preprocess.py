"""Rules of kls_fusion.estimation.inertial.preprocess on inputs with known defects."""
from __future__ import annotations

import numpy as np
import pytest

from kls_fusion.config import Config, replace
from kls_fusion.errors import DataError
from kls_fusion.estimation.inertial import preprocess as pp
from kls_fusion.types import GnssFixes, ImuSamples


def _imu(n: int = 400) -> ImuSamples:
    t = np.arange(n, dtype=np.int64) * 2_500_000
    gyro = np.zeros((n, 3))
    accel = np.tile([0.0, 0.0, 9.81], (n, 1))
    return ImuSamples(t, gyro, accel)


def _gnss(status: list[int], covs: list[np.ndarray]) -> GnssFixes:
    n = len(status)
    lla = np.tile([48.1, 11.6, 520.0], (n, 1)) + np.arange(n)[:, None] * [1e-6, 0, 0]
    return GnssFixes(np.arange(n, dtype=np.int64) * 142_857_143, lla, np.array(covs),
                     np.array(status, np.int8), np.full(n, 2, np.int8))


def test_imu_rules_sort_duplicates_saturation_nan_gap() -> None:
    imu = _imu()
    t = imu.t_ns.copy()
    t[10], t[11] = t[11], t[10]  # swapped pair
    t[20] = t[19]  # duplicate stamp
    gyro = imu.gyro.copy()
    gyro[30, 2] = 20.0  # saturated
    accel = imu.accel.copy()
    accel[40, 0] = np.nan
    keep = np.ones(len(imu), bool)
    keep[100:120] = False  # a 50 ms gap
    raw = ImuSamples(t, gyro, accel).select(keep)
    out, rep = pp.prepare_imu(raw, Config())
    assert np.all(np.diff(out.t_ns) > 0)
    assert rep["duplicate_stamps"] == 1
    assert rep["non_monotonic_stamps"] == 1
    assert rep["saturated"] == 1 and rep["non_finite"] == 1
    assert len(out) == len(raw) - 3
    assert rep["n_gaps"] == 1 and rep["gaps"][0]["length_s"] == pytest.approx(0.0525, abs=1e-9)


def test_gnss_classification_and_covariance_rules() -> None:
    good = np.diag([1e-4, 1e-4, 4e-4])
    fl = np.diag([0.04, 0.04, 0.09])
    neg = good.copy()
    neg[0, 0] = -1.0
    fixes = _gnss([2, 2, 2, 1, 0, -1], [good, fl, neg, good * 1e4, np.zeros((3, 3)), good])
    cfg = Config()
    frame = pp.choose_origin(fixes, cfg)
    assert np.allclose(frame.origin_lla, fixes.lla[0])
    ep = pp.prepare_gnss(fixes, cfg, frame)
    names = [pp.QUALITY_NAMES[q] for q in ep.quality]
    # 0 fixed; 1 float by sigma; 2 negative variance -> default sigma, status RTK -> fixed;
    # 3 sigma 1 m -> single; 4 zero covariance and status 0 < 2: nothing says how good -> single;
    # 5 no fix
    assert names == ["fixed", "float", "fixed", "single", "single", "none"]
    assert ep.report["cov_replaced"] == 2
    assert np.allclose(ep.weight, [1, cfg.gnss.floating.weight, 1, 0, 0, 0])
    assert np.allclose(ep.enu[0], 0.0, atol=1e-6)
    assert np.all(np.linalg.eigvalsh(ep.cov)[:, 0] >= cfg.gnss.covariance.floor_sigma**2 * (1 - 1e-9))


def test_gnss_nothing_usable_names_topic() -> None:
    bad = np.diag([4.0, 4.0, 9.0])
    fixes = _gnss([0, 0], [bad, bad])
    cfg = replace(Config(), frame={"origin_lla": [48.1, 11.6, 520.0]})
    with pytest.raises(DataError, match="/gnss/fix"):
        pp.prepare_gnss(fixes, cfg, pp.choose_origin(fixes, cfg))


def _sigma_cov(sigma_h: float) -> np.ndarray:
    return np.diag([sigma_h**2, sigma_h**2, (2.0 * sigma_h) ** 2])


def test_batch_and_live_classify_alike() -> None:
    """One rule: the live engine's classes and covariances are the batch ones (float
    covariances divided by gnss.floating.weight), for every status / covariance kind."""
    from kls_fusion.live.gnss import classify_fixes as live_classify

    sig = [0.01, 0.07, 0.12, 0.2, 0.4, 0.8, 0.02, 0.02, 0.01, 0.3]
    status = [2, 2, 2, 2, 1, 0, 2, 0, -1, 2]
    fixes = _gnss(status, [_sigma_cov(s) for s in sig])
    cov_type = fixes.cov_type.copy()
    cov_type[6:8] = 0  # unknown covariance
    fixes = GnssFixes(fixes.t_ns, fixes.lla, fixes.cov, fixes.status, cov_type)
    cfg = Config()
    batch = pp.classify_gnss(fixes, cfg.gnss)
    q_live, cov_live = live_classify(fixes, cfg.gnss)
    assert np.array_equal(q_live, batch.quality)
    names = [pp.QUALITY_NAMES[q] for q in batch.quality]
    # status 2 at 1, 7 and 12 cm: fixed (a fixed receiver is not demoted by a default);
    # status 2 at 20 cm (a float solution under the same status, as the simulator writes it): float;
    # status 1 at 40 cm: float; 80 cm: single; unknown covariance: fixed by status 2, single by 0
    assert names == ["fixed", "fixed", "fixed", "float", "float", "single", "fixed", "single", "none", "float"]
    flt = batch.quality == pp.QUALITY_FLOAT
    assert np.allclose(cov_live[flt], batch.cov[flt] / cfg.gnss.floating.weight)
    assert np.allclose(cov_live[~flt], batch.cov[~flt])
    d = cfg.gnss.covariance.default_sigma_h**2
    assert np.allclose(batch.cov[6], np.diag([d, d, cfg.gnss.covariance.default_sigma_v**2]))


def test_an_explicit_sigma_limit_demotes_fixes() -> None:
    fixes = _gnss([2, 2], [_sigma_cov(0.01), _sigma_cov(0.07)])
    cfg = replace(Config(), gnss={"fixed.max_sigma_h": 0.05})
    names = [pp.QUALITY_NAMES[q] for q in pp.classify_gnss(fixes, cfg.gnss).quality]
    assert names == ["fixed", "float"]


def test_simulated_fixes_keep_their_classes(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """The simulator's fixed epochs (status 2, ~1.5 cm) and float epochs (status 2 or 1,
    ~20 cm) come out as the truth says with the default configuration."""
    from kls_fusion.sim.sensors import GnssSpec, draw_gnss_errors

    spec = GnssSpec()
    t = np.arange(0.0, 600.0, 1.0 / spec.rate_hz)
    ge = draw_gnss_errors(spec, t, [(100.0, 120.0), (400.0, 60.0)], [], np.random.default_rng(3))
    for float_status in (2, 1):
        status = np.where(ge.floating, float_status, 2)
        covs = np.zeros((t.size, 3, 3))
        covs[:, [0, 1, 2], [0, 1, 2]] = ge.sigma**2
        n = t.size
        fixes = GnssFixes(np.arange(n, dtype=np.int64), np.tile([48.1, 11.6, 520.0], (n, 1)), covs,
                          status.astype(np.int8), np.full(n, spec.cov_type, np.int8))
        q = pp.classify_gnss(fixes, Config().gnss).quality
        assert np.array_equal(q == pp.QUALITY_FLOAT, ge.floating)
        assert np.array_equal(q == pp.QUALITY_FIXED, ~ge.floating)


def test_imu_cleaning_reports_the_times_of_what_it_dropped() -> None:
    imu = _imu()
    gyro, accel, t = imu.gyro.copy(), imu.accel.copy(), imu.t_ns.copy()
    gyro[50, 1] = np.inf
    accel[80, 2] = np.nan
    gyro[90, 0] = -9.0  # saturated
    t[120] = t[119]
    out, rep = pp.prepare_imu(ImuSamples(t, gyro, accel), Config())
    period = (imu.t_ns[1] - imu.t_ns[0]) * 1e-9
    assert rep["non_finite"] == 2 and rep["non_finite_times_s"] == pytest.approx([50 * period, 80 * period])
    assert rep["saturated_times_s"] == pytest.approx([90 * period])
    assert rep["duplicate_times_s"] == pytest.approx([119 * period])
    assert len(out) == len(imu) - 4 and np.isfinite(out.gyro).all()
    keep = pp.usable_imu(ImuSamples(t, gyro, accel), Config())
    assert np.flatnonzero(~keep).tolist() == [50, 80, 90]  # the per-sample rule the live path shares


def test_a_bad_imu_stretch_longer_than_the_limit_is_refused_with_its_span() -> None:
    n = 1600  # 4 s at 400 Hz
    t = np.arange(n, dtype=np.int64) * 2_500_000 + 10**18
    gyro = np.zeros((n, 3))
    gyro[400:900, 0] = np.nan  # 1.25 s of NaN from 1.0 s
    imu = ImuSamples(t, gyro, np.tile([0.0, 0.0, 9.8], (n, 1)))
    cfg = replace(Config(), inputs={"max_bad_fraction": 0.5})
    with pytest.raises(DataError, match=r"topic /imu/data: no usable IMU sample from 0\.998 s to 2\.250 s from the "
                                        r"start"
                                        r" \(stamps 1000000000\.997500000 to 1000000002\.250000000, 1\.25\d s\): 500 "
                                        r"samples in it were dropped.*inputs\.max_gap\.imu_s = 1 s"):
        pp.prepare_imu(imu, cfg)
    out, rep = pp.prepare_imu(imu, replace(cfg, inputs={"max_gap.imu_s": 2.0}))  # bridged when allowed
    assert rep["n_gaps"] == 1 and rep["gaps"][0]["t_start_s"] == pytest.approx(0.9975)
    with pytest.raises(DataError, match=r"500 of 1600 IMU samples \(non-finite or saturated\) \(31\.2 %\)"):
        pp.prepare_imu(imu, Config())
