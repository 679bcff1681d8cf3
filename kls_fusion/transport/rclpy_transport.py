"""The transport on rclpy -- the only module that imports rclpy (lazily, inside the class).

Sensor topics get ROS's sensor-data QoS (best effort); outputs are reliable, /tf too.
Raw subscriptions use ``create_subscription(..., raw=True)`` (serialized bytes, no
deserialization), raw publishing passes bytes to ``Publisher.publish`` (rclpy accepts
serialized messages).  Time is the node clock, so ``use_sim_time`` and bag replays work.
The configuration is declared as typed ROS parameters (``section.field``, defaults from
the dataclasses, descriptors from the config documentation), so the same YAML works with
``--ros-args --params-file``; ``on_set`` registers the node's handler for the runtime keys.
Subscriptions accept ``qos_overrides./topic.subscription.*`` (rclpy's QoS overriding
options: depth, history, reliability, durability); relative names resolve in the node's
namespace (rclpy), services are rclpy services.
"""
from __future__ import annotations

import typing
from collections.abc import Callable
from typing import Any

from kls_fusion.config import Config, config_from_dict
from kls_fusion.transport.base import (
    DEFAULT_QOS,
    SENSOR_QOS,
    Publisher,
    QosProfile,
    Service,
    Subscription,
    Timer,
    Transport,
)


def _qos(qos: QosProfile) -> Any:
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=max(int(qos.depth), 1),
        reliability=ReliabilityPolicy.RELIABLE if qos.reliability == "reliable" else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if qos.durability == "transient_local"
        else DurabilityPolicy.VOLATILE,
    )


class _Pub(Publisher):
    def __init__(self, pub: Any, topic: str, msgtype: str) -> None:
        self._pub = pub
        self.topic = topic
        self.msgtype = msgtype

    def publish(self, msg: Any) -> None:
        self._pub.publish(msg)

    def publish_raw(self, data: bytes | memoryview) -> None:
        self._pub.publish(bytes(data))


class _Sub(Subscription):
    def __init__(self, node: Any, sub: Any, topic: str, msgtype: str) -> None:
        self._node = node
        self._sub = sub
        self.topic = topic
        self.msgtype = msgtype

    def close(self) -> None:
        self._node.destroy_subscription(self._sub)


class _Service(Service):
    def __init__(self, node: Any, srv: Any, name: str, srvtype: str) -> None:
        self._node = node
        self._srv = srv
        self.name = name
        self.srvtype = srvtype

    def close(self) -> None:
        self._node.destroy_service(self._srv)


class _Timer(Timer):
    def __init__(self, timer: Any) -> None:
        self._timer = timer

    def cancel(self) -> None:
        self._timer.cancel()


def _descriptor(node: Any, name: str, doc: Any, ptype: Any = None) -> Any:
    from rcl_interfaces.msg import ParameterDescriptor

    desc = ParameterDescriptor(name=name, description=doc.description if doc else f"kls_fusion config {name}",
                               read_only=bool(doc.read_only) if doc else True)
    if ptype is not None:
        desc.type = int(ptype)
    if doc is not None and doc.choices:
        desc.additional_constraints = "one of: " + ", ".join(doc.choices)
    return desc


def _with_range(desc: Any, doc: Any, value: Any) -> Any:
    from rcl_interfaces.msg import FloatingPointRange, IntegerRange

    if doc is None or doc.low is None or isinstance(value, bool):
        return desc
    if isinstance(value, float):
        desc.floating_point_range = [FloatingPointRange(from_value=float(doc.low),
                                                        to_value=float(doc.high if doc.high is not None else 1e308))]
    elif isinstance(value, int):
        desc.integer_range = [IntegerRange(from_value=int(doc.low), to_value=int(doc.high or 2**62), step=0)]
    return desc


