"""A static scan of the simulator's scene (rays from a standing scanner, 2 mm range noise, in the scanner's
own frame with its pose) segmented into control surfaces: each surface lies on a planar surface of the
scene, the pose is applied, and a scan without planes or in an unreadable format is refused by name."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from kls_fusion.config import Config, replace
from kls_fusion.errors import DataError
from kls_fusion.geometry import so3
from kls_fusion.geometry.local_frame import LocalFrame
from kls_fusion.io.clouds import write_cloud
from kls_fusion.lidar.static_scan import scan_control
from kls_fusion.sim.dataset import SimSettings, prepare_run
from kls_fusion.sim.scene import RayCaster

FRAME = LocalFrame([48.1, 11.6, 520.0])


@pytest.fixture(scope="module")
def scene_scan(tmp_path_factory: pytest.TempPathFactory) -> dict:  # type: ignore[type-arg]
    run = prepare_run(SimSettings(platform="car", duration=20.0, seed=1), build_mesh=True)
    scene = run.scene
    origin = run.truth.pose(np.array([10.0]))[0][0] + np.array([0.0, 0.0, 0.3])
    rng = np.random.default_rng(3)
    az, el = np.meshgrid(np.radians(np.arange(0, 360, 0.25)), np.radians(np.arange(-60, 40, 0.25)), indexing="ij")
    d = np.column_stack([np.cos(el.ravel()) * np.cos(az.ravel()), np.cos(el.ravel()) * np.sin(az.ravel()),
                         np.sin(el.ravel())])
    caster = RayCaster.for_scene(scene)
    hits = caster.cast(np.tile(origin, (len(d), 1)), d, max_range=40.0)
    ok = hits.hit
    rng_m = hits.range[ok] + rng.normal(0.0, 0.002, int(ok.sum()))
    x_map = origin + d[ok] * rng_m[:, None]
    pose = np.array([*origin, 0.5, -0.3, 35.0])
    R = so3.euler_zyx_to_matrix(*np.radians(pose[3:]))
    x_scan = (x_map - origin) @ R  # R^T (x - t)
    path = tmp_path_factory.mktemp("scan") / "scan.ply"
    write_cloud(path, x_scan)
    return {"scene": scene, "caster": caster, "path": path, "pose": pose, "origin": origin}


def test_scan_planes_lie_on_the_scene_surfaces(scene_scan: dict) -> None:  # type: ignore[type-arg]
    cfg = replace(Config(), control={"scan_pose": scene_scan["pose"].tolist()})
    cs = scan_control(scene_scan["path"], FRAME, cfg)
    pl = cs.planes
    assert len(pl.ids) >= 3 and not cs.points.ids
    assert np.any(pl.normal[:, 2] > 0.99)  # the road
    assert np.any(np.abs(pl.normal[:, 2]) < 0.05)  # a facade
    caster = scene_scan["caster"]
    rng = np.random.default_rng(1)
    for j in range(len(pl.ids)):
        n, c = pl.normal[j], pl.centre[j]
        assert n @ (scene_scan["origin"] - c) > 0  # towards the scanner
        # points inside the outline (convex combinations), 0.2 m in front: the scene's surface lies 0.2 m
        # behind (a window recess or a step may take a few)
        w = rng.dirichlet(np.ones(len(pl.outline[j])), 30)
        x = w @ pl.outline[j] + 0.2 * n
        hit = caster.cast(x, np.tile(-n, (len(x), 1)), max_range=0.5)
        assert np.median(np.abs(np.where(hit.hit, hit.range, np.inf) - 0.2)) < 0.003, pl.ids[j]
        assert 0.001 <= pl.sigma[j] < 0.003
        assert np.allclose(pl.outline[j] @ n, pl.d[j], atol=1e-6)


def test_without_the_pose_the_planes_stay_in_the_scanner_frame(scene_scan: dict) -> None:  # type: ignore[type-arg]
    cs = scan_control(scene_scan["path"], FRAME, Config())
    assert np.linalg.norm(scene_scan["origin"]) > 80.0
    assert np.all(np.linalg.norm(cs.planes.centre, axis=1) < 41.0)  # within the 40 m range of the scanner frame


def test_bad_scans_are_refused_by_name(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    f = tmp_path / "noise.ply"
    write_cloud(f, rng.uniform(-5, 5, (5000, 3)))
    with pytest.raises(DataError, match="noise.ply: no planar surface"):
        scan_control(f, FRAME, Config())
    e57 = tmp_path / "scan.e57"
    e57.write_bytes(b"ASTM-E57")
    with pytest.raises(DataError, match="scan.e57: reading E57 needs the pye57 package"):
        scan_control(e57, FRAME, Config())
    with pytest.raises(DataError, match="does not exist"):
        scan_control(tmp_path / "missing.laz", FRAME, Config())
