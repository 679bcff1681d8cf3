"""Plane residuals (eqs. 2.5/2.6): Jacobian blocks vs central differences, zero on exact data,
unit variance of whitened residuals under the modelled noise, IRLS weights."""
from __future__ import annotations

import numpy as np
import pytest

from kls_fusion.errors import ConfigError, DataError, EstimationError
from kls_fusion.estimation.residuals.numdiff import numerical_jacobian, so3_retract
from kls_fusion.estimation.residuals.plane_residuals import (
    PlaneRows,
    evaluate_plane_rows,
    object_plane,
    plane_residuals,
    plane_whitening,
    robust_sqrt_weights,
)
from kls_fusion.geometry import so3
from kls_fusion.lidar.correspondences import ObjectPlanes, PlaneAssociation, in_plane_axes
from kls_fusion.lidar.features import PlaneFeatures


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _state(rng: np.random.Generator, m: int) -> dict[str, np.ndarray]:
    n0 = _unit(rng.normal(size=(m, 3)))
    k1, k2 = in_plane_axes(n0)
    return {
        "R": so3.exp(rng.normal(size=(m, 3))),
        "p": rng.normal(size=(m, 3)) * 10.0,
        "cs": rng.normal(size=(m, 3)) * 8.0,
        "ns": _unit(rng.normal(size=(m, 3))),
        "M": so3.exp(rng.normal(size=3) * 0.3),
        "l": rng.normal(size=3) * 0.2,
        "prm": rng.normal(size=(m, 3)) * [0.05, 0.02, 0.02],
        "c0": rng.normal(size=(m, 3)) * 5.0,
        "n0": n0,
        "k1": k1,
        "k2": k2,
    }


def _res(s: dict[str, np.ndarray], **kw: object):  # type: ignore[no-untyped-def]
    return plane_residuals(
        s["R"], s["p"], s["cs"], s["ns"], s["M"], s["l"], s["prm"], s["c0"], s["n0"], s["k1"], s["k2"], **kw
    )


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_jacobian_blocks_match_central_differences(seed: int) -> None:
    rng = np.random.default_rng(seed)
    m = 4
    s = _state(rng, m)
    W = np.eye(3) + 0.1 * rng.normal(size=(m, 3, 3))  # any constant whitening
    out = _res(s, whitening=W)

    for k in range(m):  # per row: the blocks act on that row only
        R_k = s["R"][k]

        def f_rot(Rk: np.ndarray) -> np.ndarray:
            R = s["R"].copy()
            R[k] = Rk
            return _res({**s, "R": R}, whitening=W).r[k]

        J = numerical_jacobian(f_rot, R_k, retract=so3_retract, dim=3)
        np.testing.assert_allclose(out.J_rot[k], J, atol=1e-6)

        def f_vec(name: str):  # type: ignore[no-untyped-def]
            def f(v: np.ndarray) -> np.ndarray:
                arr = s[name].copy()
                arr[k] = v
                return _res({**s, name: arr}, whitening=W).r[k]

            return f

        np.testing.assert_allclose(out.J_pos[k], numerical_jacobian(f_vec("p"), s["p"][k]), atol=1e-6)
        np.testing.assert_allclose(out.J_plane[k], numerical_jacobian(f_vec("prm"), s["prm"][k]), atol=1e-6)

    # mount: shared by all rows; each row's block is the derivative of that row
    J_l = numerical_jacobian(lambda v: _res({**s, "l": v}, whitening=W).r.ravel(), s["l"])
    np.testing.assert_allclose(out.J_lever.reshape(3 * m, 3), J_l, atol=1e-6)
    J_b = numerical_jacobian(lambda M: _res({**s, "M": M}, whitening=W).r.ravel(), s["M"], retract=so3_retract, dim=3)
    np.testing.assert_allclose(out.J_boresight.reshape(3 * m, 3), J_b, atol=1e-6)
    # unwhitened = W^-1 whitened, and the residual-only path agrees
    raw = _res(s)
    np.testing.assert_allclose(np.einsum("nij,nj->ni", W, raw.r), out.r, atol=1e-12)
    np.testing.assert_allclose(_res(s, jacobians=False).r, raw.r, atol=0)
    assert _res(s, jacobians=False).J_rot is None


def _terms(rng: np.random.Generator, s: dict[str, np.ndarray], m: int) -> tuple[np.ndarray, ...]:
    """Sensitivity terms of m rows extracted at a state near ``s``: (K, M_0, l_0, R_0, v_0)."""
    return (rng.normal(size=(m, 6, 9)) * 0.3, so3.exp(rng.normal(size=(m, 3)) * 0.05) @ s["M"],
            s["l"] + rng.normal(size=(m, 3)) * 0.02, s["R"] @ so3.exp(rng.normal(size=(m, 3)) * 0.05),
            rng.normal(size=(m, 3)) * 5.0)


