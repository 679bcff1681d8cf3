"""kls_fusion.io.input_checks: time faults found where they were put, the same in pieces; the CLI's answer."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from kls_fusion.config import Config, InputsConfig, replace
from kls_fusion.errors import DataError
from kls_fusion.io.input_checks import (
    StampMonitor,
    check_bad_fraction,
    find_time_faults,
    time_fault_error,
)

T0 = 1_700_000_000_000_000_000
MS = 1_000_000


@st.composite
def streams(draw: st.DrawFn) -> tuple[np.ndarray, np.ndarray, dict[int, str]]:
    """A 100 Hz stream with faults put at known indices: (stamps, log times, {index: kind})."""
    n = draw(st.integers(2, 300))
    dt = np.full(n - 1, 10 * MS, dtype=np.int64)
    dlog = dt.copy()
    truth: dict[int, str] = {}
    for k in draw(st.lists(st.integers(1, n - 1), unique=True, max_size=6)):
        kind = draw(st.sampled_from(["backward", "clock_jump", "gap", "reorder", "stall"]))
        if kind == "backward":
            dt[k - 1] = -draw(st.integers(60, 10_000)) * MS  # beyond max_backward_s = 0.05 s
        elif kind == "clock_jump":
            dt[k - 1] = draw(st.integers(1_020, 100_000)) * MS  # log time advances 10 ms only
        elif kind == "gap":
            dt[k - 1] = dlog[k - 1] = draw(st.integers(2_100, 9_000)) * MS  # beyond a 2 s limit, log too
        elif kind == "reorder":
            dt[k - 1] = -draw(st.integers(1, 40)) * MS  # within max_backward_s: not a fault
        else:
            dlog[k - 1] = draw(st.integers(0, 3_000)) * MS  # the recorder stalled: the header is fine
        if kind in ("backward", "clock_jump", "gap"):
            truth[k] = kind
    t = T0 + np.concatenate([[0], np.cumsum(dt)])
    log = T0 + 5 * MS + np.concatenate([[0], np.cumsum(dlog)])
    return t, log, truth


@settings(max_examples=200, deadline=None)
@given(streams(), st.data())
def test_faults_are_found_exactly_where_they_were_put_and_the_same_in_pieces(stream, data) -> None:  # type: ignore[no-untyped-def]
    t, log, truth = stream
    faults = find_time_faults(t, topic="/x", max_gap_s=2.0, gap_key="inputs.max_gap.imu_s", log_ns=log)
    assert {f.index: f.kind for f in faults} == truth
    for f in faults:
        assert f.t_before_ns == t[f.index - 1] and f.t_after_ns == t[f.index]
        assert f.jump_s == pytest.approx((t[f.index] - t[f.index - 1]) * 1e-9)
    cfg = replace(Config(), inputs={"max_gap.imu_s": 2.0})
    monitor = StampMonitor("/x", cfg, "imu")
    cuts = sorted(data.draw(st.lists(st.integers(0, len(t)), max_size=5)))
    pieces = []
    for a, b in zip([0] + cuts, cuts + [len(t)]):
        pieces += monitor.check(t[a:b], log[a:b])
    assert [(f.index, f.kind, f.jump_s) for f in pieces] == [(f.index, f.kind, f.jump_s) for f in faults]


def test_without_log_times_a_forward_jump_is_a_gap_and_limits_come_from_the_config() -> None:
    t = T0 + np.array([0, 10, 20, 5_020, 5_030]) * MS
    assert find_time_faults(t, topic="/g") == []  # no gap limit, no log times: nothing to hold it against
    (f,) = find_time_faults(t, topic="/g", max_gap_s=4.0, gap_key="inputs.max_gap.gnss_s")
    assert (f.kind, f.index, f.key) == ("gap", 3, "inputs.max_gap.gnss_s")
    lax = InputsConfig(max_backward_s=1.0)
    assert find_time_faults(T0 + np.array([0, 500, 10]) * MS, topic="/g", inputs=lax) == []
    (b,) = find_time_faults(T0 + np.array([0, 500, 10]) * MS, topic="/g")
    assert b.kind == "backward" and b.jump_s == pytest.approx(-0.49)


def test_the_error_names_topic_time_stamp_jump_and_what_to_do() -> None:
    t = T0 + np.array([0, 10, 20, 30, 20_030]) * MS
    faults = find_time_faults(t, topic="/scanner/points", max_gap_s=10.0, gap_key="inputs.max_gap.points_s",
                              log_ns=t + 3 * MS)
    err = time_fault_error(faults, T0 - 1_000 * MS)
    assert isinstance(err, DataError)
    assert str(err).startswith("topic /scanner/points: no data for 20.000 s after 1.030 s from the start "
                               "(stamp 1700000000.030000000, message 3) until stamp 1700000020.030000000 while the "
                               "bag's log time advanced 20.000 s (more than inputs.max_gap.points_s = 10 s)")
    assert "raise inputs.max_gap.points_s" in str(err)
    assert faults[0].to_dict(T0)["t_s"] == pytest.approx(0.03)


def test_a_few_bad_messages_are_isolated_many_are_refused() -> None:
    cfg = Config()
    check_bad_fraction("/g", 9, 10, cfg)  # fewer than 10: isolated, whatever the fraction
    check_bad_fraction("/g", 50, 1000, cfg)
    with pytest.raises(DataError, match=r"topic /g: 51 of 1000 messages \(5\.1 %\)"):
        check_bad_fraction("/g", 51, 1000, cfg)


# ------------------------------------------------------------------ the command line on faulty bags


@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 4 s simulated car run (the config the simulator writes beside it)."""
    from kls_fusion.cli import main

    out = tmp_path_factory.mktemp("ds") / "ds"
    assert main(["simulate", "--platform", "car", "--duration", "4", "--seed", "3", "--points-per-second", "2000",
                 "--out", str(out)]) == 0
    return out


