"""The configuration loader: load/dump round trips, errors naming the key, shipped files."""
from __future__ import annotations

import typing
from pathlib import Path
from typing import Any

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from kls_fusion import config as config_module
from kls_fusion.config import Config, config_from_dict, config_to_dict, dump_config, load_config, replace
from kls_fusion.errors import ConfigError

CONFIG_DIR = Path(__file__).resolve().parents[2] / "config"
TEXT = st.text(st.characters(codec="ascii", exclude_categories=["Cc"]), max_size=12)


def _value(key: str, ann: Any, default: Any) -> st.SearchStrategy[Any]:
    """Valid values for one field, near its default so that range rules keep holding."""
    if key in config_module._CHOICES:
        return st.sampled_from(config_module._CHOICES[key])
    if key == "frame.origin_lla":
        return st.one_of(st.just([]), st.tuples(st.floats(-90, 90), st.floats(-180, 180),
                                                st.floats(-500, 5000)).map(list))
    if key in config_module._UNIT_INTERVAL:
        return st.floats(0.0, 0.99)
    if key == "frame.output_crs":
        return st.sampled_from([0, 25832, 32633, 3857, 2056])
    if key == "extrinsics.scanner_axes":
        return st.sampled_from(["x,y,z", "y,-x,z", "-y,x,z", "-x,-y,z", "x,-z,y"])
    if key == "extrinsics.encoder_sense":
        return st.sampled_from([1, -1])
    if ann is bool:
        return st.booleans()
    if ann is int:
        return st.integers(max(default, 0), max(default, 0) + 50)
    if ann is float:  # keys ordered against each other: the lower one below its default, the upper above
        lower = {lo for lo, _ in config_module.ORDERED_KEYS}
        upper = {hi for _, hi in config_module.ORDERED_KEYS}
        lo_f, hi_f = (0.5, 0.99) if key in lower else (1.0, 2.0) if key in upper else (0.5, 2.0)
        return st.floats(lo_f, hi_f).map(lambda f: default * f)
    if ann is str:
        return TEXT
    if typing.get_origin(ann) is list:
        (item,) = typing.get_args(ann)
        lengths = config_module._LIST_LENGTHS.get(key)
        elems = TEXT if item is str else st.floats(-1e3, 1e3)
        if lengths:
            return st.sampled_from(lengths).flatmap(lambda n: st.lists(elems, min_size=n, max_size=n))
        return st.lists(elems, max_size=4)
    raise AssertionError(f"no strategy for {key}: {ann}")


@st.composite
def config_dicts(draw: st.DrawFn) -> tuple[dict[str, Any], dict[str, Any]]:
    """(a random partial parameter dict over every leaf, each drawn with p = 1/2; {dotted key: value}).

    Each drawn key is written nested (``lidar: {features: {voxel: 1}}``) or dotted inside its
    section (``lidar: {features.voxel: 1}``), as ROS 2 parameter files allow both."""
    out: dict[str, Any] = {}
    drawn: dict[str, Any] = {}
    defaults = Config()
    for key, ann in config_module.leaf_fields(Config):
        if not draw(st.booleans()):
            continue
        value = draw(_value(key, ann, config_module.get_key(defaults, key)))
        drawn[key] = value
        section, *inner, leaf = key.split(".")
        node = out.setdefault(section, {})
        if inner and draw(st.booleans()):
            node[".".join([*inner, leaf])] = value
            continue
        for part in inner:
            node = node.setdefault(part, {})
        node[leaf] = value
    return out, drawn


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(config_dicts())
def test_load_dump_roundtrip(tmp_path: Path, drawn: tuple[dict[str, Any], dict[str, Any]]) -> None:
    data, values = drawn
    cfg = config_from_dict(data)
    for key, value in values.items():
        assert config_module.get_key(cfg, key) == value
    path = tmp_path / "cfg.yaml"
    dump_config(cfg, path)
    assert load_config(path) == cfg
    assert config_from_dict(config_to_dict(cfg)) == cfg
    assert config_from_dict({"kls_fusion": {"ros__parameters": data}}) == cfg
    assert config_from_dict(config_module.flat_parameters(cfg)) == cfg  # the ROS 2 parameter names


