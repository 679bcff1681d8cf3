"""``kls-fusion info``: bag statistics against known streams, clock checks, command output."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from support.kls_io_helpers import T0, TYPES, sensor_truth, write_ros1, write_truth

import kls_fusion.io.baginfo as baginfo
from kls_fusion.cli import main
from kls_fusion.config import Config, dump_config, replace
from kls_fusion.io.baginfo import bag_info
from kls_fusion.io.bags import write_bag
from kls_fusion.types import ImuSamples
from msg_adapters.builders import tf_message
from msg_adapters.imu import imu_to_msgs


@pytest.fixture(scope="module")
def truth():  # type: ignore[no-untyped-def]
    return sensor_truth(seconds=2.0, points=30)


@pytest.fixture(scope="module")
def bag(tmp_path_factory, truth) -> Path:  # type: ignore[no-untyped-def]
    return write_truth(tmp_path_factory.mktemp("info") / "bag", truth)


def test_stats_of_regular_streams(bag: Path, truth) -> None:  # type: ignore[no-untyped-def]
    info = bag_info(bag)
    assert info.format == "cdr" and info.message_count == len(truth.messages)
    imu, gnss = info.topic("/imu/data"), info.topic("/gnss/fix")
    ang, pts = info.topic("/scanner/frame_angle"), info.topic("/scanner/points")
    assert (imu.count, gnss.count, ang.count, pts.count) == (800, 14, 200, 20)
    assert imu.rate_hz == pytest.approx(400.0, rel=1e-9)
    assert gnss.rate_hz == pytest.approx(7.0, rel=1e-7)
    assert ang.rate_hz == pytest.approx(100.0) and pts.rate_hz == pytest.approx(10.0)
    assert imu.dt_std_s < 1e-9 and gnss.dt_std_s < 1e-9  # stamps rounded to 1 ns
    assert imu.max_gap_s == pytest.approx(0.0025) and imu.span_s == pytest.approx(799 * 0.0025)
    assert imu.stamp_source == "header"
    assert imu.clock_offset_mean_s == pytest.approx(-0.0002) and gnss.clock_offset_mean_s == pytest.approx(-0.04)
    assert gnss.fix_status == {-1: 1, 2: 13}
    assert pts.total_points == 20 * 30 and imu.total_points is None and imu.fix_status is None
    assert info.issues == []
    assert info.roles["imu"] == "/imu/data"


def _imu_bag(path: Path, t_ns: np.ndarray, log_offset_ns: int = 100_000) -> Path:
    n = len(t_ns)
    imu = ImuSamples(t_ns=np.asarray(t_ns, np.int64), gyro=np.zeros((n, 3)), accel=np.zeros((n, 3)))
    msgs = [("/imu/data", T0 + k * 2_500_000 + log_offset_ns, m) for k, m in enumerate(imu_to_msgs(imu))]
    return write_bag(path, {"/imu/data": TYPES["/imu/data"]}, msgs)


def test_jitter_gap_and_chunking(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    dt = np.tile([2_000_000, 3_000_000], 50)  # mean 2.5 ms, std 0.5 ms
    dt[60] = 100_000_000  # one 0.1 s gap
    t = T0 + np.concatenate([[0], np.cumsum(dt)])
    bag = _imu_bag(tmp_path / "b", t)
    for chunk in (65536, 7):  # streaming statistics agree whatever the chunk size
        monkeypatch.setattr(baginfo, "_CHUNK", chunk)
        s = bag_info(bag).topic("/imu/data")
        d = np.diff(t) * 1e-9
        assert s.count == 101
        assert s.dt_mean_s == pytest.approx(d.mean(), rel=1e-12)
        assert s.dt_std_s == pytest.approx(d.std(), rel=1e-9)
        assert s.max_gap_s == pytest.approx(0.1) and s.max_gap_at_ns == int(t[61])
        assert s.rate_hz == pytest.approx(100 / ((t[-1] - t[0]) * 1e-9))


def test_clock_problems_are_flagged(tmp_path: Path) -> None:
    t = T0 + np.arange(20, dtype=np.int64) * 2_500_000
    t[5] = t[4]  # duplicate
    t[10] = t[9] - 1_000_000  # goes backwards
    info = bag_info(_imu_bag(tmp_path / "b", t))
    s = info.topic("/imu/data")
    assert (s.n_duplicates, s.n_backwards) == (1, 1)
    text = " ".join(info.issues)
    assert "1 header stamps go backwards" in text and "1 duplicate header stamps" in text
    assert "configured gnss topic /gnss/fix is not in the bag" in text


def test_topic_clocks_disagree(tmp_path: Path) -> None:
    skewed = sensor_truth(seconds=1.0, gnss_log_delay_ns=-2_500_000_000)
    info = bag_info(write_truth(tmp_path / "b", skewed))
    msg = [i for i in info.issues if "clocks disagree" in i]
    assert len(msg) == 1 and "/gnss/fix" in msg[0] and "2.500 s" in msg[0]


def test_ros1_bag_and_headerless_topic(tmp_path: Path, truth) -> None:  # type: ignore[no-untyped-def]
    info = bag_info(write_ros1(tmp_path / "r.bag", truth))
    assert info.format == "ros1"
    assert info.topic("/imu/data").rate_hz == pytest.approx(400.0)
    assert info.topic("/gnss/fix").fix_status == {-1: 1, 2: 13}
    assert info.topic("/scanner/points").total_points == 600
    tf = [("/tf", T0 + k * 10_000_000, tf_message([(T0 + k, "map", "imu", [0, 0, 0], [0, 0, 0, 1])]))
          for k in range(5)]
    s = bag_info(write_bag(tmp_path / "tf", {"/tf": "tf2_msgs/msg/TFMessage"}, tf)).topic("/tf")
    assert s.stamp_source == "log" and s.rate_hz == pytest.approx(100.0)


def test_info_command_output(bag: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["info", str(bag)]) == 0
    out = capsys.readouterr().out
    for text in ("/imu/data [imu]", "sensor_msgs/msg/Imu", "400.00", "/gnss/fix: fix status: GBAS/RTK 13, no fix 1",
                 "/scanner/points: 600 points in total", "checks: ok"):
        assert text in out, text
    cfg = tmp_path / "cfg.yaml"
    dump_config(replace(Config(), topics={"imu": "/other/imu"}), cfg)
    assert main(["info", str(bag), "--config", str(cfg)]) == 1  # a required topic is missing: exit 1
    captured = capsys.readouterr()
    out = captured.out
    assert "/imu/data [imu]" not in out and "FAIL  imu          configured topic topics.imu = /other/imu is not in" in out
    assert "checks: 1 configured topic(s) failed" in out and "checks: ok" not in out
    err = " ".join(captured.err.split())  # the message is wrapped to the terminal width
    assert "cannot be processed with config" in err and "/other/imu" in err


def test_info_command_bad_bag(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    junk = tmp_path / "x.mcap"
    junk.write_bytes(b"\x89MCAP0\r\n" + b"\x00" * 64)
    assert main(["info", str(junk)]) == 1
    assert "cannot open bag" in capsys.readouterr().err


def test_info_config_checks_every_configured_topic(tmp_path: Path, truth,  # type: ignore[no-untyped-def]
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    # the points topic is registered but empty, the encoder topic is absent
    bag = write_truth(tmp_path / "b", truth, topics={t: TYPES[t] for t in ("/imu/data", "/gnss/fix")})
    with __import__("kls_fusion.io.bags", fromlist=["BagWriter"]).BagWriter(tmp_path / "e") as w:
        for t in ("/imu/data", "/gnss/fix", "/scanner/points"):
            w.add_topic(t, TYPES[t])
        for topic, t_ns, msg in truth.messages:
            if topic in ("/imu/data", "/gnss/fix"):
                w.write(topic, t_ns, msg)
    cfg = tmp_path / "cfg.yaml"
    dump_config(Config(), cfg)
    for path, missing in ((bag, "is not in the bag"), (tmp_path / "e", "has no messages")):
        assert main(["info", str(path), "--config", str(cfg)]) == 1
        captured = capsys.readouterr()
        lines = {ln.split()[1]: ln for ln in captured.out.splitlines()
                 if ln.startswith(("  ok", "  warn", "  FAIL"))}
        assert lines["imu"].startswith("  ok") and "800 messages, 400.00 Hz, stamps in order" in lines["imu"]
        assert lines["gnss"].startswith("  ok")
        assert lines["points"].startswith("  FAIL") and missing in lines["points"]
        assert lines["frame_angle"].startswith("  warn") and "not in the bag" in lines["frame_angle"]
        assert "not rotating" in lines["frame_angle"]
        assert "checks: ok" not in captured.out
        assert "checks: 1 configured topic(s) failed, 1 with warnings" in captured.out
        err = " ".join(captured.err.split())
        assert "/scanner/points" in err and "cannot be processed" in err
    # without --config the same bag is described (exit 0) and the findings are printed
    assert main(["info", str(tmp_path / "e")]) == 0
    assert "FAIL  points" in capsys.readouterr().out


def test_stamp_order_and_gaps_are_named_with_times(tmp_path: Path) -> None:
    t = T0 + np.arange(400, dtype=np.int64) * 2_500_000
    t[100] = t[99] - 1_000_000  # back by 3.5 ms at 0.25 s
    t[300:] += 200_000_000  # a 0.2 s gap from 0.7475 s
    info = bag_info(_imu_bag(tmp_path / "b", t, log_offset_ns=0))
    (imu,) = [c for c in info.checks if c.name == "bag.imu"]
    assert imu.status == "warn"
    assert "1 header stamps go backwards (non-monotonic), the first at 0.2465 s (2023-11-14 22:13:20.246 UTC) " \
           "after 0.2475 s" in imu.reason
    assert "gaps longer than 5 x the mean interval 3.0 ms: 0.203 s from 0.7475 s (2023-11-14 22:13:20.747 UTC)" \
        in imu.reason
    (s,) = [x for x in info.topics if x.name == "/imu/data"]
    assert s.backwards == [(int(t[99]), int(t[100]))] and s.gaps[0] == (int(t[299]), int(t[300]))


def test_an_index_that_describes_other_data_is_flagged(tmp_path: Path, truth) -> None:  # type: ignore[no-untyped-def]
    """A metadata.yaml written for more messages than the MCAP file holds: info says so and repair
    rewrites the bag so that its index matches its messages."""
    import shutil

    from kls_fusion.io.repair import repair_bag

    full = write_truth(tmp_path / "full", truth)
    short = write_truth(tmp_path / "short" / "full", sensor_truth(seconds=0.5, points=30))
    shutil.copy(full / "metadata.yaml", short / "metadata.yaml")
    info = bag_info(short)
    text = " ".join(info.issues)
    assert f"but {info.message_count} were read" in text and f"kls-fusion repair {short}" in text
    assert repair_bag(short)["repaired"] is True
    info = bag_info(short)
    assert all(t.indexed_count == t.count for t in info.topics) and not info.issues
