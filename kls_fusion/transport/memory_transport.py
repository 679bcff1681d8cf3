"""An in-process transport: a deterministic bus for testing nodes without a middleware.

Publishing serializes with the rosbags typestore (as on the wire) and queues the bytes;
``spin_once`` delivers queued messages to the subscriptions of that topic (deserialized,
or raw) and runs due timers.  The clock is manual (``set_time_ns``/``advance``) unless
``wall_clock=True``.  Every published message is also kept in ``published[topic]`` as
(time, bytes), which tests read back.  Names are resolved against ``namespace`` and
``node_name``; ``published`` is keyed by the resolved name.  Services are called in place
with :meth:`MemoryTransport.call` (request and response serialized on the way, as on the
wire).
"""
from __future__ import annotations

import time
from collections import defaultdict, deque
from collections.abc import Callable
from typing import Any

from kls_fusion.transport.base import (
    DEFAULT_QOS,
    SENSOR_QOS,
    Publisher,
    QosProfile,
    Service,
    Subscription,
    Timer,
    Transport,
    apply_qos_overrides,
)


class _Pub(Publisher):
    def __init__(self, bus: MemoryTransport, topic: str, msgtype: str) -> None:
        self.topic = topic
        self.msgtype = msgtype
        self._bus = bus

    def publish(self, msg: Any) -> None:
        self.publish_raw(self._bus.ts.serialize_cdr(msg, self.msgtype))

    def publish_raw(self, data: bytes | memoryview) -> None:
        self._bus._queue(self.topic, self.msgtype, bytes(data))


class _Sub(Subscription):
    def __init__(self, bus: MemoryTransport, topic: str, msgtype: str, cb: Callable[[Any], None], raw: bool) -> None:
        self.topic = topic
        self.msgtype = msgtype
        self.cb = cb
        self.raw = raw
        self._bus = bus

    def close(self) -> None:
        self._bus._subs[self.topic].remove(self)


class _Service(Service):
    def __init__(self, bus: MemoryTransport, name: str, srvtype: str, cb: Callable[[Any, Any], Any]) -> None:
        self.name = name
        self.srvtype = srvtype
        self.cb = cb
        self._bus = bus

    def close(self) -> None:
        self._bus.services.pop(self.name, None)


class _Timer(Timer):
    def __init__(self, period_ns: int, cb: Callable[[], None], due: int) -> None:
        self.period_ns = period_ns
        self.cb = cb
        self.due = due
        self.cancelled = False

    def cancel(self) -> None:
        self.cancelled = True


class MemoryTransport(Transport):
    """See the module docstring."""

    def __init__(self, *, wall_clock: bool = False, keep_published: bool = True, namespace: str = "/",
                 node_name: str = "kls_fusion", qos_overrides: Any = None) -> None:
        from kls_fusion.transport.services import register_service_types
        from msg_adapters.typesys import jazzy_typestore

        self.ts = register_service_types(jazzy_typestore())
        self.namespace = namespace
        self.node_name = node_name
        self.qos_overrides = dict(qos_overrides or {})
        self.services: dict[str, _Service] = {}
        self.qos: dict[str, QosProfile] = {}
        self.types = self.ts.types
        self._subs: dict[str, list[_Sub]] = defaultdict(list)
        self._pending: deque[tuple[str, str, bytes]] = deque()
        self._timers: list[_Timer] = []
        self._now = 0
        self._wall = wall_clock
        self._ok = True
        self.keep = keep_published
        self.published: dict[str, list[tuple[int, bytes]]] = defaultdict(list)

    def _queue(self, topic: str, msgtype: str, data: bytes) -> None:
        if self.keep:
            self.published[topic].append((self.now_ns(), data))
        self._pending.append((topic, msgtype, data))

    def create_publisher(self, topic: str, msgtype: str, qos: QosProfile = DEFAULT_QOS) -> Publisher:
        topic = self.resolve(topic)
        self.qos[topic] = apply_qos_overrides(qos, self.qos_overrides, topic, "publisher")
        return _Pub(self, topic, msgtype)

    def create_subscription(self, topic: str, msgtype: str, callback: Callable[[Any], None],
                            qos: QosProfile = SENSOR_QOS, raw: bool = False) -> Subscription:
        topic = self.resolve(topic)
        self.qos.setdefault(topic, apply_qos_overrides(qos, self.qos_overrides, topic, "subscription"))
        sub = _Sub(self, topic, msgtype, callback, raw)
        self._subs[topic].append(sub)
        return sub

    def create_service(self, name: str, srvtype: str, callback: Callable[[Any, Any], Any]) -> Service:
        name = self.resolve(name)
        srv = _Service(self, name, srvtype, callback)
        self.services[name] = srv
        return srv

    def call(self, name: str, request: Any) -> Any:
        """Call the service ``name`` (resolved like a topic) with a rosbags request message."""
        from kls_fusion.errors import KlsError
        from kls_fusion.transport.services import default_message

        srv = self.services.get(self.resolve(name))
        if srv is None:
            raise KlsError(f"no service {self.resolve(name)} (offered: {', '.join(sorted(self.services)) or 'none'})")
        req_t, resp_t = srv.srvtype + "_Request", srv.srvtype + "_Response"
        req = self.ts.deserialize_cdr(self.ts.serialize_cdr(request, req_t), req_t)
        resp = srv.cb(req, default_message(self.ts, resp_t))
        return self.ts.deserialize_cdr(self.ts.serialize_cdr(resp, resp_t), resp_t)

    def now_ns(self) -> int:
        return time.time_ns() if self._wall else self._now

    def set_time_ns(self, t_ns: int) -> None:
        self._now = int(t_ns)

    def create_timer(self, period_s: float, callback: Callable[[], None]) -> Timer:
        period = max(int(period_s * 1e9), 1)
        timer = _Timer(period, callback, self.now_ns() + period)
        self._timers.append(timer)
        return timer

    def deliver(self) -> int:
        """Deliver every queued message (also those queued by callbacks); returns the count."""
        n = 0
        while self._pending:
            topic, msgtype, data = self._pending.popleft()
            for sub in list(self._subs.get(topic, ())):
                sub.cb(data if sub.raw else self.ts.deserialize_cdr(data, msgtype))
                n += 1
        return n

    def run_timers(self) -> None:
        now = self.now_ns()
        for timer in list(self._timers):
            if not timer.cancelled and timer.due <= now:
                timer.due = max(timer.due + timer.period_ns, now)
                timer.cb()

    def spin_once(self, timeout_s: float = 0.1) -> None:
        self.deliver()
        self.run_timers()
        self.deliver()

    def ok(self) -> bool:
        return self._ok

    def shutdown(self) -> None:
        self._ok = False
