"""What limits the patch-pair PFC regression (METHODS A5) on a mesh-half store: a study.

Prints its figures; asserts nothing. Every forest here is the stage's own forest
(:func:`fit_regression_tree` per tree, :func:`regression_forest`, :func:`predict_proba_fast`),
fitted on the SAME object-wise folds as the committed ``pfc_predictions`` (its ``fold``
column; without it, :func:`group_folds` with the stage's derived seed), non-finite features
filled with the training part's medians as the stage does. Each variant is compared in the same
process against the stage's setting (all 373 features, ``RegressionForestParams()``).
Usage::

    python bench/study_pfc_regression.py --store STORE [--catalog CATALOG --relabel]
        [--trees 50] [--jobs 1] [--parts reproduce,labels,features,params,distribution]

Build the store first, e.g. the 52 shared YCB scans::

    graspforge run --catalog A5.yaml --store STORE --only pfc_forest --workers 2

Parts:

1. ``reproduce``: the committed predictions (forest / median / antipodality line): weighted AUC
   and MAE, pooled over the out-of-fold rows; the stage refitted here (same folds) as a check.
2. ``labels``: the label distribution (shares near 0 and 1) and the ceilings: the weighted AUC
   of the label itself as the score (a predictor that knows every grasp's PFC), of the label
   against Binomial(N, pfc) redraws of it (the ceiling of a perfect predictor of the true PFC
   when labels are S out of N trials), and, with ``--relabel``, the reseeding floor: the
   robustness label redrawn with other seeds (:func:`label_robustness`, same grasps, same
   meshes) scored against the committed one, and the object-mean oracle (the score is the
   object's mean label: how much of the AUC is between objects).
3. ``features``: the forest on feature subsets and with the stage's cheap added features
   (:func:`summary_features`: per-contact normal angles, patch plane fits: tilt = the
   patch-smoothed normal's angle to the axis within 3 px / the whole disc, roughness,
   curvature, the nearest surface in front of the contact plane), ``--trees`` trees each;
   with the labels part and ``--relabel``, also on labels made with smoothed contact normals.
   ``full``: all 373 + the summaries at the stage's max_features (slow; ``--full`` adds the
   373 alone at ``--trees``).
4. ``params``: hyperparameters of the forest on the stage's features (min leaf, max_features,
   depth, trees).
5. ``distribution``: AUC / MAE of the committed and of the best variant per ``contact_rule``,
   per YCB class and inside / outside the mu = 0.5 cone, with the ceiling of each group (the
   label as the score), within-object AUC, and the fit on one rule only.

Study forests use the per-fold tree seeds the stage draws, from seed 0 (the stage's derived
seed gives other trees, the same statistics); with the same seed, folds and features,
:func:`oof_forest` gives the stage's predictions bit for bit.

Figures (2026-12-17, 52 shared YCB scans, 200 grasps each, N = 100 ``dexnet2016``, run seed 0;
50 objects have grasps, 9757 rows: 8935 first_exit, 822 outermost):

- committed (``features="a4"``, 100 trees): forest AUC 0.689 / MAE 0.080, antipodality line
  0.596 / 0.136, median 0.495 / 0.149;
- ceilings: the label as the score 0.728; a perfect predictor of the true PFC against
  Binomial(100, pfc) labels 0.722; reseeding floor (seed-A labels scoring seed-B labels) 0.714;
  labels: 10/50/90 % = 0.118 / 0.333 / 0.608, none above 0.95;
- features, 50 trees: angle + width + com 0.635 / 0.118; + normals/axis 0.659 / 0.103; the
  27 summary columns 0.696 / 0.074; all 373 + summaries 0.696 / 0.075;
- grasp distribution: sampled with ``--set grasps.friction=1.0`` (face normals, 10034 rows)
  the line reaches 0.711 / 0.089 (paper 0.704), the 27-column forest 0.758 / 0.055 (paper's
  forest 0.753), ceiling 0.784.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute  # noqa: F401  (pa.compute)

from graspforge import seeds as seeding
from graspforge.stages.models.balanced_forest import predict_proba_fast
from graspforge.stages.models.forest import _filled, _medians
from graspforge.stages.models.pfc_model import (
    RegressionForestParams,
    fit_antipodality_line,
    fit_regression_tree,
    median_baseline,
    pfc_features,
    predict_line,
    regression_forest,
)
from graspforge.stages.models.splits import group_folds
from graspforge.stages.models.statistics import mae, weighted_auc
from graspforge.stages.models.pfc_forest import summary_features

STAGE_DEFAULT = RegressionForestParams()


# -- data ---------------------------------------------------------------------------------------
def load_store(store: str):
    """patch_pairs, grasps and (if committed) pfc_predictions of a store.

    While a run is still going (nothing committed yet), the datasets it has already written
    are read from their Parquet parts, and the run's pfc_predictions are absent."""
    from graspforge.pipeline.catalog import Catalog

    cat = Catalog(store=store)
    names = cat.list()

    def read(name, columns=None):
        if name in names:
            return cat.load(name, columns=columns)
        import glob

        import pyarrow.parquet as pq

        parts = sorted(glob.glob(str(Path(store) / name / "v*" / "*" / "part-*.parquet")))
        if not parts:
            raise SystemExit(f"{store}: no {name} dataset")
        print(f"(reading uncommitted {name}: {parts[-1]})")
        return pq.read_table(parts[-1], columns=columns)

    pairs = read("patch_pairs").sort_by([("object_id", "ascending"), ("grasp_id", "ascending")])
    grasps = read("grasps", columns=["grasp_id", "object_id", "contact_rule", "center", "axis"])
    preds = cat.load("pfc_predictions") if "pfc_predictions" in names else None
    return cat, pairs, grasps, preds


