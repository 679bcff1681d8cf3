"""ROS parameters from the project's parameter YAML, without ROS (used by the launch file).

ROS 2 flattens nested parameter dicts to dotted names (``live.lag_s``,
``lidar.features.voxel``); the nodes declare exactly those names
(:func:`kls_fusion.transport.rclpy_transport.declare_config`).  A file with the flat keys of
earlier versions is loaded (and its keys moved to their places) before flattening.
Empty lists carry no type in a parameter override and are left out (the node declares
them typed, with the default).
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

from kls_fusion.config import flat_parameters, load_config


def ros_parameters(config_path: str | Path | None) -> dict[str, Any]:
    """{'section.field': value} (``lidar.features.voxel``) of the validated config (defaults where
    the file is silent)."""
    cfg = load_config(config_path if config_path else None)
    return {name: value for name, value in flat_parameters(cfg).items() if not (isinstance(value, list) and not value)}
