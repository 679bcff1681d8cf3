"""``kls-fusion repair BAG``: make an unfinished recording split readable.

A split whose writer was killed has an MCAP file without summary and footer and no
metadata.yaml.  Its data section is a sequence of records (opcode u8, length u64, body):
schemas (0x03), channels (0x04) and chunks (0x06, holding schema/channel/message records,
compressed with zstd or lz4 or not at all); the recorder flushes a chunk every
``recorder.flush_interval_s``.  Repair reads the records in order up to the first
truncated or corrupt one, keeps every complete chunk's messages, and writes a new bag
with the same topics and serialized messages (through rosbags' writer: a valid summary
and metadata.yaml).  The original folder is kept as ``BAG.unfinished``.  A bag that
already opens is left alone.

Also usable on a bare ``.mcap`` file (the result is written next to it as a bag folder).
"""
from __future__ import annotations

import argparse
import shutil
import struct
import tempfile
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path
from typing import BinaryIO

from kls_fusion.errors import BagError

MAGIC = b"\x89MCAP0\r\n"
OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK, OP_DATA_END, OP_FOOTER = 0x03, 0x04, 0x05, 0x06, 0x0F, 0x02


@dataclass
class Salvage:
    """What could be read from an MCAP file."""

    schemas: dict[int, str] = field(default_factory=dict)  # id -> message type name
    channels: dict[int, tuple[str, int]] = field(default_factory=dict)  # id -> (topic, schema id)
    messages: list[tuple[int, int, bytes]] = field(default_factory=list)  # (log_time, channel, data)
    chunks: int = 0
    complete: bool = False  # footer reached
    stopped_at: int = 0  # file offset where reading stopped
    reason: str = ""


def _string(b: BytesIO) -> str:
    (n,) = struct.unpack("<I", b.read(4))
    return b.read(n).decode()


def _decompress(data: bytes, compression: str, size: int) -> bytes:
    if compression == "":
        return data
    if compression == "zstd":
        try:
            from compression import zstd  # type: ignore[import-not-found]  # Python >= 3.14
        except ImportError:
            from backports import zstd  # type: ignore[no-redef]  # what rosbags uses before 3.14

        return zstd.decompress(data)  # type: ignore[no-any-return]
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.decompress(data)  # type: ignore[no-any-return]
    raise ValueError(f"unknown chunk compression {compression!r}")


def _records(bio: BinaryIO, end: int, out: Salvage, nested: bool) -> None:
    """Parse records from ``bio`` until ``end``; raises ValueError on a truncated record."""
    while bio.tell() < end:
        start = bio.tell()
        head = bio.read(9)
        if len(head) < 9:
            raise ValueError("truncated record header")
        op, length = head[0], struct.unpack("<Q", head[1:])[0]
        if start + 9 + length > end:
            raise ValueError(f"record 0x{op:02x} at {start} runs past the end of the data")
        body = bio.read(length)
        if len(body) < length:
            raise ValueError("truncated record body")
        b = BytesIO(body)
        if op == OP_SCHEMA:
            (sid,) = struct.unpack("<H", b.read(2))
            out.schemas[sid] = _string(b)
        elif op == OP_CHANNEL:
            cid, sid = struct.unpack("<HH", b.read(4))
            out.channels[cid] = (_string(b), sid)
        elif op == OP_MESSAGE:
            cid, _seq, log_time, _pub = struct.unpack("<HIQQ", b.read(22))
            out.messages.append((log_time, cid, body[22:]))
        elif op == OP_CHUNK and not nested:
            _t0, _t1, size, _crc = struct.unpack("<QQQI", b.read(28))
            compression = _string(b)
            (csize,) = struct.unpack("<Q", b.read(8))
            inner = _decompress(b.read(csize), compression, size)
            part = Salvage(dict(out.schemas), dict(out.channels))
            _records(BytesIO(inner), len(inner), part, nested=True)  # a corrupt chunk is dropped whole
            out.schemas, out.channels = part.schemas, part.channels
            out.messages.extend(part.messages)
            out.chunks += 1
        elif op in (OP_DATA_END, OP_FOOTER) and not nested:
            out.complete = True
            out.stopped_at = bio.tell()
            return
        out.stopped_at = bio.tell()


