"""Recorder node over the in-memory transport (one rosbag2 of several files), and `kls-fusion repair`
on a recording killed mid-file."""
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


def test_recorder_writes_one_bag_of_several_files_with_identical_messages(tmp_path: Path, source_bag: Path) -> None:
    import yaml

    cfg = _config(**{"split.size_mb": 0.3})
    tr = MemoryTransport()
    node = RecorderNode(tr, cfg, out_dir=tmp_path)
    sent = _play(tr, source_bag)
    (bag,) = node.stop()
    assert bag == node.session and len(node.files) >= 3  # 6 s of 3000-point clouds at 10 Hz over 0.3 MB files
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    # the ros2 bag record --max-bag-size layout: one metadata.yaml listing every storage file
    assert meta["relative_file_paths"] == [f.name for f in node.files] == [f["path"] for f in meta["files"]]
    assert sorted(p.name for p in bag.glob("*.mcap")) == sorted(meta["relative_file_paths"])
    assert meta["message_count"] == len(sent) == sum(f["message_count"] for f in meta["files"])
    qos = {t["topic_metadata"]["name"]: t["topic_metadata"]["offered_qos_profiles"]
           for t in meta["topics_with_message_count"]}
    assert qos["/imu/data"] and qos["/imu/data"][0]["reliability"] == "best_effort"
    got = _read(bag)
    # byte-identical, per topic in order, at the receive time (manual clock = log time)
    assert _by_topic(got) == _by_topic(sent)
    assert (node.session / "config.yaml").exists()
    diag = node.diagnostics()[0]
    assert diag.level == 2 and diag.values["count /imu/data"] == sum(1 for m in sent if m[0] == "/imu/data")


