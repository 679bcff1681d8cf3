"""The transport on plain DDS (the ``cyclonedds`` PyPI package) speaking the ROS 2 wire format.

ROS 2 (rmw_cyclonedds) maps topic ``/imu/data`` to the DDS topic ``rt/imu/data`` of type
``sensor_msgs::msg::dds_::Imu_`` and sends the message as XCDR1 (the 4-byte encapsulation
header, then plain CDR): exactly what rosbags' ``serialize_cdr`` produces.  So payloads are
serialized and deserialized by the rosbags typestore (Jazzy definitions) and handed to
Cyclone as opaque bytes (``ddspy_write`` / ``ddspy_take``, the calls under cyclonedds'
``DataWriter.write``/``DataReader.take``); the DDS topic type (needed for discovery and
type matching) is built once per message type from the same typestore definitions as a
dynamic ``IdlStruct`` (``cyclonedds.idl.make_idl_struct``), nested types named
``pkg::msg::dds_::Name_`` like rosidl's.  No hand-written message copies.

Domain from ``ROS_DOMAIN_ID`` (default 0).  Wall-clock time (no /clock over plain DDS).
"""
from __future__ import annotations

import heapq
import os
import threading
import time
from collections.abc import Callable
from typing import Any

from kls_fusion.errors import KlsError
from kls_fusion.transport.base import DEFAULT_QOS, SENSOR_QOS, Publisher, QosProfile, Subscription, Timer, Transport

_BASE = {
    "byte": "byte",
    "char": "uint8",
    "int8": "int8",
    "uint8": "uint8",
    "int16": "int16",
    "uint16": "uint16",
    "int32": "int32",
    "uint32": "uint32",
    "int64": "int64",
    "uint64": "uint64",
    "float32": "float32",
    "float64": "float64",
}


class TransportError(KlsError):
    """The DDS middleware failed (participant, topic, writer or reader creation)."""


def dds_topic_name(topic: str) -> str:
    """ROS topic -> DDS topic: '/imu/data' -> 'rt/imu/data'."""
    return "rt/" + topic.lstrip("/")


def dds_type_name(msgtype: str) -> str:
    """'sensor_msgs/msg/Imu' -> 'sensor_msgs::msg::dds_::Imu_'."""
    pkg, kind, name = msgtype.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


class _TypeBuilder:
    """Dynamic cyclonedds IdlStruct types from the rosbags typestore field definitions."""

    def __init__(self, typestore: Any) -> None:
        self.ts = typestore
        self.cache: dict[str, Any] = {}

    def _field_type(self, node: Any) -> Any:
        from cyclonedds.idl import types as t

        kind, detail = node
        kind = int(kind)
        if kind == 1:  # BASE
            name, bound = detail
            if name == "string":
                return t.bounded_str[bound] if bound else str
            if name == "wstring":
                raise TransportError("wstring fields are not supported over the DDS transport")
            if name == "bool":
                return bool
            return getattr(t, _BASE[name])
        if kind == 2:  # NAME (nested message)
            return self.build(detail)
        if kind == 3:  # ARRAY
            sub, length = detail
            return t.array[self._field_type(sub), length]
        if kind == 4:  # SEQUENCE
            sub, bound = detail
            return t.sequence[self._field_type(sub), bound] if bound else t.sequence[self._field_type(sub)]
        raise TransportError(f"unsupported field node {node!r}")

    def build(self, msgtype: str) -> Any:
        cls = self.cache.get(msgtype)
        if cls is not None:
            return cls
        from cyclonedds.idl import make_idl_struct
        from cyclonedds.idl import types as t

        try:
            _consts, fields = self.ts.fielddefs[msgtype]
        except KeyError:
            raise TransportError(f"message type {msgtype} is not in the ROS 2 Jazzy typestore") from None
        members = {name: self._field_type(node) for name, node in fields}
        if not members:  # empty ROS messages carry one uint8 on the wire
            members = {"structure_needs_at_least_one_member": t.uint8}
        cls = make_idl_struct(msgtype.replace("/", "_"), dds_type_name(msgtype), members)
        self.cache[msgtype] = cls
        return cls


