"""The transport on plain DDS (the ``cyclonedds`` PyPI package) speaking the ROS 2 wire format.

ROS 2 (rmw_cyclonedds) maps topic ``/imu/data`` to the DDS topic ``rt/imu/data`` of type
``sensor_msgs::msg::dds_::Imu_`` and sends the message as XCDR1 (the 4-byte encapsulation
header, then plain CDR): exactly what rosbags' ``serialize_cdr`` produces.  So payloads are
serialized and deserialized by the rosbags typestore (Jazzy definitions) and handed to
Cyclone as opaque bytes through its public API: the DDS topic type (needed for discovery and
type matching) is a dynamic ``IdlStruct`` (``cyclonedds.idl.make_idl_struct``) built once per
message type from the same typestore definitions, nested types named
``pkg::msg::dds_::Name_`` like rosidl's, whose samples carry the serialized bytes
(:class:`_Raw`: ``DataWriter.write`` sends them, ``DataReader.take`` hands them over
undecoded).  No hand-written message copies.  Tested with cyclonedds 11.0.1
(:data:`TESTED_CYCLONEDDS`; setup.py pins the range).

Like rmw_cyclonedds (Jazzy):

* every reader and writer carries ``typehash=RIHS01_...;`` in its USER_DATA (the type
  description hash of the message type), the participant ``enclave=/;``;
* the participant publishes ``rmw_dds_common/msg/ParticipantEntitiesInfo`` on
  ``ros_discovery_info`` (reliable, transient local) naming the node (``node_name`` in
  ``namespace``) and the GIDs of its readers and writers, so ``ros2 node list`` and
  ``ros2 node info`` see it;
* services ``rq/<name>Request`` / ``rr/<name>Reply`` with the request header (client GUID,
  sequence number) before the payload;
* ``qos_overrides`` (the params file's ``qos_overrides./topic.subscription.reliability`` ...,
  :func:`~kls_fusion.transport.base.apply_qos_overrides`) on publishers and subscriptions;
* ``ROS_DOMAIN_ID`` (default 0), ``ROS_AUTOMATIC_DISCOVERY_RANGE`` (SUBNET default;
  LOCALHOST: no multicast, localhost as peer; OFF: no multicast, no peers; SYSTEM_DEFAULT:
  Cyclone's own configuration) and ``ROS_STATIC_PEERS`` (';'-separated, for SUBNET and
  LOCALHOST) become a Cyclone configuration fragment after ``CYCLONEDDS_URI``.

Encapsulations: XCDR1 (CDR_LE, CDR_BE) is passed on as is; XCDR2 (plain CDR2, either
endian) is decoded with the topic's IDL type and re-serialized as XCDR1 (so raw
subscribers and the recorder see XCDR1 only); parameter-list and delimited encodings
(mutable or appendable types, which ROS messages are not) are refused, counted per topic in
``refused`` and logged once per topic.  Each ``spin_once`` takes what every subscription has
waiting and delivers it in the order it was sent (source timestamps), so a backlog on one
topic (the 400 Hz IMU after a CPU stall) does not overtake the others.  Wall-clock time (no
/clock over plain DDS).
"""
from __future__ import annotations

import heapq
import os
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from kls_fusion.errors import KlsError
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

TESTED_CYCLONEDDS = ("11.0.1",)
DISCOVERY_TOPIC = "ros_discovery_info"
DISCOVERY_TYPE = "rmw_dds_common/msg/ParticipantEntitiesInfo"
# encapsulation identifiers (the first two bytes of a serialized sample)
XCDR1 = {b"\x00\x00": "CDR_BE", b"\x00\x01": "CDR_LE"}
XCDR2_PLAIN = {b"\x00\x06": "CDR2_BE", b"\x00\x07": "CDR2_LE"}
ENCAPSULATIONS = {**XCDR1, **XCDR2_PLAIN, b"\x00\x02": "PL_CDR_BE", b"\x00\x03": "PL_CDR_LE",
                  b"\x00\x08": "D_CDR2_BE", b"\x00\x09": "D_CDR2_LE", b"\x00\x0a": "PL_CDR2_BE",
                  b"\x00\x0b": "PL_CDR2_LE"}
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


