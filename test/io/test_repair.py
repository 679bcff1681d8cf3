"""``kls-fusion repair`` / ``info`` / BagReader against damaged MCAP files, and the recorder's split lock.

MCAP files are written in tmp_path by the recorder node or by BagWriter with a chunk flushed
every few messages (as the recorder's flush timer does), then truncated or have bytes
flipped (hypothesis).  Every outcome must be a KlsError with a reason or a correct result:
repair recovers whole chunks, byte-identical, and never invents data.
"""
from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from support.kls_io_helpers import TYPES, sensor_truth

from kls_fusion.cli import main
from kls_fusion.config import Config, replace
from kls_fusion.errors import BagError, KlsError
from kls_fusion.io.baginfo import bag_info
from kls_fusion.io.bags import BagReader, BagWriter
from kls_fusion.io.repair import repair_bag, salvage_mcap
from kls_fusion.io.splits import (
    LOCK_NAME,
    SplitInUseError,
    SplitLock,
    lock_holder,
    unfinished_reason,
)
from kls_fusion.nodes.recorder_node import RecorderNode, flush_bag
from kls_fusion.transport.memory_transport import MemoryTransport

ROOT = Path(__file__).resolve().parents[2]
FLUSH_EVERY = 40  # messages per chunk of the test files


def _snapshot(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder`` (relative path -> bytes): to prove nothing was changed."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _write_chunked(path: Path, messages: list[tuple[str, int, bytes]], topics: dict[str, str], *,
                   close: bool = True) -> tuple[BagWriter, int]:
    """A bag whose chunks hold FLUSH_EVERY messages; returns the writer (open if not ``close``) and the
    number of messages in flushed chunks."""
    w = BagWriter(path).open()
    for t, ty in topics.items():
        w.add_topic(t, ty)
    flushed = 0
    for k, (topic, t_ns, raw) in enumerate(messages, 1):
        w.write_raw(topic, t_ns, raw)
        if k % FLUSH_EVERY == 0:
            assert flush_bag(w)
            flushed = k
    if close:
        w.close()
    return w, flushed


def _raw(bag: Path) -> list[tuple[str, int, bytes]]:
    with BagReader(bag) as r:
        return [(t, n, bytes(d)) for t, n, d, _ in r.raw_messages()]


@pytest.fixture(scope="module")
def source(tmp_path_factory: pytest.TempPathFactory) -> tuple[list[tuple[str, int, bytes]], bytes]:
    """The serialized messages of a 0.5 s sensor bag and the bytes of a complete chunked MCAP of them."""
    truth = sensor_truth(seconds=0.5, points=20)
    ts = __import__("msg_adapters.typesys", fromlist=["jazzy_typestore"]).jazzy_typestore()
    msgs = sorted(((t, n, bytes(ts.serialize_cdr(m, TYPES[t]))) for t, n, m in truth.messages), key=lambda m: m[1])
    d = tmp_path_factory.mktemp("src")
    _write_chunked(d / "bag", msgs, TYPES)
    return msgs, (d / "bag" / "bag.mcap").read_bytes()


def _by_topic(msgs: list[tuple[str, int, bytes]]) -> dict[str, list[tuple[int, bytes]]]:
    out: dict[str, list[tuple[int, bytes]]] = {}
    for t, n, d in msgs:
        out.setdefault(t, []).append((n, d))
    return out


# ---------------------------------------------------------------------------- the split lock


def _recorder(tmp: Path) -> tuple[RecorderNode, MemoryTransport, list[tuple[str, int, bytes]], dict]:
    truth = sensor_truth(seconds=1.0, points=20)
    ts = __import__("msg_adapters.typesys", fromlist=["jazzy_typestore"]).jazzy_typestore()
    msgs = sorted(((t, n, bytes(ts.serialize_cdr(m, TYPES[t]))) for t, n, m in truth.messages), key=lambda m: m[1])
    cfg = replace(Config(), recorder={"min_free_space_mb": 1.0})
    tr = MemoryTransport()
    tr.set_time_ns(msgs[0][1])
    node = RecorderNode(tr, cfg, out_dir=tmp)
    pubs = {t: tr.create_publisher(t, ty) for t, ty in TYPES.items()}
    return node, tr, msgs, pubs


