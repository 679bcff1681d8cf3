"""The transport on rclpy -- the only module that imports rclpy (lazily, inside the class).

Sensor topics get ROS's sensor-data QoS (best effort); outputs are reliable, /tf too.
Raw subscriptions use ``create_subscription(..., raw=True)`` (serialized bytes, no
deserialization), raw publishing passes bytes to ``Publisher.publish`` (rclpy accepts
serialized messages).  Time is the node clock, so ``use_sim_time`` and bag replays work.
The configuration is declared as typed ROS parameters (``section.field``, defaults from
the dataclasses), so the same YAML works with ``--ros-args --params-file``.
"""
from __future__ import annotations

import typing
from collections.abc import Callable
from typing import Any

from kls_fusion.config import LEGACY_KEYS, Config, config_from_dict, get_key, leaf_fields
from kls_fusion.transport.base import DEFAULT_QOS, SENSOR_QOS, Publisher, QosProfile, Subscription, Timer, Transport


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


class _Timer(Timer):
    def __init__(self, timer: Any) -> None:
        self._timer = timer

    def cancel(self) -> None:
        self._timer.cancel()


def declare_config(node: Any, cfg: Config) -> Config:
    """Declare every config field as a typed parameter ``section.field`` (``lidar.features.voxel``)
    and read them back.  Overrides under the flat names of earlier versions (:data:`kls_fusion.config.LEGACY_KEYS`)
    are taken, with a warning, where the new name is not given."""
    from rcl_interfaces.msg import ParameterDescriptor
    from rclpy.exceptions import ParameterUninitializedException
    from rclpy.parameter import Parameter

    data: dict[str, Any] = {}
    overrides = getattr(node, "_parameter_overrides", {})  # --params-file / -p values, declared or not
    for name, ann in leaf_fields(type(cfg)):
        value = get_key(cfg, name)
        if isinstance(value, list) and not value:
            # an empty default has no type: declare it typed (and uninitialized)
            item = typing.get_args(ann)[0]
            ptype = {float: Parameter.Type.DOUBLE_ARRAY, int: Parameter.Type.INTEGER_ARRAY,
                     str: Parameter.Type.STRING_ARRAY, bool: Parameter.Type.BOOL_ARRAY}[item]
            node.declare_parameter(name, ptype, ParameterDescriptor(description=f"kls_fusion config {name}"))
        else:
            # dynamic typing: a YAML '5' for a float field must not be a type error here;
            # config_from_dict below checks the types and names the key
            desc = ParameterDescriptor(description=f"kls_fusion config {name}", dynamic_typing=True)
            node.declare_parameter(name, value, desc)
        try:
            got = node.get_parameter(name).value
        except ParameterUninitializedException:
            got = value
        if isinstance(got, (list, tuple)) or type(got).__name__ == "array":
            got = list(got)
        data[name] = got
    for old, new in LEGACY_KEYS.items():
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

    def create_publisher(self, topic: str, msgtype: str, qos: QosProfile = DEFAULT_QOS) -> Publisher:
        return _Pub(self.node.create_publisher(self.types[msgtype], topic, _qos(qos)), topic, msgtype)

    def create_subscription(self, topic: str, msgtype: str, callback: Callable[[Any], None],
                            qos: QosProfile = SENSOR_QOS, raw: bool = False) -> Subscription:
        sub = self.node.create_subscription(self.types[msgtype], topic, callback, _qos(qos), raw=raw)
        return _Sub(self.node, sub, topic, msgtype)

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
