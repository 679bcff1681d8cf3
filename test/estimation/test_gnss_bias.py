"""The Gauss-Markov GNSS bias: Jacobians, the process statistics of its prior, the white /
correlated covariance split, and that it stays at zero without anything to separate it."""
from __future__ import annotations

import numpy as np
from support.jacobian_checks import check_block, knot_clear_times, random_problem

from kls_fusion.config import GnssConfig, GnssCorrelatedConfig
from kls_fusion.estimation.residuals.gnss_bias import GNSS_BIAS, GaussMarkovPrior, GnssBiasModel, gnss_bias_model
from kls_fusion.estimation.residuals.gnss_residuals import GnssResidual, whitening
from kls_fusion.estimation.solver.problem import ParameterBlock


def _bias_params(model_b: GnssBiasModel, params: dict, seed: int) -> dict:
    out = dict(params)
    blk = model_b.parameter()
    blk.value = 0.01 * np.random.default_rng(seed).normal(size=blk.value.shape)
    out[GNSS_BIAS] = blk
    return out


def test_gnss_residual_with_bias_jacobians_and_value() -> None:
    model, params = random_problem(2)
    t = knot_clear_times(model, 9, 5)
    bm = GnssBiasModel.covering(float(t.min()), float(t.max()), 0.05, np.array([0.01, 0.01, 0.02]), 120.0)
    params = _bias_params(bm, params, 1)
    cov = np.array([np.diag([1e-4, 2e-4, 5e-4]) for _ in t])
    enu = model.position(params).evaluate(t)
    blk = GnssResidual(model, t, enu, whitening(cov), None, bias=bm)
    check_block(blk, params)
    # the residual is the antenna model plus the linearly interpolated bias
    plain = GnssResidual(model, t, enu, whitening(cov), None).linearize(params, False).raw
    with_b = blk.linearize(params, False).raw
    b = params[GNSS_BIAS].value
    k = np.floor((t - bm.t0_s) / bm.dt_s).astype(int)
    u = (t - bm.t0_s) / bm.dt_s - k
    assert np.allclose(with_b - plain, (1 - u)[:, None] * b[k] + u[:, None] * b[k + 1])


def test_gauss_markov_prior_jacobian_and_whitening_of_a_simulated_process() -> None:
    sigma = np.array([0.01, 0.012, 0.02])
    bm = GnssBiasModel(0.0, 5.0, 4000, sigma, 120.0)
    prior = GaussMarkovPrior(bm)
    params = {GNSS_BIAS: ParameterBlock(GNSS_BIAS, np.zeros((bm.m, 3)))}
    small = GnssBiasModel(0.0, 5.0, 6, sigma, 120.0)
    check_block(GaussMarkovPrior(small), _bias_params(small, {}, 2))
    # a process drawn with the model's own statistics whitens to unit variance
    rng = np.random.default_rng(3)
    b = np.zeros((bm.m, 3))
    b[0] = sigma * rng.normal(size=3)
    for k in range(1, bm.m):
        b[k] = bm.phi * b[k - 1] + sigma * np.sqrt(1 - bm.phi**2) * rng.normal(size=3)
    params[GNSS_BIAS].value = b
    r = prior.linearize(params, False).r
    assert np.allclose(np.std(r, axis=0), 1.0, atol=0.04)
    assert np.allclose(np.std(b, axis=0) / sigma, 1.0, atol=0.25)  # stationary 1-sigma


def test_bias_sigma_from_the_fixed_epochs() -> None:
    G = GnssConfig(correlated=GnssCorrelatedConfig(fraction=0.7, time_s=120.0, knot_spacing_s=5.0))

    t = np.linspace(0.0, 60.0, 421)
    cov = np.array([np.diag([0.015**2, 0.015**2, 0.03**2])] * 421)
    cov[::10] *= 100.0  # float epochs
    fixed = np.ones(421, bool)
    fixed[::10] = False
    bm = gnss_bias_model(G, t, cov, fixed)
    assert np.allclose(bm.sigma, np.sqrt(0.7) * np.array([0.015, 0.015, 0.03]))  # a variance fraction
    assert bm.knot_times()[0] == 0.0 and bm.knot_times()[-1] >= 60.0 and bm.m == 14


def test_problem_splits_only_the_fixed_epochs_and_adds_the_process() -> None:
    import dataclasses

    from kls_fusion.config import Config, replace
    from kls_fusion.estimation.inertial.preprocess import QUALITY_FIXED, QUALITY_FLOAT
    from kls_fusion.estimation.steps.gnss_imu import build_gnss_imu_problem
    from kls_fusion.sim.gnss_imu_truth import make_dataset, perturbed_init

    ds = make_dataset(4.0, 200.0, 7.0, seed=1)
    quality = np.full(len(ds.epochs), QUALITY_FIXED, dtype=np.asarray(ds.epochs.quality).dtype)
    quality[::5] = QUALITY_FLOAT
    epochs = dataclasses.replace(ds.epochs, quality=quality)
    out = {}
    for frac in (0.0, 0.7):
        cfg = replace(Config(), imu={"rate_hz": 200.0}, gnss={"correlated.fraction": frac})
        setup = build_gnss_imu_problem(ds.imu, epochs, cfg, ds.frame, perturbed_init(ds))
        gnss = next(r for r in setup.problem.residuals if isinstance(r, GnssResidual))
        out[frac] = (gnss.sqrt_info, gnss.bias, GNSS_BIAS in setup.problem.params,
                     any(isinstance(r, GaussMarkovPrior) for r in setup.problem.residuals))
    (w0, b0, p0, r0), (w7, b7, p7, r7) = out[0.0], out[0.7]
    assert b0 is None and not p0 and not r0 and b7 is not None and p7 and r7
    is_float = quality[np.asarray(ds.epochs.keep, bool)][: w0.shape[0]] == QUALITY_FLOAT
    ratio = w7[:, 0, 0] / w0[:, 0, 0]  # information scale of the white part
    assert np.allclose(ratio[is_float], 1.0) and np.allclose(ratio[~is_float], 1.0 / np.sqrt(0.3))
