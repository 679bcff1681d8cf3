"""The run's control from the config: control and check items split by id and by ``check_every``, a
malformed control file named with its row, check ids the file lacks and a hold-out of everything refused,
and the ``--control`` option setting ``control.file``."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from kls_fusion.cli import build_parser
from kls_fusion.config import Config, load_config, replace
from kls_fusion.errors import ConfigError, DataError
from kls_fusion.geometry.local_frame import LocalFrame
from kls_fusion.pipeline.control_input import control_input

FRAME = LocalFrame([48.1, 11.6, 520.0])
CSV = """id,kind,x,y,z,sigma,nx,ny,nz,radius
# ground and two facades, map frame
g1,plane,10,0,-1.9,0.003,0,0,1,1.0
f1,plane,10,8,1,0.003,0,-1,0,1.0
f2,plane,30,-8,1,0.003,0,1,0,1.0
g2,plane,40,0,-1.9,0.003,0,0,1,1.0
t1,sphere,20,5,0.5,0.002
"""


def _cfg(tmp_path: Path, text: str = CSV, **control: object) -> Config:
    f = tmp_path / "control.csv"
    f.write_text(text)
    return replace(Config(), control={"file": str(f), **control})


def test_no_control_file_no_control() -> None:
    assert control_input(Config(), FRAME) is None


def test_check_items_by_id_and_every_kth(tmp_path: Path) -> None:
    ci = control_input(_cfg(tmp_path, check_ids=["f2"]), FRAME)
    assert ci is not None
    assert ci.control.planes.ids == ["g1", "f1", "g2"] and ci.check.planes.ids == ["f2"]
    assert ci.control.points.ids == ["t1"] and ci.check.points.ids == []
    np.testing.assert_allclose(ci.control.planes.normal[1], [0, -1, 0], atol=1e-12)
    ci = control_input(_cfg(tmp_path, check_every=2, min_features=7), FRAME)
    assert ci is not None and ci.min_features == 7
    # file order: points first (t1), then the surfaces g1 f1 f2 g2: every 2nd is g1, f2
    assert set(ci.check.planes.ids) == {"g1", "f2"} and ci.control.points.ids == ["t1"]


def test_bad_control_input_is_named(tmp_path: Path) -> None:
    bad = CSV.replace("f1,plane,10,8,1,0.003", "f1,plane,10,eight,1,0.003")
    with pytest.raises(DataError, match=r"control.csv line 4: field 'y' must be a number"):
        control_input(_cfg(tmp_path, bad), FRAME)
    with pytest.raises(ConfigError, match=r"'control.check_ids': nope not in the control file"):
        control_input(_cfg(tmp_path, check_ids=["nope"]), FRAME)
    with pytest.raises(ConfigError, match="hold out every control item"):
        control_input(_cfg(tmp_path, check_every=1), FRAME)
    with pytest.raises(ConfigError, match="control.scan_pose"):
        control_input(_cfg(tmp_path, scan_pose=[0, 0, 0, 0, 0, 0]), FRAME)
    with pytest.raises(ConfigError, match="control.scan_pose"):
        replace(Config(), control={"scan_pose": [1.0, 2.0]})
    with pytest.raises(ConfigError, match="control.max_distance"):
        replace(Config(), control={"max_distance": 0.0})


@pytest.mark.filterwarnings("ignore:.*config has no")
def test_the_control_option_and_the_config_file(tmp_path: Path) -> None:
    args = build_parser().parse_args(["process", "bag", "--config", "c.yaml", "--out", "o", "--control", "c.geojson"])
    assert args.control == "c.geojson"
    f = tmp_path / "c.yaml"
    f.write_text("kls_fusion:\n  ros__parameters:\n    control:\n      file: gcp.csv\n      check_ids: [a, b]\n")
    cfg = load_config(f)
    assert cfg.control.file == "gcp.csv" and cfg.control.check_ids == ["a", "b"]


def test_the_report_page_lists_every_control_item() -> None:
    from kls_fusion.pipeline.report import Figures, render_html

    control = {"control_surfaces": {"g1": {"features": 12, "status": "used", "mean_m": 0.0012, "rms_m": 0.002,
                                           "survey_offset_m": -0.001},
                                    "far": {"features": 0, "status": "unmatched", "reason": "0 plane features matched"}},
               "check_surfaces": {"f2": {"features": 5, "status": "evaluated", "mean_m": -0.004, "rms_m": 0.005}},
               "control_points": {"t1": {"status": "not used", "reason": "target centres are not extracted"}},
               "total": {"control_surfaces_used": 1}}
    page = render_html({"control": control}, Figures())
    assert "<h2>Ground control</h2>" in page and page.count("<h2>control</h2>") == 0
    for text in ("<td>g1</td><td>control</td><td>used</td><td>12</td><td>1.2</td>", "<td>far</td>",
                 "0 plane features matched", "<td>f2</td><td>check</td>", "<td>-4</td>", "<td>t1</td><td>point</td>"):
        assert text in page, text


def test_the_demo_keeps_one_control_surface_per_direction() -> None:
    from kls_fusion.commands.demo_control import check_ids

    up, north, east = np.array([0, 0, 1.0]), np.array([0, -1.0, 0]), np.array([-1.0, 0, 0])
    normals = [up, north, up, north, north, up, east, north]
    ids = [f"p{i}" for i in range(8)]
    check = check_ids(normals, ids, 3)
    assert check == ["p2", "p4", "p7"]  # p0 (up), p1 (north), p6 (east) stay control
    assert check_ids([up, north], ["a", "b"], 3) == []