@pytest.mark.parametrize(
    ("data", "key"),
    [
        ({"imu": {"gyro_noise_densty": 1e-4}}, "imu.gyro_noise_densty"),  # typo
        ({"imuu": {}}, "imuu"),
        ({"extrinsics": {"l_gnss": [0.1, 0.2]}}, "extrinsics.l_gnss"),  # 2-number lever arm
        ({"imu": {"rate_hz": "fast"}}, "imu.rate_hz"),  # wrong type
        ({"solver": {"max_iterations": 2.5}}, "solver.max_iterations"),
        ({"imu": {"estimate_delay": 1}}, "imu.estimate_delay"),
        ({"topics": {"imu": 5}}, "topics.imu"),
        ({"extrinsics": {"l_scanner": [0.0, "a", 0.0]}}, "extrinsics.l_scanner[1]"),
        ({"gnss": {"robust.loss": "l1"}}, "gnss.robust.loss"),
        ({"imu": {"gyro.noise_density": -1.0}}, "imu.gyro.noise_density"),
        ({"imu": {"gyro.noise_density": float("nan")}}, "imu.gyro.noise_density"),
        ({"frame": {"origin_lla": [95.0, 0.0, 0.0]}}, "frame.origin_lla"),
        ({"lidar": 3}, "lidar"),
        ({"gnss": {"correlated.fraction": 1.0}}, "gnss.correlated.fraction"),  # all-bias: no white part
        ({"gnss": {"correlated.time_s": 0.0}}, "gnss.correlated.time_s"),
        ({"lidar": {"workers": 0}}, "lidar.workers"),
    ],
)
def test_errors_name_the_key(data: dict[str, Any], key: str) -> None:
    with pytest.raises(ConfigError) as err:
        config_from_dict(data)
    assert f"'{key}'" in str(err.value)