def _dds_qos(qos: QosProfile) -> Any:
    from cyclonedds.core import Policy
    from cyclonedds.qos import Qos

    rel = Policy.Reliability.Reliable(max_blocking_time=int(0.1e9)) if qos.reliability == "reliable" \
        else Policy.Reliability.BestEffort
    dur = Policy.Durability.TransientLocal if qos.durability == "transient_local" else Policy.Durability.Volatile
    return Qos(rel, dur, Policy.History.KeepLast(max(int(qos.depth), 1)))


class _DdsPublisher(Publisher):
    def __init__(self, transport: DdsTransport, topic: str, msgtype: str, writer: Any) -> None:
        from cyclonedds._clayer import ddspy_write

        self.topic = topic
        self.msgtype = msgtype
        self._t = transport
        self._writer = writer
        self._write = ddspy_write

    def publish(self, msg: Any) -> None:
        self.publish_raw(self._t.serialize(msg, self.msgtype))

    def publish_raw(self, data: bytes | memoryview) -> None:
        b = bytes(data)
        pad = (-len(b)) % 4  # Cyclone's own writer pads the payload to 4 bytes the same way
        if pad:
            b += b"\0" * pad
        ret = self._write(self._writer._ref, b)
        if ret < 0:
            raise TransportError(f"DDS write on {self.topic} failed (code {ret})")


class _DdsSubscription(Subscription):
    def __init__(self, transport: DdsTransport, topic: str, msgtype: str, reader: Any, condition: Any,
                 callback: Callable[[Any], None], raw: bool) -> None:
        self.topic = topic
        self.msgtype = msgtype
        self.reader = reader
        self.condition = condition
        self.callback = callback
        self.raw = raw
        self._t = transport

    def close(self) -> None:
        self._t._drop(self)


class _DdsTimer(Timer):
    def __init__(self, period_ns: int, callback: Callable[[], None]) -> None:
        self.period_ns = period_ns
        self.callback = callback
        self.cancelled = False

    def cancel(self) -> None:
        self.cancelled = True


