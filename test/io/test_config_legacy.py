"""Files in the flat layout of earlier versions (``lidar.feature_voxel``) load into the sections.

(config-rename: skip -- this module keeps the old key names on purpose.)
"""
from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

import pytest
import yaml

from kls_fusion import config as config_module
from kls_fusion.config import LEGACY_KEYS, Config, config_from_dict, get_key, leaf_fields, load_config, replace
from kls_fusion.errors import ConfigError

DATA = Path(__file__).resolve().parent / "data"
CONFIG_DIR = Path(__file__).resolve().parents[2] / "config"


def _flat_params(path: Path) -> dict[str, Any]:
    params: dict[str, Any] = yaml.safe_load(path.read_text())["kls_fusion"]["ros__parameters"]
    return params


def _load_recording(path: Path) -> tuple[Config, list[str]]:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        cfg = load_config(path)
    return cfg, [str(w.message) for w in caught]


# keys that came after the flat layout (the fixture is that layout, so it cannot hold them)
_NEWER = {"solver.observable_min_datum_correlation", "extrinsics.scanner_axes", "extrinsics.axis_tilt_deg",
          "extrinsics.encoder_sense", "frame.trajectory_frame", "extrinsics.axis_tilt_sigma_deg",
          "extrinsics.estimate_axis_tilt", "lidar.adjustment.correlation_inflation"}
_NEWER_SECTIONS = ("ros.", "control.", "standstill.")


def _layout_leaves() -> set[str]:
    return {key for key, _ in leaf_fields(Config) if key not in _NEWER and not key.startswith(_NEWER_SECTIONS)}


def test_the_fixture_holds_every_key_of_the_flat_layout() -> None:
    flat = {f"{s}.{k}" for s, values in _flat_params(DATA / "flat_all_keys.yaml").items() for k in values}
    unchanged = _layout_leaves() - set(LEGACY_KEYS.values())
    assert flat == set(LEGACY_KEYS) | unchanged
    assert len(flat) == len(_layout_leaves())  # one old key per leaf, none lost


def test_every_flat_key_lands_at_its_new_place_with_one_warning_naming_it() -> None:
    params = _flat_params(DATA / "flat_all_keys.yaml")
    cfg, messages = _load_recording(DATA / "flat_all_keys.yaml")
    defaults = Config()
    for section, values in params.items():
        for name, value in values.items():
            old = f"{section}.{name}"
            new = LEGACY_KEYS.get(old, old)
            assert get_key(cfg, new) == value, old
            assert get_key(defaults, new) != value, f"{old}: the fixture must differ from the default"
    for old, new in LEGACY_KEYS.items():
        assert messages.count(f"config key '{old}' is now '{new}'") == 1
    assert len(messages) == len(LEGACY_KEYS)  # nothing else (all sections present, no retired keys)


@pytest.mark.parametrize("name", ["vz600i_car", "vz600i_bike", "vz600i_backpack"])
def test_the_shipped_configs_in_their_flat_form_equal_the_nested_ones(name: str) -> None:
    flat, messages = _load_recording(DATA / f"flat_{name}.yaml")
    nested, nested_messages = _load_recording(CONFIG_DIR / f"{name}.yaml")
    assert flat == nested
    assert messages and all("is now" in m for m in messages) and nested_messages == []


def test_dotted_ros_parameter_names_and_flat_names_mix() -> None:
    # what a node gets from --params-file: dotted names, some of them flat ones of earlier versions
    with pytest.warns(UserWarning, match=r"config key 'lidar.feature_voxel' is now 'lidar.features.voxel'"):
        cfg = config_from_dict({"lidar.feature_voxel": 0.5, "lidar.matching.max_distance": 0.2,
                                "live.nhc.enabled": True, "imu": {"gyro.noise_density": 2e-4}})
    assert cfg.lidar.features.voxel == 0.5 and cfg.lidar.matching.max_distance == 0.2
    assert cfg.live.nhc.enabled and cfg.imu.gyro.noise_density == 2e-4


@pytest.mark.parametrize(
    ("data", "match"),
    [
        ({"lidar": {"feature_voxel": 0.5, "features": {"voxel": 0.6}}},
         r"'lidar.feature_voxel' and its new name 'lidar.features.voxel' are both given"),
        ({"lidar": {"features": {"voxel": 0.5}, "features.voxel": 0.6}}, r"'lidar.features.voxel' is given twice"),
        ({"lidar": {"features": 2, "feature_voxel": 0.5}}, r"'lidar.features': expected a mapping"),
        ({"lidar": {"feature_voxel": -1.0}}, r"'lidar.features.voxel': must be positive"),  # checks on the new key
        ({"lidar": {"features": {"voxl": 1.0}}}, r"unknown config key 'lidar.features.voxl' \(known in this"),
        ({"solver": {"kf_gate_chi2": "x"}}, r"'solver.kalman.gate_chi2': expected a number"),
        ({"gnss": {"fixed_max_sigma_h": 0.9}}, r"'gnss.fixed.max_sigma_h'.*at most 'gnss.floating.max_sigma_h'"),
    ],
)
def test_errors_name_the_full_dotted_key(data: dict[str, Any], match: str) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(ConfigError, match=match):
            config_from_dict(data)


