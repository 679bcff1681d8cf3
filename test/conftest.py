"""Test tiers: ``pytest test -q`` runs everything (CI); ``pytest test -q -m "not slow"`` is the fast loop.

Slow are the tests that run whole simulate -> process chains, separate node processes over DDS or a
browser.  With ``CI`` set, hypothesis draws its examples deterministically. A module is marked by its path in :data:`SLOW_MODULES` (or by ``pytestmark = pytest.mark.slow``
in the module itself).
"""
from __future__ import annotations

import os
from pathlib import Path

import pytest
from hypothesis import settings

# CI draws the same examples every run (a property test that finds something new fails where a
# developer runs it, not at random in CI); elsewhere hypothesis explores
settings.register_profile("ci", derandomize=True)
if os.environ.get("CI"):
    settings.load_profile("ci")

HERE = Path(__file__).resolve().parent
SLOW_MODULES = {
    "pipeline/test_process_end_to_end.py",
    "pipeline/test_demo_command.py",
    "pipeline/test_output_folder.py",
    "pipeline/test_quality_process.py",
    "nodes/test_nodes_dds.py",
    "test_report_html.py",
    "sim/test_sim_dataset.py",
}


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "slow: whole-pipeline, multi-process or browser tests (deselect with -m 'not slow')")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        try:
            rel = Path(str(item.fspath)).resolve().relative_to(HERE).as_posix()
        except ValueError:
            continue
        if rel in SLOW_MODULES:
            item.add_marker(pytest.mark.slow)