class _Raw:
    """What the dynamic IDL types get: a sample may be the serialized message (``_kls_raw``).

    ``DataWriter.write(sample)`` calls ``sample.serialize()`` and gets the bytes;
    ``DataReader.take`` calls ``Type.deserialize(data)`` and gets a sample holding them
    (:func:`_rawify` installs these on each generated class).
    """

    @staticmethod
    def wrap(cls: Any, data: bytes) -> Any:
        obj = cls.__new__(cls)
        obj.__dict__["_kls_raw"] = bytes(data)
        return obj

    @staticmethod
    def serialize(self: Any, *args: Any, **kwargs: Any) -> bytes:
        raw = self.__dict__.get("_kls_raw")
        if raw is None:
            return self.__idl__.serialize(self, *args, **kwargs)  # type: ignore[no-any-return]
        return raw  # type: ignore[no-any-return]

    @staticmethod
    def deserialize(cls: Any, data: bytes, has_header: bool = True, use_version_2: Any = None) -> Any:
        return _Raw.wrap(cls, data)


def _rawify(cls: Any) -> Any:
    cls.wrap = classmethod(_Raw.wrap)
    cls.serialize = _Raw.serialize
    cls.deserialize = classmethod(_Raw.deserialize)
    return cls


def encapsulation(data: bytes | memoryview) -> str:
    """'CDR_LE', 'CDR2_BE', ... of a serialized sample ('?' for an unknown identifier)."""
    return ENCAPSULATIONS.get(bytes(data[:2]), "?")


def _from_idl(ts: Any, msgtype: str, obj: Any) -> Any:
    """The rosbags message of an IDL sample decoded by cyclonedds (field by field)."""
    _consts, fields = ts.fielddefs[msgtype]
    kwargs = {}
    for name, (kind, detail) in fields:
        value = getattr(obj, name)
        kind = int(kind)
        if kind == 2:
            kwargs[name] = _from_idl(ts, detail, value)
        elif kind in (3, 4) and int(detail[0][0]) == 2:
            kwargs[name] = [_from_idl(ts, detail[0][1], v) for v in value]
        elif kind in (3, 4) and detail[0][1][0] not in ("string", "wstring"):
            base = detail[0][1][0]
            dtype = {"bool": bool, "byte": np.uint8, "char": np.uint8, "float32": np.float32,
                     "float64": np.float64}.get(base, getattr(np, base, None))
            if isinstance(value, (bytes, bytearray)):
                value = list(value)
            kwargs[name] = np.asarray(value, dtype=dtype)
        else:
            kwargs[name] = list(value) if kind in (3, 4) else value
    return ts.types[msgtype](**kwargs)


def _to_idl(builder: _TypeBuilder, msgtype: str, msg: Any) -> Any:
    """The IDL sample of a rosbags message (for tests and XCDR2 producers)."""
    cls = builder.build(msgtype)
    _consts, fields = builder.ts.fielddefs[msgtype]
    kwargs = {}
    for name, (kind, detail) in fields:
        value = getattr(msg, name)
        kind = int(kind)
        if kind == 2:
            kwargs[name] = _to_idl(builder, detail, value)
        elif kind in (3, 4) and int(detail[0][0]) == 2:
            kwargs[name] = [_to_idl(builder, detail[0][1], v) for v in value]
        elif kind in (3, 4):
            kwargs[name] = [v.item() if hasattr(v, "item") else v for v in value]
        else:
            kwargs[name] = value.item() if hasattr(value, "item") else value
    if not fields:
        kwargs = {"structure_needs_at_least_one_member": 0}
    return cls(**kwargs)


