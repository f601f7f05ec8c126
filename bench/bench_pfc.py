"""PFC regression forest on YCB scans: single-grasp prediction time vs labelling time (METHODS A5).

Prints figures and ratios; asserts nothing. Usage::

    python bench/bench_pfc.py [--grasps 200] [--reps 1000] [names...]

The process pins itself to one CPU first, so every figure is per core. Steps:

1. For each YCB scan (default: 9 objects): ``prepare_object``, ``sample_grasps`` (200),
   then, timed, ``label_robustness`` (N = 100, ``dexnet2016``; median of 3 runs; the mesh's
   embree scene is already built by sampling, as in the pipeline) and ``extract_patches``
   (once); joined into
   ``patch_pairs`` rows. Labelling time per grasp = Σ robustness time / Σ grasps.
2. ``pfc_features`` → X (rows × 373). The regression forest (``RegressionForestParams()``:
   100 trees, depth 18, min leaf 4, max_features 1/3) is fitted tree by tree with
   ``fit_regression_tree_sklearn`` on all rows, so the SAME trees exist as flat arrays and as
   scikit-learn estimators.
3. Single-grasp latency, median over ``--reps`` calls (≥ 200) cycling through the rows:
   ``predict_one_fast`` on the flat arrays; ``RandomForestRegressor.predict`` on one row
   (n_jobs=1) for a forest whose ``estimators_`` are those same trees, and for an
   independently fitted ``RandomForestRegressor`` of the same size; ``predict_proba_fast`` on
   one row. Paper (papers/003): 0.21 ms per grasp.
4. For information: MAE of forest / median / antipodality line on an object-wise split (the
   last two objects held out; tiny, not an evaluation).
"""
from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import pyarrow as pa
from _common import YCB, pin_one_core, ycb_object
from graspforge.stages.models import forest_arrays as _fa
from graspforge.stages.models.balanced_forest import predict_one_fast, predict_proba_fast
from graspforge.stages.mesh.grasps import GraspParams, sample_grasps
from graspforge.stages.mesh.patch_pairs import join_patch_pairs
from graspforge.stages.mesh.patches import extract_patches
from graspforge.stages.models.pfc_model import (
    RegressionForestParams,
    fit_antipodality_line,
    fit_regression_tree_sklearn,
    median_baseline,
    pfc_features,
    predict_line,
    predict_reference,
    regression_forest,
)
from graspforge.stages.mesh.robustness import RobustnessParams, label_robustness

NAMES = ["006_mustard_bottle", "003_cracker_box", "011_banana", "048_hammer",
         "021_bleach_cleanser", "005_tomato_soup_can", "040_large_marker", "017_orange",
         "037_scissors"]
LABEL_REPS = 3  # robustness timed as the median of this many runs per object
PAPER_MS = 0.21