def rule_of(pairs: pa.Table, grasps: pa.Table) -> np.ndarray:
    gid = grasps.column("grasp_id").to_numpy()
    rule = dict(zip(gid.tolist(), grasps.column("contact_rule").to_pylist()))
    return np.array([rule.get(g, "?") for g in pairs.column("grasp_id").to_numpy().tolist()])


def ycb_class(oid: str) -> str:
    """YCB object-set category from the scan's number (Calli et al. 2015)."""
    import re

    m = re.match(r"\d+", oid)
    if m is None:
        return "other"
    k = int(m.group(0))
    if k <= 18:
        return "food"
    if k <= 34:
        return "kitchen"
    if k <= 52:
        return "tool"
    if k <= 69:
        return "shape"
    return "task"


def folds_of(pairs: pa.Table, preds: pa.Table | None, seed: int = 0) -> np.ndarray:
    """The committed fold of every pairs row (else the stage's own group_folds)."""
    objects = np.asarray(pairs.column("object_id").to_pylist(), dtype=str)
    if preds is not None:
        f = preds.filter(pa.compute.equal(preds.column("model"), "forest"))
        m = dict(zip(f.column("grasp_id").to_numpy().tolist(), f.column("fold").to_numpy().tolist()))
        return np.array([m[g] for g in pairs.column("grasp_id").to_numpy().tolist()], dtype=np.int64)
    return group_folds(objects, 5, seed=seeding.derive_seed(seed, "pfc_forest", "dataset"))


# -- cheap added features ------------------------------------------------------------------------
def extra_features(pairs: pa.Table) -> tuple[np.ndarray, list[str]]:
    """The stage's rotation-invariant summaries (:func:`summary_features`, 24 columns)."""
    E, names = summary_features(pairs)
    return E, list(names)


# -- fitting ---------------------------------------------------------------------------------------
def oof_forest(X: np.ndarray, y: np.ndarray, folds: np.ndarray, params: RegressionForestParams,
               seed: int = 0, jobs: int = 1, train_mask: np.ndarray | None = None) -> np.ndarray:
    """Out-of-fold predictions of the stage's forest (per-fold tree seeds as the stage draws)."""
    pred = np.full(len(y), np.nan)
    for k in np.unique(folds):
        train = np.flatnonzero((folds != k) & (True if train_mask is None else train_mask))
        test = np.flatnonzero(folds == k)
        rng = seeding.rng(seed, 1, int(k))
        seeds = rng.integers(0, 2**63, size=params.n_trees, dtype=np.int64)
        med = _medians(X[train])
        x = _filled(X[train], med)

        def fit(s, x=x, yt=y[train]):
            return fit_regression_tree(x, yt, params=params, seed=int(s))

        if jobs == 1:
            trees = [fit(s) for s in seeds]
        else:
            from joblib import Parallel, delayed

            trees = Parallel(n_jobs=jobs, prefer="threads")(delayed(fit)(s) for s in seeds)
        pred[test] = predict_proba_fast(regression_forest(trees, X.shape[1]), _filled(X[test], med))
    return pred


