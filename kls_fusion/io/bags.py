"""Bag reading and writing on rosbags (0.11): rosbag2 (MCAP, sqlite3) and ROS 1 bags.

:class:`BagReader` streams messages of chosen topics in log-time order without loading
the bag (``rosbags.highlevel.AnyReader`` underneath); :class:`BagWriter` writes rosbag2
with ROS 2 Jazzy message definitions (MCAP by default).  Every failure of the underlying
library - a missing or truncated file, a corrupt chunk, a message that does not
deserialize, an unknown topic - surfaces as :class:`~kls_fusion.errors.BagError` naming
the bag and, where it applies, the topic and log time (and listing the topics the bag has).

Paths: a rosbag2 directory (with metadata.yaml; one or several storage files, the layout of
``ros2 bag record --max-bag-size``), a bare ``.mcap`` or ``.db3`` file, or a ROS 1 ``.bag``
file.  Several bags of one drive are read as one, merged in log-time order: pass a list of
paths, or a folder holding the bags (no metadata.yaml of its own: the bag folders and bag
files in it, e.g. a recorder session folder of an earlier version with ``split_*`` bags).
:func:`bag_paths` lists what a path stands for.  Times are int64 nanoseconds;
``start_ns``/``end_ns`` filter on the log (receive) time, ``[start_ns, end_ns)``.

:class:`SplitBagWriter` writes one rosbag2 of several MCAP storage files (the recorder):
each file is complete when closed and ``metadata.yaml`` lists the closed ones, so a killed
writer leaves a readable bag of every closed file and one unfinished file
(``kls-fusion repair`` salvages it).
"""
from __future__ import annotations

from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

from kls_fusion.errors import BagError

ROS2_BAG_VERSION = 9  # rosbag2 metadata version written by ROS 2 Jazzy
STORAGES = ("mcap", "sqlite3")


@dataclass(frozen=True)
class TopicInfo:
    """A topic of a bag: message type ('' if the topic mixes types) and message count."""

    msgtype: str
    count: int


def _fmt_time(t_ns: int | None) -> str:
    if t_ns is None:
        return "?"
    return f"{t_ns // 1_000_000_000}.{t_ns % 1_000_000_000:09d}"


def _describe(exc: BaseException) -> str:
    text = str(exc) or type(exc).__name__
    return f"{type(exc).__name__}: {text}" if type(exc).__name__ not in text else text


BagPath = str | Path | Sequence[str | Path]


def _is_bag(p: Path) -> bool:
    if p.is_file():
        return p.suffix in (".mcap", ".db3", ".bag")
    return p.is_dir() and ((p / "metadata.yaml").exists() or any(p.glob("*.mcap")) or any(p.glob("*.db3")))


def bag_paths(path: BagPath) -> list[Path]:
    """The bags ``path`` stands for: a bag itself, each of a list, or the bags in a folder of bags.

    A folder without metadata.yaml and without storage files of its own stands for the bags in
    it (folders and .mcap/.db3/.bag files, sorted by name; readers merge them by log time).
    BagError for a missing path or a folder with no bag.
    """
    if isinstance(path, (str, Path)):
        p = Path(path)
        if not p.exists():
            raise BagError(f"bag {p} does not exist")
        if _is_bag(p) or not p.is_dir():
            return [p]
        inner = sorted(q for q in p.iterdir() if not q.name.startswith(".") and not q.name.endswith(".unfinished")
                       and _is_bag(q))
        if not inner:
            raise BagError(f"bag {p} is a folder with no rosbag2 (metadata.yaml, .mcap, .db3) or ROS 1 bag in it")
        return inner
    out: list[Path] = []
    for item in path:
        out.extend(bag_paths(item))
    if not out:
        raise BagError("no bag given")
    return out