def test_tf_static_is_subscribed_transient_local_and_recorded_latched(tmp_path: Path) -> None:
    import yaml

    cfg = _config(topics=["/imu/data", "/tf_static"])
    tr = MemoryTransport()
    node = RecorderNode(tr, cfg, out_dir=tmp_path)
    assert tr.qos["/tf_static"].durability == "transient_local"
    node.stop()
    meta = yaml.safe_load((node.session / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    qos = {t["topic_metadata"]["name"]: t["topic_metadata"]["offered_qos_profiles"]
           for t in meta["topics_with_message_count"]}
    assert qos["/tf_static"][0]["durability"] == "transient_local"


def test_several_bags_of_one_drive_read_as_one_in_time_order(tmp_path: Path, source_bag: Path) -> None:
    """Two recordings of one drive (a recorder restarted): a list of bags, or their folder, reads as one."""
    msgs = _read(source_bag)
    half = len(msgs) // 2
    drive = tmp_path / "drive"
    for name, part in (("b_second", msgs[half:]), ("a_first", msgs[:half])):
        tr = MemoryTransport()
        node = RecorderNode(tr, _config(**{"split.size_mb": 0.5}), out_dir=drive / name)
        _play(tr, source_bag, messages=part)
        node.stop()
    bags = sorted(drive.glob("*/kls_*"))
    merged = _read(tuple(bags))  # type: ignore[arg-type]
    assert _by_topic(merged) == _by_topic(msgs)
    assert [m[1] for m in merged] == sorted(m[1] for m in merged)
    for p in bags:  # the folder of the bags (no metadata.yaml of its own) stands for them
        # (two recorders started in one second give sessions of one name: keep them apart by their folder)
        shutil.move(str(p), str(drive / f"{p.name}_{p.parent.name}"))
    assert _by_topic(_read(drive)) == _by_topic(msgs)


def test_disk_space_guard_stops_recording(tmp_path: Path, source_bag: Path) -> None:
    cfg = _config(min_free_space_mb=1e12)
    tr = MemoryTransport()
    node = RecorderNode(tr, cfg, out_dir=tmp_path)
    _play(tr, source_bag, upto_s=0.5)
    node.flush()
    assert not node.recording and "free disk space" in node.stopped_reason
    assert node.diagnostics()[0].level == 2
    assert _read(node.session)  # what came before the stop is a complete bag


def test_a_recording_killed_mid_file_is_repaired_up_to_the_last_flush(tmp_path: Path, source_bag: Path) -> None:
    cfg = _config(**{"split.size_mb": 1.0})
    tr = MemoryTransport()
    tr.set_time_ns(_read(source_bag)[0][1])  # the node starts when the data does
    node = RecorderNode(tr, cfg, out_dir=tmp_path / "rec")
    sent = _play(tr, source_bag, upto_s=3.0)
    node.flush()  # what the flush timer does every recorder.flush_interval_s
    flushed = len(sent)
    everything = _read(source_bag)
    sent += _play(tr, source_bag, messages=everything[flushed:flushed + 300])  # more, never flushed
    closed = len(node.bag.files)
    assert closed >= 1  # ~1.5 MB in 3 s: at least one file closed, one open
    # a hard kill: the bag as it is on disk now (the open file without summary or footer)
    killed = tmp_path / "killed" / node.session.name
    shutil.copytree(node.session, killed, ignore=shutil.ignore_patterns("recording.lock"))
    before = _read(killed)  # the closed files read as a bag already
    assert 0 < len(before) < len(sent)
    rep = repair_bag(killed)
    assert rep["repaired"] and (killed / "metadata.yaml").exists()
    got = _read(killed)
    # everything up to the flush or the last closed file, not what came after
    assert max(flushed, len(before)) <= len(got) < len(sent)
    # per topic: exactly the first messages that were sent, byte-identical, same receive times
    sent_t, got_t = _by_topic(sent), _by_topic(got)
    for topic, msgs in got_t.items():
        assert msgs == sent_t[topic][:len(msgs)]
    assert (tmp_path / "killed" / f"{node.session.name}.unfinished").exists()
    assert repair_bag(killed)["repaired"] is False  # readable now: nothing to do
    # the last file alone, as salvaged
    last = sorted(node.session.glob("*.mcap"))[-1]
    partial = salvage_mcap(last)
    assert not partial.complete
    node.stop()


def test_recorded_topics_from_config() -> None:
    cfg = _config()
    assert set(recorded_topics(cfg)) == {"/imu/data", "/gnss/fix", "/scanner/frame_angle", "/scanner/points"}
    cfg2 = replace(cfg, recorder={"topics": ["/imu/data", "/kls/odometry", "/x:std_msgs/msg/String"]})
    assert recorded_topics(cfg2)["/x"] == "std_msgs/msg/String"
    with pytest.raises(ConfigError, match="recorder.topics"):
        recorded_topics(replace(cfg, recorder={"topics": ["/unknown"]}))
    assert np.isfinite(cfg.recorder.flush_interval_s)


def test_process_on_stop_starts_kls_fusion_process_on_the_bag(tmp_path: Path, source_bag: Path,
                                                               monkeypatch: pytest.MonkeyPatch) -> None:
    import subprocess

    started = []

    class FakePopen:
        def __init__(self, args: list[str], **kw: object) -> None:
            started.append((args, kw))

    monkeypatch.setattr(subprocess, "Popen", FakePopen)
    cfg = _config(process_on_stop=True, **{"split.size_mb": 1.0})
    tr = MemoryTransport()
    tr.set_time_ns(_read(source_bag)[0][1])
    node = RecorderNode(tr, cfg, out_dir=tmp_path)
    _play(tr, source_bag)
    (bag,) = node.stop()
    assert len(node.files) >= 2  # ~3 MB over 1 MB files
    assert len(started) == 1 and started[0][1].get("start_new_session") is True  # detached
    args = started[0][0]
    assert args[3:5] == ["process", str(bag)] and args[-1] == str(bag) + "_processed"


def test_the_recording_is_locked_until_it_stops_and_repair_refuses_it(tmp_path: Path, source_bag: Path) -> None:
    import os

    from kls_fusion.io.splits import LOCK_NAME, SplitInUseError, lock_holder

    cfg = _config(**{"split.size_mb": 0.3})
    tr = MemoryTransport()
    node = RecorderNode(tr, cfg, out_dir=tmp_path)
    _play(tr, source_bag, upto_s=3.0)
    node.flush()
    assert len(node.bag.files) >= 1  # the size limit rotated the files
    holder = lock_holder(node.session)
    assert holder is not None and holder["pid"] == os.getpid()
    with pytest.raises(SplitInUseError, match=f"{node.session} is being recorded by process {os.getpid()}"):
        repair_bag(node.session)
    assert not list(tmp_path.rglob("*.unfinished*"))
    node.stop()
    assert not list(tmp_path.rglob(LOCK_NAME)) and (node.session / "metadata.yaml").exists()
    assert repair_bag(node.session)["repaired"] is False
    with BagReader(node.session) as r:  # the index the recorder wrote matches the messages in the files
        assert sum(1 for _ in r.raw_messages()) == r.message_count > 0


def test_a_folder_without_a_bag_is_refused_naming_it(tmp_path: Path) -> None:
    from kls_fusion.errors import BagError
    from kls_fusion.io.bags import bag_paths

    (tmp_path / "empty").mkdir()
    with pytest.raises(BagError, match="no rosbag2 .* in it"):
        bag_paths(tmp_path / "empty")
    with pytest.raises(BagError, match="does not exist"):
        bag_paths([tmp_path / "nope"])
