"""The campaign adjustment on synthetic plane features with known run corrections."""
from __future__ import annotations

import numpy as np
import pytest

from kls_fusion.campaign.adjustment import RunFeatures, adjust_campaign
from kls_fusion.campaign.spec import AdjustmentSpec
from kls_fusion.config import Config
from kls_fusion.geometry import so3
from kls_fusion.io.control import ControlPlanes
from kls_fusion.lidar.correspondences import in_plane_axes

SIGMA_D = 0.002  # m, feature noise along the normal


def _scene(rng: np.random.Generator, n_planes: int = 24) -> tuple[np.ndarray, np.ndarray]:
    """Plane centres (P, 3) and unit normals (P, 3): ground patches, facades facing x and y, tilted roofs."""
    c = np.column_stack([rng.uniform(-40, 40, n_planes), rng.uniform(-40, 40, n_planes), rng.uniform(0, 6, n_planes)])
    kind = np.arange(n_planes) % 4
    n = np.zeros((n_planes, 3))
    n[kind == 0] = [0, 0, 1]
    n[kind == 1] = [1, 0, 0]
    n[kind == 2] = [0, 1, 0]
    tilt = rng.normal(size=(int(np.sum(kind == 3)), 3)) * [0.5, 0.5, 0.0] + [0, 0, 1]
    n[kind == 3] = tilt
    return c, n / np.linalg.norm(n, axis=1, keepdims=True)


def _run_features(rng: np.random.Generator, c: np.ndarray, n: np.ndarray, seen: np.ndarray, offset: np.ndarray,
                  rotvec: np.ndarray, centre: np.ndarray) -> RunFeatures:
    """Features on the planes ``seen`` (dense patches of 3 m radius, one segment per 10 features),
    displaced by the run's error: x_obs = R^T (x - centre - offset) + centre."""
    k1, k2 = in_plane_axes(n)
    xs, ns = [], []
    for p in np.nonzero(seen)[0]:
        u = rng.uniform(-3, 3, (40, 2))
        xs.append(c[p] + u[:, :1] * k1[p] + u[:, 1:] * k2[p] + rng.normal(0, SIGMA_D, (40, 1)) * n[p])
        ns.append(np.repeat(n[p][None], 40, axis=0))
    x, nn = np.concatenate(xs), np.concatenate(ns)
    R = so3.exp(rotvec)
    x_obs = (x - centre - offset) @ R + centre
    m = len(x)
    return RunFeatures(c=x_obs, n=nn @ R, sigma_d=np.full(m, SIGMA_D), segment=np.arange(m) // 10)


def _campaign(seed: int, rot_deg: float):
    rng = np.random.default_rng(seed)
    c, n = _scene(rng)
    offsets = np.array([[0.03, -0.02, 0.01], [-0.04, 0.01, -0.03], [0.0, 0.035, 0.02], [0.02, 0.0, -0.025]])
    rotvecs = np.deg2rad(rot_deg) * rng.normal(size=(4, 3))
    centre = np.array([0.0, 0.0, 2.0])
    seen = rng.random((4, len(c))) < 0.7
    runs = [_run_features(rng, c, n, seen[r], offsets[r], rotvecs[r], centre) for r in range(4)]
    return c, n, runs, offsets, rotvecs, centre


def _truth_error(corr, offset, rotvec, centre, points):
    """Corrected minus true position of the run's observed ``points`` (true positions in the scene)."""
    R = so3.exp(rotvec)
    observed = (points - centre - offset) @ R + centre
    return corr.apply(observed) - points


@pytest.mark.parametrize("model,rot_deg", [("offset", 0.0), ("offset_rotation", 0.01)])
def test_relative_run_corrections_are_recovered(model: str, rot_deg: float) -> None:
    c, n, runs, offsets, rotvecs, centre = _campaign(3, rot_deg)
    spec = AdjustmentSpec(model=model, rotation_sigma_deg=0.05, datum_sigma_m=0.05)
    res = adjust_campaign(runs, spec, Config().lidar)
    assert res.n_planes >= 15 and len(res.pairs) == 6
    assert res.rms("before") > 0.02
    assert res.rms("after") < 0.002  # the noise of co-located feature pairs (2 mm each) averaged per plane
    # relative: every run's error at the scene's planes equals run 0's (the common datum is the gauge)
    err = [_truth_error(res.corrections[r], offsets[r], rotvecs[r], centre, c) for r in range(4)]
    for r in range(1, 4):
        assert np.sqrt(np.mean(np.sum((err[r] - err[0]) ** 2, axis=1))) < 0.0015


def test_control_planes_fix_the_absolute_datum() -> None:
    c, n, runs, offsets, rotvecs, centre = _campaign(5, 0.0)
    pick = np.arange(8)  # two planes of each kind are surveyed
    k1, k2 = in_plane_axes(n[pick])
    outline = [c[p] + 4.0 * np.array([k1[i] + k2[i], k1[i] - k2[i], -k1[i] - k2[i], -k1[i] + k2[i]])
               for i, p in enumerate(pick)]
    control = ControlPlanes(ids=[f"cp{p}" for p in pick], outline=outline, normal=n[pick],
                            d=np.einsum("ij,ij->i", n[pick], c[pick]), centre=c[pick], sigma=np.full(len(pick), 0.001))
    res = adjust_campaign(runs, AdjustmentSpec(model="offset"), Config().lidar, control)
    assert res.n_control >= 6
    for r in range(4):
        np.testing.assert_allclose(res.corrections[r].offset, offsets[r], atol=0.001)


def test_a_run_without_shared_planes_keeps_its_trajectory() -> None:
    c, n, runs, offsets, rotvecs, centre = _campaign(7, 0.0)
    far = RunFeatures(c=runs[0].c + [500.0, 0.0, 0.0], n=runs[0].n, sigma_d=runs[0].sigma_d, segment=runs[0].segment)
    res = adjust_campaign(runs + [far], AdjustmentSpec(model="offset"), Config().lidar)
    assert res.n_shared[4] == 0
    np.testing.assert_array_equal(res.corrections[4].offset, 0.0)
    assert res.rms("after") < 0.002  # the noise of co-located feature pairs (2 mm each) averaged per plane
