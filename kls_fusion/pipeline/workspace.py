"""The output folder of a run: one sub-folder per step, each with a ``done.json`` stamp.

A step's stamp records a fingerprint of everything it depends on (the bag, the config
sections it reads, the fingerprints of the steps before it).  ``--resume`` reuses a step
whose stamp matches, so a run continues after a crash or after a later step's settings
changed; anything else is recomputed.

The folder belongs to one run at a time (:mod:`kls_fusion.io.output_folder`): the run holds
an exclusive lock on ``OUT/.kls_fusion.lock`` while it lives, and ``OUT/report.json`` names
the run that made the folder (bag and its fingerprint, config digest per section, pid, host,
command, start time) and its status: ``running`` from the start, then ``complete``,
``failed`` or ``interrupted`` (with the step it stopped in and the error).  A folder holding
another run's results is refused unless

* ``resume``: the same bag (its fingerprint; another bag is refused naming both), config
  changes are allowed (the steps depending on them are recomputed); the previous run's final
  outputs are removed before the steps run, the step folders are kept;
* ``overwrite``: the previous run's final outputs and step folders are removed first.

A folder holding files of these names without a kls-fusion run's ``report.json`` (a user's
``config.yaml``, say) is never written into.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import re
import time
from pathlib import Path
from typing import Any

from kls_fusion.config import Config
from kls_fusion.errors import BagError, OutputError
from kls_fusion.io import json_safe
from kls_fusion.io.output_folder import (
    PARTIAL_SUFFIX,
    atomic_output,
    describe_identity,
    lock_folder,
    make_folder,
    remove_path,
)
from kls_fusion.pipeline.step_records import STEPS

# the user-facing results in OUT itself (besides the step folders)
FINAL_OUTPUTS = ("trajectory.tum", "trajectory.csv", "trajectory.sbet", "trajectory_smrmsg.out", "calibration.yaml",
                 "cloud.laz", "cloud_gnss_imu.laz", "trajectory_bag", "report.html", "config.yaml",
                 "trajectory_sbet.json", "process.log",
                 "evaluation", "evaluation_gnss_imu", "report.json")
STEP_FOLDER = re.compile(rf"^({'|'.join(STEPS)})(\.\d+)?$")


def write_json(path: Path, data: Any) -> None:
    """JSON with numpy values converted; written to a partial file then renamed (never half-written)."""
    text = json_safe.dumps(data, indent=2)
    with atomic_output(path) as tmp:
        tmp.write_text(text)


def bag_fingerprint(bag: Path) -> str:
    """Size and modification time of every file of a bag (a folder or a single file)."""
    bag = Path(bag)
    if not bag.exists():
        raise BagError(f"bag {bag} does not exist")
    files = sorted(p for p in bag.rglob("*") if p.is_file()) if bag.is_dir() else [bag]
    h = hashlib.sha256()
    for p in files:
        st = p.stat()
        h.update(f"{p.name}:{st.st_size}:{int(st.st_mtime)}".encode())
    return h.hexdigest()[:16]


# config keys left out of the step fingerprints: how a step runs (workers) or how its results are
# written (the output CRS and trajectory frame: the cloud and the trajectory files are written anew by every
# run, `kls-fusion export` re-writes the cloud)
NOT_IN_RESULTS = ("lidar.workers", "frame.output_crs", "frame.trajectory_frame")


def config_digests(cfg: Config) -> dict[str, str]:
    """A short hash per config section (the keys of NOT_IN_RESULTS left out)."""
    out = {}
    for f in dataclasses.fields(cfg):
        values = dataclasses.asdict(getattr(cfg, f.name)) if dataclasses.is_dataclass(getattr(cfg, f.name)) \
            else getattr(cfg, f.name)
        if isinstance(values, dict):
            for key in NOT_IN_RESULTS:
                section, name = key.split(".")
                if section == f.name:
                    values.pop(name, None)
        out[f.name] = hashlib.sha256(json.dumps(values, sort_keys=True, default=str).encode()).hexdigest()[:12]
    return out


def read_report(out: Path) -> dict[str, Any] | None:
    """OUT/report.json as a dict; {} when it exists but cannot be read; None when absent."""
    path = out / "report.json"
    if not path.exists():
        return None
    try:
        data = json.loads(path.read_text())
        return data if isinstance(data, dict) else {}
    except (OSError, ValueError):
        return {}


def describe_run(run: dict[str, Any]) -> str:
    """'complete run of bag B (pid ... started ...)' from a report's 'run' section."""
    if not run:
        return "run (report.json without its details)"
    status = run.get("status", "?")
    if status == "running":
        status = "unfinished (killed?)"
    where = f" in step {run['step']}" if run.get("step") and status not in ("complete",) else ""
    return f"{status}{where} run of bag {run.get('bag', '?')} ({describe_identity(run)})"


def step_folders(out: Path) -> list[str]:
    return sorted(p.name for p in out.iterdir() if p.is_dir() and STEP_FOLDER.match(p.name))


def _kept(steps: list[str]) -> str:
    if not steps:
        return "no step finished"
    text = f"{steps[0]}..{steps[-1]}" if len(steps) > 2 else ", ".join(steps)
    return f"step{'s' if len(steps) > 1 else ''} {text} kept"


