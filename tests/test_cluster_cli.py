"""`--scheduler` against a real multi-process cluster started with the distributed CLI
(`dask scheduler` + two `dask worker` processes on loopback): the same store as a LocalCluster."""
from __future__ import annotations

import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from graspforge.pipeline.runner import RunOptions, run_pipeline
from tests.helpers import dataset_files, write_catalog, ycb

DASK = Path(sys.executable).parent / "dask"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture()
def cli_cluster(tmp_path):
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    log = open(tmp_path / "cluster.log", "w")
    sched_file = tmp_path / "scheduler.json"
    procs = [subprocess.Popen([str(DASK), "scheduler", "--host", "127.0.0.1", "--port", str(port),
                               "--dashboard-address", ":0", "--scheduler-file", str(sched_file)],
                              stdout=log, stderr=subprocess.STDOUT)]
    time.sleep(1.0)
    procs += [subprocess.Popen([str(DASK), "worker", address, "--nthreads", "1", "--nworkers", "1",
                                "--dashboard-address", ":0", "--local-directory", str(tmp_path / f"w{i}")],
                               stdout=log, stderr=subprocess.STDOUT) for i in range(2)]
    from distributed import Client

    with Client(address, timeout="30s") as c:
        c.wait_for_workers(2, timeout=60)
    try:
        yield address, sched_file
    finally:
        for p in procs[::-1]:
            p.terminate()
        for p in procs:
            p.wait(timeout=30)


def test_scheduler_cli_cluster_gives_the_same_store_as_a_local_cluster(tmp_path, cli_cluster, cluster1):
    cat = write_catalog(tmp_path / "cat", {"011_banana": ycb("011_banana"), "061_foam_brick": ycb("061_foam_brick")},
                        params={"grasps": {"n_grasps": 15}})
    address, sched_file = cli_cluster
    # the scheduler file (the SLURM hand-off in runbooks/cluster.md) instead of the address;
    # tests/test_faults.py passes the address
    remote = run_pipeline(cat, tmp_path / "remote", RunOptions(scheduler=str(sched_file), progress=False))
    assert remote.manifest["cluster"]["mode"] == "scheduler"
    assert remote.manifest["cluster"]["scheduler"] == address
    assert remote.manifest["cluster"]["workers"] == 2
    run_pipeline(cat, tmp_path / "local", RunOptions(scheduler=cluster1, progress=False))
    assert dataset_files(tmp_path / "remote") == dataset_files(tmp_path / "local")