def discovery_config(env: Any = None) -> str | None:
    """The Cyclone configuration fragment for ROS_AUTOMATIC_DISCOVERY_RANGE / ROS_STATIC_PEERS
    (None: nothing to add), as rmw_cyclonedds sets it up."""
    env = os.environ if env is None else env
    rng = (env.get("ROS_AUTOMATIC_DISCOVERY_RANGE") or "SUBNET").strip().upper()
    peers = [x.strip() for x in (env.get("ROS_STATIC_PEERS") or "").split(";") if x.strip()]
    if rng == "SYSTEM_DEFAULT":
        return None
    if rng not in ("SUBNET", "LOCALHOST", "OFF"):
        raise TransportError(f"ROS_AUTOMATIC_DISCOVERY_RANGE={env.get('ROS_AUTOMATIC_DISCOVERY_RANGE')!r} is not "
                             "one of SUBNET, LOCALHOST, OFF, SYSTEM_DEFAULT")
    if rng == "SUBNET" and not peers:
        return None
    if rng == "OFF":
        peers = []
    elif rng == "LOCALHOST":
        peers = ["localhost", *peers]
    general = "<General><AllowMulticast>false</AllowMulticast></General>" if rng != "SUBNET" else ""
    peer_xml = "".join(f'<Peer address="{p}"/>' for p in peers)
    return (f"<CycloneDDS><Domain id=\"any\">{general}<Discovery><ParticipantIndex>auto</ParticipantIndex>"
            f"<MaxAutoParticipantIndex>32</MaxAutoParticipantIndex><Peers>{peer_xml}</Peers></Discovery>"
            "</Domain></CycloneDDS>")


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

    def build(self, msgtype: str, *, dds_name: str | None = None, header: bool = False) -> Any:
        """The IDL type of ``msgtype`` (named ``dds_name`` or rosidl's); ``header``: with the
        service request header (client GUID, sequence number) in front, as rmw_cyclonedds sends it."""
        key = msgtype + ("+header" if header else "")
        cls = self.cache.get(key)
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
        if header:
            members = {"kls_client_guid": t.uint64, "kls_sequence": t.int64, **members}
        cls = _rawify(make_idl_struct(key.replace("/", "_").replace("+", "_"), dds_name or dds_type_name(msgtype),
                                      members))
        self.cache[key] = cls
        return cls


def _dds_qos(qos: QosProfile, user_data: bytes = b"") -> Any:
    from cyclonedds.core import Policy
    from cyclonedds.qos import Qos

    rel = Policy.Reliability.Reliable(max_blocking_time=int(0.1e9)) if qos.reliability == "reliable" \
        else Policy.Reliability.BestEffort
    dur = Policy.Durability.TransientLocal if qos.durability == "transient_local" else Policy.Durability.Volatile
    policies = [rel, dur, Policy.History.KeepLast(max(int(qos.depth), 1))]
    if user_data:
        policies.append(Policy.Userdata(data=user_data))
    return Qos(*policies)


def _from_dds_qos(qos: Any) -> QosProfile:
    """QosProfile of a matched endpoint's cyclonedds Qos (reliability, history depth, durability)."""
    from cyclonedds.core import Policy

    rel = "reliable" if isinstance(qos[Policy.Reliability], Policy.Reliability.Reliable) else "best_effort"
    hist = qos[Policy.History]
    depth = int(getattr(hist, "depth", 1) or 1)
    dur = qos[Policy.Durability]
    durability = "transient_local" if dur == Policy.Durability.TransientLocal else "volatile"
    return QosProfile(rel, depth, durability)


class _DdsPublisher(Publisher):
    def __init__(self, transport: DdsTransport, topic: str, msgtype: str, writer: Any, cls: Any) -> None:
        self.topic = topic
        self.msgtype = msgtype
        self._t = transport
        self._writer = writer
        self._cls = cls

    def publish(self, msg: Any) -> None:
        self.publish_raw(self._t.serialize(msg, self.msgtype))

    def publish_raw(self, data: bytes | memoryview) -> None:
        try:
            self._writer.write(self._cls.wrap(bytes(data)))  # padded to 4 bytes by Cyclone's writer
        except Exception as exc:  # DDSException
            raise TransportError(f"DDS write on {self.topic} failed ({exc})") from exc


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


class _DdsService(Service):
    def __init__(self, transport: DdsTransport, name: str, srvtype: str, reader: Any, writer: Any, condition: Any,
                 req_cls: Any, resp_cls: Any, callback: Callable[[Any, Any], Any]) -> None:
        self.name = name
        self.srvtype = srvtype
        self.reader = reader
        self.writer = writer
        self.condition = condition
        self.req_cls = req_cls
        self.resp_cls = resp_cls
        self.callback = callback
        self._t = transport

    def close(self) -> None:
        self._t._drop_service(self)


class _DdsTimer(Timer):
    def __init__(self, period_ns: int, callback: Callable[[], None]) -> None:
        self.period_ns = period_ns
        self.callback = callback
        self.cancelled = False

    def cancel(self) -> None:
        self.cancelled = True


