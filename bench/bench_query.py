"""DuckDB aggregate queries over a store's committed tables, against pyarrow / pandas.

Each query runs through :func:`graspforge.pipeline.query.connect_readonly` (the read-only,
locked connection ``graspforge query`` uses; the views read the committed Parquet files on
every query). The baselines compute the same answer from ``Catalog(store=...).load`` tables in
the same process, timed two ways: ``load+compute`` (reads the Parquet files each repeat, the
like-for-like figure) and ``compute`` (tables already in memory). Medians of ``--repeats``,
rows scanned per second, the ratio baseline / DuckDB, and whether the answers agree (to 1e-9).

Queries: mean pfc by object over every robustness row; count and 10/50/90 % quantiles of pfc by
object; patch_pairs joined with objects (count, mean pfc, mean width by number of bodies and
watertightness); per-frame means of every descriptor and their means by descriptor group
(needs a store with the scene half; skipped otherwise).

    python bench/bench_query.py --store store [--repeats 15]
    python bench/bench_query.py            # builds the sample catalog's patch_pairs + descriptors first
"""
from __future__ import annotations

import argparse
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def timed(fn, repeats: int):
    fn()  # warm (imports, page cache)
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts), out


def frame(df, key):
    """A pandas frame sorted by ``key`` with a fresh index and float columns (for comparison)."""
    return df.sort_values(key).reset_index(drop=True)


def agree(a, b, key) -> tuple[bool, float]:
    a, b = frame(a, key), frame(b, key)
    if list(a.columns) != list(b.columns) or len(a) != len(b):
        return False, float("inf")
    worst = 0.0
    for c in a.columns:
        x, y = a[c].to_numpy(), b[c].to_numpy()
        if x.dtype.kind in "fiub" and y.dtype.kind in "fiub":
            x, y = x.astype(np.float64), y.astype(np.float64)
            if not np.array_equal(np.isnan(x), np.isnan(y)):
                return False, float("inf")
            m = ~np.isnan(x)
            if m.any():
                worst = max(worst, float(np.max(np.abs(x[m] - y[m]) / np.maximum(1.0, np.abs(y[m])))))
        elif list(map(str, x)) != list(map(str, y)):
            return False, float("inf")
    return worst <= 1e-9, worst


def queries(store, cat, con):
    """(name, rows scanned, sql, baseline(load) -> DataFrame, sort key)."""
    import pyarrow as pa
    import pyarrow.compute as pc

    from graspforge.schemas.descriptors import by_group

    cur = store.current()["datasets"]
    out = []
    n_rob = cur["robustness"]["rows"]

    def mean_pfc(load):
        t = load("robustness", ["object_id", "pfc"])
        g = t.group_by("object_id").aggregate([("pfc", "mean")])
        return g.rename_columns(["object_id", "mean_pfc"]).to_pandas()

    out.append(("mean pfc by object (pyarrow group_by)", n_rob,
                "SELECT object_id, avg(pfc) AS mean_pfc FROM robustness GROUP BY object_id",
                mean_pfc, "object_id"))

    def mean_pfc_pd(load):
        df = load("robustness", ["object_id", "pfc"]).to_pandas()
        return df.groupby("object_id", sort=False)["pfc"].mean().rename("mean_pfc").reset_index()

    out.append(("mean pfc by object (pandas groupby)", n_rob,
                "SELECT object_id, avg(pfc) AS mean_pfc FROM robustness GROUP BY object_id",
                mean_pfc_pd, "object_id"))

    def pct(load):
        df = load("robustness", ["object_id", "pfc"]).to_pandas()
        g = df.groupby("object_id", sort=False)["pfc"]
        q = g.quantile([0.1, 0.5, 0.9]).unstack()
        return (g.size().rename("n").to_frame().join(q.set_axis(["p10", "p50", "p90"], axis=1))
                .reset_index())

    out.append(("count + p10/p50/p90 of pfc by object (pandas)", n_rob,
                "SELECT object_id, count(*) AS n, quantile_cont(pfc, 0.1) AS p10, "
                "quantile_cont(pfc, 0.5) AS p50, quantile_cont(pfc, 0.9) AS p90 "
                "FROM robustness GROUP BY object_id", pct, "object_id"))

    n_pp = cur["patch_pairs"]["rows"]

    def join(load):
        p = load("patch_pairs", ["object_id", "pfc", "width"])
        o = load("objects", ["object_id", "n_bodies", "watertight"])
        j = p.join(o, "object_id", join_type="inner")
        g = j.group_by(["n_bodies", "watertight"]).aggregate(
            [("pfc", "count"), ("pfc", "mean"), ("width", "mean")])
        df = g.to_pandas().rename(columns={"pfc_count": "n", "pfc_mean": "mean_pfc",
                                           "width_mean": "mean_width"})
        return df[["n_bodies", "watertight", "n", "mean_pfc", "mean_width"]]

    out.append(("patch_pairs JOIN objects by bodies, watertight (pyarrow)", n_pp + cur["objects"]["rows"],
                "SELECT o.n_bodies, o.watertight, count(*) AS n, avg(p.pfc) AS mean_pfc, "
                "avg(p.width) AS mean_width FROM patch_pairs p JOIN objects o USING (object_id) "
                "GROUP BY 1, 2", join, ["n_bodies", "watertight"]))

    if "descriptors" in cur:
        groups = {g: [d.name for d in ds] for g, ds in sorted(by_group().items())}
        cols = [c for g in groups.values() for c in g]
        n_d = cur["descriptors"]["rows"]

        def per_frame(load):
            df = load("descriptors", ["frame_id"] + cols).to_pandas()
            return df.groupby("frame_id", sort=False)[cols].mean().reset_index()

        sql = ("SELECT frame_id, " + ", ".join(f'avg("{c}") AS "{c}"' for c in cols)
               + " FROM descriptors GROUP BY frame_id")
        out.append((f"descriptors: per-frame means of {len(cols)} features (pandas)", n_d, sql,
                    per_frame, "frame_id"))

        def by_grp(load):
            t = load("descriptors", cols)
            row = {}
            for g, names in groups.items():
                # mean over every value of the group's features (NaN where undefined are skipped)
                s = n = 0.0
                for c in names:
                    col = t.column(c)
                    s += pc.sum(col).as_py() or 0.0
                    n += len(col) - col.null_count
                row[g] = s / n
            return pa.table({g: [v] for g, v in row.items()}).to_pandas().assign(k=0)

        parts = ", ".join(
            "(" + " + ".join(f'coalesce(sum("{c}"), 0)' for c in names) + ") / ("
            + " + ".join(f'count("{c}")' for c in names) + f") AS {g}"
            for g, names in groups.items())
        out.append((f"descriptors: mean by group over {len(groups)} groups (pyarrow)", n_d,
                    f"SELECT {parts}, 0 AS k FROM descriptors", by_grp, "k"))
    return out