class BagReader:
    """Read a bag (context manager).

    ``.topics``: name -> :class:`TopicInfo`; ``.messages(topics, start_ns, end_ns)`` yields
    ``(topic, log_time_ns, msg)``; ``.raw_messages(...)`` yields ``(topic, log_time_ns,
    rawdata, msgtype)`` without deserializing; ``.format`` is ``'cdr'`` (rosbag2) or
    ``'ros1'`` - the serialization of the raw data.
    """

    def __init__(self, path: BagPath) -> None:
        self.spec = path
        self.path = Path(path) if isinstance(path, (str, Path)) else Path(path[0])
        self.paths: list[Path] = []
        self._reader: Any = None
        self._topics: dict[str, TopicInfo] = {}

    # ------------------------------------------------------------------ context
    def open(self) -> BagReader:
        """Open the bag; BagError if it is missing, truncated or not a bag."""
        if self._reader is not None:
            return self
        self.paths = bag_paths(self.spec)
        if len(self.paths) > 1 and len({p.suffix == ".bag" for p in self.paths}) > 1:
            raise BagError(f"bags {', '.join(map(str, self.paths))} mix ROS 1 and ROS 2 bags; read them apart")
        from rosbags.highlevel import AnyReader

        from msg_adapters.typesys import jazzy_typestore

        try:
            reader = AnyReader(list(self.paths), default_typestore=jazzy_typestore())
            reader.open()
        except Exception as exc:  # rosbags raises many kinds (ReaderError, sqlite3, struct, OSError, ...)
            which = self.path if len(self.paths) == 1 else ", ".join(map(str, self.paths))
            raise BagError(f"cannot open bag {which}: {_describe(exc)}") from exc
        self._reader = reader
        topics = {}
        for name, info in reader.topics.items():
            topics[name] = TopicInfo(msgtype=info.msgtype or "", count=int(info.msgcount))
        self._topics = dict(sorted(topics.items()))
        return self

    def close(self) -> None:
        """Close the bag (idempotent)."""
        if self._reader is not None:
            reader, self._reader = self._reader, None
            try:
                reader.close()
            except Exception:  # noqa: S110 - closing a broken file must not mask the real error
                pass

    def __enter__(self) -> BagReader:
        return self.open()

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def _open_reader(self) -> Any:
        if self._reader is None:
            raise BagError(f"bag {self.path} is not open (use 'with BagReader(path) as bag:')")
        return self._reader

    # ------------------------------------------------------------------ metadata
    @property
    def topics(self) -> dict[str, TopicInfo]:
        """Topic name -> TopicInfo(msgtype, count), sorted by name."""
        self._open_reader()
        return dict(self._topics)

    @property
    def format(self) -> str:
        """Serialization of raw messages: ``'cdr'`` for rosbag2, ``'ros1'`` for ROS 1 bags."""
        return "cdr" if self._open_reader().is2 else "ros1"

    @property
    def start_ns(self) -> int:
        """Log time of the first message (ns)."""
        return int(self._open_reader().start_time)

    @property
    def end_ns(self) -> int:
        """Log time just after the last message (ns)."""
        return int(self._open_reader().end_time)

    @property
    def message_count(self) -> int:
        """Total number of messages."""
        return sum(t.count for t in self._topics.values())

    def topic_list(self) -> str:
        """``'/a (type, n msgs), /b (...)'`` for error messages."""
        return ", ".join(f"{k} ({v.msgtype}, {v.count})" for k, v in self._topics.items()) or "no topics"

    def require(self, topic: str, msgtype: str | None = None) -> TopicInfo:
        """The TopicInfo of ``topic``; BagError naming the bag and listing its topics if absent
        (or of another type than ``msgtype``)."""
        self._open_reader()
        info = self._topics.get(topic)
        if info is None:
            raise BagError(f"bag {self.path} has no topic {topic}; it has: {self.topic_list()}")
        if msgtype is not None and info.msgtype != msgtype:
            raise BagError(
                f"bag {self.path}: topic {topic} has type {info.msgtype or 'mixed'}, expected {msgtype}"
            )
        return info

    def has_header(self, msgtype: str) -> bool:
        """True if ``msgtype``'s first field is a std_msgs/Header (so raw stamps can be read)."""
        fielddefs = self._open_reader().typestore.fielddefs.get(msgtype)
        if not fielddefs or not fielddefs[1]:
            return False
        name, (_, ref) = fielddefs[1][0]
        return name == "header" and ref in ("std_msgs/msg/Header", "std_msgs/Header")

    # ------------------------------------------------------------------ messages
    def _connections(self, topics: str | Iterable[str] | None) -> tuple[list[Any], list[str]]:
        reader = self._open_reader()
        if topics is None:
            names = list(self._topics)
        else:
            names = [topics] if isinstance(topics, str) else list(topics)
            for t in names:
                self.require(t)
        wanted = set(names)
        return [c for c in reader.connections if c.topic in wanted], names

    def raw_messages(
        self,
        topics: str | Iterable[str] | None = None,
        start_ns: int | None = None,
        end_ns: int | None = None,
    ) -> Iterator[tuple[str, int, bytes, str]]:
        """Yield ``(topic, log_time_ns, rawdata, msgtype)`` in log-time order, streaming.

        ``topics=None`` reads every topic.  Unknown topics raise BagError before anything is
        read; read errors (truncated or corrupt data) raise BagError naming the bag, the
        topics and the log time of the last good message.
        """
        conns, names = self._connections(topics)
        reader = self._open_reader()
        if not conns:  # an empty connection list means "everything" to rosbags
            return
        try:
            gen = reader.messages(connections=conns, start=start_ns, stop=end_ns)
        except Exception as exc:
            raise BagError(f"cannot read bag {self.path} (topics {', '.join(names)}): {_describe(exc)}") from exc
        last: int | None = None
        while True:
            try:
                conn, t_ns, raw = next(gen)
            except StopIteration:
                return
            except Exception as exc:
                raise BagError(
                    f"cannot read bag {self.path} (topics {', '.join(names)}) after log time "
                    f"{_fmt_time(last)}: {_describe(exc)}; the file may be truncated or corrupt"
                ) from exc
            last = int(t_ns)
            yield conn.topic, last, raw, conn.msgtype

    def deserialize(self, raw: bytes, msgtype: str, *, topic: str = "", t_ns: int | None = None) -> Any:
        """Deserialize one raw message of this bag; BagError naming topic and log time on failure."""
        try:
            return self._open_reader().deserialize(raw, msgtype)
        except Exception as exc:
            raise BagError(
                f"bag {self.path}: cannot deserialize {msgtype} on topic {topic or '?'} at log time "
                f"{_fmt_time(t_ns)}: {_describe(exc)}"
            ) from exc

    def messages(
        self,
        topics: str | Iterable[str] | None = None,
        start_ns: int | None = None,
        end_ns: int | None = None,
    ) -> Iterator[tuple[str, int, Any]]:
        """Yield ``(topic, log_time_ns, msg)`` in log-time order, deserialized one at a time."""
        for topic, t_ns, raw, msgtype in self.raw_messages(topics, start_ns, end_ns):
            yield topic, t_ns, self.deserialize(raw, msgtype, topic=topic, t_ns=t_ns)


