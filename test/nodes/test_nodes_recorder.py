"""Recorder node over the in-memory transport, and `kls-fusion repair` on unfinished splits."""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from kls_fusion.config import Config, replace
from kls_fusion.errors import ConfigError
from kls_fusion.io.bags import BagReader
from kls_fusion.io.repair import repair_bag, salvage_mcap
from kls_fusion.nodes.recorder_node import RecorderNode, recorded_topics
from kls_fusion.sim.analytic_run import SyntheticSettings, synthesize, write_bag
from kls_fusion.transport.memory_transport import MemoryTransport

NS = 1_000_000_000


@pytest.fixture(scope="module")
def source_bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    run = synthesize(SyntheticSettings(duration_s=6.0, seed=2))
    path = tmp_path_factory.mktemp("src") / "bag"
    write_bag(run, str(path), points_hz=10.0, points_per_message=3000)
    return path


def _play(tr: MemoryTransport, bag: Path, upto_s: float | None = None,
          messages: list[tuple[str, int, bytes]] | None = None) -> list[tuple[str, int, bytes]]:
    """Publish the bag's messages (or ``messages``) on the manual clock = log time."""
    with BagReader(bag) as r:
        pubs = {t: tr.create_publisher(t, i.msgtype) for t, i in r.topics.items()}
        if messages is None:
            messages = [(t, n, bytes(raw)) for t, n, raw, _ in r.raw_messages()]
    sent = []
    t0 = messages[0][1] if messages else 0
    for topic, t_ns, raw in messages:
        if upto_s is not None and t_ns - t0 > upto_s * NS:
            break
        tr.set_time_ns(t_ns)
        pubs[topic].publish_raw(raw)
        tr.spin_once()
        sent.append((topic, t_ns, raw))
    return sent


def _by_topic(msgs: list[tuple[str, int, bytes]]) -> dict[str, list[tuple[int, bytes]]]:
    out: dict[str, list[tuple[int, bytes]]] = {}
    for t, n, d in msgs:
        out.setdefault(t, []).append((n, d))
    return out


def _config(**recorder: object) -> Config:
    """The simulator's config with recorder settings; the disk guard at 1 MB unless given, so that the
    tests do not depend on the free space of the machine they run on (the guard has its own test)."""
    return replace(synthesize(SyntheticSettings(duration_s=1.0)).config,
                   recorder={"min_free_space_mb": 1.0, **recorder})


def _read(bag: Path) -> list[tuple[str, int, bytes]]:
    with BagReader(bag) as r:
        return [(t, n, bytes(raw)) for t, n, raw, _ in r.raw_messages()]


def test_recorder_writes_identical_messages_in_size_splits(tmp_path: Path, source_bag: Path) -> None:
    cfg = _config(split={"size_mb": 0.3})
    tr = MemoryTransport()
    node = RecorderNode(tr, cfg, out_dir=tmp_path)
    sent = _play(tr, source_bag)
    splits = node.stop()
    assert len(splits) >= 3  # 6 s of 3000-point clouds at 10 Hz: ~3 MB over 0.3 MB splits
    got = [m for s in splits for m in _read(s)]
    # byte-identical, per topic in order, at the receive time (manual clock = log time)
    assert _by_topic(got) == _by_topic(sent)
    assert (node.session / "config.yaml").exists()
    diag = node.diagnostics()[0]
    assert diag.level == 2 and diag.values["count /imu/data"] == sum(1 for m in sent if m[0] == "/imu/data")


def test_disk_space_guard_stops_recording(tmp_path: Path, source_bag: Path) -> None:
    cfg = _config(min_free_space_mb=1e12)
    tr = MemoryTransport()
    node = RecorderNode(tr, cfg, out_dir=tmp_path)
    _play(tr, source_bag, upto_s=0.5)
    node.flush()
    assert not node.recording and "free disk space" in node.stopped_reason
    assert node.diagnostics()[0].level == 2
    assert _read(node.splits[0])  # what came before the stop is a complete bag


