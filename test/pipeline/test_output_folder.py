"""The output folder of ``process`` belongs to one run: the lock, another run's results, atomic final
files, the run's status in report.json, and messages instead of tracebacks around ``--out``.

A 12 s car is simulated once; one uninterrupted run is the reference the interrupted and resumed
runs must equal.  Signals go to a subprocess held in the cloud step (a wrapper blocks after the
first chunk of cloud.laz and says so on stderr), so the signal always arrives mid-step.
"""
from __future__ import annotations

import errno
import fcntl
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from kls_fusion.cli import main
from kls_fusion.config import load_config, replace
from kls_fusion.errors import ConfigError, OutputError
from kls_fusion.io.clouds import read_cloud
from kls_fusion.io.output_folder import LOCK_NAME
from kls_fusion.pipeline.process import process

pytestmark = pytest.mark.slow  # whole simulate -> process chains

ROOT = Path(__file__).resolve().parents[2]
QUIET = {"log": lambda s: None}

# runs the CLI with the cloud step held after its first chunk (the parent's writer blocks)
HOLD = """
import sys, time
import kls_fusion.io.clouds as clouds
import kls_fusion.pipeline.steps as steps
from kls_fusion.cli import main

steps.CLOUD_BATCH_POINTS = 20_000  # several chunks
original = clouds.CloudWriter.write

def write(self, *args, **kwargs):
    original(self, *args, **kwargs)
    if self.path.name == "cloud.laz":
        print("HOLD: first chunk written", file=sys.stderr, flush=True)
        time.sleep(600)

clouds.CloudWriter.write = write
sys.exit(main(sys.argv[1:]))
"""


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sim") / "car"
    subprocess.run([sys.executable, "-m", "kls_fusion", "simulate", "--platform", "car", "--duration", "12",
                    "--seed", "1", "--points-per-second", "20000", "--out", str(out)],
                   cwd=ROOT, check=True, capture_output=True)
    return out