@pytest.mark.parametrize("seed", [3, 4])
def test_jacobians_with_sensitivity_terms_match_central_differences(seed: int) -> None:
    rng = np.random.default_rng(seed)
    m = 4
    s = _state(rng, m)
    s["v"] = rng.normal(size=(m, 3)) * 5.0
    terms = _terms(rng, s, m)
    W = np.eye(3) + 0.1 * rng.normal(size=(m, 3, 3))

    def res(t: dict[str, np.ndarray], **kw: object):  # type: ignore[no-untyped-def]
        return _res(t, whitening=W, mount_terms=terms, v_map_imu=t["v"], **kw)

    out = res(s)
    J_l = numerical_jacobian(lambda v: res({**s, "l": v}).r.ravel(), s["l"])
    np.testing.assert_allclose(out.J_lever.reshape(3 * m, 3), J_l, atol=1e-6)
    J_b = numerical_jacobian(lambda M: res({**s, "M": M}).r.ravel(), s["M"], retract=so3_retract, dim=3)
    np.testing.assert_allclose(out.J_boresight.reshape(3 * m, 3), J_b, atol=1e-6)
    for k in range(m):
        def f_rot(Rk: np.ndarray, k: int = k) -> np.ndarray:
            R = s["R"].copy()
            R[k] = Rk
            return res({**s, "R": R}).r[k]

        def f_vel(vk: np.ndarray, k: int = k) -> np.ndarray:
            v = s["v"].copy()
            v[k] = vk
            return res({**s, "v": v}).r[k]

        np.testing.assert_allclose(out.J_rot[k], numerical_jacobian(f_rot, s["R"][k], retract=so3_retract, dim=3),
                                   atol=1e-6)
        np.testing.assert_allclose(out.J_vel[k], numerical_jacobian(f_vel, s["v"][k]), atol=1e-6)
    assert np.abs(out.J_vel).max() > 0.01
    # at the extraction mount and trajectory the terms vanish: the rigid model
    at0 = (terms[0], np.broadcast_to(s["M"], (m, 3, 3)), np.broadcast_to(s["l"], (m, 3)), s["R"], s["v"])
    np.testing.assert_allclose(_res(s, mount_terms=at0, v_map_imu=s["v"]).r, _res(s).r, atol=1e-12)
    with pytest.raises(EstimationError, match="velocity"):
        _res(s, mount_terms=terms)
    assert not np.any(_res(s).J_vel)  # the rigid model has no velocity response


def test_plane_jacobian_at_zero_parameters_and_large_tilts() -> None:
    rng = np.random.default_rng(9)
    s = _state(rng, 3)
    for prm in (np.zeros((3, 3)), np.array([[0.3, 0.8, -0.6], [0.0, 1e-9, 0.0], [-1.0, 2.0, 1.0]])):
        t = {**s, "prm": prm}
        out = _res(t)
        for k in range(3):
            def f(v: np.ndarray, k: int = k) -> np.ndarray:
                arr = prm.copy()
                arr[k] = v
                return _res({**t, "prm": arr}).r[k]

            np.testing.assert_allclose(out.J_plane[k], numerical_jacobian(f, prm[k]), atol=1e-6)


def _exact_features(rng: np.random.Generator, m: int):  # type: ignore[no-untyped-def]
    """Features that lie exactly on their object planes (params != 0), with their poses."""
    s = _state(rng, m)
    c, n, k1, k2 = object_plane(s["prm"], s["c0"], s["n0"], s["k1"], s["k2"])
    uv = rng.normal(size=(m, 2)) * 3.0
    x_map = c + uv[:, :1] * k1 + uv[:, 1:] * k2  # a point of the true plane
    R, p, M, lever = s["R"], s["p"], s["M"], s["l"]
    s["cs"] = (np.einsum("nji,nj->ni", R, x_map - p) - lever) @ M
    s["ns"] = np.einsum("nji,nj->ni", R, n) @ M
    return s, n, k1, k2


def test_residuals_vanish_on_exact_data() -> None:
    s, *_ = _exact_features(np.random.default_rng(4), 50)
    np.testing.assert_allclose(_res(s).r, 0.0, atol=1e-12)