class BagWriter:
    """Write a rosbag2 (context manager) with ROS 2 Jazzy message definitions.

    ``storage``: ``'mcap'`` (default) or ``'sqlite3'``.  ``path`` must not exist yet.
    ``add_topic(topic, msgtype)`` before writing; ``write(topic, t_ns, msg)`` serializes a
    rosbags-class message (CDR, little endian); ``write_raw(topic, t_ns, data)`` stores
    already serialized CDR bytes (e.g. from rclpy).
    """

    def __init__(self, path: str | Path, *, storage: str = "mcap") -> None:
        if storage not in STORAGES:
            raise BagError(f"bag storage {storage!r} is not one of {', '.join(STORAGES)}")
        self.path = Path(path)
        self.storage = storage
        self._writer: Any = None
        self._conns: dict[str, tuple[Any, str]] = {}

    def open(self) -> BagWriter:
        """Create the bag; BagError if the path exists or cannot be created."""
        from rosbags.rosbag2 import StoragePlugin, Writer

        if self.path.exists():
            raise BagError(f"cannot write bag {self.path}: the path exists already")
        plugin = StoragePlugin.MCAP if self.storage == "mcap" else StoragePlugin.SQLITE3
        try:
            writer = Writer(self.path, version=ROS2_BAG_VERSION, storage_plugin=plugin)
            writer.open()
        except Exception as exc:
            raise BagError(f"cannot write bag {self.path}: {_describe(exc)}") from exc
        self._writer = writer
        return self

    def __enter__(self) -> BagWriter:
        return self.open()

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def close(self) -> None:
        """Finish the bag (index, metadata.yaml); idempotent."""
        if self._writer is not None:
            writer, self._writer = self._writer, None
            try:
                writer.close()
            except Exception as exc:
                raise BagError(f"cannot finish bag {self.path}: {_describe(exc)}") from exc

    def add_topic(self, topic: str, msgtype: str, *, latched: bool = False) -> None:
        """Register ``topic`` of ``msgtype`` (Jazzy definition); ``latched``: transient-local QoS
        (for /tf_static-like topics)."""
        if self._writer is None:
            raise BagError(f"bag {self.path} is not open for writing")
        if topic in self._conns:
            if self._conns[topic][1] != msgtype:
                raise BagError(f"bag {self.path}: topic {topic} already added as {self._conns[topic][1]}")
            return
        from msg_adapters.typesys import jazzy_typestore

        qos = _latched_qos() if latched else ()
        try:
            conn = self._writer.add_connection(topic, msgtype, typestore=jazzy_typestore(), offered_qos_profiles=qos)
        except Exception as exc:
            raise BagError(f"bag {self.path}: cannot add topic {topic} ({msgtype}): {_describe(exc)}") from exc
        self._conns[topic] = (conn, msgtype)

    def _conn(self, topic: str) -> tuple[Any, str]:
        if self._writer is None:
            raise BagError(f"bag {self.path} is not open for writing")
        try:
            return self._conns[topic]
        except KeyError:
            raise BagError(f"bag {self.path}: topic {topic} was not added (call add_topic first)") from None

    def write(self, topic: str, t_ns: int, msg: Any) -> None:
        """Serialize ``msg`` (rosbags Jazzy class) and store it at log time ``t_ns``."""
        from msg_adapters.typesys import jazzy_typestore

        conn, msgtype = self._conn(topic)
        try:
            data = jazzy_typestore().serialize_cdr(msg, msgtype)
        except Exception as exc:
            raise BagError(
                f"bag {self.path}: cannot serialize a {type(msg).__name__} as {msgtype} on topic {topic} "
                f"at {_fmt_time(int(t_ns))}: {_describe(exc)}"
            ) from exc
        self._writer.write(conn, int(t_ns), data)

    def write_raw(self, topic: str, t_ns: int, data: bytes | memoryview) -> None:
        """Store serialized CDR ``data`` at log time ``t_ns``."""
        conn, _ = self._conn(topic)
        self._writer.write(conn, int(t_ns), data)


