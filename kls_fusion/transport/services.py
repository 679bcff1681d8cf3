"""Service and extra message definitions the nodes need beyond the Jazzy typestore.

``std_srvs/srv/Trigger`` (``~/reset``), ``robot_localization/srv/SetDatum`` with
``geographic_msgs/GeoPose`` (``~/set_datum``, the request robot_localization's navsat
transform takes).  Registered once into the rosbags typestore (memory and DDS transports);
under rclpy the generated classes of those packages are used.  A service ``pkg/srv/Name``
has the message types ``pkg/srv/Name_Request`` and ``pkg/srv/Name_Response``.
"""
from __future__ import annotations

from typing import Any

TRIGGER = "std_srvs/srv/Trigger"
SET_DATUM = "robot_localization/srv/SetDatum"

_DEFS = {
    "geographic_msgs/msg/GeoPoint": "float64 latitude\nfloat64 longitude\nfloat64 altitude",
    "geographic_msgs/msg/GeoPose": "geographic_msgs/GeoPoint position\ngeometry_msgs/Quaternion orientation",
    "std_srvs/srv/Trigger_Request": "",
    "std_srvs/srv/Trigger_Response": "bool success\nstring message",
    "robot_localization/srv/SetDatum_Request": "geographic_msgs/GeoPose geo_pose",
    "robot_localization/srv/SetDatum_Response": "",
}


def register_service_types(ts: Any) -> Any:
    """Add the definitions above to the rosbags typestore ``ts`` (idempotent); returns ``ts``."""
    from rosbags.typesys import get_types_from_msg

    missing = {k: v for k, v in _DEFS.items() if k not in ts.fielddefs}
    if not missing:
        return ts
    typs: dict[str, Any] = {}
    for name, text in missing.items():
        (defs,) = get_types_from_msg(text, name).values()
        typs[name] = defs
    ts.register(typs)
    return ts


def default_message(ts: Any, msgtype: str) -> Any:
    """A rosbags message of ``msgtype`` with every field zero / empty (like a generated class's defaults)."""
    import numpy as np

    _consts, fields = ts.fielddefs[msgtype]
    kwargs: dict[str, Any] = {}
    for name, (kind, detail) in fields:
        kind = int(kind)
        if kind == 1:
            base = detail[0]
            kwargs[name] = "" if base in ("string", "wstring") else False if base == "bool" else \
                0.0 if base.startswith("float") else 0
        elif kind == 2:
            kwargs[name] = default_message(ts, detail)
        elif kind == 3:
            sub, n = detail
            kwargs[name] = np.zeros(n) if int(sub[0]) == 1 else [default_message(ts, sub[1]) for _ in range(n)]
        else:
            sub, _bound = detail
            kwargs[name] = np.zeros(0) if int(sub[0]) == 1 and sub[1][0] not in ("string", "wstring") else []
    return ts.types[msgtype](**kwargs)