def oof_baselines(angle, y, folds):
    med, line = np.empty(len(y)), np.empty(len(y))
    for k in np.unique(folds):
        tr, te = folds != k, folds == k
        med[te] = median_baseline(y[tr])
        line[te] = predict_line(fit_antipodality_line(angle[tr], y[tr]), angle[te])
    return med, line


def scores(y, p, sel=None) -> tuple[float, float]:
    if sel is not None:
        y, p = y[sel], p[sel]
    if len(y) == 0:
        return float("nan"), float("nan")
    return weighted_auc(y, p), mae(y, p)


def within_object_auc(y, p, objects, sel=None) -> float:
    """Row-weighted mean of each object's own weighted AUC (ranking inside an object)."""
    sel = np.ones(len(y), bool) if sel is None else sel
    num = den = 0.0
    for o in np.unique(objects[sel]):
        m = sel & (objects == o)
        if m.sum() < 5 or np.ptp(y[m]) == 0:
            continue
        a = weighted_auc(y[m], p[m])
        if np.isfinite(a):
            num += a * m.sum()
            den += m.sum()
    return num / den if den else float("nan")


def line(label: str, auc: float, m: float, ref: tuple[float, float] | None = None, extra: str = ""):
    d = "" if ref is None else f"  ΔAUC {auc - ref[0]:+.3f}  ΔMAE {m - ref[1]:+.3f}"
    print(f"  {label:46s} AUC {auc:.3f}  MAE {m:.3f}{d}{extra}", flush=True)


# -- parts -----------------------------------------------------------------------------------------
def part_labels(y, n, objects, pairs, args, grasps):
    print("\n[labels] distribution of the committed labels (pfc = (S+1)/(N+2))")
    s = pairs.column("n_success").to_numpy()
    pm = s / n
    qs = np.quantile(y, [0.1, 0.25, 0.5, 0.75, 0.9])
    print(f"  rows {len(y)}, N = {int(np.median(n))}; quantiles 10/25/50/75/90 % of pfc: "
          + " ".join(f"{q:.3f}" for q in qs))
    for lo, hi in ((0, 0.05), (0.05, 0.2), (0.2, 0.5), (0.5, 0.8), (0.8, 0.95), (0.95, 1.01)):
        print(f"  S/N in [{lo:.2f}, {min(hi, 1):.2f}{']' if hi > 1 else ')'}: "
              f"{np.mean((pm >= lo) & (pm < hi)):6.1%}")
    print(f"  S = 0: {np.mean(s == 0):.1%}; S = N: {np.mean(s == n):.1%}; label sd {y.std():.3f}")
    ob_mean = {o: y[objects == o].mean() for o in np.unique(objects)}
    om = np.array([ob_mean[o] for o in objects])
    print(f"  between-object share of the label variance: {om.var() / y.var():.1%}")

    print("\n[labels] ceilings of the weighted AUC (score → label)")
    a_self = weighted_auc(y, y)
    line("perfect: the label itself as the score", a_self, 0.0)
    rng = np.random.default_rng(12345)
    draws = []
    for _ in range(10):
        s2 = rng.binomial(n.astype(np.int64), y)
        y2 = (s2 + 1.0) / (n + 2.0)
        draws.append((weighted_auc(y2, y), mae(y2, y)))
    d = np.array(draws)
    line("true PFC = label; labels S~Bin(100, pfc) (10)", d[:, 0].mean(), d[:, 1].mean(),
         extra=f"  (sd {d[:, 0].std():.4f})")
    # the same with the spread of the true PFC shrunk by the binomial noise (method of
    # moments: var(true) = var(label) - mean(p(1-p)/N))
    noise = np.mean(y * (1 - y) / n)
    shrink = np.sqrt(max(y.var() - noise, 0) / y.var())
    p_true = np.clip(y.mean() + shrink * (y - y.mean()), 0, 1)
    draws = []
    for _ in range(10):
        y2 = (rng.binomial(n.astype(np.int64), p_true) + 1.0) / (n + 2.0)
        draws.append((weighted_auc(y2, p_true), mae(y2, p_true)))
    d = np.array(draws)
    line(f"  same, true spread shrunk ×{shrink:.3f}", d[:, 0].mean(), d[:, 1].mean())
    line("object-mean oracle (score = object's mean label)", weighted_auc(y, om), mae(y, om))
    out = {"self": a_self}
    if args.relabel:
        out["relabel"] = relabel(pairs, grasps, args, y, n, objects)
    return out