def _latched_qos() -> tuple[Any, ...]:
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

    never = QosTime(sec=2147483647, nsec=4294967295)
    return (
        Qos(
            history=QosHistory.KEEP_LAST,
            depth=1,
            reliability=QosReliability.RELIABLE,
            durability=QosDurability.TRANSIENT_LOCAL,
            deadline=never,
            lifespan=never,
            liveliness=QosLiveliness.AUTOMATIC,
            liveliness_lease_duration=never,
            avoid_ros_namespace_conventions=False,
        ),
    )


def write_bag(
    path: str | Path,
    topics: dict[str, str],
    messages: Iterable[tuple[str, int, Any]],
    *,
    storage: str = "mcap",
) -> Path:
    """Write ``messages`` ``(topic, log_time_ns, msg)`` to a new rosbag2 at ``path``.

    ``topics``: topic -> message type, registered up front (so empty topics exist too).
    Messages need not be sorted; readers return them in log-time order.
    """
    with BagWriter(path, storage=storage) as writer:
        for topic, msgtype in topics.items():
            writer.add_topic(topic, msgtype)
        for topic, t_ns, msg in messages:
            writer.write(topic, t_ns, msg)
    return Path(path)


def qos_profile(reliable: bool = True, depth: int = 10, transient_local: bool = False) -> Any:
    """A rosbags Qos (for ``offered_qos_profiles`` in metadata.yaml)."""
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

    never = QosTime(sec=2147483647, nsec=4294967295)
    return Qos(
        history=QosHistory.KEEP_LAST,
        depth=int(depth),
        reliability=QosReliability.RELIABLE if reliable else QosReliability.BEST_EFFORT,
        durability=QosDurability.TRANSIENT_LOCAL if transient_local else QosDurability.VOLATILE,
        deadline=never,
        lifespan=never,
        liveliness=QosLiveliness.AUTOMATIC,
        liveliness_lease_duration=never,
        avoid_ros_namespace_conventions=False,
    )


