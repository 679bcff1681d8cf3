"""Degeneracy helper: a corridor leaves the direction of travel unconstrained."""
from __future__ import annotations

import numpy as np

from kls_fusion.lidar.degeneracy import position_information, weak_directions
from kls_fusion.lidar.georeference import georeference_vectors
from kls_fusion.sim import lidar_synth as ls


def test_corridor_is_weak_along_its_axis_and_a_box_is_not() -> None:
    rng = np.random.default_rng(0)
    axis = np.array([np.cos(0.4), np.sin(0.4), 0.0])  # corridor direction in map
    side = np.cross([0.0, 0.0, 1.0], axis)
    n = np.vstack([np.tile(side, (50, 1)), np.tile(-side, (50, 1)), np.tile([0.0, 0.0, 1.0], (80, 1))])
    n = n + rng.normal(0, 1e-3, n.shape)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    sig = np.full(n.shape[0], 0.002)
    rep = weak_directions(position_information(n, sig))
    w = rep.weak_directions()
    assert w.shape == (1, 3) and abs(abs(w[0] @ axis) - 1.0) < 1e-3
    assert rep.sigma[0, 0] > 10 * rep.sigma[0, 2]
    assert rep.as_dict()["weak_directions"]
    # add a wall across the corridor: nothing weak any more
    n2 = np.vstack([n, np.tile(axis, (30, 1))])
    rep2 = weak_directions(position_information(n2, np.full(n2.shape[0], 0.002)))
    assert not rep2.weak.any() and np.isfinite(rep2.condition[0])
    # batched per group, an empty group is entirely weak
    g = np.r_[np.zeros(n.shape[0], np.int64), np.ones(30, np.int64)]
    rep3 = weak_directions(position_information(n2, np.full(n2.shape[0], 0.002), g, n_groups=3))
    assert rep3.weak[0].sum() == 1 and rep3.weak[1].sum() == 2 and rep3.weak[2].all()
    assert rep3.as_dict(2)["condition"] is None


def test_street_segment_information_from_features() -> None:
    sc, hit, names, traj, feats, planes = ls.one_segment()
    _, n_map = georeference_vectors(feats.t_ns, feats.c_scanner, feats.n_scanner, traj, ls.MOUNT)
    info = position_information(n_map, feats.sigma_d)
    # a street: the few x-facing chimney features constrain its axis ~12x worse than across
    rep = weak_directions(info)
    w = rep.weak_directions()
    assert w.shape[0] == 1 and abs(w[0, 0]) > 0.99
    assert not weak_directions(info, rel_threshold=1e-3).weak.any()
    assert rep.sigma[0, 0] < 1e-3  # m, still sub-millimetre for one segment
    along = np.abs(n_map[:, 0]) < 0.5  # without the x-facing planes nothing constrains x
    rep2 = weak_directions(position_information(n_map[along], feats.sigma_d[along]), rel_threshold=1e-4)
    w2 = rep2.weak_directions()
    assert w2.shape[0] == 1 and abs(w2[0, 0]) > 0.99
