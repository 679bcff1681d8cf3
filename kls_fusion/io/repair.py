"""Repair of an unfinished recording split (the library behind ``kls-fusion repair BAG``).

A split whose writer was killed has an MCAP file without summary and footer and no
metadata.yaml.  Its data section is a sequence of records (opcode u8, length u64, body):
schemas (0x03), channels (0x04) and chunks (0x06, holding schema/channel/message records,
compressed with zstd or lz4 or not at all); the recorder flushes a chunk every
``recorder.flush_interval_s``.  Repair reads the records in order up to the first
truncated one and keeps the messages of every chunk that is intact: its sizes agree, it
decompresses, its CRC (when the writer stored one) matches, every record inside parses and
every message's log time lies in the chunk's time range; a chunk that fails one of these is
dropped whole and named in the summary.  The kept messages are written into a new bag with
the same topics and serialized messages (through rosbags' writer: a valid summary and
metadata.yaml), which is read back and must hold exactly the messages recovered.

* A split folder: the original folder is kept as ``BAG.unfinished``; the repaired bag
  takes its name.  A bare ``.mcap`` file: the bag is written next to it (``BAG`` without
  the suffix) and the file stays as it is.
* A split that a running recorder holds (its ``recording.lock``, see
  :mod:`kls_fusion.io.splits`) is refused with :class:`~kls_fusion.io.splits.SplitInUseError`.
* A bag that reads completely already is left alone.
* Nothing recoverable (no intact chunk with messages) is a :class:`BagError`; the user's
  files are left exactly as they were.

Two passes over the file keep the memory bounded by one chunk (the first counts, the
second writes).
"""
from __future__ import annotations

import shutil
import struct
import tempfile
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path
from typing import BinaryIO

from kls_fusion.errors import BagError
from kls_fusion.io.splits import check_not_recording, unfinished_reason

MAGIC = b"\x89MCAP0\r\n"
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
OP_DATA_END = 0x0F
KNOWN_OPS = set(range(0x01, 0x10))


@dataclass
class Salvage:
    """What could be read from an MCAP file.

    messages: (log_time ns, channel id, serialized data) of the intact chunks, in file
    order (only filled by :func:`salvage_mcap`); bad_chunks: (file offset, reason) of the
    chunks dropped; stopped_at: file offset where reading stopped; reason: why it stopped
    before the footer ('' if it reached the footer or the end of the file cleanly).
    """

    schemas: dict[int, str] = field(default_factory=dict)  # id -> message type name
    channels: dict[int, tuple[str, int]] = field(default_factory=dict)  # id -> (topic, schema id)
    messages: list[tuple[int, int, bytes]] = field(default_factory=list)
    chunks: int = 0
    bad_chunks: list[tuple[int, str]] = field(default_factory=list)
    unknown_channel_messages: int = 0
    complete: bool = False  # footer reached
    stopped_at: int = 0
    reason: str = ""


class _Corrupt(ValueError):
    pass


def _string(b: BytesIO) -> str:
    raw = b.read(4)
    if len(raw) < 4:
        raise _Corrupt("truncated string length")
    (n,) = struct.unpack("<I", raw)
    data = b.read(n)
    if len(data) < n:
        raise _Corrupt("string runs past its record")
    try:
        return data.decode()
    except UnicodeDecodeError as exc:
        raise _Corrupt(f"string is not UTF-8 ({exc})") from None


def _unpack(fmt: str, b: BytesIO) -> tuple[int, ...]:
    size = struct.calcsize(fmt)
    raw = b.read(size)
    if len(raw) < size:
        raise _Corrupt("record shorter than its fields")
    return struct.unpack(fmt, raw)


def _decompress(data: bytes, compression: str) -> bytes:
    if compression == "":
        return data
    try:
        if compression == "zstd":
            try:
                from compression import zstd  # type: ignore[import-not-found]  # Python >= 3.14
            except ImportError:
                from backports import zstd  # type: ignore[no-redef]  # what rosbags uses before 3.14
            return zstd.decompress(data)  # type: ignore[no-any-return]
        if compression == "lz4":
            import lz4.frame  # type: ignore[import-untyped]

            return lz4.frame.decompress(data)  # type: ignore[no-any-return]
    except Exception as exc:  # each library has its own error class
        raise _Corrupt(f"{compression} data do not decompress ({type(exc).__name__}: {exc})") from None
    raise _Corrupt(f"unknown chunk compression {compression!r}")


