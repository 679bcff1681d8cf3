"""ROS 2 parameter files without ROS: node-name keys, wildcards, dotted names, reserved keys.

A ROS 2 params file maps node names to ``ros__parameters``: ``kls_fusion:``, ``/kls_fusion:``,
``/ns/kls_fusion:``, ``/**:`` (every node), ``/**/kls_fusion:``, ``/ns/*:``.  rcl applies
every entry whose name matches the node's fully qualified name, in file order (a later one
overrides an earlier one key by key).  Parameter names may be nested mappings or dotted
(``live: {lag_s: 3.0}`` and ``live.lag_s: 3.0`` are the same parameter).  Keys ROS itself
owns (``use_sim_time``, ``qos_overrides.<topic>.<kind>.<policy>``, ...) are not project
configuration: :func:`node_parameters` returns them apart.
"""
from __future__ import annotations

import re
from typing import Any

from kls_fusion.errors import ConfigError

PARAMS_KEY = "ros__parameters"
NODE_NAMES = ("kls_fusion", "kls_recorder")  # the nodes that read the project configuration
RESERVED = ("use_sim_time", "qos_overrides", "start_type_description_service", "start_parameter_services",
            "start_parameter_event_publisher")


def is_params_file(data: Any) -> bool:
    """True when ``data`` (parsed YAML) is in the node-name -> ros__parameters layout."""
    return isinstance(data, dict) and any(isinstance(v, dict) and PARAMS_KEY in v for v in data.values())


def _pattern(key: str) -> re.Pattern[str]:
    name = key if key.startswith("/") else "/" + key
    out = ""
    for part in re.split(r"(\*\*|\*)", name):
        out += ".*" if part == "**" else "[^/]*" if part == "*" else re.escape(part)
    return re.compile(out.replace("/.*", "(/.*)?", 1) if name.startswith("/**") else out)


def matches(key: str, node_fqn: str) -> bool:
    """Does the params-file key ``key`` apply to the node ``node_fqn`` ('/ns/name')?"""
    return _pattern(key).fullmatch(node_fqn) is not None


def flatten(params: Any, prefix: str = "") -> dict[str, Any]:
    """{'a.b': value} from nested and dotted parameter mappings."""
    if not isinstance(params, dict):
        raise ConfigError(f"config key '{prefix.rstrip('.') or PARAMS_KEY}': expected a mapping, got {params!r}")
    out: dict[str, Any] = {}
    for k, v in params.items():
        name = f"{prefix}{k}"
        items = flatten(v, name + ".") if isinstance(v, dict) and v else {name: v}
        for key, value in items.items():
            if key in out:  # nested and dotted forms of one key in one mapping
                raise ConfigError(f"config key '{key}' is given twice")
            out[key] = value
    return out


def unflatten(flat: dict[str, Any]) -> dict[str, Any]:
    """Nested sections from dotted names ('live.lag_s' -> {'live': {'lag_s': ...}})."""
    out: dict[str, Any] = {}
    for key, value in flat.items():
        parts = key.split(".")
        node = out
        for p in parts[:-1]:
            nxt = node.setdefault(p, {})
            if not isinstance(nxt, dict):
                raise ConfigError(f"config key '{key}': '{p}' is also set as a value")
            node = nxt
        if value == {} and isinstance(node.get(parts[-1]), dict):
            continue  # an empty section beside dotted keys of it
        node[parts[-1]] = value
    return out


def split_reserved(flat: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """(project parameters, ROS-reserved parameters) of a flat mapping."""
    own: dict[str, Any] = {}
    ros: dict[str, Any] = {}
    for k, v in flat.items():
        (ros if k.split(".", 1)[0] in RESERVED else own)[k] = v
    return own, ros


def node_parameters(data: Any, node_fqn: str | None = None) -> tuple[dict[str, Any], dict[str, Any]]:
    """(nested project parameters, flat reserved parameters) for one node from a parsed YAML.

    ``data``: a params file (node-name keys) or a bare parameter mapping.  ``node_fqn``:
    the node's fully qualified name; None = any of :data:`NODE_NAMES` in any namespace (the
    CLI, which reads the file the nodes get).  ConfigError when no entry applies.
    """
    if data is None:
        return {}, {}
    if not is_params_file(data):
        if isinstance(data, dict) and any(isinstance(k, str) and k.startswith("/") for k in data):
            first = next(k for k in data if isinstance(k, str) and k.startswith("/"))
            raise ConfigError(f"config key '{first}': a node-name entry needs '{PARAMS_KEY}:' under it")
        own, ros = split_reserved(flatten(data))
        return unflatten(own), ros
    merged: dict[str, Any] = {}
    used = []
    for key, entry in data.items():
        key = str(key)
        if node_fqn is None:
            last = key.rstrip("/").rsplit("/", 1)[-1]
            hit = last in ("*", "**") or last in NODE_NAMES
        else:
            hit = matches(key, node_fqn)
        if not hit:
            continue
        if not isinstance(entry, dict) or PARAMS_KEY not in entry:
            raise ConfigError(f"config key '{key}': expected '{PARAMS_KEY}' under it")
        used.append(key)
        merged.update(flatten(entry[PARAMS_KEY] or {}))
    if not used:
        want = node_fqn or " or ".join(NODE_NAMES)
        raise ConfigError(f"the parameter file has no entry for {want} (its keys: "
                          f"{', '.join(map(str, data))}); use '{NODE_NAMES[0]}:', '/**:' or '/<namespace>/<node>:'")
    own, ros = split_reserved(merged)
    return unflatten(own), ros
