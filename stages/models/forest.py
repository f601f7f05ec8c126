"""The scene classifier path (METHODS D, E): out-of-fold forest and baseline scores per candidate.

What :func:`scene_forest` does, for ``n_folds`` outer folds by scene (no scene in two parts):

1. The feature matrix is the descriptor vector (all registry columns, in registry order; the
   screening stage will later narrow it) of every candidate that has a label; NaN descriptors
   (no depth under a footprint, for example) are filled with the *training part's* column
   medians, fitted inside each fold.
2. The training part is split again by scene into a fitting part and a validation part
   (``validation_fraction``). The balanced forest (:mod:`.balanced_forest`) is fitted on the
   fitting part, one task per chunk of trees (``map``), and its validation scores fit the
   rank-preserving isotonic map. Then (``refit``, METHODS D) the forest is refitted on the
   whole training part with the same tree seeds (NaN filled with the training part's
   medians), and that forest scores the test part: ``forest_uncalibrated`` (p_RF) and
   ``forest`` (p_cal, the map above applied to it).
3. Each baseline (:mod:`.baselines`) is fitted on the whole training part (the same rows the
   forest saw, fitting + validation) and scores the test part.
4. Robustness: the calibrated forest of the fold scores every test candidate under each of its
   perturbation replicas, once per condition. Since photometric perturbations change only the
   colour group ``a``, depth dropout only the depth groups ``d, g, q`` and hand-eye offsets only
   ``r`` (see :mod:`.replicas`), a condition's feature vector is the clean vector with that
   condition's groups taken from the replica: ``lighting``, ``depth_dropout``, ``calibration``,
   and ``all`` (the full replica).
5. The final forest is fitted on every labelled candidate and calibrated on the pooled
   out-of-fold p_RF of step 2 (every row scored by a forest that never saw its scene); it is
   returned for saving as the run's model artifact.

Hard negatives (drawn more often by the balanced bootstrap): infeasible candidates on an object
that has a feasible candidate in the same scene, i.e. near a valid grasp.

Determinism: every tree draws from its own seed, every fold's split and baselines from seeds
spawned from ``seed`` and the fold index, so the result does not depend on how ``map`` spreads
the work.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Any, Callable, Sequence

import numpy as np
import pyarrow as pa

from graspforge import seeds as seeding
from graspforge.schemas import REPLICA_PREDICTIONS, SCENE_PREDICTIONS
from graspforge.schemas.descriptors import REGISTRY

from graspforge.stages.models.baselines import BASELINES, BaselineParams, fit_predict, impute_median
from graspforge.stages.scene.candidate_labels import LabelParams
from graspforge.stages.common.errors import BadInput
from graspforge.stages.models.balanced_forest import (
    Forest,
    ForestParams,
    apply_calibration,
    fit_calibration,
    fit_tree,
    forest_from_trees,
    predict_proba_fast,
)
from graspforge.stages.models.splits import group_folds, inner_split

__all__ = ["SceneForestParams", "SceneForestResult", "scene_forest", "feature_matrix",
           "CONDITIONS", "condition_columns", "hard_negatives"]

Map = Callable[[Callable[..., Any], Sequence[tuple], dict[str, Any]], list[Any]]

#: perturbation conditions and the descriptor groups each takes from the replica
CONDITIONS: dict[str, tuple[str, ...]] = {
    "lighting": ("a",),
    "depth_dropout": ("d", "g", "q"),
    "calibration": ("r",),
    "all": ("a", "d", "g", "q", "r"),
}


@dataclass(frozen=True)
class SceneForestParams:
    """Parameters of the ``forest`` dataset stage.

    Attributes
    ----------
    n_folds : int
        Outer folds by scene (clipped to the number of scenes).
    validation_fraction : float
        Share of a training part's scenes held out to calibrate the forest.
    model : ForestParams
        The balanced forest itself (METHODS D): trees, bootstrap, calibration and the
        acceptance thresholds (``tau_r`` in metres of reach margin). Set one field as
        ``--set forest.model.n_trees=100`` or ``params: {forest: {model: {n_trees: 100}}}``.
    refit : bool
        Refit each outer fold's forest on its whole training part (fitting + validation, the
        same tree seeds) after the calibration map was fitted on the validation predictions of
        the forest of the fitting part (METHODS D: "after selection, refit on train +
        validation"); the refitted forest scores the test part. False: the fitting part's
        forest scores it (what version 1 of the stage did: 25 % fewer training scenes than the
        baselines, which see the whole training part).
    trees_per_task : int
        Trees fitted by one task (a task is ~tens of ms of work; one tree would drown the
        scheduler in overhead).
    baselines : tuple of str
        Baselines fitted under the same split (any of :data:`.baselines.BASELINES`).
    ablations : tuple of str
        Forest ablations on the selected features: ``"no_balancing"`` (model
        ``forest[no_balancing]``: an ordinary bootstrap). The "no calibration" ablation is always
        there as ``forest_uncalibrated``; the screening ablations come from the screening stage.
    reach_min_m, reach_max_m : float
        Reach shell of the acceptance rule's reach margin ``min(reach - r_min, r_max - reach)``
        (defaults: the labelling stage's).
    """

    n_folds: int = 5
    validation_fraction: float = 0.25
    model: ForestParams = ForestParams()
    refit: bool = True
    trees_per_task: int = 50
    baselines: tuple[str, ...] = BASELINES
    ablations: tuple[str, ...] = ()
    reach_min_m: float = LabelParams.reach_min_m
    reach_max_m: float = LabelParams.reach_max_m

    def __post_init__(self):
        for name in ("baselines", "ablations"):
            if isinstance(getattr(self, name), list):
                object.__setattr__(self, name, tuple(getattr(self, name)))
        if set(self.ablations) - {"no_balancing"}:
            raise ValueError(f"unknown forest ablation(s) {sorted(set(self.ablations) - {'no_balancing'})}; "
                             "known: no_balancing")
        unknown = sorted(set(self.baselines) - set(BASELINES))
        if unknown:
            raise ValueError(f"unknown baseline(s) {unknown}; known: {list(BASELINES)}")
        if self.n_folds < 2:
            raise ValueError("n_folds must be at least 2")
        if not 0.0 < self.validation_fraction < 1.0:
            raise ValueError("validation_fraction must lie in (0, 1)")
        if self.trees_per_task < 1:
            raise ValueError("trees_per_task must be at least 1")
        if not isinstance(self.model, ForestParams):
            raise ValueError(f"model must be ForestParams, got {type(self.model).__name__}")


@dataclass
class SceneForestResult:
    """Out-of-fold predictions, replica predictions, the final model and timing notes."""

    predictions: pa.Table
    replica_predictions: pa.Table
    forest: Forest
    feature_names: tuple[str, ...]
    medians: np.ndarray
    info: dict[str, Any] = field(default_factory=dict)
    #: per outer fold, the candidate ids of its fitting, validation and test parts (for audit)
    splits: list[dict[str, np.ndarray]] = field(default_factory=list)
    #: descriptor columns of the final forest (indices into the registry)
    columns: np.ndarray | None = None


# --- inputs ---------------------------------------------------------------------------------


def feature_matrix(descriptors: pa.Table, labels: pa.Table) -> dict[str, np.ndarray]:
    """Join descriptors and labels on ``candidate_id``, rows sorted by (frame_id, candidate_id).

    Returns
    -------
    dict
        ``X`` float32 (N, D) in registry order (NaN kept), ``y`` int8 (N,), ``candidate_id``
        int64 (N,), ``frame_id`` object (N,), ``object_id`` object (N,) (None where no target),
        ``row`` int64 (N,) (the row of each candidate in ``descriptors``).
    """
    names = [d.name for d in REGISTRY]
    d_ids = descriptors.column("candidate_id").to_numpy()
    l_ids = labels.column("candidate_id").to_numpy()
    common, di, li = np.intersect1d(d_ids, l_ids, assume_unique=True, return_indices=True)
    frames = np.asarray(labels.column("frame_id").to_pylist(), dtype=object)[li]
    order = np.lexsort((common, frames.astype(str)))
    di, li = di[order], li[order]
    X = np.column_stack([descriptors.column(n).to_numpy(zero_copy_only=False)[di] for n in names]
                        ).astype(np.float32) if len(di) else np.zeros((0, len(names)), np.float32)
    feas = labels.column("feasible").to_numpy(zero_copy_only=False)[li]
    return {"X": X, "y": feas.astype(np.int8), "candidate_id": common[order],
            "frame_id": frames[order],
            "object_id": np.asarray(labels.column("object_id").to_pylist(), dtype=object)[li],
            "row": di.astype(np.int64)}


def hard_negatives(y: np.ndarray, frame_id: np.ndarray, object_id: np.ndarray) -> np.ndarray:
    """Infeasible candidates on an object with a feasible candidate in the same scene.

    (N,) int labels, frame ids, object ids (None: no target) → bool (N,)."""
    key = np.array([f"{f}\x00{o}" for f, o in zip(frame_id, object_id)], dtype=object)
    has_obj = np.array([o is not None for o in object_id])
    good = set(key[(y == 1) & has_obj])
    return (y == 0) & has_obj & np.fromiter((k in good for k in key), bool, len(key))


def condition_columns() -> dict[str, np.ndarray]:
    """Descriptor column indices each perturbation condition takes from the replica."""
    groups = np.array([d.group for d in REGISTRY])
    return {c: np.flatnonzero(np.isin(groups, g)) for c, g in CONDITIONS.items()}


def _reach_margin(X: np.ndarray, params: SceneForestParams) -> np.ndarray:
    reach = X[:, [d.name for d in REGISTRY].index("r_reach")].astype(np.float64)
    return np.minimum(reach - params.reach_min_m, params.reach_max_m - reach)


def _clearance(X: np.ndarray) -> np.ndarray:
    return X[:, [d.name for d in REGISTRY].index("r_clearance_min")].astype(np.float64)


# --- tasks (run on workers through ``map``; module-level so they pickle by reference) -------


def _medians(X: np.ndarray) -> np.ndarray:
    """Column medians of the finite values (0 where a column has none), float32 (D,)."""
    return impute_median(X)[2].astype(np.float32)


def _filled(X: np.ndarray, med: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(np.where(np.isfinite(X), X, med[None, :]), dtype=np.float32)


def _fit_trees_task(shared: dict, rows: np.ndarray, cols: np.ndarray, med: np.ndarray,
                    seeds: np.ndarray, params: ForestParams) -> list:
    x = _filled(shared["X"][rows][:, cols], med[cols])
    y, h = shared["y"][rows], shared["hard"][rows]
    return [fit_tree(x, y, h, params=params, seed=int(s)) for s in seeds]


def _baseline_task(shared: dict, name: str, train: np.ndarray, test: np.ndarray,
                   params: BaselineParams, seed: int) -> np.ndarray:
    X, y = shared["X"], shared["y"]
    return fit_predict(name, X[train], y[train], X[test], params=params, seed=seed)


def _task(shared: dict, kind: str, *args):
    """One task of the stage: a chunk of trees or one baseline of one fold."""
    return (_fit_trees_task if kind == "trees" else _baseline_task)(shared, *args)


def serial_map(fn, items, shared):
    """The in-process ``map``: ``[fn(shared, *item) for item in items]``."""
    return [fn(shared, *it) for it in items]


# --- the stage ------------------------------------------------------------------------------


def _seeds(seed: int, fold: int, n: int) -> np.ndarray:
    """The ``n`` tree seeds of one outer fold (the same for every variant: paired)."""
    return seeding.rng(seed, 1, fold).integers(0, 2**63, size=n, dtype=np.int64)


def _sub_seed(seed: int, *key: int) -> int:
    return seeding.derive_seed(seed, *key)


def scene_forest(descriptors: pa.Table, labels: pa.Table, replicas: dict[str, Any] | None, *,
                 params: SceneForestParams, seed: int, map: Map = serial_map,
                 split_seed: int | None = None,
                 selection: dict[int, np.ndarray] | None = None,
                 variant_selections: dict[str, dict[int, np.ndarray]] | None = None
                 ) -> SceneForestResult:
    """Out-of-fold scores of the forest and its baselines; see the module docstring.

    Parameters
    ----------
    descriptors : pa.Table
        The ``descriptors`` dataset (candidate_id, frame_id, one float32 column per descriptor).
    labels : pa.Table
        The ``candidate_labels`` dataset (``feasible`` is the label).
    replicas : dict or None
        ``{"candidate_id": int64 (M,), "values": float32 (M, B, D)}`` of the ``replicas``
        dataset, or None (then no replica predictions).
    params : SceneForestParams
    seed : int
        The stage's seed.
    map : callable
        ``map(fn, items, shared) -> [fn(shared, *item) for item in items]``, possibly on a
        cluster (the runner passes a Dask-backed one).
    split_seed : int, optional
        Seed of the outer folds (default ``seed``); the screening stage uses the same one, so
        its per-fold selections belong to these folds.
    selection : dict, optional
        Outer fold → selected descriptor column indices (``-1``: the final set, fitted on all
        rows). Then ``forest`` uses each fold's selection and ``forest_all`` (every descriptor,
        the same tree seeds) is the unselected comparison.
    variant_selections : dict, optional
        Name → (outer fold → columns) of screening variants (ablations, impurity- or
        permutation-ranked sets): each becomes model ``forest[<name>]`` with the same tree seeds.

    Returns
    -------
    SceneForestResult

    Raises
    ------
    BadInput
        Fewer than two scenes, or a class missing from the labelled candidates.
    """
    data = feature_matrix(descriptors, labels)
    X, y, groups = data["X"], data["y"], data["frame_id"].astype(str)
    n = X.shape[0]
    if n == 0 or len(set(groups)) < 2:
        raise BadInput(f"the scene forest needs labelled candidates in at least 2 scenes; "
                       f"got {n} candidates in {len(set(groups))} scene(s)")
    if y.min() == y.max():
        raise BadInput(f"all {n} labelled candidates are {'feasible' if y[0] else 'infeasible'}; "
                       "the forest needs both classes (more scenes, or check candidate_labels)")
    hard = hard_negatives(y, data["frame_id"], data["object_id"])
    fp = params.model
    folds = group_folds(groups, params.n_folds, seed=seed if split_seed is None else split_seed)
    n_folds = int(folds.max()) + 1
    all_cols = np.arange(X.shape[1])
    every = {k: all_cols for k in (*range(n_folds), -1)}
    if selection is not None:
        _check_folds(selection, n_folds, "the feature selection")
        main = {k: np.asarray(selection[k], dtype=np.int64) for k in selection}
        # "forest": the selected features of each fold; "forest_all": every descriptor
        variants = {"forest": (main, fp), "forest_all": (every, fp)}
    else:
        main = every
        variants = {"forest": (every, fp)}
    for name, sel in (variant_selections or {}).items():  # screening ablations / ranked baselines
        _check_folds(sel, n_folds, f"the {name} selection", final=False)
        variants[f"forest[{name}]"] = ({k: np.asarray(c, dtype=np.int64) for k, c in sel.items()}, fp)
    if "no_balancing" in params.ablations:  # an ordinary bootstrap on the same features
        variants["forest[no_balancing]"] = (main, replace(fp, balanced_bootstrap=False))
    shared = {"X": X, "y": y, "hard": hard}
    chunk = params.trees_per_task

    # plan every task up front: forest trees of each fold and variant, the final model, baselines
    plans, tree_items, base_items = [], [], []
    bparams = BaselineParams()
    for k in range(n_folds + 1):
        if k < n_folds:
            train = np.flatnonzero(folds != k)
            test = np.flatnonzero(folds == k)
            val_in_train = inner_split(groups[train], validation_fraction=params.validation_fraction,
                                       seed=_sub_seed(seed, 2, k))
            fit_rows, val_rows = train[~val_in_train], train[val_in_train]
        else:  # the final model: every row
            train, test = np.arange(n), np.zeros(0, np.int64)
            fit_rows, val_rows = train, np.zeros(0, np.int64)
        if y[fit_rows].min() == y[fit_rows].max():
            raise BadInput(f"fold {k}: the fitting part has a single class; use fewer folds "
                           f"(params.forest.n_folds) or more scenes")
        med = _medians(X[fit_rows])
        # the scoring forest: refitted on the whole training part (fit + validation, METHODS D)
        refit = k < n_folds and params.refit
        score_rows = train if refit else fit_rows
        score_med = _medians(X[score_rows]) if refit else med
        seeds = _seeds(seed, k, fp.n_trees)  # the same trees' seeds for every variant: paired
        spans = {}
        for v, (cols_of, fpv) in variants.items():
            if k == n_folds and v != "forest":
                continue  # only the selected forest becomes the run's model
            cols = cols_of[k if k < n_folds else -1]
            first = len(tree_items)
            for s in range(0, fp.n_trees, chunk):   # the calibration forest (fitting part)
                tree_items.append((fit_rows, cols, med, seeds[s:s + chunk], fpv))
            mid = len(tree_items)
            if refit:                                 # the scoring forest, the same tree seeds
                for s in range(0, fp.n_trees, chunk):
                    tree_items.append((score_rows, cols, score_med, seeds[s:s + chunk], fpv))
            spans[v] = (first, mid, len(tree_items), cols, fpv)
        plans.append({"train": train, "test": test, "fit": fit_rows, "val": val_rows, "med": med,
                      "score_med": score_med, "spans": spans})
        if k < n_folds:
            for b, name in enumerate(params.baselines):
                base_items.append((name, train, test, bparams, _sub_seed(seed, 3, k, b)))
    t0 = time.perf_counter()
    done = map(_task, [("trees", *it) for it in tree_items] + [("baseline", *it) for it in base_items],
               shared)
    fitted, base_scores = done[:len(tree_items)], done[len(tree_items):]
    fit_seconds = time.perf_counter() - t0

    cid, fid = data["candidate_id"], data["frame_id"]
    clearance, margin = _clearance(X), _reach_margin(X, params)
    cond_cols = condition_columns()
    parts, rparts = [], []
    oof_raw = np.full(n, np.nan)

    def block(rows, k, model, score):
        return {"candidate_id": cid[rows], "frame_id": fid[rows], "fold": np.full(len(rows), k, np.int32),
                "model": [model] * len(rows), "label": y[rows].astype(bool), "score": score,
                "clearance_m": clearance[rows], "reach_margin_m": margin[rows]}

    rep_index = None
    if replicas is not None:
        rep_index = {int(c): i for i, c in enumerate(np.asarray(replicas["candidate_id"]))}
    final = final_cols = None
    for k, pl in enumerate(plans):
        for v, (a, b, c, cols, fpv) in pl["spans"].items():
            trees = [t for chunk_trees in fitted[a:b] for t in chunk_trees]
            forest = forest_from_trees(trees, n_features=len(cols), params=fpv)
            if k == n_folds:
                final, final_cols = forest, cols
                continue
            test, med = pl["test"], pl["med"]
            raw_val = predict_proba_fast(forest.arrays, _filled(X[pl["val"]][:, cols], med[cols]))
            cal = _calibration(raw_val, y[pl["val"]], fp)
            if c > b:  # the refitted forest scores the test part with the calibration above
                trees = [t for chunk_trees in fitted[b:c] for t in chunk_trees]
                forest = forest_from_trees(trees, n_features=len(cols), params=fpv)
                med = pl["score_med"]
            raw = predict_proba_fast(forest.arrays, _filled(X[test][:, cols], med[cols]))
            parts.append(block(test, k, v, apply_calibration(cal, raw)))
            if v == "forest":
                oof_raw[test] = raw
                parts.append(block(test, k, "forest_uncalibrated", raw))
            if rep_index is not None and v in ("forest", "forest_all"):
                rparts.append(_replica_block(forest, cal, med, cols, X, y, cid, fid, test, k, v,
                                             replicas, rep_index, cond_cols))
    for (name, train, test, _, _), sc in zip(base_items, base_scores):
        k = int(folds[test[0]])
        parts.append(block(test, k, name, np.asarray(sc, dtype=np.float64)))

    final = Forest(arrays=final.arrays, params=fp, calibration=_calibration(oof_raw, y, fp))
    predictions = _table(parts, SCENE_PREDICTIONS.schema, ("fold", "model", "frame_id", "candidate_id"))
    rpred = _table(rparts, REPLICA_PREDICTIONS.schema,
                   ("fold", "model", "frame_id", "candidate_id", "replica", "condition"))
    info = {"fit_seconds": fit_seconds, "folds": n_folds, "rows": n,
            "positives": int(y.sum()), "hard_negatives": int(hard.sum()),
            "tasks": len(tree_items) + len(base_items), "features": int(len(final_cols)),
            "features_per_fold": [int(len(pl["spans"]["forest"][3])) for pl in plans[:n_folds]]}
    splits = [{part: cid[pl[part]] for part in ("fit", "val", "test")} for pl in plans[:n_folds]]
    names = tuple(d.name for d in REGISTRY)
    return SceneForestResult(predictions=predictions, replica_predictions=rpred, forest=final,
                             feature_names=tuple(names[i] for i in final_cols),
                             medians=plans[-1]["med"][final_cols], info=info, splits=splits,
                             columns=np.asarray(final_cols, dtype=np.int64))


def _check_folds(selection: dict, n_folds: int, what: str, final: bool = True) -> None:
    got = sorted(k for k in selection if k >= 0)
    if got != list(range(n_folds)) or (final and -1 not in selection):
        raise BadInput(f"{what} has folds {got}; the forest has {n_folds} folds: give screening "
                       "and forest the same n_folds")


def _calibration(raw: np.ndarray, y: np.ndarray, fp: ForestParams):
    from graspforge.stages.models.balanced_forest import Calibration

    if not fp.calibrate or raw.size < 2:
        return Calibration.identity()
    return fit_calibration(raw, y)


def _replica_block(forest, cal, med, cols, X, y, cid, fid, test, k, model, replicas, rep_index,
                   cond_cols):
    """Calibrated scores of the test rows under every replica and condition, plus clean."""
    have = np.array([int(c) in rep_index for c in cid[test]], dtype=bool)
    rows = test[have]
    Xr = X[rows]

    def score(x):
        return apply_calibration(cal, predict_proba_fast(forest.arrays, _filled(x[:, cols], med[cols])))

    out = {"candidate_id": [cid[rows]], "frame_id": [fid[rows]], "fold": [np.full(len(rows), k, np.int32)],
           "model": [[model] * len(rows)],
           "replica": [np.full(len(rows), -1, np.int32)], "condition": [["clean"] * len(rows)],
           "label": [y[rows].astype(bool)], "score": [score(Xr)]}
    if len(rows):
        vals = np.asarray(replicas["values"][np.array([rep_index[int(c)] for c in cid[rows]])])
        n_rep = vals.shape[1]
        m = len(rows) * n_rep
        for cond, cc in cond_cols.items():
            Xc = np.repeat(Xr[:, None, :], n_rep, axis=1)  # (R, B, D)
            Xc[:, :, cc] = vals[:, :, cc]
            out["candidate_id"].append(np.repeat(cid[rows], n_rep))
            out["frame_id"].append(np.repeat(fid[rows], n_rep))
            out["fold"].append(np.full(m, k, np.int32))
            out["model"].append([model] * m)
            out["replica"].append(np.tile(np.arange(n_rep, dtype=np.int32), len(rows)))
            out["condition"].append([cond] * m)
            out["label"].append(np.repeat(y[rows].astype(bool), n_rep))
            out["score"].append(score(Xc.reshape(-1, X.shape[1])))
    return {c: np.concatenate([np.asarray(v, dtype=object) if c in ("frame_id", "condition", "model")
                               else v for v in vs]) for c, vs in out.items()}


def _table(parts: list[dict], schema: pa.Schema, sort: tuple[str, ...]) -> pa.Table:
    if not parts:
        return schema.empty_table()
    cols = {}
    for name in schema.names:
        vals = [np.asarray(p[name], dtype=object) if schema.field(name).type == pa.string()
                else np.asarray(p[name]) for p in parts]
        cols[name] = np.concatenate(vals)
    t = pa.table({n: pa.array(cols[n].tolist() if schema.field(n).type == pa.string() else cols[n],
                              type=schema.field(n).type) for n in schema.names})
    return t.sort_by([(c, "ascending") for c in sort])


# -- the stage ---------------------------------------------------------------------------------
def replica_arrays(replicas) -> dict[str, np.ndarray] | None:
    """The ``replicas`` dataset (index table + Zarr group, or None) as candidate ids (N,) and
    values (N, R, D) in memory."""
    if replicas is None:
        return None
    return {"candidate_id": replicas["index"].column("candidate_id").to_numpy(),
            "values": np.asarray(replicas["arrays"]["values"][:])}


def replica_matrix(replicas: dict[str, np.ndarray] | None, candidate_id: np.ndarray) -> np.ndarray | None:
    """Replica values (N, R, D) aligned with ``candidate_id``; NaN where a candidate has none."""
    if replicas is None:
        return None
    where = {int(c): i for i, c in enumerate(replicas["candidate_id"])}
    idx = np.array([where.get(int(c), -1) for c in candidate_id])
    vals = replicas["values"][np.maximum(idx, 0)]
    vals[idx < 0] = np.nan
    return vals


def _selections(feature_selection):
    """(main selection per fold, variant selections) of the screening stage's table, or Nones."""
    if feature_selection is None:
        return None, None
    fs = feature_selection.to_pandas()
    fs = fs[fs.selected].sort_values(["variant", "fold", "rank"])
    sets = {v: {int(k): g["feature_index"].to_numpy(np.int64) for k, g in gv.groupby("fold")}
            for v, gv in fs.groupby("variant")}
    return sets.pop("main"), sets


def run(descriptors: pa.Table, candidate_labels: pa.Table, replicas, feature_selection,
        descriptor_notes: list[dict], *, params: SceneForestParams, seed: int, split_seed: int, map: Map):
    """The ``forest`` dataset stage: out-of-fold and replica predictions of the balanced,
    calibrated forest (and its baselines and ablations), the final model as an artifact, and
    the measured latency per scene (descriptor time + forest scoring) for the report."""
    import io

    from graspforge.stage import Artifact, DatasetOutput
    from graspforge.stages.models.balanced_forest import forest_files, predict_proba_fast

    selection, sets = _selections(feature_selection)
    res = scene_forest(descriptors, candidate_labels, replica_arrays(replicas), params=params, seed=seed,
                       map=map, split_seed=split_seed, selection=selection,
                       variant_selections=sets if selection is not None else None)
    info = dict(res.info)
    # classifier time per scene: the final forest scoring that scene's candidates (median of 3)
    data = feature_matrix(descriptors, candidate_labels)
    frames = data["frame_id"].astype(str)
    per_scene = {}
    for f in np.unique(frames):
        x = _filled(data["X"][frames == f][:, res.columns], res.medians)
        ts = []
        for _ in range(3):
            t0 = time.perf_counter()
            predict_proba_fast(res.forest.arrays, x)
            ts.append(time.perf_counter() - t0)
        per_scene[str(f)] = float(np.median(ts))
    info["forest_seconds_per_scene"] = per_scene
    info["groups_needed"] = sorted({REGISTRY[int(i)].group for i in res.columns})
    files = forest_files(res.forest, feature_names=res.feature_names, selected_indices=res.columns,
                         seed=seed)
    buf = io.BytesIO()
    np.save(buf, np.asarray(res.medians, dtype=np.float32), allow_pickle=False)
    files = {**files, "medians.npy": buf.getvalue()}
    return DatasetOutput(tables={"scene_predictions": res.predictions,
                                 "replica_predictions": res.replica_predictions},
                         artifacts={"forest_model": Artifact("forest", files)}, info=info,
                         notes=_latency_notes(per_scene, info["groups_needed"], descriptor_notes))


def _latency_notes(per_scene: dict[str, float], groups: list[str], descriptor_notes: list[dict]) -> dict:
    """Per scene: descriptor time (the descriptors unit's seconds; and the frozen feature set's
    share: its groups' own seconds plus their shared preparations) and forest scoring time."""
    from graspforge.stages.scene.descriptors import GROUP_PREPS

    markers = {m["entry_id"]: m for m in descriptor_notes}
    preps = {q for g in groups for q in GROUP_PREPS[g]}
    scenes = {}
    for f, s in sorted(per_scene.items()):
        m = markers.get(f, {})
        row = {"features_s": float(m.get("seconds", float("nan"))), "forest_s": float(s)}
        if m.get("own_seconds") and m.get("prep_seconds"):
            row["features_selected_s"] = float(sum(m["own_seconds"][g] for g in groups)
                                               + sum(m["prep_seconds"][q] for q in preps))
        scenes[f] = row
    return {"latency": {"scene_seconds": scenes, "groups_needed": groups}}


def load_artifact(name: str, files: dict[str, bytes], where: str = ""):
    """Decode the stage's ``forest_model`` artifact (checksums verified, no pickle)."""
    from graspforge.stages.models.balanced_forest import forest_from_files

    return forest_from_files(files, where=where or name)


def _declare():
    from graspforge.stage import Dataset, Map as MapInput, Seed, Stage, UnitNotes

    return Stage("forest", run, per="dataset",
                 inputs={"descriptors": Dataset("descriptors"), "candidate_labels": Dataset("candidate_labels"),
                         "replicas": Dataset("replicas", optional=True),
                         "feature_selection": Dataset("feature_selection", optional=True),
                         "descriptor_notes": UnitNotes("descriptors"),
                         "seed": Seed(), "split_seed": Seed("outer-splits"), "map": MapInput()},
                 outputs=("scene_predictions", "replica_predictions", "forest_model"),
                 params=SceneForestParams, version=2, load=load_artifact,
                 description="the balanced, calibrated scene forest with baselines and ablations, out of fold (METHODS D)")


STAGE = _declare()
