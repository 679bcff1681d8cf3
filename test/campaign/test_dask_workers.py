"""The per-segment map of steps 5 and 7 as Dask tasks when a Dask client is active."""
from __future__ import annotations

import sys
import warnings

import numpy as np
import pytest

from kls_fusion.errors import DataError
from kls_fusion.pipeline.workers import active_dask_client, ordered_map

distributed = pytest.importorskip("distributed")


def _scaled(context, item):
    """(big[item] * factor, the Dask worker's name); item 13 warns, item -1 raises."""
    if item in (13, -1):
        if item == -1:
            raise DataError("topic /scanner/points: message 7 is broken")
        warnings.warn(f"item {item} is unlucky", UserWarning, stacklevel=2)
    return int(context[0][item] * context[1]), distributed.get_worker().name


@pytest.fixture(scope="module")
def client():
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=False, dashboard_address=None) as cluster, \
            distributed.Client(cluster) as c:
        yield c


def test_items_run_as_dask_tasks_in_order_with_their_warnings(client) -> None:
    with active_dask_client() as active:
        assert active is client
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        out = list(ordered_map(_scaled, range(30), (np.arange(100), 3), 1))  # workers=1: Dask still takes them
    assert [v for v, _ in out] == [3 * i for i in range(30)]
    workers = {w["name"] for w in client.scheduler_info()["workers"].values()}
    assert {name for _, name in out} <= workers  # run on the cluster's workers
    assert [str(w.message) for w in caught] == ["item 13 is unlucky"]


def test_a_task_error_reaches_the_caller_as_it_is(client) -> None:
    with pytest.raises(DataError, match="message 7 is broken"):
        list(ordered_map(_scaled, [1, 2, -1, 3], (np.arange(5), 1), 2))


def _nested(context, item):
    """A task that maps its own items (a run's steps inside a campaign task)."""
    return sum(v for v, _ in ordered_map(_scaled, range(item), context, 2))


def test_a_task_maps_its_items_as_tasks_of_the_same_cluster(client) -> None:
    out = client.gather([client.submit(_nested, (np.arange(10), 2), k, pure=False) for k in (4, 5)])
    assert out == [2 * sum(range(4)), 2 * sum(range(5))]


def test_without_distributed_loaded_the_map_never_touches_dask(client, monkeypatch) -> None:
    monkeypatch.delitem(sys.modules, "distributed")  # a `process` run that never imported Dask
    with active_dask_client() as active:
        assert active is None


def test_the_campaign_client_connects_to_a_scheduler_address_and_names_the_extra(client, monkeypatch) -> None:
    from kls_fusion.campaign.driver import start_client
    from kls_fusion.errors import ConfigError

    lines: list[str] = []
    other, close = start_client(client.scheduler.address, 2, lines.append)
    try:
        assert other.submit(sum, [1, 2]).result() == 3
    finally:
        close()
    assert "dashboard" in lines[0] and client.scheduler.address in lines[0]
    with pytest.raises(ConfigError, match="--workers must be at least 1"):
        start_client(None, 0, lines.append)
    monkeypatch.setitem(sys.modules, "distributed", None)
    with pytest.raises(ConfigError, match=r"kls_fusion\[campaign\]"):
        start_client(None, 2, lines.append)