def test_file_errors(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read config file"):
        load_config(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("kls_fusion: [unclosed")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(bad)
    wrong = tmp_path / "wrong.yaml"
    wrong.write_text("kls_fusion:\n  ros__parameters:\n    extrinsics:\n      l_gnss: [1, 2]\n")
    with pytest.raises(ConfigError, match=r"wrong.yaml.*'extrinsics.l_gnss'"):
        load_config(wrong)
    assert load_config(None) == Config()


def test_replace_validates() -> None:
    cfg = replace(Config(), imu={"delay_s": -0.003})  # a negative delay is allowed
    assert cfg.imu.delay_s == -0.003 and cfg.imu.gyro.noise_density == Config().imu.gyro.noise_density
    with pytest.raises(ConfigError, match="'imu.gyro.noise_density'"):
        replace(Config(), imu={"gyro.noise_density": "x"})


@pytest.mark.parametrize("name", ["vz600i_car.yaml", "vz600i_bike.yaml", "vz600i_backpack.yaml"])
def test_shipped_config_files_load(name: str) -> None:
    path = CONFIG_DIR / name
    if not path.exists():
        pytest.skip(f"{path} not written yet")
    cfg = load_config(path)
    assert len(cfg.extrinsics.l_gnss) == 3
    assert cfg.topics.imu.startswith("/")


def test_a_retired_key_loads_with_a_warning_naming_it() -> None:
    with pytest.warns(UserWarning, match=r"'lidar.range_noise' is not used"):
        cfg = config_from_dict({"lidar": {"range_noise": 0.005, "features.voxel": 0.5}})
    assert cfg.lidar.features.voxel == 0.5 and not hasattr(cfg.lidar, "range_noise")
    with pytest.warns(UserWarning, match=r"'lidar.output_voxel' is not used.*keeps every point"):
        config_from_dict({"lidar": {"output_voxel": 0.05}})
    with pytest.raises(ConfigError, match="'lidar.range_nois'"):  # a typo is still an error
        config_from_dict({"lidar": {"range_nois": 0.005}})


def test_the_cli_prints_a_retired_key_as_one_warning_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from kls_fusion.cli import main

    cfg = tmp_path / "old.yaml"
    cfg.write_text("kls_fusion:\n  ros__parameters:\n    lidar:\n      range_noise: 0.005\n")
    assert main(["process", str(tmp_path / "no_bag"), "--config", str(cfg), "--out", str(tmp_path / "o")]) == 1
    err = " ".join(capsys.readouterr().err.split())  # the messages are wrapped at 100 columns
    assert err.count("kls-fusion: warning: config key 'lidar.range_noise' is not used") == 1
    assert "_build(" not in err and "UserWarning" not in err  # no source line, no category
    assert f"error: bag {tmp_path / 'no_bag'} does not exist" in err and not (tmp_path / "o").exists()


# ------------------------------------------------------------------ files that carry no usable config


@pytest.mark.parametrize("text", ["", "\n# only a comment\n", "kls_fusion:\n  ros__parameters:\n",
                                  "kls_fusion:\n  ros__parameters: {}\n"])
def test_an_empty_config_file_is_refused(tmp_path: Path, text: str) -> None:
    path = tmp_path / "empty.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=r"empty.yaml sets nothing.*vz600i_car.yaml"):
        load_config(path)


@pytest.mark.parametrize("data", [bytes(range(256)), b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR", b"imu:\x00\x01"])
def test_a_binary_config_file_is_a_clear_config_error(tmp_path: Path, data: bytes) -> None:
    path = tmp_path / "cfg.bin"
    path.write_bytes(data)
    with pytest.raises(ConfigError, match=r"cfg.bin (is not a text \(UTF-8\) file|holds NUL bytes)"):
        load_config(path)
    with pytest.raises(ConfigError, match="is a directory"):
        load_config(tmp_path)


def test_missing_sections_with_extrinsics_origin_or_noise_warn_naming_the_assumed_values(tmp_path: Path) -> None:
    path = tmp_path / "partial.yaml"
    path.write_text("kls_fusion:\n  ros__parameters:\n    imu:\n      gyro:\n        noise_density: 2.0e-4\n")
    with pytest.warns(UserWarning) as caught:
        cfg = load_config(path)
    texts = [str(w.message) for w in caught]
    assert any("no extrinsics section: assuming l_gnss [0.0, 0.0, 0.3], l_scanner [0.0, 0.0, 0.1], "
               "boresight_rpy_deg [0.0, 0.0, 0.0]" in t for t in texts), texts
    assert any("no frame section" in t and "first RTK-fixed fix" in t for t in texts)
    assert not any("no imu section" in t for t in texts)
    assert cfg.imu.gyro.noise_density == 2.0e-4 and cfg.extrinsics.l_gnss == [0.0, 0.0, 0.3]


@pytest.mark.parametrize("name", ["vz600i_car.yaml", "vz600i_bike.yaml", "vz600i_backpack.yaml"])
def test_shipped_config_files_load_without_warnings(name: str) -> None:
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        load_config(CONFIG_DIR / name)


@pytest.mark.parametrize(
    "section, values, match",
    [
        ("lidar", {"min_range": 90.0}, r"'lidar.min_range' \(90.0\) must be below 'lidar.max_range' \(80.0\)"),
        ("lidar", {"min_range": 5.0, "max_range": 5.0}, "'lidar.min_range'.*below 'lidar.max_range'"),
        ("lidar", {"features.min_voxel": 2.0}, "'lidar.features.min_voxel'.*at most 'lidar.features.voxel'"),
        ("live", {"alignment.min_s": 40.0}, "'live.alignment.min_s'.*at most 'live.alignment.max_s'"),
        ("gnss", {"fixed.max_sigma_h": 1.0}, "'gnss.fixed.max_sigma_h'.*at most 'gnss.floating.max_sigma_h'"),
        ("solver", {"output_rate_hz": 0.0}, "'solver.output_rate_hz': must be positive"),
        ("solver", {"bias_knot_spacing_s": 0.0}, "'solver.bias_knot_spacing_s': must be positive"),
        ("lidar", {"trajectory_sample_hz": 0.0}, "'lidar.trajectory_sample_hz': must be positive"),
        ("solver", {"max_iterations": 0}, "'solver.max_iterations': must be positive"),
        ("live", {"keyframe_rate_hz": 0.0}, "'live.keyframe_rate_hz': must be positive"),
        ("imu", {"gyro.saturation": 0.0}, "'imu.gyro.saturation': must be positive"),
        ("inputs", {"max_bad_fraction": 1.0}, r"'inputs.max_bad_fraction': must be in \[0, 1\)"),
        ("inputs", {"max_gap.imu_s": -1.0}, "'inputs.max_gap.imu_s': must not be negative"),
        ("frame", {"output_crs": 99999}, "'frame.output_crs': EPSG:99999 is not a coordinate reference system"),
        ("frame", {"output_crs": -25832}, "'frame.output_crs': EPSG code must be positive"),
        ("frame", {"output_crs": 4326}, r"'frame.output_crs': EPSG:4326 \(WGS 84\) is not a projected CRS"),
        ("frame", {"output_crs": 2263}, r"'frame.output_crs': EPSG:2263 .* has axes in US survey foot"),
    ],
)
def test_cross_field_and_range_checks_name_the_keys(tmp_path: Path, section: str, values: dict[str, Any],
                                                    match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        config_from_dict({section: values})
    path = tmp_path / "c.yaml"
    path.write_text(yaml.safe_dump({"kls_fusion": {"ros__parameters": {**_FULL, section: values}}}))
    with pytest.raises(ConfigError, match=f"c.yaml: config key {match}"):
        load_config(path)
    with pytest.raises(ConfigError, match=match):  # replace() validates as loading does
        config_module.replace(Config(), **{section: values})


def test_documented_zero_values_still_load() -> None:
    cfg = config_from_dict({"solver": {"knot_spacing_s": 0.0, "jerk_prior_density": 0.0, "pose_sigma.samples": 0},
                            "imu": {"rate_hz": 0.0}, "frame": {"output_crs": 0}, "lidar": {"matching.radius": 0.0},
                            "inputs": {"max_gap.gnss_s": 0.0, "max_gap.points_s": 0.0},
                            "live": {"publish_rate_hz": 0.0}})
    assert cfg.solver.knot_spacing_s == 0.0 and cfg.inputs.max_gap.gnss_s == 0.0
    assert config_from_dict({"frame": {"output_crs": 25832}}).frame.output_crs == 25832


_FULL = {"extrinsics": {"l_gnss": [0.0, 0.0, 0.3]}, "frame": {"origin_lla": []},
         "imu": {"gyro.noise_density": 1.0e-4}}


def test_the_cli_refuses_a_bad_crs_before_reading_the_bag(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from kls_fusion.cli import main

    cfg = tmp_path / "crs.yaml"
    body = {**_FULL, "frame": {"output_crs": 99999}}
    cfg.write_text(yaml.safe_dump({"kls_fusion": {"ros__parameters": body}}))
    assert main(["process", str(tmp_path / "no_bag"), "--config", str(cfg), "--out", str(tmp_path / "o")]) == 1
    err = " ".join(capsys.readouterr().err.split())
    assert "error:" in err and "'frame.output_crs': EPSG:99999" in err and "Traceback" not in err
    assert not (tmp_path / "o").exists()
