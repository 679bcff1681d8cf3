"""The campaign file: paths relative to it, defaults, and errors that name the key."""
from __future__ import annotations

from pathlib import Path

import pytest

from kls_fusion.campaign.spec import load_campaign
from kls_fusion.errors import ConfigError


def _write(tmp_path: Path, text: str) -> Path:
    (tmp_path / "bags" / "a").mkdir(parents=True)
    (tmp_path / "bags" / "b").mkdir(parents=True)
    (tmp_path / "car.yaml").write_text("kls_fusion: {ros__parameters: {}}\n")
    path = tmp_path / "campaign.yaml"
    path.write_text(text)
    return path


GOOD = """
campaign:
  output: out
  origin_lla: [48.1, 11.6, 520.0]
  tiling: {tile_size_m: 25}
  adjustment: {model: offset, datum_sigma_m: 0.03}
runs:
  - {name: a, bag: bags/a, config: car.yaml}
  - {name: b, bag: bags/b, config: car.yaml}
"""


def test_a_campaign_file_loads_with_paths_relative_to_it(tmp_path: Path) -> None:
    spec = load_campaign(_write(tmp_path, GOOD))
    assert [r.name for r in spec.runs] == ["a", "b"]
    assert spec.runs[1].bag == (tmp_path / "bags" / "b").resolve()
    assert spec.output == (tmp_path / "out").resolve()
    assert spec.tile_size_m == 25.0 and spec.adjustment.model == "offset"
    assert spec.adjustment.datum_sigma_m == 0.03 and spec.adjustment.min_shared_planes == 3
    assert spec.origin_lla == (48.1, 11.6, 520.0) and spec.output_crs == 0


@pytest.mark.parametrize("change,key", [
    (("bags/b", "bags/missing"), "runs[1].bag"),
    (("name: b", "name: a"), "runs[1].name"),
    (("model: offset", "model: spline"), "campaign.adjustment.model"),
    (("tile_size_m: 25", "tile_size_m: -1"), "campaign.tiling.tile_size_m"),
    (("output: out", "outptu: out"), "campaign: unknown key"),
    ((", config: car.yaml}\n  - {name: b", "}\n  - {name: b"), "runs[0].config: missing"),
    (("[48.1, 11.6, 520.0]", "[48.1, 11.6]"), "campaign.origin_lla"),
])
def test_a_bad_campaign_file_names_the_key(tmp_path: Path, change: tuple[str, str], key: str) -> None:
    path = _write(tmp_path, GOOD.replace(*change))
    with pytest.raises(ConfigError, match=rf"{path.name}: {key}".replace("[", r"\[").replace("]", r"\]")):
        load_campaign(path)


def test_no_runs_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="runs: must be a non-empty list"):
        load_campaign(_write(tmp_path, "campaign: {}\nruns: []\n"))