def _inner_records(inner: bytes, t_lo: int, t_hi: int, schemas: dict[int, str],
                   channels: dict[int, tuple[str, int]]) -> list[tuple[int, int, bytes]]:
    """Parse the records of a decompressed chunk into ``schemas``/``channels``; its messages.

    Strict: any record that does not parse, or a message outside [t_lo, t_hi], is _Corrupt.
    """
    b = BytesIO(inner)
    end = len(inner)
    msgs: list[tuple[int, int, bytes]] = []
    while b.tell() < end:
        start = b.tell()
        head = b.read(9)
        if len(head) < 9:
            raise _Corrupt(f"truncated record header at chunk offset {start}")
        op, length = head[0], struct.unpack("<Q", head[1:])[0]
        if start + 9 + length > end:
            raise _Corrupt(f"record 0x{op:02x} at chunk offset {start} runs past the chunk")
        body = b.read(length)
        rb = BytesIO(body)
        if op == OP_SCHEMA:
            (sid,) = _unpack("<H", rb)
            schemas[sid] = _string(rb)
        elif op == OP_CHANNEL:
            cid, sid = _unpack("<HH", rb)
            channels[cid] = (_string(rb), sid)
        elif op == OP_MESSAGE:
            cid, _seq, log_time, _pub = _unpack("<HIQQ", rb)
            if not t_lo <= log_time <= t_hi:
                raise _Corrupt(f"a message's log time {log_time} lies outside the chunk's range [{t_lo}, {t_hi}]")
            msgs.append((log_time, cid, body[22:]))
        elif op not in KNOWN_OPS:
            raise _Corrupt(f"unknown record 0x{op:02x} inside the chunk")
    return msgs


def iter_mcap(path: str | Path, out: Salvage) -> Iterator[list[tuple[int, int, bytes]]]:
    """Yield the messages of each intact chunk of the MCAP file at ``path`` (see the module docstring).

    ``out`` collects schemas, channels, chunk counts and where / why reading stopped.
    Messages of channels with no known channel record are counted in
    ``out.unknown_channel_messages`` and left out.
    """
    p = Path(path)
    try:
        fh: BinaryIO = open(p, "rb")  # noqa: SIM115
        size = p.stat().st_size
    except OSError as exc:
        raise BagError(f"cannot read {p}: {exc}") from exc
    with fh:
        if fh.read(8) != MAGIC:
            raise BagError(f"{p} is not an MCAP file (it does not start with the MCAP magic)")
        out.stopped_at = 8
        while fh.tell() < size:
            start = fh.tell()
            head = fh.read(9)
            if len(head) < 9:
                out.reason = f"truncated record header at offset {start}"
                return
            op, length = head[0], struct.unpack("<Q", head[1:])[0]
            if start + 9 + length > size:
                out.reason = f"record 0x{op:02x} at offset {start} runs past the end of the file (truncated)"
                return
            if op == OP_CHUNK:
                body = fh.read(length)
                try:
                    msgs = _chunk(body, out)
                except _Corrupt as exc:
                    out.bad_chunks.append((start, str(exc)))
                else:
                    out.chunks += 1
                    known = [m for m in msgs if m[1] in out.channels]
                    out.unknown_channel_messages += len(msgs) - len(known)
                    if known:
                        yield known
            elif op in (OP_SCHEMA, OP_CHANNEL, OP_MESSAGE):  # records outside chunks (other writers)
                body = fh.read(length)
                try:
                    msgs = _inner_records(head + body, 0, 2**64 - 1, out.schemas, out.channels)
                except _Corrupt as exc:
                    out.bad_chunks.append((start, str(exc)))
                else:
                    known = [m for m in msgs if m[1] in out.channels]
                    out.unknown_channel_messages += len(msgs) - len(known)
                    if known:
                        yield known
            elif op in (OP_DATA_END, OP_FOOTER):
                out.complete = True
                out.stopped_at = start + 9 + length
                return
            else:
                if op not in KNOWN_OPS:  # not an MCAP record: a damaged opcode (a chunk may be lost with it)
                    out.bad_chunks.append((start, f"unknown record 0x{op:02x} of {length} bytes skipped"))
                fh.seek(length, 1)
            out.stopped_at = fh.tell()


