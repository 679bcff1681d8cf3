"""The plane residual block of step 6: Jacobians w.r.t. spline control points, IMU delay,
scanner lever arm, boresight and plane parameters against central differences through
retract; zero residuals on consistent data; the boresight prior's Jacobian."""
from __future__ import annotations

import numpy as np
import pytest
from support.step6_rows import check_jacobians as _check
from support.step6_rows import model_params as _model_params
from support.step6_rows import plane_rows as _rows

from kls_fusion.estimation.residuals.plane_block import BORESIGHT, L_SCANNER, PLANES, PlaneBlock, RotationPrior
from kls_fusion.estimation.residuals.plane_residuals import PlaneRows
from kls_fusion.estimation.solver.problem import ParameterBlock, Problem
from kls_fusion.estimation.spline.trajectory import IMU_DELAY, POSITION, ROTATION
from kls_fusion.geometry import so3


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


@pytest.mark.parametrize("seed,time_base", [(0, "imu"), (1, "imu"), (2, "physical")])
def test_plane_block_jacobians_match_central_differences(seed: int, time_base: str) -> None:
    model, params = _model_params(seed, time_base)
    rows = _rows(model, 25, seed + 10)
    W = PlaneBlock.whitening_at(model, rows, params)
    block = PlaneBlock(model, rows, W, None)
    names = [POSITION, ROTATION, L_SCANNER, BORESIGHT, PLANES]
    _check(block, params, names)
    lin = block.linearize(params, True)
    has_delay = any(jb.param == IMU_DELAY for jb in lin.blocks)
    if time_base == "imu":
        assert has_delay
        _check(block, params, [IMU_DELAY], tol=2e-6)
    else:  # the scanner runs on physical time: no delay dependence in that time base
        assert not has_delay
        r0 = block.linearize(params, False).r
        p2 = dict(params)
        p2[IMU_DELAY] = ParameterBlock(IMU_DELAY, np.array([0.01]))
        np.testing.assert_array_equal(block.linearize(p2, False).r, r0)


def test_plane_block_jacobians_with_sensitivity_terms_match_central_differences() -> None:
    """With the features' swept sensitivity the rows depend on the trajectory's rotation and velocity
    beyond the rigid model: the chain to the control points (velocity through the basis derivatives)
    and to the IMU delay (acceleration) is checked numerically."""
    import dataclasses

    model, params = _model_params(3, "imu")
    rows = _rows(model, 25, 13)
    rng = np.random.default_rng(14)
    K = len(rows)
    t = model.spline_time(model.seconds(rows.t_ns), params)
    R = model.rotation(params).evaluate(t, derivatives=0).R
    v = model.position(params).evaluate(t, 1)
    M, lever = PlaneBlock.mount(params)
    rows = dataclasses.replace(
        rows, sensitivity=rng.normal(size=(K, 6, 9)) * 0.3, M_extraction=so3.exp(rng.normal(size=(K, 3)) * 0.01) @ M,
        l_extraction=lever + rng.normal(size=(K, 3)) * 0.01, R_extraction=R @ so3.exp(rng.normal(size=(K, 3)) * 0.01),
        v_extraction=v + rng.normal(size=(K, 3)) * 0.05)
    block = PlaneBlock(model, rows, PlaneBlock.whitening_at(model, rows, params), None)
    _check(block, params, [POSITION, ROTATION, L_SCANNER, BORESIGHT, PLANES])
    _check(block, params, [IMU_DELAY], tol=2e-6)
    rigid = PlaneBlock(model, dataclasses.replace(rows, sensitivity=None), block.whitening, None)
    assert np.abs(block.linearize(params, False).r - rigid.linearize(params, False).r).max() > 1e-3


