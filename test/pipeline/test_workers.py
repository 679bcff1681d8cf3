"""The fork pool of steps 5 and 7: order, warnings, errors, and the step fingerprints."""
from __future__ import annotations

import dataclasses
import os
import warnings

import numpy as np
import pytest

from kls_fusion.config import Config
from kls_fusion.errors import DataError
from kls_fusion.pipeline.workers import can_fork, ordered_map
from kls_fusion.pipeline.workspace import Workspace


def _scaled_sum(context, item):
    big, factor = context
    if item == 13:
        warnings.warn(f"item {item} is unlucky", UserWarning, stacklevel=2)
    if item == -1:
        raise DataError("topic /scanner/points: message 7 is broken")
    return int(big[item] * factor), os.getpid()


@pytest.mark.parametrize("workers", [1, 2])
def test_results_in_order_with_the_forked_context(workers: int) -> None:
    big = np.arange(100)  # reaches the workers by fork, not by pickling
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        out = list(ordered_map(_scaled_sum, range(40), (big, 3), workers))
    assert [v for v, _ in out] == [3 * i for i in range(40)]
    assert [str(w.message) for w in caught] == ["item 13 is unlucky"]  # re-issued in the parent
    pids = {pid for _, pid in out}
    if workers == 1 or not can_fork():
        assert pids == {os.getpid()}
    else:
        assert os.getpid() not in pids and len(pids) >= 1


def test_a_worker_error_reaches_the_parent_as_it_is() -> None:
    with pytest.raises(DataError, match="message 7 is broken"):
        list(ordered_map(_scaled_sum, [1, 2, -1, 3], (np.arange(5), 1), 2))


def test_worker_count_is_not_part_of_the_step_fingerprints(tmp_path) -> None:
    cfg = Config()
    one = dataclasses.replace(cfg, lidar=dataclasses.replace(cfg.lidar, workers=1))
    other = dataclasses.replace(cfg, lidar=dataclasses.replace(cfg.lidar, adjustment=dataclasses.replace(cfg.lidar.adjustment, reject_sigma=4.0)))
    bag = tmp_path / "bag"
    bag.mkdir()
    (bag / "metadata.yaml").write_text("rosbag2_bagfile_information: {}\n")
    fp = {name: Workspace(tmp_path / name, bag, c, resume=True).fingerprint("features", ("lidar",))
          for name, c in (("default", cfg), ("one", one), ("other", other))}
    assert fp["default"] == fp["one"] != fp["other"]


def test_a_new_result_format_changes_only_that_steps_fingerprint(tmp_path) -> None:
    bag = tmp_path / "bag"
    bag.mkdir()
    (bag / "metadata.yaml").write_text("rosbag2_bagfile_information: {}\n")
    ws = Workspace(tmp_path / "out", bag, Config(), resume=True)
    first = ws.fingerprint("features", ("lidar",))
    assert ws.fingerprint("features", ("lidar",), 1) == first  # results of format 1 stay valid
    assert ws.fingerprint("features", ("lidar",), 2) != first  # older results are recomputed


def test_a_later_steps_setting_in_the_same_section_leaves_the_fingerprint(tmp_path) -> None:
    bag = tmp_path / "bag"
    bag.mkdir()
    (bag / "metadata.yaml").write_text("rosbag2_bagfile_information: {}\n")
    cfg = Config()
    later = dataclasses.replace(cfg, lidar=dataclasses.replace(cfg.lidar, adjustment=dataclasses.replace(cfg.lidar.adjustment, round_max_iterations=2), matching=dataclasses.replace(cfg.lidar.matching, max_distance=0.3)))
    mine = dataclasses.replace(cfg, lidar=dataclasses.replace(cfg.lidar, features=dataclasses.replace(cfg.lidar.features, voxel=0.5)))
    unused = ("lidar.matching", "lidar.adjustment")
    fp = {name: Workspace(tmp_path / name, bag, c, resume=True).fingerprint("features", ("lidar",), 2, unused)
          for name, c in (("default", cfg), ("later", later), ("mine", mine))}
    assert fp["default"] == fp["later"] != fp["mine"]
