"""Benchmark of the ``rectangle_forest`` stage (METHODS G3–G6) on 1 and 2 workers.

Reads the committed ``regions``, ``rectangles``, ``candidate_labels``, ``object_categories``,
``frames`` and ``scene_predictions`` of a store made by ``catalog/rectangles.yaml`` and runs the
stage function with the engine's Dask ``map`` on a ``LocalCluster`` of 1 worker (the
baseline, same process) and of 2 workers, one thread each. Prints the wall time of each
(median over ``--repeats``), the 2-worker speed-up, the trees fitted, and whether the two
runs' tables and model bytes are identical (they must be: tree seeds never depend on the
scheduling). Asserts nothing.

Usage::

    graspforge run --catalog catalog/rectangles.yaml --store store-rect      # once
    python bench/bench_rectangle_forest.py --store store-rect                 # ~15 min on 2 cores
    python bench/bench_rectangle_forest.py --store store-rect --trees 10 --no-sweeps
"""
from __future__ import annotations

import argparse
import dataclasses
import statistics
import time


def _datasets(store_root: str) -> dict:
    from graspforge.pipeline.store import Store

    st = Store(store_root)
    cur = st.current().get("datasets", {})
    names = ("regions", "rectangles", "candidate_labels", "object_categories", "frames", "scene_predictions")
    missing = [n for n in names[:3] if n not in cur]
    if missing:
        raise SystemExit(f"{store_root} has no {', '.join(missing)}: run "
                         "`graspforge run --catalog catalog/rectangles.yaml --store <store>` first")
    return {n: (st.read_dataset(n, cur[n]) if n in cur else None) for n in names}


def _run(d: dict, params, n_workers: int):
    from distributed import Client, LocalCluster

    from graspforge.pipeline.dataset_stages import dask_map
    from graspforge.stages.models import rectangle_forest as rf

    with LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True, dashboard_address=None) as lc, \
            Client(lc) as client:
        client.run(lambda: __import__("graspforge.stages.models.rectangle_forest"))  # imports off the clock
        t0 = time.perf_counter()
        out = rf.run(d["regions"], d["rectangles"], d["candidate_labels"], d["object_categories"], d["frames"],
                     d["scene_predictions"], seed=0, split_seed=1, map=dask_map(client, label="rect"),
                     params=params)
        return time.perf_counter() - t0, out


def main() -> None:
    from graspforge.stages.models import joint_forest as jf
    from graspforge.stages.models import rectangle_forest as rf

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--store", required=True)
    ap.add_argument("--trees", type=int, default=50)
    ap.add_argument("--no-sweeps", action="store_true", help="main forests only (no ω sweep, no map subsets)")
    ap.add_argument("--repeats", type=int, default=1)
    a = ap.parse_args()
    params = rf.RectangleForestParams(forest=jf.JointForestParams(n_trees=a.trees),
                                      trees_sweep=tuple(k for k in (10, 25) if k <= a.trees))
    if a.no_sweeps:
        params = dataclasses.replace(params, omega_sweep=(), subsets=(), beta_sweep=())
    d = _datasets(a.store)
    print(f"regions {d['regions'].num_rows} rows, trees per forest {a.trees}, sweeps "
          f"{'off' if a.no_sweeps else 'on'}")
    times = {1: [], 2: []}
    outs = {}
    for _ in range(a.repeats):
        for w in (1, 2):
            s, outs[w] = _run(d, params, w)
            times[w].append(s)
    m1, m2 = statistics.median(times[1]), statistics.median(times[2])
    same = all(outs[1].tables[n].equals(outs[2].tables[n]) for n in outs[1].tables) and \
        outs[1].artifacts["rectangle_model"].files == outs[2].artifacts["rectangle_model"].files
    print(f"trees fitted        {outs[1].info['n_trees_fitted']}")
    print(f"1 worker  (baseline) {m1:8.1f} s   median of {a.repeats}")
    print(f"2 workers            {m2:8.1f} s   speed-up {m1 / m2:.2f}x")
    print(f"identical outputs    {same}")


if __name__ == "__main__":
    main()
