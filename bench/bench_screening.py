"""The screening dataset stage on a built store: in process vs a LocalCluster of 1 and 2 workers.

Runs the real ``screening`` stage function (every outer fold's training part, then all rows: the
frozen set) on the store's committed descriptors, labels and replicas, with the
``ScreeningParams`` of the store's committing run (``runs/<id>/manifest.json`` →
``params.screening``) and the seeds the runner derives from that run's seed, so the result is
the pipeline's own. The inputs are read from the store once, before any timing (the figures
are the stage's compute, not its reads). Three ``map``s are timed, median over ``--repeats``
rounds, each round running every mode once in turn (serial, 1 worker, 2 workers; both clusters
stay up) so a change of a shared machine's load hits all modes alike:

- ``serial``: :func:`graspforge.stages.models.forest.serial_map` (the in-process baseline);
- ``1 worker`` / ``2 workers``: :func:`graspforge.pipeline.dataset_stages.dask_map` on a
  ``LocalCluster(n_workers=N, threads_per_worker=1, processes=True)`` (cluster start and a
  worker warm-up import are timed apart, not in the stage time).

Prints rows / features / folds, seconds per mode, the 2-worker speed-up against 1 worker and
against serial, the tasks of each phase, and whether ``feature_selection`` and
``subset_curve`` are identical (``Table.equals``) across modes and to the committed tables.

    python bench/bench_screening.py [--store store] [--repeats 2]

Build a store first if there is none (about 90 s):
``graspforge run --catalog catalog/sample.yaml --store /tmp/bench_store --quiet --no-report``.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import statistics
import sys
import time
from collections import Counter

import numpy as np
import pyarrow.compute as pc

TABLES = ("feature_selection", "subset_curve")


def _warm():
    """Import the selection stack in a worker (so the first task pays no import time)."""
    import graspforge.stages.models.screening  # noqa: F401
    from graspforge.stages import forest  # noqa: F401
    from graspforge.stages.models import forest_arrays as _forest_arrays

    return os.getpid()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", default="store")
    ap.add_argument("--repeats", type=int, default=2)
    args = ap.parse_args()

    from distributed import Client, LocalCluster
    from graspforge.pipeline.dataset_stages import dask_map
    from graspforge.pipeline.params import build_params
    from graspforge.pipeline.store import Store
    from graspforge.seeds import derive_seed
    from graspforge.stages.models import screening
    from graspforge.stages.models.forest import feature_matrix, serial_map

    store = Store(args.store)
    cur = store.current()
    if not cur.get("datasets"):
        print(f"no committed store at {store.root}; build one with: graspforge run --catalog "
              f"catalog/sample.yaml --store {args.store} --quiet --no-report", file=sys.stderr)
        return 2
    run_id = cur["committed_by"]
    manifest = json.loads((store.root / "runs" / run_id / "manifest.json").read_text())
    params = build_params(screening.STAGE.params, manifest["params"]["screening"], "screening")
    run_seed = int(manifest.get("seed", 0))
    # the runner's seeds (run_dataset_stages), so the tables match the committed ones
    seed = derive_seed(run_seed, "screening", "dataset")
    split = derive_seed(run_seed, "outer-splits", "dataset")
    datasets = cur["datasets"]
    present = {n: datasets[n] for n in ("descriptors", "candidate_labels", "replicas")
               if n in datasets and datasets[n].get("rows", 1) > 0}
    missing = [n for n in ("descriptors", "candidate_labels") if n not in present]
    if missing:
        print(f"the store has no {', '.join(missing)}: no scene half to screen", file=sys.stderr)
        return 2

    # inputs read once and kept in memory: the benchmark times the stage, not the disk
    cache = {n: store.read_dataset(n, info) for n, info in present.items()}
    if "replicas" in cache:  # materialise the zarr arrays once
        r = cache["replicas"]
        values = np.asarray(r["arrays"]["values"][:])
        cache["replicas"] = {"index": r["index"], "arrays": {"values": values}}
    data = feature_matrix(cache["descriptors"], cache["candidate_labels"])
    n_rows, n_feat = data["X"].shape
    n_scenes = len(np.unique(data["frame_id"]))
    reps = cache["replicas"]["arrays"]["values"].shape[1] if "replicas" in cache else 0
    print(f"store {store.root} (run {run_id}, seed {run_seed}): {n_rows} candidate rows, "
          f"{n_feat} descriptors, {n_scenes} scenes, {reps} replicas/row; "
          f"n_folds={params.n_folds}, n_inner={params.n_inner}, n_trees={params.model.n_trees}, "
          f"n_repeats={params.n_repeats}, variants={list(getattr(params, 'variants', ())) or 'none'}")
    print(f"machine: {os.cpu_count()} CPUs visible (shared); repeats={args.repeats}")

    def run_once(map_fn):
        calls: list[tuple[str, int]] = []

        def counting_map(fn, items, shared):
            items = list(items)
            calls.append((fn.__name__, len(items)))
            return map_fn(fn, items, shared)

        t0 = time.perf_counter()
        out = screening.run(cache["descriptors"], cache["candidate_labels"], cache.get("replicas"),
                            params=params, seed=seed, split_seed=split, map=counting_map)
        return time.perf_counter() - t0, out, calls

    # every mode is timed once per round, rounds interleaved (serial, 1 worker, 2 workers, ...)
    # so a change of the shared machine's load hits all modes alike; both clusters stay up
    modes: dict[str, dict] = {m: {"all": []} for m in ("serial", "1 worker", "2 workers")}
    with contextlib.ExitStack() as stack:
        maps, up = {"serial": serial_map}, {}
        for n in (1, 2):
            t0 = time.perf_counter()
            cluster = stack.enter_context(LocalCluster(
                n_workers=n, threads_per_worker=1, processes=True, dashboard_address=":0",
                silence_logs=logging.ERROR))
            client = stack.enter_context(Client(cluster))
            client.run(_warm)
            up[n] = time.perf_counter() - t0
            maps[f"{n} worker{'s' if n > 1 else ''}"] = dask_map(client, label="screening")
        print(f"cluster start + worker warm-up (not counted): 1 worker {up[1]:.1f} s, "
              f"2 workers {up[2]:.1f} s")
        for _ in range(args.repeats):
            for name, map_fn in maps.items():
                s, out, calls = run_once(map_fn)
                modes[name]["all"].append(s)
                modes[name].update(out=out, calls=calls)
    for name, m in modes.items():
        m["s"] = statistics.median(m["all"])
        print(f"{name:>10}: {m['s']:7.2f} s median ({', '.join(f'{x:.2f}' for x in m['all'])})")

    # tasks per phase (from the map calls and the stage's own per-fold info)
    out = modes["serial"]["out"]
    per_fold = out.info["per_fold"]
    by_fn = Counter()
    for fn, k in modes["serial"]["calls"]:
        by_fn[fn] += k
    n_calls = len(modes["serial"]["calls"])
    print(f"folds: {out.info['folds']} outer + frozen set = {len(per_fold)} selections; "
          f"{n_calls} map calls; tasks: phase 1 (_cpi_task) {by_fn['_cpi_task']}, "
          f"phase 2 (_error_task) {by_fn['_error_task']}, total {sum(by_fn.values())}")
    for k, inf in per_fold.items():
        ph = inf.get("seconds", {})
        print(f"  fold {k:>2}: rows {inf.get('rows')}, gated {inf.get('n_gated')}, "
              f"k*={inf['k_star']}, tasks {inf.get('tasks')}, serial phase1 {ph.get('phase1', 0):.2f} s,"
              f" phase2 {ph.get('phase2', 0):.2f} s, total {ph.get('total', 0):.2f} s")
    # the outer folds call map from their own threads, so compare the calls, not their order
    if any(sorted(m["calls"]) != sorted(modes["serial"]["calls"]) for m in modes.values()):
        print("  (map calls differ between modes!)")

    s0, s1, s2 = modes["serial"]["s"], modes["1 worker"]["s"], modes["2 workers"]["s"]
    print(f"speed-up 2 workers vs 1 worker: {s1 / s2:.2f}x; 2 workers vs serial: {s0 / s2:.2f}x; "
          f"1 worker vs serial: {s0 / s1:.2f}x (dask overhead)")

    ref = modes["serial"]["out"].tables
    same = all(m["out"].tables[t].equals(ref[t]) for m in modes.values() for t in TABLES)
    print(f"identical across modes ({', '.join(TABLES)}): {'yes' if same else 'no'}")
    committed, drift = [], set()
    for t in TABLES:
        if t not in datasets:
            continue
        stored, mine = store.read_dataset(t, datasets[t]), ref[t]
        if "variant" in mine.schema.names and "variant" not in stored.schema.names:
            mine = mine.filter(pc.equal(mine["variant"], "main"))  # older store: main only
        cols = [c for c in stored.schema.names if c in mine.schema.names]
        drift |= set(stored.schema.names) ^ set(mine.schema.names)
        committed.append(stored.select(cols).equals(mine.select(cols).cast(stored.select(cols).schema)))
    if committed:  # no: the store was built by other code or other params
        note = f" (on the shared columns; schemas differ by {sorted(drift)})" if drift else ""
        print(f"identical to the store's committed tables: {'yes' if all(committed) else 'no'}{note}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
