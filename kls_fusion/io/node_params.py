"""ROS parameters from the project's parameter YAML, without ROS (used by the launch file).

ROS 2 flattens nested parameter dicts to dotted names (``live.lag_s``); the nodes declare
exactly those names (:func:`kls_fusion.transport.rclpy_transport.declare_config`).
Empty lists carry no type in a parameter override and are left out (the node declares
them typed, with the default).  :func:`parameter_docs` gives every parameter's descriptor
(description and unit from the config documentation, range from its checks, read-only
unless the node applies a change at run time: :data:`RUNTIME_KEYS`).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from kls_fusion.config import Config, flat_parameters, load_config


def ros_parameters(config_path: str | Path | None) -> dict[str, Any]:
    """{'section.field': value} of the validated config (defaults where the file is silent), plus the
    ROS-reserved parameters the file sets (``use_sim_time``, ``qos_overrides.*``) unchanged."""
    cfg = load_config(config_path if config_path else None)
    # nested sections flattened to dotted names (lidar.features.voxel); empty lists carry no type
    flat = {name: value for name, value in flat_parameters(cfg).items() if not (isinstance(value, list) and not value)}
    if config_path:
        import yaml

        from kls_fusion.io.ros_params import node_parameters

        flat.update(node_parameters(yaml.safe_load(Path(config_path).read_text()))[1])
    return flat


def qos_overrides_of(config_path: str | Path | None, node_fqn: str | None = None) -> dict[str, Any]:
    """{'/topic.subscription.depth': 2000, ...}: the params file's ``qos_overrides.*`` for the node."""
    if not config_path:
        return {}
    import yaml

    from kls_fusion.io.ros_params import node_parameters

    reserved = node_parameters(yaml.safe_load(Path(config_path).read_text()), node_fqn)[1]
    return {k.split(".", 1)[1]: v for k, v in reserved.items() if k.startswith("qos_overrides.")}


# parameters the running fusion node takes without a restart (its own output pacing); every
# other key configures the engine or a subscription when the node starts: read-only
RUNTIME_KEYS = frozenset({"live.publish_rate_hz", "live.path.decimation", "live.diagnostics_rate_hz",
                          "ros.publish_tf"})

_UNITS = (("_mps", "m/s"), ("_hz", "Hz"), ("_deg", "deg"), ("_ppm", "ppm"), ("_mb", "MB"), ("_ms", "ms"),
          ("_s", "s"), ("_m", "m"))


@dataclass(frozen=True)
class ParamDoc:
    """What a parameter descriptor says: description (with the unit), unit, range, read-only."""

    name: str
    description: str
    unit: str
    low: float | None
    high: float | None
    read_only: bool
    choices: tuple[str, ...] = ()


def _field_comments(cls: type) -> dict[str, str]:
    """field -> its trailing '# comment' in the dataclass source."""
    import inspect
    import re

    try:
        src = inspect.getsource(cls)
    except (OSError, TypeError):
        return {}
    out = {}
    for m in re.finditer(r"^\s+(\w+): [^=\n]+=[^#\n]*#\s*(.+)$", src, re.M):
        out[m.group(1)] = m.group(2).strip()
    return out


def _docstring_sentence(doc: str, name: str) -> str:
    """The sentence of a section docstring that mentions ``name``, or ''."""
    import re

    text = " ".join(doc.split())
    for sentence in re.split(r"(?<=[.;])\s+", text):
        if re.search(rf"\b{re.escape(name)}\b", sentence):
            return sentence.strip()
    return ""


def parameter_docs(cfg: Config | None = None) -> dict[str, ParamDoc]:
    """'section.field' -> :class:`ParamDoc` from the config documentation and its checks."""
    import dataclasses

    from kls_fusion import config as C

    cfg = cfg or Config()
    out: dict[str, ParamDoc] = {}

    def walk(section: object, prefix: str) -> None:
        cls = type(section)
        comments = _field_comments(cls)
        head = (cls.__doc__ or "").strip().splitlines()[0] if cls.__doc__ else prefix
        for f in dataclasses.fields(section):  # type: ignore[arg-type]
            key = f"{prefix}.{f.name}"
            value = getattr(section, f.name)
            if dataclasses.is_dataclass(value):  # a subsection: lidar.features.*
                walk(value, key)
                continue
            unit = next((u for suffix, u in _UNITS if f.name.endswith(suffix)), "")
            low = high = None
            if key in C._POSITIVE or key.endswith(C._NON_NEGATIVE_SUFFIXES) or key in C._NON_NEGATIVE:
                low = 0.0
            if key in C._UNIT_INTERVAL:
                low, high = 0.0, 1.0
            if key == "imu.delay_s":
                low = None
            text = comments.get(f.name) or _docstring_sentence(cls.__doc__ or "", f.name) or head
            desc = f"{key}: {text}" + (f" [{unit}]" if unit and f"[{unit}]" not in text else "")
            if key in C._POSITIVE:
                desc += " (> 0)"
            out[key] = ParamDoc(key, desc, unit, low, high, key not in RUNTIME_KEYS, tuple(C._CHOICES.get(key, ())))

    for sec in dataclasses.fields(cfg):
        walk(getattr(cfg, sec.name), sec.name)
    return out