def _publish(tr: MemoryTransport, pubs: dict, msgs: list[tuple[str, int, bytes]]) -> None:
    for topic, t_ns, raw in msgs:
        tr.set_time_ns(t_ns)
        pubs[topic].publish_raw(raw)
        tr.spin_once()


def test_repair_refuses_the_split_a_recorder_writes(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    node, tr, msgs, pubs = _recorder(tmp_path / "rec")
    half = len(msgs) // 2
    _publish(tr, pubs, msgs[:half])
    node.flush()
    split = node.splits[-1]
    assert (split / LOCK_NAME).exists() and lock_holder(split) is not None
    before = _snapshot(split)
    with pytest.raises(SplitInUseError, match=rf"being recorded by process {os.getpid()}") as err:
        repair_bag(split)
    assert isinstance(err.value, BagError) and "cannot repair" in str(err.value)
    with pytest.raises(SplitInUseError):  # the bare file of the split: refused too
        repair_bag(next(split.glob("*.mcap")))
    assert main(["repair", str(split)]) == 1
    assert f"process {os.getpid()}" in capsys.readouterr().err
    assert _snapshot(split) == before and not list(split.parent.glob("*.unfinished*"))
    # info on the open split says it is being recorded (no repair hint)
    with pytest.raises(SplitInUseError, match="being recorded"):
        bag_info(split)
    # the recorder goes on and closes the split: everything, and metadata counts that match the file
    _publish(tr, pubs, msgs[half:])
    node.stop()
    assert not (split / LOCK_NAME).exists() and lock_holder(split) is None
    got = _raw(split)
    assert _by_topic(got) == _by_topic(msgs)
    info = bag_info(split)
    assert all(t.indexed_count == t.count for t in info.topics) and info.message_count == len(msgs)
    assert repair_bag(split)["repaired"] is False


_HOLD = """
import sys, time
sys.path.insert(0, sys.argv[2])
from kls_fusion.io.splits import SplitLock
lock = SplitLock(sys.argv[1]).acquire()
print("locked", flush=True)
time.sleep(60)
"""


def test_a_killed_recorder_leaves_no_held_lock(tmp_path: Path) -> None:
    split = tmp_path / "split_0000"
    split.mkdir()
    proc = subprocess.Popen([sys.executable, "-c", _HOLD, str(split), str(ROOT)], stdout=subprocess.PIPE)
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == b"locked"
        holder = lock_holder(split)
        assert holder is not None and holder["pid"] == proc.pid
        with pytest.raises(SplitInUseError, match=str(proc.pid)):
            SplitLock(split).acquire()
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert (split / LOCK_NAME).exists()  # the file stays, the lock does not
    end = time.monotonic() + 10
    while lock_holder(split) is not None and time.monotonic() < end:
        time.sleep(0.05)
    assert lock_holder(split) is None
    lock = SplitLock(split).acquire()  # a new recorder may take it
    assert lock.held and lock_holder(split) is not None
    lock.release()
    assert not (split / LOCK_NAME).exists()


def test_killed_split_is_repaired_and_every_printed_path_exists(tmp_path: Path, source,  # type: ignore[no-untyped-def]
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    msgs, _ = source
    split = tmp_path / "split_0000"
    writer, flushed = _write_chunked(split, msgs, TYPES, close=False)
    killed = tmp_path / "killed" / "split_0000"  # the split as a SIGKILL leaves it (no footer, no metadata)
    killed.mkdir(parents=True)
    shutil.copy(split / "split_0000.mcap", killed / "split_0000.mcap")
    (killed / LOCK_NAME).write_text('{"pid": 1}')  # a stale lock file of the killed recorder
    writer.close()
    assert unfinished_reason(killed) is not None
    assert main(["repair", str(killed)]) == 0
    out = capsys.readouterr().out
    assert f"{flushed} messages" in out
    kept = tmp_path / "killed" / "split_0000.unfinished"
    assert f"kept as {kept}" in out and kept.is_dir() and (kept / "split_0000.mcap").exists()
    got = _raw(killed)
    assert len(got) == flushed and _by_topic(got) == _by_topic(msgs[:flushed])
    assert unfinished_reason(killed) is None and bag_info(killed).message_count == flushed


def test_repair_of_a_bare_mcap_names_the_files_that_exist(tmp_path: Path, source,  # type: ignore[no-untyped-def]
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    msgs, data = source
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    assert main(["repair", str(cut)]) == 0
    out = capsys.readouterr().out
    assert f"repaired {tmp_path / 'cut'}:" in out and f"the original file {cut} is unchanged" in out
    assert ".unfinished" not in out and not list(tmp_path.glob("*.unfinished*"))
    assert cut.read_bytes() == data[: len(data) * 2 // 3]
    got = _raw(tmp_path / "cut")
    assert 0 < len(got) < len(msgs) and len(got) % FLUSH_EVERY == 0
    assert _by_topic(got) == _by_topic(msgs[: len(got)])
    with pytest.raises(BagError, match="exists already"):  # never overwrites
        repair_bag(cut)
    complete = tmp_path / "whole.mcap"
    complete.write_bytes(data)
    assert repair_bag(complete)["repaired"] is False and not (tmp_path / "whole").exists()


@pytest.mark.parametrize("size", [8, 30, 2048])
def test_a_stub_with_nothing_to_recover_is_an_error_and_changes_nothing(tmp_path: Path, source,  # type: ignore[no-untyped-def]
                                                                        size: int) -> None:
    _, data = source
    split = tmp_path / "rec" / "split_0000"
    split.mkdir(parents=True)
    (split / "split_0000.mcap").write_bytes(data[:size])  # header / part of the first chunk only
    bare = tmp_path / "bare.mcap"
    bare.write_bytes(data[:size])
    before = _snapshot(tmp_path)
    for target in (split, bare):
        with pytest.raises(BagError, match="no complete message to recover.*nothing was changed"):
            repair_bag(target)
        assert main(["repair", str(target)]) == 1
    assert _snapshot(tmp_path) == before
    assert sorted(p.name for p in tmp_path.rglob("*")) == sorted(["rec", "split_0000", "split_0000.mcap", "bare.mcap"])


def test_a_corrupt_chunk_is_dropped_and_named(tmp_path: Path, source) -> None:  # type: ignore[no-untyped-def]
    msgs, data = source
    part = salvage_mcap(_put(tmp_path / "ok.mcap", data))
    assert part.complete and part.chunks == -(-len(msgs) // FLUSH_EVERY) and not part.bad_chunks
    # a message's log time inside the second chunk moved out of the chunk's range
    second = _chunk_offsets(data)[1]
    body = bytearray(data)
    msg_at = second + 9 + 40  # the first message record, after the chunk's fields (no compression)
    assert data[msg_at] == 0x05
    body[msg_at + 9 + 6 + 7] ^= 0x40  # high byte of the log time
    bad = salvage_mcap(_put(tmp_path / "bad.mcap", bytes(body)))
    assert bad.chunks == part.chunks - 1 and len(bad.bad_chunks) == 1 and "log time" in bad.bad_chunks[0][1]
    rep = repair_bag(tmp_path / "bad.mcap")
    assert rep["messages"] == len(msgs) - FLUSH_EVERY and rep["bad_chunks"][0][1] == second


def _put(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path


def _chunk_offsets(data: bytes) -> list[int]:
    import struct

    offs, pos = [], 8
    while pos + 9 <= len(data):
        op, n = data[pos], struct.unpack("<Q", data[pos + 1: pos + 9])[0]
        if op == 0x06:
            offs.append(pos)
        if op == 0x0F:
            break
        pos += 9 + n
    return offs


# ---------------------------------------------------------------------------- info hints and checks


def test_info_suggests_repair_for_unfinished_bags(tmp_path: Path, source,  # type: ignore[no-untyped-def]
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    _, data = source
    split = tmp_path / "split_0000"
    split.mkdir()
    (split / "split_0000.mcap").write_bytes(data[: len(data) // 2])
    cut = _put(tmp_path / "cut.mcap", data[: len(data) // 2])
    for bag in (split, cut):
        with pytest.raises(BagError, match=f"kls-fusion repair {bag}"):
            bag_info(bag)
        assert main(["info", str(bag)]) == 1
        err = capsys.readouterr().err.replace("\n", " ")
        assert "looks unfinished" in err and "kls-fusion repair" in err
    junk = _put(tmp_path / "junk.bag", b"not a bag at all")
    with pytest.raises(BagError) as exc:
        bag_info(junk)
    assert "kls-fusion repair" not in str(exc.value)


# ---------------------------------------------------------------------------- attacks (hypothesis)


def _outcome(path: Path, msgs: list[tuple[str, int, bytes]]) -> None:
    """info, BagReader and repair on a damaged file: a KlsError or a result consistent with the source."""
    try:
        info = bag_info(path)
        assert info.message_count <= len(msgs) + 1  # a flipped byte may not invent a chunk of messages
    except KlsError:
        pass
    try:
        _raw(path)
    except KlsError:
        pass
    try:
        rep = repair_bag(path)
    except KlsError as exc:
        assert str(exc)
        return
    if not rep["repaired"]:
        return
    got = _raw(Path(str(rep["bag"])))
    assert len(got) == rep["messages"] > 0
    # never invents data: every recovered payload is one of the source's, but for the one a flip hit
    extra = Counter(d for _, _, d in got) - Counter(d for _, _, d in msgs)
    assert sum(extra.values()) <= 1


@pytest.mark.slow  # fast loop: test_truncated_and_flipped_unfinished_splits
@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(cut=st.floats(0.0, 1.0))
def test_truncated_files(source, cut: float) -> None:  # type: ignore[no-untyped-def]
    msgs, data = source
    n = int(cut * len(data))
    with tempfile.TemporaryDirectory() as d:
        split = Path(d) / "split_0000"
        split.mkdir()
        path = _put(split / "split_0000.mcap", data[:n])
        _outcome(split, msgs)
        if (split / "metadata.yaml").exists():  # repaired: whole chunks, per topic the first messages
            got = _by_topic(_raw(split))
            ref = _by_topic(msgs)
            assert all(v == ref[k][: len(v)] for k, v in got.items())
            assert sum(map(len, got.values())) in {*range(0, len(msgs), FLUSH_EVERY), len(msgs)}
        else:
            assert path.read_bytes() == data[:n]  # untouched when nothing was recovered


@pytest.mark.slow  # fast loop: test_truncated_and_flipped_unfinished_splits
@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(pos=st.floats(0.0, 1.0), bit=st.integers(0, 7))
def test_byte_flips(source, pos: float, bit: int) -> None:  # type: ignore[no-untyped-def]
    msgs, data = source
    k = min(int(pos * len(data)), len(data) - 1)
    body = bytearray(data)
    body[k] ^= 1 << bit
    with tempfile.TemporaryDirectory() as d:
        path = _put(Path(d) / "flip.mcap", bytes(body))
        _outcome(path, msgs)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(cut=st.floats(0.05, 1.0), flips=st.lists(st.tuples(st.floats(0.0, 1.0), st.integers(0, 255)), max_size=4))
def test_truncated_and_flipped_unfinished_splits(source, cut: float, flips) -> None:  # type: ignore[no-untyped-def]
    msgs, data = source
    body = bytearray(data[: int(cut * len(data))])
    for p, v in flips:
        if body:
            body[min(int(p * len(body)), len(body) - 1)] = v
    with tempfile.TemporaryDirectory() as d:
        split = Path(d) / "split_0000"
        split.mkdir()
        _put(split / "split_0000.mcap", bytes(body))
        try:
            rep = repair_bag(split)
        except KlsError:
            return
        if rep["repaired"]:
            got = _raw(split)
            assert len(got) == rep["messages"]
            extra = Counter(x for _, _, x in got) - Counter(x for _, _, x in msgs)
            assert sum(extra.values()) <= len(flips)


def test_repair_of_a_session_folder_names_its_unfinished_splits(tmp_path: Path, source) -> None:  # type: ignore[no-untyped-def]
    _, data = source
    session = tmp_path / "kls_20240101_000000"
    (session / "split_0001").mkdir(parents=True)
    (session / "split_0001" / "split_0001.mcap").write_bytes(data[:5000])
    with pytest.raises(BagError, match=r"a recording session, not a split; its unfinished split\(s\): .*split_0001"):
        repair_bag(session)