def salvage_mcap(path: str | Path) -> Salvage:
    """Read everything complete from an MCAP file, stopping at the first bad record."""
    out = Salvage()
    p = Path(path)
    with open(p, "rb") as fh:
        if fh.read(8) != MAGIC:
            raise BagError(f"{p} is not an MCAP file (bad magic)")
        out.stopped_at = 8
        size = p.stat().st_size
        try:
            _records(fh, size, out, nested=False)
        except (ValueError, struct.error, UnicodeDecodeError) as exc:
            out.reason = str(exc)
        except Exception as exc:  # decompression errors of a torn chunk
            out.reason = f"{type(exc).__name__}: {exc}"
    return out


def _readable(bag: Path) -> bool:
    from kls_fusion.io.bags import BagReader

    try:
        with BagReader(bag) as reader:
            _ = reader.message_count
        return True
    except Exception:
        return False


def repair_bag(bag: str | Path, *, keep_original: bool = True) -> dict[str, object]:
    """Repair ``bag`` (a rosbag2 folder or an .mcap file) in place; returns a summary."""
    from kls_fusion.io.bags import BagWriter

    path = Path(bag)
    if not path.exists():
        raise BagError(f"cannot repair {path}: no such file or folder")
    if path.is_dir():
        if (path / "metadata.yaml").exists() and _readable(path):
            return {"bag": str(path), "repaired": False, "reason": "bag is readable already"}
        files = sorted(path.glob("*.mcap"))
        if not files:
            raise BagError(f"cannot repair {path}: no .mcap file in it (only MCAP splits can be repaired)")
        target = path
    else:
        files = [path]
        target = path.with_suffix("")
        if target.exists():
            raise BagError(f"cannot repair {path}: {target} exists already")
    parts = [salvage_mcap(f) for f in files]
    schemas: dict[tuple[int, int], str] = {}
    msgs: list[tuple[int, str, bytes]] = []
    topics: dict[str, str] = {}
    for k, s in enumerate(parts):
        for cid, (topic, sid) in s.channels.items():
            msgtype = s.schemas.get(sid, "")
            if msgtype:
                topics[topic] = msgtype
                schemas[(k, cid)] = topic
        for log_time, cid, data in s.messages:
            topic = schemas.get((k, cid))
            if topic is not None:
                msgs.append((log_time, topic, data))
    msgs.sort(key=lambda m: m[0])
    tmp_parent = Path(tempfile.mkdtemp(prefix=".repair_", dir=target.parent))
    tmp = tmp_parent / target.name
    with BagWriter(tmp) as writer:
        skipped = []
        for topic, msgtype in sorted(topics.items()):
            try:
                writer.add_topic(topic, msgtype)
            except BagError:
                skipped.append(topic)
        for log_time, topic, data in msgs:
            if topic not in skipped:
                writer.write_raw(topic, log_time, data)
    if path.is_dir():
        backup = path.with_name(path.name + ".unfinished")
        n = 1
        while backup.exists():
            backup = path.with_name(f"{path.name}.unfinished{n}")
            n += 1
        path.rename(backup)
        if not keep_original:
            shutil.rmtree(backup)
    tmp.rename(target)
    tmp_parent.rmdir()
    return {
        "bag": str(target),
        "repaired": True,
        "messages": len(msgs) - sum(1 for m in msgs if m[1] in skipped),
        "topics": {t: sum(1 for m in msgs if m[1] == t) for t in topics if t not in skipped},
        "chunks": sum(p.chunks for p in parts),
        "skipped_topics": skipped,
        "stopped": [p.reason or ("complete" if p.complete else "end of file") for p in parts],
        "last_log_time_ns": msgs[-1][0] if msgs else None,
    }


def run(args: argparse.Namespace) -> int:
    rep = repair_bag(args.bag)
    if not rep["repaired"]:
        print(f"{rep['bag']}: {rep['reason']}; nothing to do")
        return 0
    topics = rep["topics"]
    assert isinstance(topics, dict)
    print(f"repaired {rep['bag']}: {rep['messages']} messages from {rep['chunks']} chunks ("
          + ", ".join(f"{t} {n}" for t, n in sorted(topics.items())) + ")")
    if rep["skipped_topics"]:
        print(f"skipped topics with message types unknown to ROS 2 Jazzy: {rep['skipped_topics']}")
    print(f"the unfinished original is kept next to it ({Path(str(rep['bag'])).name}.unfinished)")
    return 0