def test_unfinished_split_is_repaired_up_to_the_last_flush(tmp_path: Path, source_bag: Path) -> None:
    cfg = _config()
    tr = MemoryTransport()
    tr.set_time_ns(_read(source_bag)[0][1])  # the node starts when the data does (one split)
    node = RecorderNode(tr, cfg, out_dir=tmp_path / "rec")
    sent = _play(tr, source_bag, upto_s=3.0)
    node.flush()  # what the flush timer does every recorder.flush_interval_s
    flushed = len(sent)
    everything = _read(source_bag)
    sent += _play(tr, source_bag, messages=everything[flushed:flushed + 300])  # more, never flushed
    # a hard kill: the split as it is on disk now, without summary, footer or metadata.yaml
    split = node.splits[-1]
    killed = tmp_path / "killed" / split.name
    killed.mkdir(parents=True)
    shutil.copy(next(split.glob("*.mcap")), killed / f"{split.name}.mcap")
    assert not (killed / "metadata.yaml").exists()
    partial = salvage_mcap(next(killed.glob("*.mcap")))
    assert not partial.complete and partial.chunks >= 1
    rep = repair_bag(killed)
    assert rep["repaired"] and (killed / "metadata.yaml").exists()
    got = _read(killed)
    assert flushed <= len(got) < len(sent)  # everything up to the flush, not what came after
    # per topic: exactly the first messages that were sent, byte-identical, same receive times
    sent_t, got_t = _by_topic(sent), _by_topic(got)
    for topic, msgs in got_t.items():
        assert msgs == sent_t[topic][:len(msgs)]
    assert (tmp_path / "killed" / f"{split.name}.unfinished").exists()
    assert repair_bag(killed)["repaired"] is False  # readable now: nothing to do
    node.stop()


def test_recorded_topics_from_config() -> None:
    cfg = _config()
    assert set(recorded_topics(cfg)) == {"/imu/data", "/gnss/fix", "/scanner/frame_angle", "/scanner/points"}
    cfg2 = replace(cfg, recorder={"topics": ["/imu/data", "/kls/odometry", "/x:std_msgs/msg/String"]})
    assert recorded_topics(cfg2)["/x"] == "std_msgs/msg/String"
    with pytest.raises(ConfigError, match="recorder.topics"):
        recorded_topics(replace(cfg, recorder={"topics": ["/unknown"]}))
    assert np.isfinite(cfg.recorder.flush_interval_s)


def test_process_on_stop_starts_kls_fusion_process_per_split(tmp_path: Path, source_bag: Path,
                                                             monkeypatch: pytest.MonkeyPatch) -> None:
    import subprocess

    started = []

    class FakePopen:
        def __init__(self, args: list[str], **kw: object) -> None:
            started.append((args, kw))

    monkeypatch.setattr(subprocess, "Popen", FakePopen)
    cfg = _config(process_on_stop=True, split={"size_mb": 1.0})
    tr = MemoryTransport()
    tr.set_time_ns(_read(source_bag)[0][1])
    node = RecorderNode(tr, cfg, out_dir=tmp_path)
    _play(tr, source_bag)
    splits = node.stop()
    assert len(splits) >= 2  # ~3 MB over 1 MB splits
    assert len(started) == 1 and started[0][1].get("start_new_session") is True  # detached
    script = started[0][0][2]
    for i, split in enumerate(splits):
        assert f"'process' '{split}' '--config'" in script and f"processed_{i:04d}" in script


def test_only_the_open_split_is_locked_and_repair_refuses_it(tmp_path: Path, source_bag: Path) -> None:
    import os

    from kls_fusion.io.splits import LOCK_NAME, SplitInUseError, lock_holder

    cfg = _config(split={"size_mb": 0.3})
    tr = MemoryTransport()
    node = RecorderNode(tr, cfg, out_dir=tmp_path)
    _play(tr, source_bag, upto_s=3.0)
    node.flush()
    *closed, open_split = node.splits
    assert closed  # the size limit rotated the splits
    for split in closed:  # closed: complete, unlocked, nothing to repair
        assert not (split / LOCK_NAME).exists() and lock_holder(split) is None
        assert repair_bag(split)["repaired"] is False
    holder = lock_holder(open_split)
    assert holder is not None and holder["pid"] == os.getpid()
    with pytest.raises(SplitInUseError, match=f"{open_split} is being recorded by process {os.getpid()}"):
        repair_bag(open_split)
    assert not (open_split / "metadata.yaml").exists() and not list(tmp_path.rglob("*.unfinished*"))
    node.stop()
    assert not list(tmp_path.rglob(LOCK_NAME)) and (open_split / "metadata.yaml").exists()
    with BagReader(open_split) as r:  # the index the recorder wrote matches the messages in the file
        assert sum(1 for _ in r.raw_messages()) == r.message_count > 0
