"""The driver's run-or-reuse of one step (``--resume``): a saved result of the same inputs is
reused, an unreadable one or one of another type is recomputed with a warning, a config change
in the step's sections recomputes it and the steps after it."""
from __future__ import annotations

import pickle
from pathlib import Path

import pytest

from kls_fusion.config import Config, replace
from kls_fusion.pipeline.process import run_step
from kls_fusion.pipeline.run_state import Run
from kls_fusion.pipeline.steps import StepJob
from kls_fusion.pipeline.workspace import Workspace


class Counter:
    """A step job whose result is a list [value]; counts its computations."""

    def __init__(self, value: int) -> None:
        self.value = value
        self.calls = 0

    def job(self) -> StepJob[list[int]]:
        def compute() -> list[int]:
            self.calls += 1
            return [self.value]

        def saved(obj: object) -> list[int] | None:
            return obj if isinstance(obj, list) else None

        def save(res: list[int], folder: Path) -> dict[str, object]:
            (folder / "value.txt").write_text(str(res[0]))
            return {"value": res[0]}

        return StepJob(compute, saved, save)


def _run(tmp_path: Path, cfg: Config, *, resume: bool) -> Run:
    bag = tmp_path / "bag.mcap"
    if not bag.exists():
        bag.write_bytes(b"not read by these steps")
    ws = Workspace(tmp_path / "out", bag, cfg, resume, until="gnss_imu")
    return Run(bag=bag, cfg=cfg, ws=ws, until="gnss_imu", log=lambda s: None)


def _steps(run: Run, kalman: Counter, gnss_imu: Counter) -> tuple[list[int], list[int]]:
    try:
        a = run_step(run, "kalman", kalman.job())
        b = run_step(run, "gnss_imu", gnss_imu.job())
        run.ws.write_status("complete", run.report)
    finally:
        run.ws.release()
    return a, b


def test_a_step_is_reused_only_with_the_same_inputs_and_a_readable_result(tmp_path: Path) -> None:
    cfg = Config()
    kalman, gnss_imu = Counter(1), Counter(2)
    first = _run(tmp_path, cfg, resume=False)
    assert _steps(first, kalman, gnss_imu) == ([1], [2])
    assert (kalman.calls, gnss_imu.calls) == (1, 1) and first.ws.reused == []
    assert (tmp_path / "out" / "gnss_imu" / "value.txt").read_text() == "2"

    again = _run(tmp_path, cfg, resume=True)
    assert _steps(again, Counter(10), Counter(20)) == ([1], [2])  # the saved results, not recomputed
    assert again.ws.reused == ["kalman", "gnss_imu"] and again.warnings == []

    # a truncated result and one of another type are recomputed, with a warning naming the step
    pkl = tmp_path / "out" / "kalman" / "result.pkl"
    pkl.write_bytes(pkl.read_bytes()[:5])
    (tmp_path / "out" / "gnss_imu" / "result.pkl").write_bytes(pickle.dumps({"not": "a list"}))
    broken = _run(tmp_path, cfg, resume=True)
    kalman, gnss_imu = Counter(3), Counter(4)
    assert _steps(broken, kalman, gnss_imu) == ([3], [4])
    assert broken.ws.reused == [] and (kalman.calls, gnss_imu.calls) == (1, 1)
    assert [w.split(":")[0] for w in broken.warnings] == ["kalman", "gnss_imu"]
    assert "not a result of this step" in broken.warnings[1]

    # a setting only step 3 reads recomputes step 3 alone; one step 2 reads recomputes both
    changed = _run(tmp_path, replace(cfg, solver={"max_iterations": cfg.solver.max_iterations + 1}), resume=True)
    kalman, gnss_imu = Counter(5), Counter(6)
    assert _steps(changed, kalman, gnss_imu) == ([3], [6]) and changed.ws.reused == ["kalman"]
    changed = _run(tmp_path, replace(cfg, imu={"rate_hz": 123.0}), resume=True)
    assert _steps(changed, Counter(7), Counter(8)) == ([7], [8]) and changed.ws.reused == []


def test_a_repeated_step_round_uses_its_steps_sections(tmp_path: Path) -> None:
    run = _run(tmp_path, Config(), resume=False)
    try:
        assert run_step(run, "joint.2", Counter(9).job()) == [9]
        with pytest.raises(KeyError):
            run_step(run, "kalman.2", Counter(9).job())
    finally:
        run.ws.release()
    assert (tmp_path / "out" / "joint.2" / "done.json").exists()