@pytest.fixture(scope="module")
def reference(dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An uninterrupted run (never modified: tests copy it), in a process of its own as the runs it is
    compared with (bitwise equality is asked of runs in fresh processes, not of one after other tests)."""
    out = tmp_path_factory.mktemp("reference") / "run"
    proc = subprocess.run([sys.executable, "-m", "kls_fusion", *_args(dataset, out)], cwd=ROOT,
                          capture_output=True, text=True, check=False)
    assert proc.returncode in (0, 3) and (out / "report.json").exists(), proc.stderr
    return out


def _args(dataset: Path, out: Path, *extra: str) -> list[str]:
    return ["process", str(dataset / "bag"), "--config", str(dataset / "config.yaml"), "--out", str(out), *extra]


def _status(out: Path) -> dict:
    return json.loads((out / "report.json").read_text())["run"]


def _copy(reference: Path, tmp_path: Path) -> Path:
    out = tmp_path / "run"
    shutil.copytree(reference, out)
    return out


def _first_difference(a: str, b: str) -> str:
    """The first differing line of two texts (a short message, not a diff of megabytes)."""
    la, lb = a.splitlines(), b.splitlines()
    for i, (x, y) in enumerate(zip(la, lb)):
        if x != y:
            return f"line {i + 1}: {x!r} != {y!r}"
    return f"{len(la)} lines != {len(lb)} lines"


def _assert_same_results(out: Path, reference: Path) -> None:
    a_tum, b_tum = (out / "trajectory.tum").read_text(), (reference / "trajectory.tum").read_text()
    assert a_tum == b_tum, _first_difference(a_tum, b_tum)
    assert (out / "trajectory.sbet").read_bytes() == (reference / "trajectory.sbet").read_bytes()
    a, b = read_cloud(out / "cloud.laz"), read_cloud(reference / "cloud.laz")
    assert len(a) == len(b) > 10_000
    np.testing.assert_array_equal(a.xyz, b.xyz)
    np.testing.assert_array_equal(a.gps_time, b.gps_time)
    np.testing.assert_array_equal(a.source_id, b.source_id)


class Held:
    """``process`` in a subprocess, held in the cloud step until signalled."""

    def __init__(self, dataset: Path, out: Path, tmp_path: Path, *extra: str) -> None:
        self.proc = subprocess.Popen([sys.executable, "-c", HOLD, *_args(dataset, out, *extra)], cwd=ROOT,
                                     stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                                     start_new_session=True)  # its own process group, like a terminal's job
        self.lines: list[str] = []
        held = threading.Event()

        def read() -> None:
            assert self.proc.stderr is not None
            for line in self.proc.stderr:
                self.lines.append(line)
                if line.startswith("HOLD:"):
                    held.set()
            held.set()  # the process ended

        self._reader = threading.Thread(target=read, daemon=True)
        self._reader.start()
        held.wait(timeout=300)
        assert self.proc.poll() is None, "".join(self.lines)

    def signal_group(self, sig: int) -> int:
        os.killpg(self.proc.pid, sig)  # Ctrl-C reaches the workers too
        rc = self.proc.wait(timeout=120)
        self._reader.join(timeout=30)
        return rc

    @property
    def stderr(self) -> str:
        return "".join(self.lines)


# ------------------------------------------------------------------ signals, the lock, resume


def test_sigint_in_the_cloud_step_records_interrupted_and_resume_completes(
        dataset: Path, reference: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    held = Held(dataset, out, tmp_path)
    assert (out / "cloud.laz.partial").exists() and not (out / "cloud.laz").exists()
    rc = held.signal_group(signal.SIGINT)
    err = held.stderr
    assert rc == 130, err
    assert "Traceback" not in err  # neither the parent's nor the workers'
    assert f"interrupted in step cloud; steps kalman..joint kept in {out}; run again with --resume" in err
    assert not (out / "cloud.laz").exists() and not (out / "cloud.laz.partial").exists()
    status = _status(out)
    assert status["status"] == "interrupted" and status["step"] == "cloud"
    assert status["steps_kept"] == ["kalman", "gnss_imu", "features", "joint"]

    # a new run without --resume is refused, naming the interrupted run
    with pytest.raises(OutputError, match="interrupted in step cloud run of bag"):
        process(dataset / "bag", load_config(dataset / "config.yaml"), out, **QUIET)
    report = process(dataset / "bag", load_config(dataset / "config.yaml"), out, resume=True, **QUIET)
    assert report["reused_steps"] == ["kalman", "gnss_imu", "features", "joint"]
    assert _status(out)["status"] == "complete"
    _assert_same_results(out, reference)


def test_sigkill_leaves_no_cloud_and_no_lock_and_a_second_run_is_refused_meanwhile(
        dataset: Path, reference: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    held = Held(dataset, out, tmp_path)
    # a second process into the same folder while the first writes it: refused at once, naming it
    second = subprocess.run([sys.executable, "-m", "kls_fusion", *_args(dataset, out, "--resume")], cwd=ROOT,
                            capture_output=True, text=True, timeout=120, check=False)
    assert second.returncode == 4, second.stderr
    text = " ".join(second.stderr.split())
    assert f"is being written by another run: pid {held.proc.pid} on" in text and "started" in text
    assert "process" in text and "Traceback" not in text
    with pytest.raises(OutputError, match=f"pid {held.proc.pid}"):  # in-process, with --overwrite as well
        process(dataset / "bag", load_config(dataset / "config.yaml"), out, overwrite=True, **QUIET)

    assert held.signal_group(signal.SIGKILL) == -signal.SIGKILL
    assert not (out / "cloud.laz").exists()  # only the partial file, never a cloud.laz with a wrong header
    assert _status(out)["status"] == "running"  # the killed run could not say more
    with pytest.raises(OutputError, match="unfinished"):
        process(dataset / "bag", load_config(dataset / "config.yaml"), out, **QUIET)
    # the kernel released the lock with the process: --resume continues at once
    report = process(dataset / "bag", load_config(dataset / "config.yaml"), out, resume=True, **QUIET)
    assert report["reused_steps"] == ["kalman", "gnss_imu", "features", "joint"]
    assert not list(out.glob("*.partial"))
    _assert_same_results(out, reference)


def test_a_lock_held_elsewhere_refuses_the_run_naming_the_holder(dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    out.mkdir()
    with open(out / LOCK_NAME, "w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        fh.write(json.dumps({"pid": 4242, "host": "survey-van", "command": "kls-fusion process other",
                             "started": "2026-05-01 08:00:00 UTC"}))
        fh.flush()
        with pytest.raises(OutputError) as info:
            process(dataset / "bag", load_config(dataset / "config.yaml"), out, **QUIET)
        text = str(info.value)
        assert "pid 4242 on survey-van" in text and "2026-05-01 08:00:00" in text and "process other" in text
        assert info.value.exit_code == 4
    assert sorted(p.name for p in out.iterdir()) == [LOCK_NAME]  # nothing written


# ------------------------------------------------------------------ another run's results


def test_another_runs_results_are_refused_and_the_folder_is_untouched(
        dataset: Path, reference: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = _copy(reference, tmp_path)
    def stamps() -> dict[str, int]:  # the lock file names whoever locked last; the results stay
        return {p.name: p.stat().st_mtime_ns for p in out.iterdir() if p.name != LOCK_NAME}

    before = stamps()
    assert main(_args(dataset, out)) == 4
    err = " ".join(capsys.readouterr().err.split())
    assert "holds the results of another complete run of bag" in err and "--resume" in err and "--overwrite" in err
    assert "Traceback" not in err
    assert stamps() == before


def test_resume_with_another_bag_is_refused_naming_both(dataset: Path, reference: Path, tmp_path: Path) -> None:
    out = _copy(reference, tmp_path)
    other = tmp_path / "other_bag"
    shutil.copytree(dataset / "bag", other)
    os.utime(next(other.glob("*.mcap")), (1e9, 1e9))  # another recording for the fingerprint
    with pytest.raises(OutputError) as info:
        process(other, load_config(dataset / "config.yaml"), out, resume=True, **QUIET)
    text = str(info.value)
    assert str(dataset / "bag") in text and str(other) in text and "fingerprint" in text
    assert _status(out)["status"] == "complete" and (out / "cloud.laz").exists()


def test_overwrite_removes_the_previous_runs_outputs_and_steps(dataset: Path, reference: Path, tmp_path: Path) -> None:
    out = _copy(reference, tmp_path)
    (out / "features.2").mkdir()  # a step folder of an older run with more outer iterations
    (out / "features.2" / "done.json").write_text("{}")
    other = tmp_path / "other_bag"
    shutil.copytree(dataset / "bag", other)
    os.utime(next(other.glob("*.mcap")), (1e9, 1e9))
    report = process(other, load_config(dataset / "config.yaml"), out, overwrite=True, until="kalman", **QUIET)
    names = sorted(p.name for p in out.iterdir())
    assert names == sorted([LOCK_NAME, "config.yaml", "kalman", "process.log", "report.html", "report.json"])
    assert report["reused_steps"] == [] and _status(out)["bag"] == str(other)


def test_a_resume_up_to_an_earlier_step_leaves_no_older_final_output(dataset: Path, reference: Path,
                                                                      tmp_path: Path) -> None:
    out = _copy(reference, tmp_path)
    old = {name: (out / name).stat().st_mtime_ns for name in ("trajectory.csv", "trajectory.sbet")}
    process(dataset / "bag", load_config(dataset / "config.yaml"), out, resume=True, until="joint", **QUIET)
    names = {p.name for p in out.iterdir()}
    # every trajectory format is this run's (--until joint writes them all); the cloud is not
    assert {"trajectory.tum", "calibration.yaml", "report.json", "trajectory.csv", "trajectory.sbet"} <= names
    assert "cloud.laz" not in names
    assert all((out / name).stat().st_mtime_ns > t for name, t in old.items())
    status = _status(out)
    assert status["status"] == "complete" and status["until"] == "joint"


def test_a_folder_with_such_names_but_no_run_is_never_written(dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "mine"
    out.mkdir()
    (out / "config.yaml").write_text("my own config\n")
    for flags in ({}, {"overwrite": True}, {"resume": True}):
        with pytest.raises(OutputError, match="not a kls-fusion process output folder"):
            process(dataset / "bag", load_config(dataset / "config.yaml"), out, **flags, **QUIET)
    assert (out / "config.yaml").read_text() == "my own config\n"


# ------------------------------------------------------------------ failures


def test_a_full_disk_while_writing_the_cloud_is_an_output_error_naming_it(
        dataset: Path, reference: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    import laspy

    out = _copy(reference, tmp_path)

    def full(self, points):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(laspy.LasWriter, "write_points", full)
    assert main(_args(dataset, out, "--resume")) == 4
    err = " ".join(capsys.readouterr().err.split())
    assert f"cannot write {out / 'cloud.laz'}: the disk is full" in err and "Traceback" not in err
    assert "failed in step cloud; steps kalman..joint kept" in err
    assert not (out / "cloud.laz").exists() and not (out / "cloud.laz.partial").exists()
    status = _status(out)
    assert status["status"] == "failed" and status["step"] == "cloud" and "disk is full" in status["error"]


def test_a_truncated_saved_result_is_recomputed_with_a_warning(dataset: Path, reference: Path, tmp_path: Path) -> None:
    out = _copy(reference, tmp_path)
    pkl = out / "joint" / "result.pkl"
    pkl.write_bytes(pkl.read_bytes()[: pkl.stat().st_size // 2])
    report = process(dataset / "bag", load_config(dataset / "config.yaml"), out, resume=True, until="joint", **QUIET)
    assert report["reused_steps"] == ["kalman", "gnss_imu", "features"]
    assert any("joint: the saved result" in w and "cannot be read" in w for w in report["warnings"])
    assert (out / "trajectory.tum").read_text() == (reference / "trajectory.tum").read_text()


def test_a_zero_output_rate_is_a_config_error_before_anything_is_written(dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    with pytest.raises(ConfigError, match="output_rate_hz"):
        cfg = replace(load_config(dataset / "config.yaml"), solver={"output_rate_hz": 0.0})
        process(dataset / "bag", cfg, out, **QUIET)
    assert not out.exists()


def test_an_error_in_a_step_records_failed_and_keeps_the_steps_before(
        dataset: Path, reference: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import kls_fusion.pipeline.steps as steps
    from kls_fusion.errors import EstimationError

    out = _copy(reference, tmp_path)

    def broken(*args, **kwargs):
        raise EstimationError("the adjustment diverged")

    monkeypatch.setattr(steps, "step_joint", broken)
    with pytest.raises(EstimationError):
        process(dataset / "bag", load_config(dataset / "config.yaml"), out, resume=True, **QUIET)
    status = _status(out)
    assert status["status"] == "failed" and "the adjustment diverged" in status["error"]
    assert status["steps_kept"] == ["kalman", "gnss_imu", "features"]
    assert not (out / "cloud.laz").exists() and not (out / "trajectory.tum").exists()  # none of the old run's


# ------------------------------------------------------------------ --out of every command


def _commands(dataset: Path, out: str) -> dict[str, list[str]]:
    bag, cfg = str(dataset / "bag"), str(dataset / "config.yaml")
    cloud = str(dataset / "truth" / "reference.laz")
    return {
        "process": ["process", bag, "--config", cfg, "--out", out],
        "replay": ["replay", bag, "--config", cfg, "--out", out],
        "simulate": ["simulate", "--duration", "1", "--out", out],
        "evaluate": ["evaluate", "--cloud", cloud, "--reference", cloud, "--out", out],
        "calibrate": ["calibrate", bag, "--config", cfg, "--out", out + "/calib.yaml"],
        "allan": ["allan", bag, "--out", out],
        "demo": ["demo", "--duration", "5", "--out", out],
    }


@pytest.mark.parametrize("command", ["process", "replay", "simulate", "evaluate", "calibrate", "allan", "demo"])
@pytest.mark.parametrize("case", ["a file", "below a file", "not writable"])
def test_an_unusable_out_is_one_message_for_every_command(
        dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch,
        command: str, case: str) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("x")
    out = {"a file": blocker, "below a file": blocker / "sub" / "out", "not writable": tmp_path / "ro"}[case]
    if case == "not writable":
        out.mkdir()
        real = os.access
        monkeypatch.setattr(os, "access", lambda p, mode, **kw: False if Path(p) == out else real(p, mode, **kw))
    argv = _commands(dataset, str(out))[command]
    if command == "calibrate" and case == "a file":
        argv[-1] = str(tmp_path)  # calibrate writes a file: a folder is the wrong kind here
    assert main(argv) == 4
    err = " ".join(capsys.readouterr().err.split())
    assert "Traceback" not in err and ("--out" in err)
    assert str(blocker if case != "not writable" else out) in err or str(tmp_path) in err
