"""Shared fixtures: real LocalClusters (one and two worker processes)."""
from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def cluster2():
    from distributed import LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0") as c:
        yield c.scheduler_address


@pytest.fixture(scope="session")
def cluster1():
    from distributed import LocalCluster

    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=":0") as c:
        yield c.scheduler_address


@pytest.fixture(scope="session")
def transparent_store(tmp_path_factory, cluster2):
    """The small transparent-object pipeline (tests/transparent_store.py), built once."""
    from tests.transparent_store import build

    return build(tmp_path_factory.mktemp("transparent"), cluster2)