def _chunk(body: bytes, out: Salvage) -> list[tuple[int, int, bytes]]:
    b = BytesIO(body)
    t_lo, t_hi, size, crc = _unpack("<QQQI", b)
    compression = _string(b)
    (csize,) = _unpack("<Q", b)
    if b.tell() + csize != len(body):
        raise _Corrupt(f"chunk says {csize} bytes of records but holds {len(body) - b.tell()}")
    inner = _decompress(b.read(csize), compression)
    if len(inner) != size:
        raise _Corrupt(f"chunk records are {len(inner)} bytes, the chunk says {size}")
    if crc and zlib.crc32(inner) != crc:
        raise _Corrupt("chunk CRC does not match its records")
    schemas, channels = dict(out.schemas), dict(out.channels)
    msgs = _inner_records(inner, t_lo, t_hi, schemas, channels)
    out.schemas, out.channels = schemas, channels  # only an intact chunk defines topics
    return msgs


def salvage_mcap(path: str | Path) -> Salvage:
    """Read everything intact from an MCAP file into a :class:`Salvage` (messages in memory)."""
    out = Salvage()
    for msgs in iter_mcap(path, out):
        out.messages.extend(msgs)
    return out


def _readable(bag: Path) -> bool:
    """True if ``bag`` opens and every message reads, as many as its summary says."""
    from kls_fusion.io.bags import BagReader

    try:
        with BagReader(bag) as reader:
            n = sum(1 for _ in reader.raw_messages())
            return n == reader.message_count
    except BagError:
        return False


@dataclass
class _Plan:
    files: list[Path]
    parts: list[Salvage]
    topics: dict[str, str]  # topic -> msgtype
    counts: dict[str, int]  # topic -> messages recovered


def _topic_of(part: Salvage) -> Callable[[int], tuple[str, str] | None]:
    def topic(cid: int) -> tuple[str, str] | None:
        ch = part.channels.get(cid)
        if ch is None or not part.schemas.get(ch[1]):
            return None
        return ch[0], part.schemas[ch[1]]

    return topic


def _survey(files: list[Path]) -> _Plan:
    """First pass: topics and message counts of what can be recovered."""
    plan = _Plan(files, [], {}, {})
    for f in files:
        part = Salvage()
        per_channel: dict[int, int] = {}
        for msgs in iter_mcap(f, part):
            for _, cid, _ in msgs:
                per_channel[cid] = per_channel.get(cid, 0) + 1
        topic_of = _topic_of(part)
        for cid, n in per_channel.items():
            tt = topic_of(cid)
            if tt is None:
                part.unknown_channel_messages += n
                continue
            topic, msgtype = tt
            if plan.topics.setdefault(topic, msgtype) != msgtype:
                raise BagError(f"cannot repair {f}: topic {topic} has two message types ({plan.topics[topic]}, "
                               f"{msgtype})")
            plan.counts[topic] = plan.counts.get(topic, 0) + n
        plan.parts.append(part)
    return plan


def _why_nothing(plan: _Plan) -> str:
    notes = []
    for f, part in zip(plan.files, plan.parts):
        what = f"{f.name}: {part.chunks} intact chunk(s)"
        if part.bad_chunks:
            what += f", {len(part.bad_chunks)} corrupt ({part.bad_chunks[0][1]})"
        if part.reason:
            what += f"; reading stopped: {part.reason}"
        notes.append(what)
    return "; ".join(notes)