def test_plane_block_in_problem_assembles_whitened_rows() -> None:
    """Assembled through Problem: J^T J and residuals match the block; whitening is constant."""
    model, params = _model_params(3, "imu")
    rows = _rows(model, 12, 4)
    W = PlaneBlock.whitening_at(model, rows, params)
    block = PlaneBlock(model, rows, W, None)
    prob = Problem()
    for blk in params.values():
        prob.add_parameter(ParameterBlock(blk.name, blk.value, blk.manifold))
    prob.add_residual(block)
    ev = prob.evaluate(jacobians=True)
    J, r = prob.assemble(ev)
    lin = ev.parts[0][1]
    np.testing.assert_allclose(r, lin.r.reshape(-1))
    np.testing.assert_allclose(lin.r, np.einsum("nij,nj->ni", W, lin.raw))
    assert J.shape == (12 * 3, prob.n_free)
    # cost and statistics name the sensor
    stats = prob.statistics(ev)
    assert {"plane", "plane_offset", "plane_tilt"} <= set(stats)
    assert stats["plane"]["n"] == 12


def test_plane_block_select_keeps_the_rows_values_and_jacobian_columns() -> None:
    """A block cut to some rows (rejected correspondences dropped) linearizes those rows exactly as
    before, in the same spline columns (so the normal matrix's pattern is a subset)."""
    model, params = _model_params(3, "imu")
    rows = _rows(model, 12, 4)
    block = PlaneBlock(model, rows, PlaneBlock.whitening_at(model, rows, params), None)
    full = block.linearize(params, jacobians=True)
    keep = np.ones(12, bool)
    keep[[1, 5, 6]] = False
    sub = block.select(keep).linearize(params, jacobians=True)
    np.testing.assert_allclose(sub.r, full.r[keep])
    assert [b.param for b in sub.blocks] == [b.param for b in full.blocks]
    for bs, bf in zip(sub.blocks, full.blocks):
        np.testing.assert_array_equal(bs.cols, np.broadcast_to(bf.cols, (12,) + bf.cols.shape[1:])[keep]
                                      if bf.cols.shape[0] == 12 else bf.cols)
        np.testing.assert_allclose(bs.vals, bf.vals[keep] if bf.vals.shape[0] == 12 else bf.vals)
    assert len(block.select(keep).rows) == 9 and block.select(keep).rows.plane.shape == (9,)


def test_plane_block_zero_on_consistent_features() -> None:
    """Features made from the spline poses and the mount on the current planes give r = 0."""
    model, params = _model_params(5, "imu")
    rows = _rows(model, 30, 6)
    block = PlaneBlock(model, rows, np.broadcast_to(np.eye(3), (30, 3, 3)).copy(), None)
    rot, _, _, (p,) = block.trajectory(params)
    M, lever = PlaneBlock.mount(params)
    from kls_fusion.estimation.residuals.plane_residuals import object_plane

    c, n, _, _ = object_plane(params[PLANES].value[rows.plane], rows.c0, rows.n0, rows.k1_0, rows.k2_0)
    # a point on the plane, seen from the scanner: c_s = M^T (R^T (x - p) - l), n_s = M^T R^T n
    rng = np.random.default_rng(0)
    x = c + np.cross(n, rng.normal(size=(30, 3))) * 2.0
    RT = np.swapaxes(rot.R, 1, 2)
    c_s = (np.einsum("nij,nj->ni", RT, x - p) - lever) @ M
    n_s = np.einsum("nij,nj->ni", RT, n) @ M
    rows2 = PlaneRows(rows.t_ns, c_s, n_s, rows.sigma_d, rows.cov_n_scanner, rows.feature, rows.plane,
                      rows.c0, rows.n0, rows.k1_0, rows.k2_0)
    r = PlaneBlock(model, rows2, block.whitening, None).linearize(params, False).r
    np.testing.assert_allclose(r, 0.0, atol=1e-9)


def test_rotation_prior_jacobian() -> None:
    R0 = so3.exp(np.array([0.01, 0.02, -0.4]))
    params = {BORESIGHT: ParameterBlock(BORESIGHT, (R0 @ so3.exp(np.array([0.05, -0.1, 0.2])))[None], manifold="so3")}
    prior = RotationPrior("boresight_prior", BORESIGHT, R0, np.radians([0.5, 0.4, 0.3]))
    _check(prior, params, [BORESIGHT])
    r = prior.linearize(params, False)
    np.testing.assert_allclose(r.raw[0], [0.05, -0.1, 0.2], atol=1e-12)
    np.testing.assert_allclose(r.r[0], np.array([0.05, -0.1, 0.2]) / np.radians([0.5, 0.4, 0.3]), rtol=1e-12)