def declare_config(node: Any, cfg: Config) -> Config:
    """Declare every config field as a typed parameter ``section.field`` and read them back.

    Descriptors from :func:`kls_fusion.io.node_params.parameter_docs` (description with the
    unit, range, read-only unless a runtime key).  A value of the wrong type in the params
    file is a ConfigError naming the parameter (an integer where a double is declared: write
    ``5.0``).
    """
    from rclpy.exceptions import InvalidParameterTypeException, ParameterUninitializedException
    from rclpy.parameter import Parameter

    from kls_fusion.config import LEGACY_KEYS, get_key, leaf_fields
    from kls_fusion.errors import ConfigError
    from kls_fusion.io.node_params import parameter_docs

    docs = parameter_docs(cfg)
    data: dict[str, Any] = {}
    overrides = getattr(node, "_parameter_overrides", {})  # --params-file / -p values, declared or not
    for name, ann in leaf_fields(type(cfg)):
        value = get_key(cfg, name)
        doc = docs.get(name)
        try:
            if isinstance(value, list) and not value:
                # an empty default has no type: declare it typed (and uninitialized)
                item = typing.get_args(ann)[0]
                ptype = {float: Parameter.Type.DOUBLE_ARRAY, int: Parameter.Type.INTEGER_ARRAY,
                         str: Parameter.Type.STRING_ARRAY, bool: Parameter.Type.BOOL_ARRAY}[item]
                node.declare_parameter(name, ptype, _descriptor(node, name, doc))
            else:
                node.declare_parameter(name, value, _with_range(_descriptor(node, name, doc), doc, value))
        except InvalidParameterTypeException as exc:
            raise ConfigError(f"parameter '{name}' of node {node.get_fully_qualified_name()}: {exc}; "
                              f"the default is {value!r} ({type(value).__name__})") from None
        try:
            got = node.get_parameter(name).value
        except ParameterUninitializedException:
            got = value
        if isinstance(got, (list, tuple)) or type(got).__name__ == "array":
            got = list(got)
        data[name] = got
    for old, new in LEGACY_KEYS.items():  # overrides under the flat names of earlier versions, with a warning
        if old in overrides and new not in overrides:
            data.pop(new, None)
            data[old] = overrides[old].value
    return config_from_dict(data)


class RclpyTransport(Transport):
    """The transport inside an rclpy node named ``node_name`` (creates the node)."""

    def __init__(self, node_name: str, *, args: list[str] | None = None) -> None:
        import rclpy
        from rclpy.node import Node

        from msg_adapters.typesys import rclpy_types

        if not rclpy.ok():
            rclpy.init(args=args)
        self._rclpy = rclpy
        self.node = Node(node_name)
        self.types = rclpy_types()
        self.namespace = self.node.get_namespace()
        self.node_name = self.node.get_name()

    def create_publisher(self, topic: str, msgtype: str, qos: QosProfile = DEFAULT_QOS) -> Publisher:
        return _Pub(self.node.create_publisher(self.types[msgtype], topic, _qos(qos)), topic, msgtype)

    def create_subscription(self, topic: str, msgtype: str, callback: Callable[[Any], None],
                            qos: QosProfile = SENSOR_QOS, raw: bool = False) -> Subscription:
        from rclpy.qos_overriding_options import QoSOverridingOptions

        sub = self.node.create_subscription(self.types[msgtype], topic, callback, _qos(qos), raw=raw,
                                            qos_overriding_options=QoSOverridingOptions.with_default_policies())
        return _Sub(self.node, sub, topic, msgtype)

    def create_service(self, name: str, srvtype: str, callback: Callable[[Any, Any], Any]) -> Service:
        srv = self.node.create_service(self.types[srvtype], name, callback)
        return _Service(self.node, srv, name, srvtype)

    def offered_qos(self, topic: str) -> list[QosProfile]:
        from rclpy.qos import DurabilityPolicy, ReliabilityPolicy

        out = []
        for info in self.node.get_publishers_info_by_topic(topic):
            q = info.qos_profile
            out.append(QosProfile("reliable" if q.reliability == ReliabilityPolicy.RELIABLE else "best_effort",
                                  int(q.depth or 1),
                                  "transient_local" if q.durability == DurabilityPolicy.TRANSIENT_LOCAL
                                  else "volatile"))
        return out

    def on_set(self, handler: Callable[[str, Any], str | None]) -> None:
        """``handler(name, value)`` for every parameter set at run time: None accepts, a text refuses."""
        from rcl_interfaces.msg import SetParametersResult

        def _cb(params: list[Any]) -> Any:
            for prm in params:
                why = handler(prm.name, prm.value)
                if why:
                    return SetParametersResult(successful=False, reason=why)
            return SetParametersResult(successful=True)

        self.node.add_on_set_parameters_callback(_cb)

    def now_ns(self) -> int:
        return int(self.node.get_clock().now().nanoseconds)

    def create_timer(self, period_s: float, callback: Callable[[], None]) -> Timer:
        return _Timer(self.node.create_timer(period_s, callback))

    def spin_once(self, timeout_s: float = 0.1) -> None:
        self._rclpy.spin_once(self.node, timeout_sec=timeout_s)

    def spin(self, until: Callable[[], bool] | None = None) -> None:
        if until is None:
            self._rclpy.spin(self.node)
        else:
            super().spin(until)

    def ok(self) -> bool:
        return bool(self._rclpy.ok())

    def shutdown(self) -> None:
        try:
            self.node.destroy_node()
        finally:
            self._rclpy.try_shutdown()

    def config(self, default: Config) -> Config:
        return declare_config(self.node, default)

    def log(self, level: str, text: str) -> None:
        logger = self.node.get_logger()
        {"debug": logger.debug, "info": logger.info, "warn": logger.warning, "error": logger.error}.get(
            level, logger.info)(text)