def _median_call(fn, reps: int, warm: int = 20) -> float:
    for i in range(warm):
        fn(i)
    ts = []
    for i in range(reps):
        t = time.perf_counter()
        fn(i)
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def build_pairs(names, n_grasps: int):
    """patch_pairs rows of the objects, and the summed robustness / patch times."""
    tables, t_rob, t_patch, n_total = [], 0.0, 0.0, 0
    print(f"{'object':22s} {'faces':>7s} {'grasps':>6s} {'robust s':>9s} {'ms/grasp':>9s} "
          f"{'patches s':>9s}")
    for name in names:
        p = YCB / name / "textured.obj"
        if not p.exists():
            print(f"{name:22s} missing ({p})")
            continue
        obj = ycb_object(name)
        g = sample_grasps(obj.mesh, object_id=name, params=GraspParams(n_grasps=n_grasps),
                          rng=np.random.default_rng(0))
        if g.num_rows == 0:
            print(f"{name:22s} no grasps")
            continue
        ts = []
        for _ in range(LABEL_REPS):
            t = time.perf_counter()
            rob = label_robustness(obj.mesh, g, params=RobustnessParams(),
                                   rng=np.random.default_rng(1))
            ts.append(time.perf_counter() - t)
        tr = statistics.median(ts)
        t = time.perf_counter()
        patches = extract_patches(obj.mesh, g)
        tp = time.perf_counter() - t
        tables.append(join_patch_pairs(obj.row, g, rob, patches))
        t_rob, t_patch, n_total = t_rob + tr, t_patch + tp, n_total + g.num_rows
        print(f"{name:22s} {len(obj.mesh.faces):7d} {g.num_rows:6d} {tr:9.3f} "
              f"{tr / g.num_rows * 1e3:9.3f} {tp:9.3f}")
    return pa.concat_tables(tables), t_rob, t_patch, n_total


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("names", nargs="*", default=NAMES)
    ap.add_argument("--grasps", type=int, default=200, help="grasps sampled per object")
    ap.add_argument("--reps", type=int, default=1000, help="single-row calls timed (>= 200)")
    args = ap.parse_args()
    reps = max(200, args.reps)
    print(f"bench_pfc: {pin_one_core()}; {len(args.names)} YCB objects, {args.grasps} grasps "
          "each, robustness N = 100 (dexnet2016)")
    pairs, t_rob, t_patch, n = build_pairs(args.names, args.grasps)
    label_ms = t_rob / n * 1e3
    print(f"labelling: {n} grasps, robustness {t_rob:.2f} s = {label_ms:.3f} ms/grasp "
          f"(+ patches {t_patch / n * 1e3:.3f} ms/grasp)")

    X, names = pfc_features(pairs)
    y = pairs.column("pfc").to_numpy()
    params = RegressionForestParams()
    import sklearn.ensemble
    import sklearn.tree  # noqa: F401

    seeds = np.random.default_rng(0).integers(0, 2**63, size=params.n_trees)
    t = time.perf_counter()
    fitted = [fit_regression_tree_sklearn(X, y, params=params, seed=s) for s in seeds]
    t_fit = time.perf_counter() - t
    arrays = regression_forest([tr for _, tr in fitted], X.shape[1])
    depths = [tr.depth for _, tr in fitted]
    print(f"forest: {params.n_trees} trees on {X.shape[0]} rows × {X.shape[1]} features, fit "
          f"{t_fit:.2f} s; {arrays.n_nodes} nodes, depth median {int(np.median(depths))}, "
          f"max {arrays.max_depth}")

    from sklearn.ensemble import RandomForestRegressor

    same = RandomForestRegressor(n_estimators=params.n_trees, n_jobs=1)
    same.estimators_ = [e for e, _ in fitted]
    same.n_outputs_ = 1
    same.n_features_in_ = X.shape[1]
    t = time.perf_counter()
    indep = RandomForestRegressor(n_estimators=params.n_trees, max_depth=params.max_depth,
                                  min_samples_leaf=params.min_samples_leaf,
                                  max_features=params.max_features, n_jobs=1,
                                  random_state=0).fit(X, y)
    t_fit_sk = time.perf_counter() - t
    n_sk = sum(e.tree_.node_count for e in indep.estimators_)
    print(f"sklearn RandomForestRegressor (same size): fit {t_fit_sk:.2f} s, {n_sk} nodes "
          f"(fit ratio ours/sklearn {t_fit / t_fit_sk:.2f})")

    ref = predict_reference(same.estimators_, X)
    err_b = np.abs(predict_proba_fast(arrays, X) - ref).max()
    err_s = np.abs(same.predict(X) - ref).max()
    t = time.perf_counter()
    predict_one_fast(arrays, X[0])  # builds the cached single-row tables (not in the latency)
    t_build = time.perf_counter() - t
    err_1 = max(abs(predict_one_fast(arrays, X[i]) - ref[i]) for i in range(min(200, n)))
    print(f"agreement with the per-tree reference: batch {err_b:.1e}, one-row {err_1:.1e}, "
          f"sklearn predict {err_s:.1e}; single-row tables built in {t_build * 1e3:.1f} ms")

    rows = [X[i:i + 1] for i in range(n)]
    t_one = _median_call(lambda i: predict_one_fast(arrays, X[i % n]), reps)
    # The flat-array traversal may run a compiled kernel (work in progress elsewhere in the
    # repo) or its numpy implementation; report which, and time the numpy one where it exists.
    kmod = getattr(_fa, "_kernel", None)
    kernel_on = getattr(kmod, "KERNEL", None) is not None
    numpy_one = getattr(_fa, "traverse_one_numpy", None)
    t_np = None
    if numpy_one is not None:
        t_np = _median_call(lambda i: numpy_one(arrays, X[i % n]), reps)
    t_batch1 = _median_call(lambda i: predict_proba_fast(arrays, rows[i % n]), reps)
    t_same = _median_call(lambda i: same.predict(rows[i % n]), max(200, reps // 5))
    t_indep = _median_call(lambda i: indep.predict(rows[i % n]), max(200, reps // 5))
    print(f"\nsingle-grasp prediction, median of {reps} calls (sklearn: {max(200, reps // 5)}):")
    print(f"  predict_one_fast                      {t_one * 1e3:8.4f} ms  "
          f"(compiled kernel {'ON' if kernel_on else 'off / absent'})")
    if t_np is not None:
        print(f"  traverse_one_numpy (numpy path)       {t_np * 1e3:8.4f} ms")
    print(f"  predict_proba_fast (1 row)            {t_batch1 * 1e3:8.4f} ms")
    print(f"  sklearn RFRegressor.predict, same trees {t_same * 1e3:6.4f} ms  "
          f"({t_same / t_one:.1f}x predict_one_fast)")
    print(f"  sklearn RFRegressor.predict, own fit  {t_indep * 1e3:8.4f} ms  "
          f"({t_indep / t_one:.1f}x predict_one_fast)")
    print(f"  paper 0.21 ms/grasp: predict_one_fast is {PAPER_MS / (t_one * 1e3):.1f}x faster")
    print(f"  labelling {label_ms:.3f} ms/grasp (robustness only) = {label_ms / (t_one * 1e3):.0f}x "
          f"predict_one_fast; with patches {(t_rob + t_patch) / n / t_one:.0f}x")

    # For information only: a tiny object-wise split (last two objects held out).
    oid = np.asarray(pairs.column("object_id").to_pylist())
    objs = list(dict.fromkeys(oid))
    if len(objs) >= 3:
        te = np.isin(oid, objs[-2:])
        seeds = np.random.default_rng(1).integers(0, 2**63, size=params.n_trees)
        a2 = regression_forest([fit_regression_tree_sklearn(X[~te], y[~te], params=params,
                                                            seed=s)[1] for s in seeds],
                               X.shape[1])
        ang = names.index("antipodality")
        mae_f = np.abs(predict_proba_fast(a2, X[te]) - y[te]).mean()
        mae_m = np.abs(median_baseline(y[~te]) - y[te]).mean()
        line = fit_antipodality_line(X[~te, ang], y[~te])
        mae_l = np.abs(predict_line(line, X[te, ang]) - y[te]).mean()
        print(f"\nobject-wise split (test: {', '.join(objs[-2:])}; {te.sum()} grasps): MAE "
              f"forest {mae_f:.3f}, median {mae_m:.3f}, antipodality line {mae_l:.3f} "
              "(paper: 0.22 / 0.316 / 0.273; tiny sample, not an evaluation)")


if __name__ == "__main__":
    main()
