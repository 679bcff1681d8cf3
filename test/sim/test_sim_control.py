"""Control surfaces cut from the simulated scene: on one planar surface each, spread over two facade
orientations and the ground, and read back through the control-file reader."""
from __future__ import annotations

import numpy as np

from kls_fusion.geometry.local_frame import LocalFrame
from kls_fusion.io.control import read_control
from kls_fusion.sim.control import control_surfaces, write_control_geojson
from kls_fusion.sim.dataset import SimSettings, prepare_run
from kls_fusion.sim.scene import RayCaster


def test_patches_lie_on_scene_surfaces_and_round_trip(tmp_path):
    run = prepare_run(SimSettings(platform="car", duration=60.0, seed=1), build_mesh=True)
    t = np.linspace(0.5, 59.5, 600)
    path, _ = run.truth.pose(t)
    scene = run.scene
    patches = control_surfaces(scene, path, count=5, sigma=0.003, seed=1)
    assert len(patches) >= 4
    kinds = {q.kind for q in patches}
    assert kinds == {"facade", "ground"}
    facades = [q.normal for q in patches if q.kind == "facade"]
    assert max(abs(n[0]) for n in facades) > 0.9 and max(abs(n[1]) for n in facades) > 0.9  # east and north
    caster = RayCaster.for_scene(scene)
    for q in patches:
        c = q.outline.mean(axis=0) - q.true_offset_error * q.normal  # the true surface point
        hit = caster.cast((c + 0.3 * q.normal)[None], -q.normal[None], max_range=1.0)
        assert hit.hit[0] and abs(hit.range[0] - 0.3) < 1e-6
        assert abs(q.true_offset_error) < 5 * q.sigma
    frame = LocalFrame([48.1, 11.5, 500.0])
    f = write_control_geojson(tmp_path / "control.geojson", patches, frame)
    cs = read_control(f, frame)
    assert cs.planes.ids == [q.id for q in patches]
    for j, q in enumerate(patches):
        assert cs.planes.normal[j] @ q.normal > 1 - 1e-9
        assert abs(cs.planes.d[j] - q.normal @ q.outline.mean(axis=0)) < 1e-6