def _cli(*args: str) -> tuple[int, str]:
    import subprocess

    res = subprocess.run([sys.executable, "-m", "kls_fusion", *args], capture_output=True, text=True,
                         cwd=Path(__file__).resolve().parents[2], timeout=600)
    return res.returncode, " ".join(res.stderr.split())


@pytest.mark.slow  # simulate -> process through the CLI; fast loop: the library-level checks above
def test_process_refuses_a_bag_whose_imu_clock_goes_back(small_dataset: Path, tmp_path: Path) -> None:
    from support.kls_io_helpers import rewrite_bag, set_stamp, stamp_of

    def back(topic: str, k: int, log: int, raw: bytes) -> bytes:
        return set_stamp(raw, stamp_of(raw) - 2_000_000_000) if topic == "/imu/data" and k >= 800 else raw

    bag = rewrite_bag(small_dataset / "bag", tmp_path / "bag", back)
    code, err = _cli("process", str(bag), "--config", str(small_dataset / "config.yaml"), "--out", str(tmp_path / "o"))
    assert code == 1, err
    assert "error: topic /imu/data: header stamps jump back by 1.998 s at 1.998 s from the start" in err
    assert "Traceback" not in err and "duplicate" not in err and "positive definite" not in err


@pytest.mark.slow  # simulate -> process through the CLI; fast loop: the library-level checks above
def test_process_refuses_empty_points_and_gnss_topics_naming_them(small_dataset: Path, tmp_path: Path) -> None:
    from support.kls_io_helpers import rewrite_bag

    for topic in ("/scanner/points", "/gnss/fix"):
        bag = rewrite_bag(small_dataset / "bag", tmp_path / topic.strip("/").replace("/", "_"), empty_topics=(topic,))
        code, err = _cli("process", str(bag), "--config", str(small_dataset / "config.yaml"),
                         "--out", str(tmp_path / ("o" + topic.replace("/", "_"))))
        assert code == 1 and f"topic {topic} has no messages; the bag has: " in err, err
        assert "/imu/data (sensor_msgs/msg/Imu, 1600)" in err