def test_whitened_residuals_have_unit_covariance_under_the_feature_noise() -> None:
    rng = np.random.default_rng(5)
    m = 20000
    s, n, k1, k2 = _exact_features(rng, m)
    # feature covariance parameters (scanner frame): eigen-axes e1, e2 in the plane
    R, M = s["R"], s["M"]
    ns = s["ns"]
    e1 = _unit(np.cross(ns, rng.normal(size=(m, 3))))
    e2 = np.cross(ns, e1)
    N = rng.integers(30, 500, m)
    l1 = rng.uniform(0.02, 0.1, m)
    l2 = l1 * rng.uniform(0.05, 1.0, m)
    l3 = rng.uniform(1e-6, 2e-5, m)
    fp = rng.uniform(0.0, 0.003, m)
    feats = PlaneFeatures(
        t_ns=np.zeros(m, np.int64), c_scanner=s["cs"], n_scanner=ns, e1_scanner=e1, e2_scanner=e2,
        eigenvalues=np.stack([l1, l2, l3], 1), n_points=N, sigma_fp=fp, segment=np.zeros(m, np.int64),
        cell_size=np.ones(m), thickness=np.sqrt(l3),
    )
    # draw the modelled noise: offset along n_s, tilts along e1, e2
    sig = feats.sigma_tilt
    noisy_cs = s["cs"] + (feats.sigma_d * rng.standard_normal(m))[:, None] * ns
    noisy_ns = _unit(ns + (sig[:, 0] * rng.standard_normal(m))[:, None] * e1 + (sig[:, 1] * rng.standard_normal(m))[:, None] * e2)
    W = plane_whitening(R, M, feats.sigma_d, feats.normal_covariance_scanner(), k1, k2)
    r = _res({**s, "cs": noisy_cs, "ns": noisy_ns}, whitening=W, jacobians=False).r
    C = np.cov(r.T)
    np.testing.assert_allclose(C, np.eye(3), atol=0.04)
    np.testing.assert_allclose(r.mean(axis=0), 0.0, atol=0.03)
    # W is the inverse Cholesky factor of the modelled covariance
    B = np.stack([k1, k2], 1) @ (R @ M)
    S = B @ feats.normal_covariance_scanner() @ np.swapaxes(B, 1, 2)
    Wt = W[:, 1:, 1:]
    np.testing.assert_allclose(Wt @ S @ np.swapaxes(Wt, 1, 2), np.broadcast_to(np.eye(2), (m, 2, 2)), atol=1e-8)


def test_plane_rows_gather_from_an_association() -> None:
    rng = np.random.default_rng(6)
    m = 6
    ns = _unit(rng.normal(size=(m, 3)))
    e1 = _unit(np.cross(ns, [0.3, 0.5, 0.8]))
    feats = PlaneFeatures(
        t_ns=np.arange(m, dtype=np.int64) * 10, c_scanner=rng.normal(size=(m, 3)), n_scanner=ns, e1_scanner=e1,
        e2_scanner=np.cross(ns, e1), eigenvalues=np.tile([0.08, 0.02, 1e-5], (m, 1)), n_points=np.full(m, 100),
        sigma_fp=np.zeros(m), segment=np.arange(m), cell_size=np.ones(m), thickness=np.full(m, 0.003),
    )
    n0 = _unit(rng.normal(size=(2, 3)))
    k1, k2 = in_plane_axes(n0)
    planes = ObjectPlanes(rng.normal(size=(2, 3)), n0, k1, k2, np.array([2, 2]), np.array([2, 2]))
    assoc = PlaneAssociation(planes, np.array([4, 1, 2, 5]), np.array([0, 0, 1, 1]))
    rows = PlaneRows.from_association(feats, assoc)
    assert len(rows) == 4
    np.testing.assert_array_equal(rows.t_ns, [40, 10, 20, 50])
    np.testing.assert_array_equal(rows.n0, n0[[0, 0, 1, 1]])
    np.testing.assert_allclose(rows.sigma_d, np.sqrt(1e-5 / 100))
    # the convenience evaluation = gather + plane_whitening + plane_residuals
    R = so3.exp(rng.normal(size=(4, 3)))
    p = rng.normal(size=(4, 3))
    M, lever = so3.exp(np.array([0.01, 0.02, -0.01])), np.array([0.0, 0.1, 0.2])
    params = rng.normal(size=(2, 3)) * 0.01
    got = evaluate_plane_rows(rows, R, p, M, lever, params)
    prm = params[rows.plane]
    _, _, k1r, k2r = object_plane(prm, rows.c0, rows.n0, rows.k1_0, rows.k2_0)
    W = plane_whitening(R, M, rows.sigma_d, rows.cov_n_scanner, k1r, k2r)
    ref = plane_residuals(R, p, rows.c_scanner, rows.n_scanner, M, lever, prm, rows.c0, rows.n0, rows.k1_0,
                          rows.k2_0, whitening=W)
    np.testing.assert_allclose(got.r, ref.r)
    np.testing.assert_allclose(got.J_plane, ref.J_plane)


