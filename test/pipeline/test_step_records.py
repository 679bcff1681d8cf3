"""The step table of ``process``: every step named once, in run order, the CLI's --until choices
equal to it, the step folders and output files it names the ones the workspace knows."""
from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path

import pytest

from kls_fusion.cli import build_parser
from kls_fusion.config import Config
from kls_fusion.pipeline.step_records import STEP_RECORDS, STEPS, StepRecord, step_record

ROOT = Path(__file__).resolve().parents[2]


def test_every_step_is_named_once_in_run_order() -> None:
    names = [r.name for r in STEP_RECORDS]
    assert len(set(names)) == len(names)
    assert STEPS == tuple(names) == ("kalman", "gnss_imu", "georeference", "features", "joint", "cloud")
    first_paper_step = [int(r.paper_step.split("-")[0]) for r in STEP_RECORDS]
    assert first_paper_step == sorted(first_paper_step) and first_paper_step[0] == 2 and first_paper_step[-1] == 7


def test_the_cli_until_choices_are_the_steps() -> None:
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    process = sub.choices["process"]  # type: ignore[index]
    until = next(a for a in process._actions if a.dest == "until")
    assert tuple(until.choices) == STEPS
    assert until.default == STEPS[-1]
    assert parser.parse_args(["process", "b", "--config", "c", "--out", "o", "--until", "joint"]).until == "joint"
    with pytest.raises(SystemExit):
        parser.parse_args(["process", "b", "--config", "c", "--out", "o", "--until", "load"])


def test_records_name_config_sections_and_outputs_the_package_has() -> None:
    from kls_fusion.pipeline.workspace import FINAL_OUTPUTS, STEP_FOLDER

    sections = {f.name for f in dataclasses.fields(Config)}
    for r in STEP_RECORDS:
        assert r.sections and set(r.sections) <= sections, r.name
        assert all(u.split(".")[0] in r.sections for u in r.unused), r.name
        assert set(r.out_files) <= set(FINAL_OUTPUTS), r.name
        assert r.saved or not r.step_files, r.name  # files in a step folder only for a saved step
        assert STEP_FOLDER.match(r.name) and bool(STEP_FOLDER.match(f"{r.name}.2"))
    assert not STEP_FOLDER.match("load") and not STEP_FOLDER.match("joint.x")


def test_a_repeated_step_round_has_its_steps_record() -> None:
    assert step_record("joint.3") is step_record("joint")
    assert step_record("features.2").result_format == 2
    for bad in ("kalman.2", "joint.", "joint.x", "load", ""):
        with pytest.raises(KeyError):
            step_record(bad)
    assert isinstance(step_record("cloud"), StepRecord) and not step_record("cloud").saved


def test_the_step_table_and_the_cli_parser_import_without_numpy() -> None:
    code = ("import sys, kls_fusion.pipeline.step_records, kls_fusion.cli; "
            "print(sorted(m for m in ('numpy', 'scipy') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
