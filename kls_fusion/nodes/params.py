"""ROS parameters from the project's parameter YAML, without ROS (used by the launch file).

ROS 2 flattens nested parameter dicts to dotted names (``live.lag_s``); the nodes declare
exactly those names (:func:`kls_fusion.transport.rclpy_transport.declare_config`).
Empty lists carry no type in a parameter override and are left out (the node declares
them typed, with the default).
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

from kls_fusion.config import PARAMS_KEY, ROOT_KEY, config_to_dict, load_config


def ros_parameters(config_path: str | Path | None) -> dict[str, Any]:
    """{'section.field': value} of the validated config (defaults where the file is silent)."""
    cfg = load_config(config_path if config_path else None)
    nested = config_to_dict(cfg)[ROOT_KEY][PARAMS_KEY]
    flat: dict[str, Any] = {}
    for section, fields in nested.items():
        for name, value in fields.items():
            if isinstance(value, list) and not value:
                continue
            flat[f"{section}.{name}"] = value
    return flat