def build_sample(folder: Path) -> Path:
    from graspforge.pipeline.runner import RunOptions, run_pipeline

    store = folder / "store"
    print("building the sample catalog's patch_pairs and descriptors (a few minutes on 2 cores)...",
          flush=True)
    run_pipeline(REPO / "catalog" / "sample.yaml", store,
                 RunOptions(workers=2, progress=False, dashboard=False, only=["patch_pairs", "descriptors"]))
    return store


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", type=Path, default=None)
    ap.add_argument("--repeats", type=int, default=15)
    args = ap.parse_args()

    import duckdb
    import pyarrow

    from graspforge.pipeline.catalog import Catalog
    from graspforge.pipeline.query import connect_readonly
    from graspforge.pipeline.store import Store

    tmp = None
    if args.store is None:
        tmp = Path(tempfile.mkdtemp(prefix="gf-bench-q-"))
        args.store = build_sample(tmp)
    try:
        store = Store(args.store)
        cat = Catalog(store=args.store)
        t_con, con = timed(lambda: connect_readonly(store), max(3, args.repeats // 3))
        print(f"store {store.root}: duckdb {duckdb.__version__}, pyarrow {pyarrow.__version__}; "
              f"connect_readonly (views + runs history) {t_con * 1e3:.1f} ms (median)")
        cache: dict = {}

        def load_files(name, columns):
            return cat.load(name, columns=columns)

        def load_memory(name, columns):
            key = (name, tuple(columns))
            if key not in cache:
                cache[key] = cat.load(name, columns=columns)
            return cache[key]

        all_ok = True
        print(f"{'query':<58} {'rows':>7} {'duckdb ms':>10} {'rows/s':>11} {'load+compute ms':>16} "
              f"{'ratio':>6} {'compute ms':>11} {'ratio':>6}  answers")
        for name, rows, sql, base, key in queries(store, cat, con):
            t_db, got = timed(lambda: con.execute(sql).df(), args.repeats)
            t_lc, want = timed(lambda: base(load_files), args.repeats)
            t_c, _ = timed(lambda: base(load_memory), args.repeats)
            ok, worst = agree(got, want, key)
            all_ok &= ok
            print(f"{name:<58} {rows:>7} {t_db * 1e3:>10.2f} {rows / t_db:>11,.0f} {t_lc * 1e3:>16.2f} "
                  f"{t_lc / t_db:>5.2f}x {t_c * 1e3:>11.2f} {t_c / t_db:>5.2f}x  "
                  + ("agree" if ok else "DIFFER") + f" (max rel diff {worst:.1e})", flush=True)
        print(f"medians of {args.repeats} repeats; ratio = baseline time / DuckDB time (>1: DuckDB faster); "
              "DuckDB reads the Parquet files on every query, 'load+compute' does too, 'compute' "
              "starts from tables already in memory")
        con.close()
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    return 0 if all_ok else 1


if __name__ == "__main__":
    sys.exit(main())