@pytest.mark.slow  # simulate -> process through the CLI; fast loop: the library-level checks above
def test_process_refuses_a_config_with_min_range_above_max_range(small_dataset: Path, tmp_path: Path) -> None:
    import yaml

    data = yaml.safe_load((small_dataset / "config.yaml").read_text())
    data["kls_fusion"]["ros__parameters"]["lidar"]["min_range"] = 100.0
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text(yaml.safe_dump(data))
    code, err = _cli("process", str(small_dataset / "bag"), "--config", str(cfg), "--out", str(tmp_path / "o"))
    assert code == 1 and "'lidar.min_range' (100.0) must be below 'lidar.max_range' (80.0)" in err, err
    assert not (tmp_path / "o").exists()


def test_the_streaming_imu_rule_gives_what_process_uses(tmp_path: Path) -> None:
    """clean_imu_chunk over pieces (the live replay) == load_sensor_data + prepare_imu (process)."""
    from support.kls_io_helpers import sensor_truth

    from kls_fusion.estimation.inertial.preprocess import prepare_imu
    from kls_fusion.io.bags import BagReader
    from kls_fusion.io.input_checks import clean_imu_chunk
    from kls_fusion.io.sensor_data import load_sensor_data
    from kls_fusion.types import ImuSamples
    from msg_adapters.imu import imu_to_msgs
    from msg_adapters.typesys import jazzy_typestore

    truth = sensor_truth(seconds=1.0)
    imu = truth.imu
    imu.gyro[[30, 31, 200], 1] = [np.nan, np.inf, 9.5]  # two non-finite, one saturated
    ts = jazzy_typestore()
    raws = [bytes(ts.serialize_cdr(m, "sensor_msgs/msg/Imu")) for m in imu_to_msgs(imu)]
    raws[100] = raws[100][:-20]
    bag = tmp_path / "bag"
    from kls_fusion.io.bags import BagWriter

    with BagWriter(bag) as w:
        w.add_topic("/imu/data", "sensor_msgs/msg/Imu")
        w.add_topic("/gnss/fix", "sensor_msgs/msg/NavSatFix")
        for k, raw in enumerate(raws):
            w.write_raw("/imu/data", int(imu.t_ns[k]), raw)
        for t, msg in [(lg, m) for tp, lg, m in truth.messages if tp == "/gnss/fix"]:
            w.write("/gnss/fix", t, msg)
    cfg = Config()
    whole, _ = prepare_imu(load_sensor_data(bag, cfg, points=False).imu, cfg)
    parts, skipped, dropped = [], [], []
    with BagReader(bag) as reader:
        stream = [raw for _, _, raw, _ in reader.raw_messages("/imu/data")]
    for a in range(0, len(stream), 37):
        part, sk, dr = clean_imu_chunk(stream[a:a + 37], cfg, topic="/imu/data", first_index=a)
        parts.append(part)
        skipped += sk
        dropped.append(dr)
    live = ImuSamples.concat(parts)
    np.testing.assert_array_equal(live.t_ns, whole.t_ns)
    np.testing.assert_array_equal(live.gyro, whole.gyro)
    assert [s.index for s in skipped] == [100]
    np.testing.assert_array_equal(np.concatenate(dropped), imu.t_ns[[30, 31, 200]])


def test_the_clock_jump_rule_can_be_switched_off_for_retimed_bags() -> None:
    t = T0 + np.array([0, 10, 5_010, 5_020]) * MS
    log = T0 + np.array([0, 1, 2, 3]) * MS  # a bag recorded from an as-fast-as-possible playback
    (f,) = find_time_faults(t, topic="/g", log_ns=log)
    assert f.kind == "clock_jump" and "inputs.clock_jump_s: 0" in str(time_fault_error([f]))
    assert find_time_faults(t, topic="/g", log_ns=log, inputs=InputsConfig(clock_jump_s=0.0)) == []
