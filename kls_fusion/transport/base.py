"""A small publish/subscribe interface the nodes are written against (rclpy or plain DDS).

Messages are objects of ``transport.types`` (rclpy-generated classes, or rosbags
dataclasses for the DDS transport); ``raw=True`` subscriptions hand over the serialized
CDR bytes untouched (the recorder), ``publish_raw`` sends such bytes.  Time comes from
``now_ns()`` (the node clock: ROS time / sim time under rclpy, wall clock over DDS).
Callbacks and timers run in the thread that calls ``spin``/``spin_once`` (one at a time,
like rclpy's single-threaded executor).

Names follow ROS: ``/abs``, ``rel`` (in the node's namespace) and ``~/private`` (under the
node's name), resolved by :func:`resolve_name` where the middleware does not do it (rclpy
does).  Services (``create_service``) take ``callback(request, response) -> response``
like rclpy, for ``pkg/srv/Name`` types (:mod:`kls_fusion.transport.services`).
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from kls_fusion.config import Config


@dataclass(frozen=True)
class QosProfile:
    """reliability: 'reliable' | 'best_effort'; durability: 'volatile' | 'transient_local'."""

    reliability: str = "reliable"
    depth: int = 50
    durability: str = "volatile"


SENSOR_QOS = QosProfile("best_effort", 100)  # like rclpy's qos_profile_sensor_data, deeper queue
DEFAULT_QOS = QosProfile("reliable", 50)
LATCHED_QOS = QosProfile("reliable", 1, "transient_local")


QOS_POLICIES = ("reliability", "depth", "durability", "history")


def apply_qos_overrides(qos: QosProfile, overrides: Mapping[str, Any], topic: str, kind: str) -> QosProfile:
    """``qos`` with the params-file overrides of ``topic`` applied (rclpy's
    ``qos_overrides./topic.{publisher,subscription}.{reliability,depth,durability,history}``,
    keys here without the ``qos_overrides.`` prefix); KlsError naming a bad value."""
    from dataclasses import replace

    from kls_fusion.errors import ConfigError

    out = qos
    for policy in QOS_POLICIES:
        key = f"{topic}.{kind}.{policy}"
        if key not in overrides:
            continue
        value = overrides[key]
        name = f"qos_overrides.{key}"
        if policy == "depth":
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ConfigError(f"parameter '{name}': expected a positive integer, got {value!r}")
            out = replace(out, depth=int(value))
        elif policy == "reliability":
            if value not in ("reliable", "best_effort"):
                raise ConfigError(f"parameter '{name}': expected reliable or best_effort, got {value!r}")
            out = replace(out, reliability=value)
        elif policy == "durability":
            if value not in ("volatile", "transient_local"):
                raise ConfigError(f"parameter '{name}': expected volatile or transient_local, got {value!r}")
            out = replace(out, durability=value)
        elif value not in ("keep_last", "keep_all"):
            raise ConfigError(f"parameter '{name}': expected keep_last or keep_all, got {value!r}")
        elif value == "keep_all":
            out = replace(out, depth=max(out.depth, 100_000))
    return out


def setup_logging(node_name: str, level: str = "info") -> None:
    """Log lines like rclpy's console output: ``[WARN] [1703.123456789] [kls_fusion]: text`` (stderr)."""
    import logging
    import sys

    class _Fmt(logging.Formatter):
        def format(self, record: logging.LogRecord) -> str:
            lvl = {"WARNING": "WARN", "CRITICAL": "FATAL"}.get(record.levelname, record.levelname)
            return f"[{lvl}] [{record.created:.9f}] [{node_name}]: {record.getMessage()}"

    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(_Fmt())
    logger = logging.getLogger("kls_fusion")
    logger.handlers[:] = [handler]
    logger.setLevel(level.upper())
    logger.propagate = False


