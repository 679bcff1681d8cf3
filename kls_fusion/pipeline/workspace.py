"""The output folder of a run: one sub-folder per step, each with a ``done.json`` stamp.

A step's stamp records a fingerprint of everything it depends on (the bag, the config
sections it reads, the fingerprints of the steps before it).  ``--resume`` reuses a step
whose stamp matches, so a run continues after a crash or after a later step's settings
changed; anything else is recomputed.  Nothing is deleted: a recomputed step overwrites
only its own folder's files.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import time
from pathlib import Path
from typing import Any

from kls_fusion.config import Config
from kls_fusion.errors import BagError


def _json_default(obj: Any) -> Any:
    import numpy as np

    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serializable: {type(obj).__name__}")


def write_json(path: Path, data: Any) -> None:
    """JSON with numpy values converted; written to a temp file then renamed (never half-written)."""
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, default=_json_default))
    tmp.replace(path)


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


NOT_IN_RESULTS = ("lidar.workers",)  # config keys left out of the step fingerprints


class Workspace:
    """Step folders under ``out`` with fingerprints for resuming."""

    def __init__(self, out: str | Path, bag: str | Path, cfg: Config, resume: bool) -> None:
        self._chain = bag_fingerprint(Path(bag))  # first: a missing bag leaves no output folder behind
        self.out = Path(out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.cfg = cfg
        self.resume = resume
        self.timings: dict[str, float] = {}
        self.reused: list[str] = []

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
        except (OSError, ValueError):
            return False

    def mark_done(self, step: str, fingerprint: str, seconds: float, summary: dict[str, Any]) -> None:
        write_json(self.step_dir(step) / "done.json",
                   {"fingerprint": fingerprint, "seconds": seconds, "finished": time.time(), "summary": summary})

    def advance(self, fingerprint: str) -> None:
        """Make the next steps depend on this step's fingerprint."""
        self._chain = fingerprint