def repair_bag(bag: str | Path, *, keep_original: bool = True) -> dict[str, object]:
    """Repair ``bag`` (a rosbag2 folder or an .mcap file); returns a summary.

    Summary keys: bag (the readable bag), repaired, original (where the input is now),
    messages and topics (read back from the repaired bag), chunks, bad_chunks, skipped_topics,
    unknown_channel_messages, stopped (per file), last_log_time_ns.  Raises SplitInUseError
    for a split a recorder is writing, BagError when nothing can be recovered (files untouched).
    """
    from kls_fusion.io.bags import BagReader, BagWriter

    path = Path(bag)
    if not path.exists():
        raise BagError(f"cannot repair {path}: no such file or folder")
    check_not_recording(path, f"cannot repair {path} (it would be taken from under the recorder)")
    if path.is_dir():
        files = sorted(path.glob("*.mcap"))
        if not files:
            if (path / "metadata.yaml").exists() and _readable(path):
                return {"bag": str(path), "repaired": False, "reason": "bag is readable already"}
            splits = sorted(p for p in path.glob("split_*") if p.is_dir() and not (p / "metadata.yaml").exists())
            if splits:
                raise BagError(f"cannot repair {path}: it is a recording session, not a split; its unfinished "
                               f"split(s): {', '.join(str(p) for p in splits)}")
            raise BagError(f"cannot repair {path}: no .mcap file in it (only MCAP splits can be repaired)")
        if (path / "metadata.yaml").exists() and _readable(path) and unfinished_reason(path) is None:
            return {"bag": str(path), "repaired": False, "reason": "bag is readable already"}
        target = path  # (a bag of several files with an unfinished one: every file merged into one)
        files = [f for f in files if f.stat().st_size > 0] or files  # a file opened but never written: nothing in it
    else:
        if path.suffix != ".mcap":
            raise BagError(f"cannot repair {path}: not an .mcap file (only MCAP recordings can be repaired)")
        if _readable(path):
            return {"bag": str(path), "repaired": False, "reason": "bag is readable already"}
        files = [path]
        target = path.with_suffix("")
        if target.exists():
            raise BagError(f"cannot repair {path}: the output {target} exists already")
    plan = _survey(files)
    total = sum(plan.counts.values())
    if total == 0:
        raise BagError(f"cannot repair {path}: no complete message to recover ({_why_nothing(plan)}); "
                       "nothing was changed")

    try:
        tmp_parent = Path(tempfile.mkdtemp(prefix=".repair_", dir=target.parent))
    except OSError as exc:
        raise BagError(f"cannot repair {path}: cannot write into {target.parent}: {exc}") from exc
    tmp = tmp_parent / target.name
    skipped: list[str] = []
    last = -1
    try:
        with BagWriter(tmp) as writer:
            for topic, msgtype in sorted(plan.topics.items()):
                try:
                    writer.add_topic(topic, msgtype)
                except BagError:
                    skipped.append(topic)
            for f in files:
                part = Salvage()
                for msgs in iter_mcap(f, part):
                    topic_of = _topic_of(part)
                    for log_time, cid, data in msgs:
                        tt = topic_of(cid)
                        if tt is not None and tt[0] not in skipped:
                            writer.write_raw(tt[0], log_time, data)
                            last = max(last, log_time)
        expected = {t: n for t, n in plan.counts.items() if t not in skipped}
        with BagReader(tmp) as reader:
            got = {t: i.count for t, i in reader.topics.items() if i.count}
            n_read = sum(1 for _ in reader.raw_messages())
        if got != expected or n_read != sum(expected.values()):
            raise BagError(f"cannot repair {path}: the repaired bag holds {got} ({n_read} read back), "
                           f"{expected} were recovered; nothing was changed")
        if not expected:
            raise BagError(f"cannot repair {path}: every recovered topic has a message type unknown to ROS 2 "
                           f"Jazzy ({', '.join(skipped)}); nothing was changed")
        original = path
        if path.is_dir():
            backup = path.with_name(path.name + ".unfinished")
            n = 1
            while backup.exists():
                backup = path.with_name(f"{path.name}.unfinished{n}")
                n += 1
            path.rename(backup)
            try:
                tmp.rename(target)
            except OSError:
                backup.rename(path)
                raise
            original = backup
            if not keep_original:
                shutil.rmtree(backup)
        else:
            tmp.rename(target)
    except OSError as exc:
        raise BagError(f"cannot repair {path}: {exc}; nothing was changed") from exc
    finally:
        shutil.rmtree(tmp_parent, ignore_errors=True)
    return {
        "bag": str(target),
        "repaired": True,
        "original": str(original) if keep_original or not path.is_dir() else "",
        "messages": sum(expected.values()),
        "topics": dict(sorted(expected.items())),
        "chunks": sum(p.chunks for p in plan.parts),
        "bad_chunks": [(str(f), off, why) for f, p in zip(files, plan.parts) for off, why in p.bad_chunks],
        "skipped_topics": skipped,
        "unknown_channel_messages": sum(p.unknown_channel_messages for p in plan.parts),
        "stopped": [p.reason or ("complete" if p.complete else "end of file") for p in plan.parts],
        "last_log_time_ns": last,
    }