def test_tile_planes_cuts_a_curved_surface_into_planar_pieces() -> None:
    """A 60 m 'road' bent like the simulator's terrain (sag 5 cm) grouped into one object
    plane is cut into cubes of lidar.adjustment.max_extent; each piece is planar to < 1 mm."""
    from kls_fusion.estimation.steps.joint import tile_planes
    from kls_fusion.lidar.correspondences import ObjectPlanes, PlaneAssociation
    from kls_fusion.lidar.features import PlaneFeatures

    rng = np.random.default_rng(3)
    m = 600
    x = rng.uniform(-30, 30, m)
    y = rng.uniform(-4, 4, m)
    kappa = 1e-4  # 1/m: z = kappa x^2 / 2
    c_map = np.column_stack([x, y, 0.5 * kappa * x**2])
    n_map = _unit(np.column_stack([-kappa * x, np.zeros(m), np.ones(m)]))
    seg = rng.integers(0, 3, m)
    z3 = np.zeros((m, 3))
    ev = np.tile([0.08, 0.06, 1e-6], (m, 1))
    feats = PlaneFeatures(np.arange(m, dtype=np.int64), c_map, n_map, z3, z3, ev, np.full(m, 200, np.int64),
                          np.full(m, 1e-3), seg.astype(np.int64), np.ones(m), np.full(m, 1e-3))
    one = PlaneAssociation(ObjectPlanes(np.zeros((1, 3)), np.array([[0.0, 0.0, 1.0]]), np.array([[1.0, 0, 0]]),
                                        np.array([[0.0, 1, 0]]), np.array([m]), np.array([3])),
                           np.arange(m, dtype=np.int64), np.zeros(m, np.int64))
    tiled = tile_planes(one, feats, c_map, n_map, 8.0, 2)
    P = tiled.planes
    assert 8 <= len(P) <= 16 and len(tiled) > 0.95 * m
    off = np.einsum("ij,ij->i", c_map[tiled.feature] - P.c0[tiled.plane], P.n0[tiled.plane])
    assert np.abs(off).max() < 1e-3  # planar pieces (the single plane is off by cm)
    for k in range(len(P)):
        pts = c_map[tiled.feature[tiled.plane == k]]
        assert np.all(np.ptp(pts, axis=0) < 8.0)
        assert np.unique(seg[tiled.feature[tiled.plane == k]]).size >= 2
        assert P.n_features[k] == pts.shape[0]
    np.testing.assert_allclose(np.cross(P.k1, P.k2), P.n0, atol=1e-12)
    assert np.all(np.diff(tiled.plane) >= 0)  # rows sorted by plane, as PlaneAssociation promises
    assert tile_planes(one, feats, c_map, n_map, 0.0, 2) is one  # 0 = no cut


def test_plane_block_scaled_divides_offset_and_tilt_rows_by_their_factors() -> None:
    """Variance factors (lidar.adjustment.variance_components): the offset row over f_offset, the tilt rows
    over f_tilt, in residuals and Jacobian values alike, in the same columns; factors 1 give the block."""
    model, params = _model_params(3, "imu")
    rows = _rows(model, 12, 4)
    block = PlaneBlock(model, rows, PlaneBlock.whitening_at(model, rows, params), None)
    assert block.scaled(1.0, 1.0) is block
    full = block.linearize(params, jacobians=True)
    out = block.scaled(0.5, 2.0)
    lin = out.linearize(params, jacobians=True)
    scale = np.array([1 / 0.5, 1 / 2.0, 1 / 2.0])
    np.testing.assert_allclose(lin.r.reshape(-1, 3), full.r.reshape(-1, 3) * scale)
    np.testing.assert_allclose(out.rows.sigma_d, rows.sigma_d * 0.5)
    np.testing.assert_allclose(out.rows.cov_n_scanner, rows.cov_n_scanner * 4.0)
    for bs, bf in zip(lin.blocks, full.blocks):
        np.testing.assert_array_equal(bs.cols, bf.cols)
        # (entries of 1e-100 hold the sparsity pattern; they are not scaled)
        np.testing.assert_allclose(bs.vals.reshape(12, 3, -1), bf.vals.reshape(12, 3, -1) * scale[None, :, None],
                                   atol=1e-90)
