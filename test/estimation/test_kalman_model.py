"""The filter's linearized model against central differences of the nonlinear one.

State perturbation conventions (kalman.py): p + dp, v + dv, Exp(dth) R (left, map axes),
b + db, s + ds, l + dl.  The error transition over a stretch of IMU steps (product of the
per-step matrices) must match the numerical Jacobian of strapdown.propagate; the GNSS
measurement Jacobian must match the numerical Jacobian of h = p + v tau + R Exp(w tau) l.
"""
from __future__ import annotations

import numpy as np
import pytest

from kls_fusion.estimation.inertial import kalman as kf
from kls_fusion.estimation.inertial.strapdown import correct_imu, propagate
from kls_fusion.estimation.residuals.numdiff import numerical_jacobian
from kls_fusion.geometry import so3
from kls_fusion.sim.kalman_synth import ORIGIN, SynthSettings, make_dataset

FIELDS = ("p", "v", "R", "bg", "ba", "sg", "sa", "lg")


def _retract(x: dict, dx: np.ndarray) -> dict:
    y = dict(x)
    y["p"] = x["p"] + dx[0:3]
    y["v"] = x["v"] + dx[3:6]
    y["R"] = so3.exp(dx[6:9]) @ x["R"]
    for i, name in enumerate(("bg", "ba", "sg", "sa", "lg")):
        y[name] = x[name] + dx[9 + 3 * i : 12 + 3 * i]
    return y


def _local(y0: dict, y: dict) -> np.ndarray:
    parts = [y["p"] - y0["p"], y["v"] - y0["v"], so3.log(y["R"] @ y0["R"].T)]
    parts += [y[n] - y0[n] for n in ("bg", "ba", "sg", "sa", "lg")]
    return np.concatenate(parts)


@pytest.fixture(scope="module")
def data():
    d = make_dataset(SynthSettings(duration=8.0, noise=False, seed=3))
    model = kf._model(d.cfg, np.array(ORIGIN))
    assert model.layout.n == 24
    return d, model


def _state(d, j: int) -> dict:
    rng = np.random.default_rng(j)
    return {
        "p": d.p[j], "v": d.v[j], "R": d.R[j],
        "bg": rng.normal(0, 1e-3, 3), "ba": rng.normal(0, 2e-2, 3),
        "sg": rng.normal(0, 5e-4, 3), "sa": rng.normal(0, 5e-4, 3), "lg": d.lever.copy(),
    }


def _run(d, x: dict, sl: slice) -> dict:
    omega, f = correct_imu(d.imu.gyro[sl], d.imu.accel[sl], x["bg"], x["ba"], x["sg"], x["sa"])
    tr = propagate(x["R"], x["v"], x["p"], d.t[sl], omega, f, np.array(ORIGIN))
    return {**x, "p": tr.p_map[-1], "v": tr.v_map[-1], "R": tr.R_map_imu[-1]}


@pytest.mark.parametrize("start", [400, 1700, 2900])
def test_error_transition_matches_numerical_jacobian(data, start):
    d, model = data
    m = 40  # 0.1 s of IMU steps
    sl = slice(start, start + m + 1)
    x0 = _state(d, start)
    J_num = numerical_jacobian(lambda x: _run(d, x, sl), x0, retract=_retract, local=_local, dim=24, eps=1e-6)
    omega, f = correct_imu(d.imu.gyro[sl], d.imu.accel[sl], x0["bg"], x0["ba"], x0["sg"], x0["sa"])
    tr = propagate(x0["R"], x0["v"], x0["p"], d.t[sl], omega, f, np.array(ORIGIN))
    Phi = kf._transitions(
        tr.R_map_imu[None], tr.f_map[None], omega[None], f[None], np.diff(d.t[sl]),
        x0["sg"][None], x0["sa"][None], model,
    )[0]
    J = np.eye(24)
    for j in range(m):
        J = Phi[j] @ J
    # every block to a small fraction of its largest entry (the model is second order per step)
    blocks = [slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12), slice(12, 15), slice(15, 18), slice(18, 21), slice(21, 24)]
    for bi in blocks:
        for bj in blocks:
            ref = np.abs(J_num[bi, bj]).max()
            err = np.abs(J[bi, bj] - J_num[bi, bj]).max()
            assert err <= 2e-3 * ref + 1e-9, (bi, bj, err, ref)
    # the dominant couplings are really there (guards against a vacuous comparison)
    assert np.abs(J_num[3:6, 6:9]).max() > 0.5  # dv/dth ~ g dt
    assert np.abs(J_num[6:9, 15:18]).max() > 0.1 * 0.1  # dth/dsg ~ rate dt (head turning)


@pytest.mark.parametrize("tau", [-0.00125, 0.0, 0.0011])
def test_measurement_jacobian_matches_numerical(data, tau):
    d, model = data
    x0 = _state(d, 1234)
    omega_j = correct_imu(d.imu.gyro[1234][None], d.imu.accel[1234][None], x0["bg"], x0["ba"], x0["sg"], x0["sa"])[0][0]

    def bank_of(x):
        one = lambda a: np.asarray(a, dtype=float)[None]
        return kf._Bank(one(x["R"]), one(x["v"]), one(x["p"]), one(x["bg"]), one(x["ba"]),
                        one(x["sg"]), one(x["sa"]), one(x["lg"]), np.eye(24)[None])

    def h(x):
        return kf._measurement(bank_of(x), model, omega_j[None], tau)[0][0]

    J_num = numerical_jacobian(h, x0, retract=_retract, dim=24, eps=1e-6)
    J = kf._measurement(bank_of(x0), model, omega_j[None], tau)[1][0]
    np.testing.assert_allclose(J, J_num, atol=1e-8)
    assert np.abs(J[:, 6:9]).max() > 0.1  # the lever arm makes attitude observable


def test_state_layout_sizes():
    assert kf.StateLayout.build(estimate_scale=False, estimate_lever_arm=False).n == 15
    assert kf.StateLayout.build(estimate_scale=True, estimate_lever_arm=False).n == 21
    L = kf.StateLayout.build(estimate_scale=False, estimate_lever_arm=True)
    assert L.n == 18 and L.lg == slice(15, 18) and L.sg is None


def test_discrete_noise_matches_white_noise_integrals(data):
    """Qd(dt) of a random-walk velocity: var(v) = q dt, cov(p, v) = q dt^2/2, var(p) = q dt^3/3."""
    d, model = data
    L = model.layout
    q_a = d.cfg.imu.accel.noise_density ** 2
    dt = np.array([0.0025, 0.1])
    Q = model.qd(dt)
    assert model.qd(np.full(5, 0.0025)).shape == (L.n, L.n)  # equal steps: one matrix
    np.testing.assert_allclose(model.qd(np.full(5, 0.0025)), Q[0])
    for k, h in enumerate(dt):
        np.testing.assert_allclose(Q[k][L.v, L.v], q_a * h * np.eye(3))
        np.testing.assert_allclose(Q[k][L.p, L.v], q_a * h**2 / 2 * np.eye(3))
        np.testing.assert_allclose(Q[k][L.p, L.p], q_a * h**3 / 3 * np.eye(3))
        np.testing.assert_allclose(Q[k][L.th, L.th], d.cfg.imu.gyro.noise_density**2 * h * np.eye(3))
