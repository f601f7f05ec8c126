"""The patch-pair path (METHODS A5): out-of-fold PFC regression and its two baselines.

For ``n_folds`` outer folds by object (no object in two parts), on the training part:

- ``forest``: a regression forest on the patch-pair features (:mod:`.pfc_model`), one task per
  chunk of trees (``map``), scored with the flat-array predictor; non-finite features (the
  geometry of a user grasp without contacts) are filled with the training part's medians;
- ``median``: the training median of PFC (papers/003: MAE 0.316, AUC 0.501);
- ``antipodality_line``: least squares of PFC on the antipodality angle (MAE 0.273, AUC 0.704).

Every test row gets one prediction per model. The single-grasp prediction time of the first
fold's forest (median over single-row calls) goes into ``info`` with the number of trees: it
is a measurement, so it never enters a dataset (stores stay byte-identical across runs).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pyarrow as pa

from graspforge import seeds as seeding
from graspforge.schemas import PFC_PREDICTIONS

from graspforge.stages.common.errors import BadInput
from graspforge.stages.models.balanced_forest import predict_one_fast, predict_proba_fast
from graspforge.stages.models.pfc_model import (
    RegressionForestParams,
    fit_antipodality_line,
    fit_regression_tree,
    median_baseline,
    pfc_features,
    predict_line,
    regression_forest,
)
from graspforge.stages.models.forest import Map, _filled, _medians, serial_map
from graspforge.stages.models.splits import group_folds

__all__ = ["PfcForestParams", "PfcForestResult", "pfc_forest", "MODELS"]

MODELS = ("forest", "median", "antipodality_line")


@dataclass(frozen=True)
class PfcForestParams:
    """Parameters of the ``pfc_forest`` dataset stage.

    Attributes
    ----------
    n_folds : int
        Outer folds by object (clipped to the number of objects).
    model : RegressionForestParams
        The regression forest (``--set pfc_forest.model.n_trees=50``).
    trees_per_task : int
        Trees fitted by one task.
    timing_rows : int
        Single-row calls timed for the prediction time per grasp.
    """

    n_folds: int = 5
    model: RegressionForestParams = RegressionForestParams()
    trees_per_task: int = 25
    timing_rows: int = 200

    def __post_init__(self):
        if self.n_folds < 2:
            raise ValueError("n_folds must be at least 2")
        if self.trees_per_task < 1:
            raise ValueError("trees_per_task must be at least 1")
        if not isinstance(self.model, RegressionForestParams):
            raise ValueError(f"model must be RegressionForestParams, got {type(self.model).__name__}")


@dataclass
class PfcForestResult:
    predictions: pa.Table
    info: dict[str, Any] = field(default_factory=dict)


def _fit_trees_task(shared: dict, rows: np.ndarray, med: np.ndarray, seeds: np.ndarray,
                    params: RegressionForestParams) -> list:
    x = _filled(shared["X"][rows], med)
    y = shared["y"][rows]
    return [fit_regression_tree(x, y, params=params, seed=int(s)) for s in seeds]


def pfc_forest(patch_pairs: pa.Table, *, params: PfcForestParams, seed: int,
               map: Map = serial_map) -> PfcForestResult:
    """Out-of-fold PFC predictions of the forest, median and antipodality-line models.

    Parameters
    ----------
    patch_pairs : pa.Table
        The ``patch_pairs`` dataset.
    params : PfcForestParams
    seed : int
    map : callable
        See :func:`.scene_forest.scene_forest`.

    Returns
    -------
    PfcForestResult
        ``predictions`` in the ``pfc_predictions`` schema, sorted by (model, fold, object,
        grasp); ``info`` with timings.
    """
    t = patch_pairs.sort_by([("object_id", "ascending"), ("grasp_id", "ascending")])
    objects = np.asarray(t.column("object_id").to_pylist(), dtype=object).astype(str)
    if len(set(objects)) < 2:
        raise BadInput(f"the patch-pair regression needs grasps on at least 2 objects; got "
                       f"{t.num_rows} grasp(s) on {len(set(objects))} object(s)")
    X, _ = pfc_features(t)
    y = t.column("pfc").to_numpy(zero_copy_only=False).astype(np.float64)
    angle = t.column("antipodality").to_numpy(zero_copy_only=False).astype(np.float64)
    folds = group_folds(objects, params.n_folds, seed=seed)
    n_folds = int(folds.max()) + 1
    fp = params.model
    items, spans = [], []
    for k in range(n_folds):
        train = np.flatnonzero(folds != k)
        rng = seeding.rng(seed, 1, k)
        seeds = rng.integers(0, 2**63, size=fp.n_trees, dtype=np.int64)
        med = _medians(X[train])  # a user grasp without contacts has NaN geometry
        first = len(items)
        for s in range(0, fp.n_trees, params.trees_per_task):
            items.append((train, med, seeds[s:s + params.trees_per_task], fp))
        spans.append((first, len(items), med))
    t0 = time.perf_counter()
    fitted = map(_fit_trees_task, items, {"X": X, "y": y})
    fit_seconds = time.perf_counter() - t0

    ids = t.column("grasp_id").to_numpy()
    n_samples = t.column("n_samples").to_numpy(zero_copy_only=False)
    cols: dict[str, list] = {n: [] for n in PFC_PREDICTIONS.schema.names}
    timing: dict[str, float] = {}
    for k, (a, b, med) in enumerate(spans):
        train, test = np.flatnonzero(folds != k), np.flatnonzero(folds == k)
        arrays = regression_forest([tr for c in fitted[a:b] for tr in c], X.shape[1])
        x_test = _filled(X[test], med)
        preds = {
            "forest": predict_proba_fast(arrays, x_test),
            "median": np.full(len(test), median_baseline(y[train])),
            "antipodality_line": predict_line(fit_antipodality_line(angle[train], y[train]), angle[test]),
        }
        for model in MODELS:
            cols["grasp_id"].append(ids[test])
            cols["object_id"].append(objects[test])
            cols["fold"].append(np.full(len(test), k, np.int32))
            cols["model"].append(np.full(len(test), model, dtype=object))
            cols["pfc"].append(y[test])
            cols["n_samples"].append(n_samples[test])
            cols["prediction"].append(np.asarray(preds[model], dtype=np.float64))
        if k == 0:
            timing = _single_row_ms(arrays, x_test, params.timing_rows)
    schema = PFC_PREDICTIONS.schema
    table = pa.table({n: pa.array(np.concatenate(v).tolist() if schema.field(n).type == pa.string()
                                  else np.concatenate(v), type=schema.field(n).type)
                      for n, v in cols.items()})
    table = table.sort_by([("model", "ascending"), ("fold", "ascending"), ("object_id", "ascending"),
                           ("grasp_id", "ascending")])
    info = {"fit_seconds": fit_seconds, "folds": n_folds, "rows": int(t.num_rows),
            "tasks": len(items), "n_trees": fp.n_trees, **timing}
    return PfcForestResult(predictions=table, info=info)


def _single_row_ms(arrays, X: np.ndarray, n: int) -> dict[str, float]:
    """Median wall time of one single-row prediction (ms), over up to ``n`` rows."""
    if X.shape[0] == 0:
        return {}
    rows = X[: max(1, min(n, X.shape[0]))]
    predict_one_fast(arrays, rows[0])  # builds the per-forest block tables once
    times = []
    for r in rows:
        t0 = time.perf_counter()
        predict_one_fast(arrays, r)
        times.append(time.perf_counter() - t0)
    return {"predict_ms_per_grasp": float(np.median(times) * 1e3), "timed_rows": len(rows)}


# -- the stage ---------------------------------------------------------------------------------
def run(patch_pairs: pa.Table, robustness_notes: list[dict], *, params: PfcForestParams, seed: int,
        map: Map):
    """The ``pfc_forest`` dataset stage: out-of-fold PFC predictions from patch features, and
    the labelling time per grasp (the robustness units' own seconds) to compare with."""
    from graspforge.stage import DatasetOutput

    res = pfc_forest(patch_pairs, params=params, seed=seed, map=map)
    info = dict(res.info)
    rows = sum(m.get("rows", 0) or 0 for m in robustness_notes)
    if rows:
        info["label_ms_per_grasp"] = 1e3 * sum(m.get("seconds", 0.0) for m in robustness_notes) / rows
    notes = {}
    if "predict_ms_per_grasp" in info:
        notes["pfc_timing"] = {k: info[k] for k in ("predict_ms_per_grasp", "label_ms_per_grasp",
                                                      "n_trees") if k in info}
    return DatasetOutput(tables={"pfc_predictions": res.predictions}, info=info, notes=notes)


def _declare():
    from graspforge.stage import Dataset, Map as MapInput, Seed, Stage, UnitNotes

    return Stage("pfc_forest", run, per="dataset",
                 inputs={"patch_pairs": Dataset("patch_pairs"), "robustness_notes": UnitNotes("robustness"),
                         "seed": Seed(), "map": MapInput()},
                 outputs=("pfc_predictions",), params=PfcForestParams, version=1,
                 description="a regression forest predicting PFC from patch features, out of fold (METHODS E)")


STAGE = _declare()