class DdsTransport(Transport):
    """The :class:`~kls_fusion.transport.base.Transport` over Cyclone DDS (see module doc).

    ``node_name`` and ``namespace`` name the node in ``ros_discovery_info`` and resolve
    relative and private (``~/``) names.
    """

    def __init__(self, *, domain_id: int | None = None, node_name: str = "kls_fusion", namespace: str = "/",
                 qos_overrides: Any = None) -> None:
        from cyclonedds.core import GuardCondition, Policy, WaitSet
        from cyclonedds.domain import Domain, DomainParticipant
        from cyclonedds.qos import Qos

        from kls_fusion.transport.services import register_service_types
        from msg_adapters.typesys import jazzy_typestore

        if domain_id is None:
            domain_id = int(os.environ.get("ROS_DOMAIN_ID", "0") or 0)
        self.node_name = node_name
        self.namespace = "/" + namespace.strip("/") if namespace.strip("/") else "/"
        self.qos_overrides = dict(qos_overrides or {})
        extra = discovery_config()
        try:
            self._domain = None
            if extra is not None:
                base = os.environ.get("CYCLONEDDS_URI", "")
                self._domain = Domain(domain_id, (base + "," if base else "") + extra)
            self._dp = DomainParticipant(domain_id, qos=Qos(Policy.Userdata(data=b"enclave=/;")))
        except Exception as exc:  # cyclonedds raises DDSException
            raise TransportError(f"cannot create a DDS participant on domain {domain_id}: {exc}") from exc
        self._ts = register_service_types(jazzy_typestore())
        self.types = self._ts.types
        self._builder = _TypeBuilder(self._ts)
        self._topics: dict[str, tuple[Any, str]] = {}
        self._subs: list[_DdsSubscription] = []
        self._services: list[_DdsService] = []
        self._waitset = WaitSet(self._dp)
        self._guard = GuardCondition(self._dp)
        self._waitset.attach(self._guard)
        self._timers: list[tuple[int, int, _DdsTimer]] = []
        self._seq = 0
        self._ok = True
        self._lock = threading.Lock()
        self.refused: dict[str, int] = {}
        self._readers: list[Any] = []
        self._writers: list[Any] = []
        self._discovery_writer: Any = None
        self._discovery_cls: Any = None
        self._start_discovery_info()

    # -------------------------------------------------------------- serialization

    def serialize(self, msg: Any, msgtype: str) -> memoryview:
        return self._ts.serialize_cdr(msg, msgtype)  # type: ignore[no-any-return]

    def deserialize(self, data: bytes | memoryview, msgtype: str) -> Any:
        return self._ts.deserialize_cdr(data, msgtype)

    def to_xcdr1(self, data: bytes, msgtype: str, topic: str = "") -> bytes | None:
        """``data`` as XCDR1: as is, XCDR2 (plain) decoded and re-serialized; None (counted, logged
        once per topic) for an encapsulation a ROS message cannot have."""
        head = bytes(data[:2])
        if head in XCDR1:
            return data
        if head in XCDR2_PLAIN:
            cls = self._builder.build(msgtype)
            try:
                obj = cls.__idl__.deserialize(bytes(data), has_header=True)
                return bytes(self._ts.serialize_cdr(_from_idl(self._ts, msgtype, obj), msgtype))
            except Exception as exc:
                why = f"an XCDR2 sample that does not decode as {msgtype} ({exc})"
        else:
            why = f"encapsulation {encapsulation(data)} (0x{head.hex()}), not XCDR1/XCDR2 plain CDR"
        n = self.refused.get(topic, 0) + 1
        self.refused[topic] = n
        if n == 1:
            self.log("warn", f"kls_fusion: {topic}: refused {why}; such samples are dropped (counted)")
        return None

    # -------------------------------------------------------------- ROS graph

    def _type_hash_qos(self, qos: QosProfile, msgtype: str) -> Any:
        try:
            digest = self._ts.hash_rihs01(msgtype)
        except Exception:
            digest = ""
        return _dds_qos(qos, f"typehash={digest};".encode() if digest else b"")

    def _start_discovery_info(self) -> None:
        from cyclonedds.pub import DataWriter
        from cyclonedds.topic import Topic

        try:
            self._discovery_cls = self._builder.build(DISCOVERY_TYPE)
            topic = Topic(self._dp, DISCOVERY_TOPIC, self._discovery_cls)
            self._discovery_writer = DataWriter(self._dp, topic, qos=_dds_qos(LATCHED_DISCOVERY))
        except Exception as exc:  # the graph info is an extra: the node works without it
            self._discovery_writer = None
            self.log("warn", f"kls_fusion: no {DISCOVERY_TOPIC} ({exc}); ros2 node list will not show this node")

    @staticmethod
    def _gid(entity: Any, T: Any) -> Any:
        return T["rmw_dds_common/msg/Gid"](data=np.frombuffer(entity.guid.bytes, dtype=np.uint8).copy())

    def publish_discovery_info(self) -> None:
        """ParticipantEntitiesInfo of this participant (its node, readers and writers) on ros_discovery_info."""
        if self._discovery_writer is None:
            return
        T = self.types
        node = T["rmw_dds_common/msg/NodeEntitiesInfo"](
            node_namespace=self.namespace, node_name=self.node_name,
            reader_gid_seq=[self._gid(r, T) for r in self._readers],
            writer_gid_seq=[self._gid(w, T) for w in self._writers])
        info = T[DISCOVERY_TYPE](gid=self._gid(self._dp, T), node_entities_info_seq=[node])
        try:
            self._discovery_writer.write(self._discovery_cls.wrap(bytes(self.serialize(info, DISCOVERY_TYPE))))
        except Exception as exc:
            self.log("warn", f"kls_fusion: cannot publish {DISCOVERY_TOPIC}: {exc}")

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

        topic = self.resolve(topic)
        qos = apply_qos_overrides(qos, self.qos_overrides, topic, "publisher")
        writer = DataWriter(self._dp, self._topic(topic, msgtype), qos=self._type_hash_qos(qos, msgtype))
        self._writers.append(writer)
        self.publish_discovery_info()
        return _DdsPublisher(self, topic, msgtype, writer, self._builder.build(msgtype))

    def create_subscription(self, topic: str, msgtype: str, callback: Callable[[Any], None],
                            qos: QosProfile = SENSOR_QOS, raw: bool = False) -> Subscription:
        from cyclonedds.core import InstanceState, ReadCondition, SampleState, ViewState
        from cyclonedds.sub import DataReader

        topic = self.resolve(topic)
        qos = apply_qos_overrides(qos, self.qos_overrides, topic, "subscription")
        reader = DataReader(self._dp, self._topic(topic, msgtype), qos=self._type_hash_qos(qos, msgtype))
        cond = ReadCondition(reader, SampleState.Any | ViewState.Any | InstanceState.Any)
        self._waitset.attach(cond)
        sub = _DdsSubscription(self, topic, msgtype, reader, cond, callback, raw)
        self._subs.append(sub)
        self._readers.append(reader)
        self.publish_discovery_info()
        return sub

    def create_service(self, name: str, srvtype: str, callback: Callable[[Any, Any], Any]) -> Service:
        """A service as rmw_cyclonedds makes one: ``rq/<name>Request`` in, ``rr/<name>Reply`` out."""
        from cyclonedds.core import InstanceState, ReadCondition, SampleState, ViewState
        from cyclonedds.pub import DataWriter
        from cyclonedds.sub import DataReader
        from cyclonedds.topic import Topic

        name = self.resolve(name)
        pkg, _, srv = srvtype.split("/")
        req_t, resp_t = srvtype + "_Request", srvtype + "_Response"
        if req_t not in self._ts.fielddefs:
            raise TransportError(f"service type {srvtype} is not known to the DDS transport")
        req_cls = self._builder.build(req_t, dds_name=f"{pkg}::srv::dds_::{srv}_Request_", header=True)
        resp_cls = self._builder.build(resp_t, dds_name=f"{pkg}::srv::dds_::{srv}_Response_", header=True)
        qos = QosProfile("reliable", 10)
        try:
            rq = Topic(self._dp, "rq" + name + "Request", req_cls)
            rr = Topic(self._dp, "rr" + name + "Reply", resp_cls)
            reader = DataReader(self._dp, rq, qos=self._type_hash_qos(qos, req_t))
            writer = DataWriter(self._dp, rr, qos=self._type_hash_qos(qos, resp_t))
        except Exception as exc:
            raise TransportError(f"cannot create the DDS service {name} ({srvtype}): {exc}") from exc
        cond = ReadCondition(reader, SampleState.Any | ViewState.Any | InstanceState.Any)
        self._waitset.attach(cond)
        svc = _DdsService(self, name, srvtype, reader, writer, cond, req_cls, resp_cls, callback)
        self._services.append(svc)
        self._readers.append(reader)
        self._writers.append(writer)
        self.publish_discovery_info()
        return svc

    def _drop(self, sub: _DdsSubscription) -> None:
        if sub in self._subs:
            self._subs.remove(sub)
            try:
                self._waitset.detach(sub.condition)
            except Exception:
                pass

    def _drop_service(self, svc: _DdsService) -> None:
        if svc in self._services:
            self._services.remove(svc)
            try:
                self._waitset.detach(svc.condition)
            except Exception:
                pass

    def offered_qos(self, topic: str) -> list[QosProfile]:
        topic = self.resolve(topic)
        out = []
        for sub in self._subs:
            if sub.topic == topic:
                try:
                    for handle in sub.reader.get_matched_publications():
                        e = sub.reader.get_matched_publication_data(handle)
                        if e is not None:
                            out.append(_from_dds_qos(e.qos))
                except Exception:
                    continue
        return out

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

    def _take(self, sub: _DdsSubscription, out: list[tuple[int, int, _DdsSubscription, bytes]]) -> int:
        """Append every sample waiting on ``sub`` as (source timestamp, arrival, sub, XCDR1 bytes)."""
        n = 0
        while True:
            try:
                samples = sub.reader.take(N=256)
            except Exception as exc:
                raise TransportError(f"DDS take on {sub.topic} failed ({exc})") from exc
            if not samples:
                return n
            for sample in samples:
                info = getattr(sample, "sample_info", None)
                if info is None or not info.valid_data:
                    continue
                data = self.to_xcdr1(sample.__dict__.get("_kls_raw", b""), sub.msgtype, sub.topic)
                if data is None:
                    continue
                out.append((int(info.source_timestamp), len(out), sub, data))
                n += 1
            if len(samples) < 256:
                return n

    def _dispatch(self) -> int:
        """Deliver what every subscription has waiting in the order it was sent (source timestamps):
        after a stall the IMU backlog does not run ahead of the GNSS and encoder messages sent
        between its samples."""
        batch: list[tuple[int, int, _DdsSubscription, bytes]] = []
        for sub in list(self._subs):
            self._take(sub, batch)
        batch.sort(key=lambda e: (e[0], e[1]))
        for _t, _k, sub, data in batch:
            if sub not in self._subs:
                continue
            if sub.raw:
                sub.callback(data)
            else:
                sub.callback(self.deserialize(data, sub.msgtype))
        return len(batch)

    def _serve(self, svc: _DdsService) -> None:
        from kls_fusion.transport.services import default_message

        for sample in svc.reader.take(N=64):
            info = getattr(sample, "sample_info", None)
            if info is None or not info.valid_data:
                continue
            raw = bytes(sample.__dict__.get("_kls_raw", b""))
            if bytes(raw[:2]) not in XCDR1 or len(raw) < 20:
                self.log("warn", f"kls_fusion: service {svc.name}: refused a request in {encapsulation(raw)}")
                continue
            header = raw[4:20]
            req_t, resp_t = svc.srvtype + "_Request", svc.srvtype + "_Response"
            try:
                request = self.deserialize(raw[:4] + raw[20:], req_t)
                response = svc.callback(request, default_message(self._ts, resp_t))
                body = bytes(self.serialize(response, resp_t))
            except Exception as exc:  # a failing handler must not stop the node
                self.log("error", f"kls_fusion: service {svc.name} failed: {exc}")
                continue
            little = raw[1] == 1
            if not little:  # answer in the request's byte order: re-serialize big-endian
                body = bytes(self._ts.serialize_cdr(response, resp_t, little_endian=False))
            svc.writer.write(svc.resp_cls.wrap(body[:4] + header + body[4:]))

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
                nxt = due + timer.period_ns
                if nxt <= now:  # late (a stall): once now, then a full period on; no catch-up burst
                    nxt = now + timer.period_ns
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
        self._dispatch()
        for svc in list(self._services):
            self._serve(svc)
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


LATCHED_DISCOVERY = QosProfile("reliable", 1, "transient_local")
