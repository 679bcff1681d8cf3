"""Checks of the analytic GNSS/IMU generator kls_fusion.sim.kalman_synth: exact derivatives, head profile, static start."""
from __future__ import annotations

import numpy as np
import pytest

from kls_fusion.geometry import so3
from kls_fusion.sim.kalman_synth import HEAD_RATE, REVERSAL_S, SynthSettings, head_profile, make_dataset, truth


def _num_derivative(fun, t, h=1e-4):
    return (fun(t + h) - fun(t - h)) / (2 * h)


@pytest.mark.parametrize("static_s", [0.0, 3.0])
def test_truth_derivatives_are_consistent(static_s):
    s = SynthSettings(static_s=static_s, ramp_s=4.0 if static_s else 0.0)
    t = np.linspace(0.1, 40.0, 57)
    tr = truth(t, s)
    v_num = _num_derivative(lambda x: truth(x, s)["p"], t)
    a_num = _num_derivative(lambda x: truth(x, s)["v"], t)
    np.testing.assert_allclose(tr["v"], v_num, atol=1e-6)
    np.testing.assert_allclose(tr["a"], a_num, atol=1e-5)
    # body angular rate: R^T dR/dt = hat(omega)
    Rd = _num_derivative(lambda x: truth(x, s)["R"], t, h=1e-5)
    w_num = so3.vee(np.swapaxes(tr["R"], 1, 2) @ Rd)
    np.testing.assert_allclose(tr["omega_body"], w_num, atol=1e-6)


def test_head_rate_profile_and_reversals():
    s = SynthSettings()
    t = np.arange(0, 60, 0.01)
    _, rate = head_profile(t, s)
    plateau = np.abs(rate) > 0.9 * HEAD_RATE
    assert np.mean(plateau) > 0.85
    assert np.max(np.abs(rate)) < 1.1 * HEAD_RATE
    # reversals every 15 s
    flips = np.flatnonzero(np.diff(np.sign(rate)) != 0)
    assert np.allclose(np.diff(t[flips]), REVERSAL_S, atol=0.02)


def test_static_start_is_static():
    s = SynthSettings(static_s=5.0, noise=False)
    d = make_dataset(s)
    st = d.t < 5.0
    assert np.ptp(d.p[st], axis=0).max() < 1e-12
    # a level-ish platform at rest measures about +g upwards, whatever the head does
    f_up = np.einsum("nij,nj->ni", d.R[st], d.accel_true[st])
    np.testing.assert_allclose(f_up[:, 2], 9.809, atol=0.01)