class Publisher(ABC):
    """Publishes one topic."""

    topic: str
    msgtype: str

    @abstractmethod
    def publish(self, msg: Any) -> None:
        """Publish a message object of ``transport.types[msgtype]``."""

    @abstractmethod
    def publish_raw(self, data: bytes | memoryview) -> None:
        """Publish serialized CDR bytes (with the 4-byte encapsulation header)."""


class Subscription(ABC):
    """A live subscription; ``close()`` ends it."""

    topic: str
    msgtype: str

    @abstractmethod
    def close(self) -> None: ...


class Service(ABC):
    """A service server; ``close()`` ends it."""

    name: str
    srvtype: str

    @abstractmethod
    def close(self) -> None: ...


def resolve_name(name: str, namespace: str = "/", node_name: str = "") -> str:
    """ROS name resolution: '/a' stays, 'a' -> '/ns/a', '~/a' -> '/ns/node/a'."""
    ns = "/" + namespace.strip("/") if namespace.strip("/") else ""
    if name.startswith("/"):
        return name
    if name.startswith("~"):
        rest = name[1:].lstrip("/")
        return f"{ns}/{node_name}" + (f"/{rest}" if rest else "")
    return f"{ns}/{name}"


class Timer(ABC):
    """A periodic callback; ``cancel()`` stops it."""

    @abstractmethod
    def cancel(self) -> None: ...


class Transport(ABC):
    """The interface; see the module docstring."""

    types: Mapping[str, Any]
    namespace: str = "/"
    node_name: str = "kls_fusion"
    qos_overrides: Mapping[str, Any] = {}

    def resolve(self, name: str) -> str:
        """The fully qualified name of a topic or service name (see :func:`resolve_name`)."""
        return resolve_name(name, self.namespace, self.node_name)

    @abstractmethod
    def create_publisher(self, topic: str, msgtype: str, qos: QosProfile = DEFAULT_QOS) -> Publisher: ...

    @abstractmethod
    def create_subscription(
        self,
        topic: str,
        msgtype: str,
        callback: Callable[[Any], None],
        qos: QosProfile = SENSOR_QOS,
        raw: bool = False,
    ) -> Subscription:
        """``callback(msg)``, or ``callback(data: bytes)`` when ``raw``."""

    def create_service(self, name: str, srvtype: str, callback: Callable[[Any, Any], Any]) -> Service:
        """A service server for ``srvtype`` (``pkg/srv/Name``); ``callback(request, response) -> response``."""
        from kls_fusion.errors import KlsError

        raise KlsError(f"{type(self).__name__} offers no services (asked for {name}, {srvtype})")

    @abstractmethod
    def now_ns(self) -> int:
        """The node clock, int64 ns."""

    @abstractmethod
    def create_timer(self, period_s: float, callback: Callable[[], None]) -> Timer: ...

    @abstractmethod
    def spin_once(self, timeout_s: float = 0.1) -> None:
        """Wait up to ``timeout_s`` for data or a timer, then run what is due."""

    def spin(self, until: Callable[[], bool] | None = None) -> None:
        """Run callbacks until ``shutdown()`` (or until ``until()`` is true)."""
        while self.ok() and not (until is not None and until()):
            self.spin_once(0.1)

    @abstractmethod
    def ok(self) -> bool: ...

    @abstractmethod
    def shutdown(self) -> None:
        """Stop spinning and release the middleware (idempotent)."""

    def config(self, default: Config) -> Config:
        """The configuration in effect: ``default`` here; rclpy declares it as parameters."""
        return default

    def offered_qos(self, topic: str) -> list[QosProfile]:
        """The QoS offered by the publishers of ``topic`` matched so far ([] where the transport cannot tell)."""
        return []

    def on_set(self, handler: Callable[[str, Any], str | None]) -> None:
        """Register ``handler(name, value)`` for parameters set at run time (rclpy only; here kept unused)."""
        self._on_set = handler

    def log(self, level: str, text: str) -> None:
        """Log a line (``level``: debug, info, warn, error)."""
        import logging

        getattr(logging.getLogger("kls_fusion"), "warning" if level == "warn" else level)(text)