def test_robust_weights_and_errors() -> None:
    r = np.array([[0.0, 0.0, 0.0], [3.0, 0.0, 0.0], [0.0, 30.0, 40.0]])
    np.testing.assert_allclose(robust_sqrt_weights(r, "none", 3.0), 1.0)
    np.testing.assert_allclose(robust_sqrt_weights(r, "cauchy", 3.0), [1.0, 1 / np.sqrt(2.0), 1 / np.sqrt(1 + 2500 / 9)])
    np.testing.assert_allclose(robust_sqrt_weights(r, "huber", 3.0), [1.0, 1.0, np.sqrt(3.0 / 50.0)])
    with pytest.raises(ConfigError):
        robust_sqrt_weights(r, "tukey", 3.0)
    s = _state(np.random.default_rng(0), 2)
    with pytest.raises(EstimationError):
        _res(s, whitening=np.ones((3, 3, 3)))


def test_a_turn_of_the_whole_scene_leaves_the_residuals_with_sensitivity_terms() -> None:
    """Trajectory (rotation, position, velocity) and object planes turned together by Q: the residuals
    stay (to second order in Q); the trajectory turned alone is seen (the shear of its sweep)."""
    rng = np.random.default_rng(11)
    m = 5
    s = _state(rng, m)
    v = rng.normal(size=(m, 3)) * 5.0
    terms = (rng.normal(size=(m, 6, 9)) * 0.3, np.broadcast_to(s["M"], (m, 3, 3)), np.broadcast_to(s["l"], (m, 3)),
             s["R"], v)
    base = _res(s, mount_terms=terms, v_map_imu=v).r
    for scale in (1e-3, 1e-4):
        Q = so3.exp(rng.normal(size=3) * scale)
        turned = {**s, "R": Q @ s["R"], "p": s["p"] @ Q.T, "c0": s["c0"] @ Q.T, "n0": s["n0"] @ Q.T,
                  "k1": s["k1"] @ Q.T, "k2": s["k2"] @ Q.T}
        r = _res(turned, mount_terms=terms, v_map_imu=v @ Q.T).r
        assert np.abs(r - base).max() < 50.0 * scale**2
        alone = _res({**s, "R": Q @ s["R"]}, mount_terms=terms, v_map_imu=v).r - _res({**s, "R": Q @ s["R"]}).r
        assert np.abs(alone).max() > 0.1 * scale


def test_plane_rows_carry_the_extraction_state_of_their_features() -> None:
    rng = np.random.default_rng(12)
    m = 5
    ns = _unit(rng.normal(size=(m, 3)))
    e1 = _unit(np.cross(ns, [0.3, 0.5, 0.8]))
    K = rng.normal(size=(m, 6, 9))
    R0 = so3.exp(rng.normal(size=(m, 3)))
    v0 = rng.normal(size=(m, 3))
    M0 = so3.exp(rng.normal(size=(m, 3)) * 0.05)
    base = dict(t_ns=np.arange(m, dtype=np.int64), c_scanner=rng.normal(size=(m, 3)), n_scanner=ns, e1_scanner=e1,
                e2_scanner=np.cross(ns, e1), eigenvalues=np.tile([0.08, 0.02, 1e-5], (m, 1)),
                n_points=np.full(m, 100), sigma_fp=np.zeros(m), segment=np.arange(m), cell_size=np.ones(m),
                thickness=np.full(m, 0.003))
    feats = PlaneFeatures(**base, mount_sensitivity=K, M_extraction=M0, l_extraction=np.zeros((m, 3)),
                          R_extraction=R0, v_extraction=v0)
    n0 = _unit(rng.normal(size=(1, 3)))
    k1, k2 = in_plane_axes(n0)
    planes = ObjectPlanes(rng.normal(size=(1, 3)), n0, k1, k2, np.array([5]), np.array([5]))
    pick = np.array([3, 1, 4])
    rows = PlaneRows.from_association(feats, PlaneAssociation(planes, pick, np.zeros(3, np.int64)))
    Ks, Ms, ls, Rs, vs = rows.mount_terms
    np.testing.assert_array_equal(Ks, K[pick])
    np.testing.assert_array_equal(Ms, M0[pick])
    np.testing.assert_array_equal(Rs, R0[pick])
    np.testing.assert_array_equal(vs, v0[pick])
    # a sensitivity without the rotation it was extracted with is refused, naming what to do
    with pytest.raises(DataError, match="features step"):
        PlaneFeatures(**base, mount_sensitivity=K, R_extraction=R0)