class DdsTransport(Transport):
    """The :class:`~kls_fusion.transport.base.Transport` over Cyclone DDS (see module doc)."""

    def __init__(self, *, domain_id: int | None = None) -> None:
        from cyclonedds.core import GuardCondition, WaitSet
        from cyclonedds.domain import DomainParticipant

        from msg_adapters.typesys import jazzy_typestore

        if domain_id is None:
            domain_id = int(os.environ.get("ROS_DOMAIN_ID", "0") or 0)
        try:
            self._dp = DomainParticipant(domain_id)
        except Exception as exc:  # cyclonedds raises DDSException
            raise TransportError(f"cannot create a DDS participant on domain {domain_id}: {exc}") from exc
        self._ts = jazzy_typestore()
        self.types = self._ts.types
        self._builder = _TypeBuilder(self._ts)
        self._topics: dict[str, tuple[Any, str]] = {}
        self._subs: list[_DdsSubscription] = []
        self._waitset = WaitSet(self._dp)
        self._guard = GuardCondition(self._dp)
        self._waitset.attach(self._guard)
        self._timers: list[tuple[int, int, _DdsTimer]] = []
        self._seq = 0
        self._ok = True
        self._lock = threading.Lock()

    # -------------------------------------------------------------- serialization

    def serialize(self, msg: Any, msgtype: str) -> memoryview:
        return self._ts.serialize_cdr(msg, msgtype)  # type: ignore[no-any-return]

    def deserialize(self, data: bytes | memoryview, msgtype: str) -> Any:
        return self._ts.deserialize_cdr(data, msgtype)

    # -------------------------------------------------------------- entities

    def _topic(self, topic: str, msgtype: str) -> Any:
        from cyclonedds.topic import Topic

        have = self._topics.get(topic)
        if have is not None:
            if have[1] != msgtype:
                raise TransportError(f"topic {topic} is used with {have[1]}, not {msgtype}")
            return have[0]
        try:
            t = Topic(self._dp, dds_topic_name(topic), self._builder.build(msgtype))
        except TransportError:
            raise
        except Exception as exc:
            raise TransportError(f"cannot create DDS topic {dds_topic_name(topic)} ({msgtype}): {exc}") from exc
        self._topics[topic] = (t, msgtype)
        return t

    def create_publisher(self, topic: str, msgtype: str, qos: QosProfile = DEFAULT_QOS) -> Publisher:
        from cyclonedds.pub import DataWriter

        writer = DataWriter(self._dp, self._topic(topic, msgtype), qos=_dds_qos(qos))
        return _DdsPublisher(self, topic, msgtype, writer)

    def create_subscription(self, topic: str, msgtype: str, callback: Callable[[Any], None],
                            qos: QosProfile = SENSOR_QOS, raw: bool = False) -> Subscription:
        from cyclonedds.core import InstanceState, ReadCondition, SampleState, ViewState
        from cyclonedds.sub import DataReader

        reader = DataReader(self._dp, self._topic(topic, msgtype), qos=_dds_qos(qos))
        cond = ReadCondition(reader, SampleState.Any | ViewState.Any | InstanceState.Any)
        self._waitset.attach(cond)
        sub = _DdsSubscription(self, topic, msgtype, reader, cond, callback, raw)
        self._subs.append(sub)
        return sub

    def _drop(self, sub: _DdsSubscription) -> None:
        if sub in self._subs:
            self._subs.remove(sub)
            try:
                self._waitset.detach(sub.condition)
            except Exception:
                pass

    def now_ns(self) -> int:
        return time.time_ns()

    def create_timer(self, period_s: float, callback: Callable[[], None]) -> Timer:
        period = max(int(period_s * 1e9), 1)
        timer = _DdsTimer(period, callback)
        with self._lock:
            heapq.heappush(self._timers, (time.monotonic_ns() + period, self._seq, timer))
            self._seq += 1
        return timer

    # -------------------------------------------------------------- executor

    def _take(self, sub: _DdsSubscription) -> int:
        from cyclonedds._clayer import ddspy_take
        from cyclonedds.core import InstanceState, SampleState, ViewState

        mask = SampleState.Any | ViewState.Any | InstanceState.Any
        n = 0
        while True:
            ret = ddspy_take(sub.reader._ref, mask, 256)
            if isinstance(ret, int):
                raise TransportError(f"DDS take on {sub.topic} failed (code {ret})")
            if not ret:
                return n
            for data, info in ret:
                if not info.valid_data:
                    continue
                n += 1
                if sub.raw:
                    sub.callback(data)
                else:
                    sub.callback(self.deserialize(data, sub.msgtype))
            if len(ret) < 256:
                return n

    def _run_timers(self) -> int:
        """Run due timers; returns ns until the next one (or a large number)."""
        now = time.monotonic_ns()
        while self._timers and self._timers[0][0] <= now:
            with self._lock:
                due, _, timer = heapq.heappop(self._timers)
            if timer.cancelled:
                continue
            timer.callback()
            with self._lock:
                nxt = max(due + timer.period_ns, now)  # no catch-up bursts after a stall
                heapq.heappush(self._timers, (nxt, self._seq, timer))
                self._seq += 1
        return self._timers[0][0] - time.monotonic_ns() if self._timers else 10**9

    def spin_once(self, timeout_s: float = 0.1) -> None:
        from cyclonedds.util import duration

        if not self._ok:
            return
        wait_ns = min(int(timeout_s * 1e9), max(self._run_timers(), 0))
        if wait_ns > 0:
            self._waitset.wait(duration(nanoseconds=wait_ns))
        for sub in list(self._subs):
            self._take(sub)
        self._run_timers()

    def ok(self) -> bool:
        return self._ok

    def shutdown(self) -> None:
        if not self._ok:
            return
        self._ok = False
        try:
            self._guard.set(True)
        except Exception:
            pass

    def wait_for_subscribers(self, publisher: Publisher, count: int = 1, timeout_s: float = 5.0) -> bool:
        """Block until ``publisher`` matches ``count`` readers (discovery), or time out."""
        writer = publisher._writer  # type: ignore[attr-defined]
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if len(writer.get_matched_subscriptions()) >= count:
                return True
            time.sleep(0.02)
        return False