def _robustness_params(mode: str):
    from graspforge.stages.mesh.robustness import RobustnessParams

    try:
        from graspforge.stages.common.normals import NormalParams
    except ImportError:  # before smoothed normals existed: face normals only
        if mode != "face":
            return None
        return RobustnessParams()
    return RobustnessParams(normals=NormalParams(mode=mode))


def relabel(pairs, grasps, args, y, n, objects):
    """Robustness redrawn on the same grasps and meshes: face normals (as the store's labels,
    if the store predates smoothed normals) with two other seeds, and smoothed normals
    (``stages/common/normals.py``; same grasps, so only the label changes)."""
    from graspforge.pipeline.catalog import read_catalog
    from graspforge.pipeline.execute import seeded_rng
    from graspforge.stages.mesh.objects import prepare_object
    from graspforge.stages.mesh.robustness import label_robustness

    spec = read_catalog(args.catalog)
    entries = {e.entry_id: e for e in spec.meshes}
    gid_all = pairs.column("grasp_id").to_numpy()
    variants = {"face, run seed": ("face", None), "face, seed A": ("face", 101),
                "face, seed B": ("face", 202), "smoothed, run seed": ("smoothed", None)}
    labels = {k: np.full(len(y), np.nan) for k in variants if _robustness_params(variants[k][0])}
    t0 = time.perf_counter()
    gsort = grasps.sort_by([("object_id", "ascending"), ("grasp_id", "ascending")])
    for o in np.unique(objects):
        e = entries[o]
        p = Path(e.path)
        obj = prepare_object(p.read_bytes(), e.file_type, object_id=o, source=e.source,
                             path=e.rel_path, units=e.units, scale=e.extra_scale, mass_kg=e.mass_kg)
        g = gsort.filter(pa.compute.equal(gsort.column("object_id"), o))
        sel = np.flatnonzero(objects == o)
        pos = {gg: i for i, gg in zip(sel, gid_all[sel])}
        rows = np.array([pos[gg] for gg in g.column("grasp_id").to_numpy().tolist()])
        for k in labels:
            mode, s = variants[k]
            rng = seeded_rng(args.seed, "robustness", o) if s is None else np.random.default_rng(s)
            r = label_robustness(obj.mesh, g, params=_robustness_params(mode), rng=rng)
            labels[k][rows] = r.column("pfc").to_numpy()
    print(f"\n[labels] relabelled: robustness redrawn on the same grasps and meshes "
          f"({time.perf_counter() - t0:.0f} s); the stage's rng is seeded_rng(run seed, "
          f"'robustness', object)")
    for k, v in labels.items():
        print(f"  {k:20s} mean {v.mean():.4f}  sd {v.std():.3f}  |Δ| vs committed max "
              f"{np.abs(v - y).max():.3f} mean {np.abs(v - y).mean():.4f}")
    if "face, seed A" in labels:
        ya, yb = labels["face, seed A"], labels["face, seed B"]
        print("  reseeding floor (face normals; 'a perfect predictor of one labelling'):")
        line("score = seed-A label, label = seed-B label", weighted_auc(yb, ya), mae(yb, ya))
        line("score = seed-A label, label = committed", weighted_auc(y, ya), mae(y, ya))
    if "smoothed, run seed" in labels:
        ys = labels["smoothed, run seed"]
        q = np.quantile(ys, [0.1, 0.5, 0.9])
        print(f"  smoothed-normal labels: quantiles 10/50/90 % {q[0]:.3f} {q[1]:.3f} {q[2]:.3f}; "
              f"S/N < 0.05 {np.mean(ys < 0.05):.1%}, > 0.95 {np.mean(ys > 0.95):.1%}; "
              f"corr with committed {np.corrcoef(y, ys)[0, 1]:.3f}")
        line("ceiling on smoothed labels (label as score)", weighted_auc(ys, ys), 0.0)
        line("antipodality alone on smoothed labels", weighted_auc(ys, -pairs.column("antipodality").to_numpy()), float("nan"))
    return labels