class Workspace:
    """Step folders under ``out`` with fingerprints for resuming, owned by one run (see the module doc)."""

    def __init__(self, out: str | Path, bag: str | Path, cfg: Config, resume: bool, *, overwrite: bool = False,
                 until: str | None = None, command: str | None = None) -> None:
        self._chain = bag_fingerprint(Path(bag))  # first: a missing bag leaves no output folder behind
        self.bag = Path(bag)
        self.bag_fingerprint = self._chain
        self.out = make_folder(out)
        self.cfg = cfg
        self.resume = resume
        self.timings: dict[str, float] = {}
        self.reused: list[str] = []
        self.finished_steps: list[str] = []  # steps whose results this run holds (computed or reused)
        self.step: str | None = None  # the phase the run is in (for the status on failure)
        self.previous: dict[str, Any] | None = None  # the 'run' section of the folder's previous report
        self.config_changes: list[str] = []
        self.complete = False  # report.json says complete
        self.lock = lock_folder(self.out, command)
        self.identity: dict[str, Any] = dict(self.lock.info) | {
            "bag": str(self.bag), "bag_fingerprint": self.bag_fingerprint, "config": config_digests(cfg),
            "until": until}
        try:
            self._claim(resume, overwrite)
            self.write_status("running")
        except BaseException:
            self.lock.release()
            raise

    # ------------------------------------------------------------------ ownership

    def _claim(self, resume: bool, overwrite: bool) -> None:
        out = self.out
        report = read_report(out)
        steps = step_folders(out)
        finals = [n for n in FINAL_OUTPUTS if (out / n).exists()]
        partials = [p.name for p in out.iterdir() if p.name.endswith(PARTIAL_SUFFIX)]
        if report is None and not steps and not finals and not partials:
            return  # a new or an empty folder (or one with other files only)
        if report is None and not any((out / s / "done.json").exists() or (out / s / "result.pkl").exists()
                                      for s in steps):
            names = (finals + steps + partials)[:6]
            raise OutputError(f"--out {out} holds {', '.join(names)} but no report.json: it is not a kls-fusion "
                              "process output folder, and nothing in it is replaced; choose another --out")
        self.previous = (report or {}).get("run") or {}
        if overwrite:
            for name in finals + steps + partials:
                remove_path(out / name)
            return
        if not resume:
            raise OutputError(f"--out {out} holds the results of another {describe_run(self.previous)}; pass "
                              "--resume to continue it with the same bag, --overwrite to replace it, or choose "
                              "another --out")
        old_fp = self.previous.get("bag_fingerprint")
        if old_fp is not None and old_fp != self.bag_fingerprint:
            same_path = str(self.previous.get("bag")) == str(self.bag)
            raise OutputError(
                f"--resume into {out}: the folder holds results of bag {self.previous.get('bag')} (fingerprint "
                f"{old_fp}), this run reads bag {self.bag} (fingerprint {self.bag_fingerprint})"
                + ("; the bag's files changed since" if same_path else "")
                + "; pass --overwrite to replace the results or choose another --out")
        old_cfg = self.previous.get("config") or {}
        self.config_changes = sorted(k for k, v in self.identity["config"].items() if k in old_cfg and old_cfg[k] != v)
        for name in finals + partials:  # recomputed by this run; an older one must not look current
            remove_path(out / name)

    def write_status(self, status: str, report: dict[str, Any] | None = None, *, error: str | None = None) -> None:
        """OUT/report.json with the run's status (``report``: the run's report, else a stub)."""
        run = dict(self.identity) | {"status": status, "step": None if status == "complete" else self.step,
                                     "steps_kept": list(self.finished_steps)}
        if error is not None:
            run["error"] = error
        if status != "running":
            run["finished"] = time.strftime("%Y-%m-%d %H:%M:%S %Z", time.localtime())
        data = report if report is not None else {}
        data["run"] = run
        write_json(self.out / "report.json", data)
        self.complete = status == "complete"

    def stopped_message(self, status: str) -> str:
        """'interrupted in step cloud; steps kalman..joint kept in OUT; run again with --resume'."""
        return (f"{status} in step {self.step}; {_kept(self.finished_steps)} in {self.out}; "
                "run again with --resume")

    def release(self) -> None:
        self.lock.release()

    # ------------------------------------------------------------------ steps

    def step_dir(self, step: str) -> Path:
        d = self.out / step
        d.mkdir(exist_ok=True)
        return d

    def fingerprint(self, step: str, sections: tuple[str, ...], result_format: int = 1,
                    unused: tuple[str, ...] = ()) -> str:
        """Hash of the step, the steps before it, its config sections and ``result_format`` (raised
        when a step's saved result gains content older results lack: they are recomputed).

        unused: "section.prefix" keys of those sections the step does not read (a later step's
        settings kept in the same section: changing them must not redo this step)."""
        parts = {s: dataclasses.asdict(getattr(self.cfg, s)) for s in sections}
        for key in NOT_IN_RESULTS:  # settings that change how a step runs, not what it gives
            section, name = key.split(".")
            parts.get(section, {}).pop(name, None)
        for key in unused:
            section, prefix = key.split(".")
            for name in [n for n in parts.get(section, {}) if n.startswith(prefix)]:
                parts[section].pop(name)
        key: dict[str, Any] = {"step": step, "upstream": self._chain, "config": parts}
        if result_format != 1:
            key["format"] = result_format
        text = json.dumps(key, sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def is_done(self, step: str, fingerprint: str) -> bool:
        stamp = self.out / step / "done.json"
        if not (self.resume and stamp.exists()):
            return False
        try:
            return json.loads(stamp.read_text()).get("fingerprint") == fingerprint
        except (OSError, ValueError, AttributeError):
            return False

    def forget(self, step: str) -> None:
        """Remove the step's stamp (before it is recomputed: a half-saved step is never reused)."""
        remove_path(self.out / step / "done.json")

    def mark_done(self, step: str, fingerprint: str, seconds: float, summary: dict[str, Any]) -> None:
        write_json(self.step_dir(step) / "done.json",
                   {"fingerprint": fingerprint, "seconds": seconds, "finished": time.time(), "summary": summary})

    def advance(self, fingerprint: str) -> None:
        """Make the next steps depend on this step's fingerprint."""
        self._chain = fingerprint