def _file_target(target: Path) -> Path:
    """A path whose ``/ name`` is ``target``: rosbags' MCAP storage opens ``path / f'{path.name}.mcap'``,
    so this lets it write a storage file of any name straight into an existing bag folder."""

    class _Target(type(Path())):  # type: ignore[misc]
        def __truediv__(self, key: Any) -> Path:
            return target

    return _Target(target.with_suffix(""))  # type: ignore[no-any-return]


class SplitBagWriter:
    """One rosbag2 (MCAP) of several storage files in ``folder``: ``<stem>_0.mcap``, ``<stem>_1.mcap`` ...

    The layout of ``ros2 bag record --max-bag-size``: ``add_topic`` first (``qos``: the offered
    QoS profiles to record, or ``latched``), ``write_raw``; :meth:`split` closes the open file
    (its index and summary written) and opens the next; after each close ``metadata.yaml`` is
    rewritten (atomically) to list every closed file with its start, duration and message
    count.  ``folder`` may exist (other files in it are left alone) but must hold no
    metadata.yaml.  ``writer`` is the open file's rosbags writer (for
    :func:`kls_fusion.nodes.recorder_node.flush_bag`).
    """

    def __init__(self, folder: str | Path, *, stem: str | None = None) -> None:
        self.folder = Path(folder)
        self.stem = stem or self.folder.name
        self._topics: dict[str, tuple[str, tuple[Any, ...]]] = {}
        self._writer: Any = None
        self._conns: dict[str, Any] = {}
        self.files: list[dict[str, Any]] = []  # closed files: path, start, duration, count, per topic
        self.index = 0
        self.current: Path | None = None

    @property
    def metadata_path(self) -> Path:
        return self.folder / "metadata.yaml"

    def open(self) -> SplitBagWriter:
        self.folder.mkdir(parents=True, exist_ok=True)
        if self.metadata_path.exists():
            raise BagError(f"cannot write bag {self.folder}: it holds a bag already (metadata.yaml)")
        return self

    def add_topic(self, topic: str, msgtype: str, *, latched: bool = False, qos: Sequence[Any] = ()) -> None:
        self._topics[topic] = (msgtype, tuple(qos) if qos else (_latched_qos() if latched else ()))
        if self._writer is not None and topic not in self._conns:
            self._add(topic)

    def _add(self, topic: str) -> None:
        from msg_adapters.typesys import jazzy_typestore

        msgtype, qos = self._topics[topic]
        try:
            self._conns[topic] = self._writer.add_connection(topic, msgtype, typestore=jazzy_typestore(),
                                                             offered_qos_profiles=qos)
        except Exception as exc:
            raise BagError(f"bag {self.folder}: cannot add topic {topic} ({msgtype}): {_describe(exc)}") from exc

    def _open_file(self) -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer

        target = self.folder / f"{self.stem}_{self.index}.mcap"
        if target.exists():
            raise BagError(f"cannot write bag {self.folder}: {target.name} exists already")

        class _FileWriter(Writer):  # type: ignore[misc]
            def open(self) -> None:  # the folder exists; the storage file is ``target``
                self.storage = self.STORAGE_PLUGINS[self.storage_plugin](_file_target(target), self.compression_mode)

        try:
            writer = _FileWriter(self.folder / f".{target.stem}", version=ROS2_BAG_VERSION,
                                 storage_plugin=StoragePlugin.MCAP)
            writer.metapath = self.folder / f".{target.stem}.metadata.yaml"
            writer.open()
            bio = getattr(writer.storage, "bio", None)
            if bio is not None:
                bio.flush()  # the MCAP header on disk: an unfinished file is recognisably MCAP
        except Exception as exc:
            raise BagError(f"cannot write bag {self.folder} ({target.name}): {_describe(exc)}") from exc
        self._writer = writer
        self._conns = {}
        self.current = target
        for topic in self._topics:
            self._add(topic)

    @property
    def writer(self) -> Any:
        if self._writer is None:
            self._open_file()
        return self._writer

    def write_raw(self, topic: str, t_ns: int, data: bytes | memoryview) -> None:
        writer = self.writer
        conn = self._conns.get(topic)
        if conn is None:
            raise BagError(f"bag {self.folder}: topic {topic} was not added (call add_topic first)")
        writer.write(conn, int(t_ns), data)

    def _close_file(self) -> None:
        import yaml

        writer, self._writer = self._writer, None
        if writer is None:
            return
        try:
            writer.close()
        except Exception as exc:
            raise BagError(f"cannot finish bag {self.folder} ({self.current}): {_describe(exc)}") from exc
        part = writer.metapath
        info = yaml.safe_load(part.read_text())["rosbag2_bagfile_information"]
        part.unlink()
        assert self.current is not None
        self.files.append({"path": self.current.name, "info": info})
        self.index += 1
        self._write_metadata()

    def _write_metadata(self) -> None:
        import yaml

        files = [f for f in self.files if f["info"]["message_count"] > 0] or self.files[:1]
        topics: dict[str, dict[str, Any]] = {}
        for f in files:
            for t in f["info"]["topics_with_message_count"]:
                name = t["topic_metadata"]["name"]
                if name in topics:
                    topics[name]["message_count"] += t["message_count"]
                else:
                    topics[name] = {"topic_metadata": t["topic_metadata"], "message_count": t["message_count"]}
        starts = [f["info"]["starting_time"]["nanoseconds_since_epoch"] for f in files if f["info"]["message_count"]]
        ends = [f["info"]["starting_time"]["nanoseconds_since_epoch"] + f["info"]["duration"]["nanoseconds"]
                for f in files if f["info"]["message_count"]]
        start = min(starts) if starts else 0
        first = files[0]["info"]
        meta = {"rosbag2_bagfile_information": {
            "version": first["version"],
            "storage_identifier": "mcap",
            "relative_file_paths": [f["path"] for f in files],
            "duration": {"nanoseconds": (max(ends) - start) if ends else 0},
            "starting_time": {"nanoseconds_since_epoch": start},
            "message_count": sum(f["info"]["message_count"] for f in files),
            "topics_with_message_count": list(topics.values()),
            "compression_format": "",
            "compression_mode": "",
            "files": [{"path": f["path"], "starting_time": f["info"]["starting_time"],
                       "duration": f["info"]["duration"], "message_count": f["info"]["message_count"]}
                      for f in files],
            "custom_data": None,
            "ros_distro": "rosbags",
        }}
        for f in self.files:  # empty files (a split with no message) are not part of the bag
            if f not in files:
                (self.folder / f["path"]).unlink(missing_ok=True)
        tmp = self.metadata_path.with_suffix(".yaml.tmp")
        tmp.write_text(yaml.safe_dump(meta, sort_keys=False))
        tmp.replace(self.metadata_path)

    def split(self) -> None:
        """Close the open storage file (if any); the next write opens the next one."""
        self._close_file()

    def close(self) -> None:
        """Close the open file and write metadata.yaml (a bag with no file gets one empty file)."""
        if self._writer is None and not self.files:
            self._open_file()
        self._close_file()

    def __enter__(self) -> SplitBagWriter:
        return self.open()

    def __exit__(self, *exc: Any) -> None:
        self.close()