def feature_sets(X, names, E, enames):
    col = {n: i for i, n in enumerate(names)}
    ecol = {n: i for i, n in enumerate(enames)}
    idx = lambda ns: [col[n] for n in ns]  # noqa: E731
    g3 = idx(["antipodality", "width", "com_distance"])
    nrm = [col[f"{c}_{a}"] for c in ("n1", "n2", "axis") for a in "xyz"]
    pos = [col[f"{c}_{a}"] for c in ("c1", "c2") for a in "xyz"]
    disc = [i for i, n in enumerate(names) if n.startswith(("d1_", "d2_"))]
    ang = [ecol[n] for n in ("angle1", "angle2", "angle_min", "n1_dot_n2")]
    patch = [ecol[n] for n in enames if n not in ("angle1", "angle2", "angle_min", "n1_dot_n2")]
    tilt = [ecol[n] for n in enames if n.startswith("tilt")]

    def mk(base, ext=()):
        parts = [X[:, base]] + ([E[:, list(ext)]] if len(ext) else [])
        return np.concatenate(parts, axis=1)

    return {
        "angle+width+com (3)": mk(g3),
        "+ normals/axis (12)": mk(g3 + nrm),
        "+ normals/axis + contacts c1,c2 (18)": mk(g3 + nrm + pos),
        "+ discs D1,D2, no c/n/axis (357)": mk(g3 + disc),
        "stage: all 373": X,
        "3 + per-contact angles (7)": mk(g3, ang),
        "3 + angles + patch tilts (13)": mk(g3, ang + tilt),
        "3 + angles + patch stats (invariant, %d)" % (3 + len(ang) + len(patch)): mk(g3, ang + patch),
        "all 373 + angles + patch stats (%d)" % (373 + len(ang) + len(patch)): mk(list(range(X.shape[1])), ang + patch),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", required=True)
    ap.add_argument("--catalog", help="catalog YAML of the store (for --relabel)")
    ap.add_argument("--relabel", action="store_true", help="redraw robustness with two other seeds")
    ap.add_argument("--seed", type=int, default=0, help="the store's run seed")
    ap.add_argument("--trees", type=int, default=50, help="trees of each study forest")
    ap.add_argument("--jobs", type=int, default=1, help="threads per forest fit")
    ap.add_argument("--parts", default="reproduce,labels,features,params,distribution")
    ap.add_argument("--refit-stage", action="store_true",
                    help="refit the 100-tree forest on the 373 A4 columns (pfc_forest v1's setting)")
    ap.add_argument("--full", action="store_true",
                    help="also the 373-feature sets at the stage's max_features (slow)")
    args = ap.parse_args()
    parts = set(args.parts.split(","))
    t_start = time.perf_counter()

    cat, pairs, grasps, preds = load_store(args.store)
    objects = np.asarray(pairs.column("object_id").to_pylist(), dtype=str)
    y = pairs.column("pfc").to_numpy().astype(np.float64)
    n = pairs.column("n_samples").to_numpy().astype(np.float64)
    angle = pairs.column("antipodality").to_numpy().astype(np.float64)
    rule = rule_of(pairs, grasps)
    folds = folds_of(pairs, preds)
    X, names = pfc_features(pairs)
    E, enames = extra_features(pairs)
    classes = np.array([ycb_class(o) for o in objects])
    print(f"study_pfc_regression: {len(np.unique(objects))} objects, {len(y)} grasps "
          f"({', '.join(f'{r} {np.sum(rule == r)}' for r in np.unique(rule))}), "
          f"{len(np.unique(folds))} object-wise folds; study forests: {args.trees} trees")

    med_p, line_p = oof_baselines(angle, y, folds)
    stage_p = None
    if preds is not None:
        gid = pairs.column("grasp_id").to_numpy()
        pos = {g: i for i, g in enumerate(gid.tolist())}
        committed = {}
        for m in ("forest", "median", "antipodality_line"):
            t = preds.filter(pa.compute.equal(preds.column("model"), m))
            p = np.full(len(y), np.nan)
            p[[pos[g] for g in t.column("grasp_id").to_numpy().tolist()]] = t.column("prediction").to_numpy()
            committed[m] = p
        stage_p = committed["forest"]

    if "reproduce" in parts:
        print("\n[reproduce] out-of-fold, pooled over folds (weighted AUC, MAE)")
        if preds is not None:
            for m, p in committed.items():
                line(f"committed {m}", *scores(y, p))
        line("median (recomputed)", *scores(y, med_p))
        line("antipodality line (recomputed)", *scores(y, line_p))
        if args.refit_stage:
            t = time.perf_counter()
            p = oof_forest(X, y, folds, STAGE_DEFAULT, jobs=args.jobs)
            line(f"A4 forest refitted ({STAGE_DEFAULT.n_trees} trees, {time.perf_counter() - t:.0f} s)",
                 *scores(y, p), extra=(f"  max |Δ| vs committed {np.nanmax(np.abs(p - stage_p)):.1e}"
                                      if stage_p is not None else ""))

    lab = {}
    if "labels" in parts:
        lab = part_labels(y, n, objects, pairs, args, grasps)

    base_p = stage_p if stage_p is not None else line_p
    base = scores(y, base_p)
    base_name = "committed stage forest" if stage_p is not None else "antipodality line"
    cheap = RegressionForestParams(**{**STAGE_DEFAULT.to_json(), "n_trees": args.trees})
    sqrt = RegressionForestParams(**{**cheap.to_json(), "max_features": "sqrt"})
    sets = feature_sets(X, names, E, enames)
    results = {}

    def run(label, Xs, prm, ref=base, ref_name=base_name, mask=None, store=True, target=None):
        yy = y if target is None else target
        t = time.perf_counter()
        p = oof_forest(Xs, yy, folds, prm, jobs=args.jobs, train_mask=mask)
        sc = scores(yy, p)
        line(label, *sc, ref, extra=f"  ({Xs.shape[1]} f, {time.perf_counter() - t:.0f} s)")
        if store:
            results[label] = (p, sc)
        return p, sc

    if "features" in parts:
        print(f"\n[features] forest ({args.trees} trees, stage params unless said); Δ vs {base_name}")
        for label in ("angle+width+com (3)", "+ normals/axis (12)", "+ normals/axis + contacts c1,c2 (18)",
                      "3 + per-contact angles (7)", "3 + angles + patch tilts (13)"):
            run(label, sets[label], cheap)
        inv = [k for k in sets if k.startswith("3 + angles + patch stats")][0]
        run(inv, sets[inv], cheap)
        big = [k for k in sets if k.startswith("all 373 + angles")][0]
        print("  373-feature sets at max_features=sqrt (stage's 1/3 costs ~6x), Δ vs sqrt on all 373:")
        _, ref_sqrt = run("stage: all 373, sqrt", X, sqrt)
        run("+ discs D1,D2, no c/n/axis (357), sqrt", sets["+ discs D1,D2, no c/n/axis (357)"], sqrt,
            ref_sqrt, "sqrt 373")
        run(big + ", sqrt", sets[big], sqrt, ref_sqrt, "sqrt 373")
        if args.full:
            run(f"stage: all 373, stage params, {args.trees} trees", X, cheap)
            run(big + ", stage params", sets[big], cheap)
        ys = lab.get("relabel", {}).get("smoothed, run seed")
        if ys is not None:
            print("  the same grasps labelled with smoothed contact normals (target changes, features not):")
            ml, ll = oof_baselines(angle, ys, folds)
            sl = scores(ys, ll)
            line("antipodality line, smoothed labels", *sl)
            for label in ("angle+width+com (3)", inv):
                run(label + ", smoothed labels", sets[label], cheap, sl, "line", store=False, target=ys)
            line("ceiling (label as score), smoothed labels", weighted_auc(ys, ys), 0.0)
        print("  each added feature alone as a score (weighted AUC, sign: + = higher pfc)")
        for j, nm in enumerate(enames):
            e = E[:, j].astype(np.float64)
            ok = np.isfinite(e)
            a_ = weighted_auc(y[ok], e[ok])
            print(f"    {nm:14s} AUC {max(a_, 1 - a_):.3f} ({'+' if a_ >= 0.5 else '-'}), finite {ok.mean():.1%}")
        print(f"    {'antipodality':14s} AUC {max(weighted_auc(y, angle), 1 - weighted_auc(y, angle)):.3f} (-)")
    if "full" in parts:
        big = [k for k in sets if k.startswith("all 373 + angles")][0]
        print(f"\n[full] the stage's max_features on all 373 + the added features, {args.trees} trees; "
              f"Δ vs {base_name}")
        run(big + ", stage params", sets[big], cheap)
        if args.full:
            run(f"stage: all 373, stage params, {args.trees} trees", X, cheap)
    if "params" in parts:
        inv = [k for k in sets if k.startswith("3 + angles + patch stats")][0]
        Xi = sets[inv]
        print(f"\n[params] hyperparameters on '{inv}' and on all 373 (sqrt); Δ vs the same set at stage params")
        _, r_inv = run(f"{inv}: stage params", Xi, cheap, store=False)
        for kw in (dict(min_samples_leaf=16), dict(min_samples_leaf=64), dict(min_samples_leaf=256),
                   dict(max_depth=8), dict(max_features=1.0), dict(max_features="sqrt"),
                   dict(min_samples_leaf=64, max_features=1.0), dict(n_trees=2 * args.trees)):
            prm = RegressionForestParams(**{**cheap.to_json(), **kw})
            run("  " + ", ".join(f"{k}={v}" for k, v in kw.items()), Xi, prm, r_inv, "stage params")
        r_sq = results.get("stage: all 373, sqrt", (None, None))[1]
        if r_sq is None:
            _, r_sq = run("all 373, sqrt", X, sqrt, store=False)
        for kw in (dict(min_samples_leaf=64), dict(min_samples_leaf=256)):
            prm = RegressionForestParams(**{**sqrt.to_json(), **kw})
            run("  all 373 sqrt, " + ", ".join(f"{k}={v}" for k, v in kw.items()), X, prm, r_sq, "sqrt 373")
    if "distribution" in parts:
        print("\n[distribution] per contact rule and YCB class (pooled OOF predictions)")
        models = {"ceiling (label as score)": y, "line": line_p}
        if stage_p is not None:
            models["stage forest"] = stage_p
        if results:
            bl = max(results, key=lambda k: results[k][1][0])
            models[f"best study forest [{bl}]"] = results[bl][0]
        ns = pairs.column("n_success").to_numpy()
        cone = np.where(angle <= np.arctan(0.5), "in_mu0.5", "outside")
        for grp_name, grp in (("contact_rule", rule), ("class", classes), ("antipodality", cone)):
            for gval in np.unique(grp):
                sel = grp == gval
                nobj = len(np.unique(objects[sel]))
                s_ = (f"  {grp_name}={gval:10s} rows {sel.sum():5d} obj {nobj:2d}, mean pfc {y[sel].mean():.3f}, "
                      f"S/N<.05 {np.mean(ns[sel] / n[sel] < 0.05):.0%}, >.95 {np.mean(ns[sel] / n[sel] > 0.95):.0%} | ")
                s_ += "; ".join(f"{m.split(' [')[0].split(' (')[0]} {scores(y, p, sel)[0]:.3f}/{scores(y, p, sel)[1]:.3f}"
                                for m, p in models.items())
                print(s_ + "  (AUC/MAE)")
        for m, p in models.items():
            print(f"  within-object AUC (row-weighted mean of per-object AUCs), {m}: "
                  f"{within_object_auc(y, p, objects):.3f}")
        if len(np.unique(rule)) > 1:
            inv = [k for k in sets if k.startswith("3 + angles + patch stats")][0]
            Xi = sets[inv]
            print(f"  training-rule effect on '{inv}' ({args.trees} trees), Δ vs trained on both:")
            p_all, _ = run("trained on both rules", Xi, cheap, store=False)
            for r in np.unique(rule):
                p = oof_forest(Xi, y, folds, cheap, jobs=args.jobs, train_mask=(rule == r))
                for r2 in np.unique(rule):
                    line(f"trained on {r} only, scored on {r2}", *scores(y, p, rule == r2),
                         scores(y, p_all, rule == r2))
            onehot = np.concatenate([Xi, (rule == "outermost").astype(np.float32)[:, None]], axis=1)
            run("+ contact_rule as a feature", onehot, cheap, scores(y, p_all), "both rules", store=False)
    print(f"\ntotal {time.perf_counter() - t_start:.0f} s")


if __name__ == "__main__":
    main()