def test_replace_takes_only_the_new_names() -> None:
    with pytest.raises(ConfigError, match=r"unknown config key 'lidar.feature_voxel': it is now 'lidar.features.voxel'"):
        replace(Config(), lidar={"feature_voxel": 0.5})
    cfg = replace(Config(), lidar={"features.voxel": 0.5, "matching": {"radius": 2.0}})
    assert cfg.lidar.features.voxel == 0.5 and cfg.lidar.matching.radius == 2.0
    assert cfg.lidar.features.min_points == Config().lidar.features.min_points  # the rest kept


def test_the_legacy_map_points_at_leaves() -> None:
    leaves = {key for key, _ in leaf_fields(Config)}
    assert set(LEGACY_KEYS.values()) <= leaves
    assert not set(LEGACY_KEYS) & leaves  # an old name is never a new one (the rename script is idempotent)
    assert not set(config_module.RETIRED_KEYS) & (leaves | set(LEGACY_KEYS))


def test_launch_parameters_of_a_flat_file_carry_the_nested_names() -> None:
    from kls_fusion.io.node_params import ros_parameters

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        flat = ros_parameters(DATA / "flat_vz600i_car.yaml")
    nested = ros_parameters(CONFIG_DIR / "vz600i_car.yaml")
    assert flat == nested
    assert flat["live.nhc.point_base"] == [0.6, 0.0, -1.75] and "live.nhc_point_base" not in flat
    assert set(flat) <= {key for key, _ in leaf_fields(Config)}


class _Param:
    def __init__(self, value: Any) -> None:
        self.value = value


class _Type:
    """An rclpy parameter type: declared without a value (uninitialized)."""


class _FakeNode:
    """The part of rclpy.node.Node that declare_config uses; overrides as from --params-file."""

    def __init__(self, overrides: dict[str, Any]) -> None:
        self._parameter_overrides = {k: _Param(v) for k, v in overrides.items()}
        self.declared: dict[str, Any] = {}

    def declare_parameter(self, name: str, value: Any, descriptor: Any = None) -> None:
        assert name not in self.declared
        self.declared[name] = self._parameter_overrides[name].value if name in self._parameter_overrides else value

    def get_parameter(self, name: str) -> _Param:
        if isinstance(self.declared[name], _Type):
            raise KeyError(name)  # rclpy: ParameterUninitializedException
        return _Param(self.declared[name])


def test_node_parameters_take_nested_names_and_flat_overrides(monkeypatch: pytest.MonkeyPatch) -> None:
    import sys
    import types

    fake = {"rcl_interfaces": types.ModuleType("rcl_interfaces"), "rcl_interfaces.msg": types.ModuleType("m"),
            "rclpy": types.ModuleType("rclpy"), "rclpy.exceptions": types.ModuleType("e"),
            "rclpy.parameter": types.ModuleType("p")}
    for cls in ("ParameterDescriptor", "FloatingPointRange", "IntegerRange"):
        setattr(fake["rcl_interfaces.msg"], cls, types.SimpleNamespace)
    fake["rclpy.exceptions"].ParameterUninitializedException = KeyError  # type: ignore[attr-defined]
    fake["rclpy.exceptions"].InvalidParameterTypeException = TypeError  # type: ignore[attr-defined]
    fake["rclpy.parameter"].Parameter = types.SimpleNamespace(Type=types.SimpleNamespace(  # type: ignore[attr-defined]
        DOUBLE_ARRAY=_Type(), INTEGER_ARRAY=_Type(), STRING_ARRAY=_Type(), BOOL_ARRAY=_Type()))
    for name, module in fake.items():
        monkeypatch.setitem(sys.modules, name, module)
    from kls_fusion.transport.rclpy_transport import declare_config

    node = _FakeNode({"lidar.features.voxel": 0.5, "lidar.match_max_distance": 0.2, "solver.kf_gate_chi2": 20.0,
                      "solver.kalman.gate_chi2": 25.0})
    with pytest.warns(UserWarning, match=r"'lidar.match_max_distance' is now 'lidar.matching.max_distance'"):
        cfg = declare_config(node, Config())
    assert "lidar.features.voxel" in node.declared and "lidar.feature_voxel" not in node.declared
    assert set(node.declared) == {key for key, _ in leaf_fields(Config)}
    assert cfg.lidar.features.voxel == 0.5 and cfg.lidar.matching.max_distance == 0.2
    assert cfg.solver.kalman.gate_chi2 == 25.0  # the new name wins over the flat one
