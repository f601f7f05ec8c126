"""Every declared stage, per-entry and dataset, passes the contract checks of tests/contracts.py
(one test per (stage, check), e.g. ``test_stage_contract[robustness-check_deterministic]``).

The shared data is built once for the module and only where a check asks for it: the contract
catalog (YCB meshes, rendered scenes, RealSense frames), its per-entry units computed in-process,
the dataset stages run on them, and two real runs of the catalog on one and on two workers."""
from __future__ import annotations

import pytest

from tests.contracts import (all_stage_checks, build_dataset_store, build_entry_store,
                             build_worker_stores, write_contract_catalog)

CHECKS = all_stage_checks()


@pytest.fixture(scope="module")
def contract_catalog(tmp_path_factory):
    return write_contract_catalog(tmp_path_factory.mktemp("contract-catalog"))


@pytest.fixture(scope="module")
def entry_store(contract_catalog, tmp_path_factory):
    return build_entry_store(contract_catalog, tmp_path_factory.mktemp("contract-entry") / "store")


@pytest.fixture(scope="module")
def dataset_store(entry_store, tmp_path_factory):
    return build_dataset_store(entry_store, tmp_path_factory.mktemp("contract-dataset") / "store")


@pytest.fixture(scope="module")
def worker_stores(contract_catalog, tmp_path_factory, cluster1, cluster2):
    return build_worker_stores(contract_catalog, tmp_path_factory.mktemp("contract-workers"),
                               cluster1, cluster2)


class _Data:
    """The stores a check uses, fetched (built once per module) when first touched."""

    _fixtures = {"entry": "entry_store", "dataset": "dataset_store", "workers": "worker_stores"}

    def __init__(self, request, tmp):
        self._request, self.tmp = request, tmp

    def __getattr__(self, name):
        if name in self._fixtures:
            return self._request.getfixturevalue(self._fixtures[name])
        raise AttributeError(name)


@pytest.mark.parametrize("stage, check", CHECKS, ids=[f"{s.name}-{c.__name__}" for s, c in CHECKS])
def test_stage_contract(stage, check, request, tmp_path):
    check(stage, _Data(request, tmp_path))


def test_every_declared_stage_is_checked():
    from graspforge.stages import declarations

    assert {s.name for s, _ in CHECKS} == {s.name for s in declarations()}
    assert all(any(c.__name__ == "check_deterministic" for s2, c in CHECKS if s2.name == s.name)
               for s in declarations())
