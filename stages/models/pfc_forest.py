"""The patch-pair path (METHODS A5): out-of-fold PFC regression and its two baselines.

For ``n_folds`` outer folds by object (no object in two parts), on the training part:

- ``forest``: a regression forest on the patch-pair features (:mod:`.pfc_model`), one task per
  chunk of trees (``map``), scored with the flat-array predictor; non-finite features (the
  geometry of a user grasp without contacts) are filled with the training part's medians. By
  default (``features="a4+summary"``) the 373 A4 columns are followed by 24 rotation-invariant
  summaries of the same row (:func:`summary_features`: per-contact normal angles and plane /
  quadric fits of each disc), which the trees cannot form from single pixels;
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

__all__ = ["FEATURE_SETS", "PfcForestParams", "PfcForestResult", "forest_features", "pfc_forest",
           "summary_features", "MODELS"]

MODELS = ("forest", "median", "antipodality_line")

#: ``PfcForestParams.features``: the A4 columns (:func:`pfc_features`, 373), those followed by
#: :func:`summary_features` (397), or the three scalar A4 columns with the summaries (27).
FEATURE_SETS = ("a4", "a4+summary", "summary")

#: Radius (px) of the near-contact neighbourhood of :func:`summary_features` (3 px = 10.7 mm at
#: the A4 pitch, about twice the 5 mm grasp-translation noise of ``dexnet2016``).
NEAR_RADIUS_PX = 3.0
#: Depth step (m) counted by ``step*``: a pixel within the near radius this far off the plane.
STEP_M = 0.003


@dataclass(frozen=True)
class PfcForestParams:
    """Parameters of the ``pfc_forest`` dataset stage.

    Attributes
    ----------
    n_folds : int
        Outer folds by object (clipped to the number of objects).
    features : str
        One of :data:`FEATURE_SETS`: ``"a4"`` (the 373 columns of :func:`pfc_features`),
        ``"a4+summary"`` (default: those and :func:`summary_features`) or ``"summary"``
        (antipodality, width, com distance and the summaries: 27 columns, ~10x faster to fit).
    patch_width_m : float
        Side of the patches the discs were cut from (``patches.width_m``): sets the pixel pitch
        of the summaries' plane fits.
    model : RegressionForestParams
        The regression forest (``--set pfc_forest.model.n_trees=50``).
    trees_per_task : int
        Trees fitted by one task.
    timing_rows : int
        Single-row calls timed for the prediction time per grasp.
    """

    n_folds: int = 5
    features: str = "a4+summary"
    patch_width_m: float = 0.05
    model: RegressionForestParams = RegressionForestParams()
    trees_per_task: int = 25
    timing_rows: int = 200

    def __post_init__(self):
        if self.n_folds < 2:
            raise ValueError("n_folds must be at least 2")
        if self.trees_per_task < 1:
            raise ValueError("trees_per_task must be at least 1")
        if self.features not in FEATURE_SETS:
            raise ValueError(f"features must be one of {list(FEATURE_SETS)}, got {self.features!r}")
        if not self.patch_width_m > 0:
            raise ValueError(f"patch_width_m must be > 0, got {self.patch_width_m!r}")
        if not isinstance(self.model, RegressionForestParams):
            raise ValueError(f"model must be RegressionForestParams, got {type(self.model).__name__}")


@dataclass
class PfcForestResult:
    predictions: pa.Table
    info: dict[str, Any] = field(default_factory=dict)


# -- features --------------------------------------------------------------------------------------
def _disc_geometry(n_disc: int, width_m: float) -> tuple[np.ndarray, np.ndarray, float]:
    """In-plane pixel offsets (m) of the disc pixels, in the order of ``patch_pairs`` discs."""
    from graspforge.stages.mesh.patch_pairs import disc_mask

    for p in range(1, 64):
        m = disc_mask(p).reshape(-1)
        if int(m.sum()) == n_disc:
            break
    else:
        raise BadInput(f"no square patch gives a disc of {n_disc} pixels")
    pitch = width_m / max(p - 1, 1)
    c = (p - 1) / 2.0
    i, j = np.meshgrid(np.arange(p), np.arange(p), indexing="ij")
    return (i.reshape(-1) - c)[m] * pitch, (j.reshape(-1) - c)[m] * pitch, pitch


def _disc_fit(d: np.ndarray, hit: np.ndarray, x: np.ndarray, y: np.ndarray, quadratic: bool):
    """Least squares of each row's hit depths on ``1, x, y`` (and ``x², xy, y²``).

    Returns tilt (rad, the fitted surface normal's angle to the axis at the contact), rms
    residual (m), the quadric's mean curvature ``c_xx + c_yy = (z_xx + z_yy)/2`` (1/m, small
    slopes; 0 for a plane) and the hit share; NaN (tilt, rms, curvature) where fewer than
    ``terms + 1`` pixels hit.
    """
    cols = [np.ones_like(x), x, y] + ([x * x, x * y, y * y] if quadratic else [])
    A = np.stack(cols, axis=1)
    W = hit.astype(np.float64)
    dz = np.where(hit, d, 0.0)
    AtWA = np.einsum("nk,kp,kq->npq", W, A, A) + 1e-12 * np.eye(A.shape[1])
    AtWd = np.einsum("nk,kp->np", W * dz, A)
    coef = np.linalg.solve(AtWA, AtWd[..., None])[..., 0]
    nh = W.sum(axis=1)
    res = np.where(hit, d - coef @ A.T, 0.0)
    rms = np.sqrt((res ** 2).sum(axis=1) / np.maximum(nh, 1.0))
    tilt = np.arctan(np.hypot(coef[:, 1], coef[:, 2]))
    curv = coef[:, 3] + coef[:, 5] if quadratic else np.zeros(len(d))
    bad = np.where(nh >= A.shape[1] + 1, 1.0, np.nan)
    return tilt * bad, rms * bad, curv * bad, W.mean(axis=1)


def summary_features(table: pa.Table, *, patch_width_m: float = 0.05,
                     X: np.ndarray | None = None) -> tuple[np.ndarray, tuple[str, ...]]:
    """Rotation-invariant summaries of a ``patch_pairs`` row (24 columns, float32).

    Per contact ``k`` (1, 2), from ``n_k``, ``v`` and the disc ``D_k`` (misses: the sentinel):

    - ``angle_k``: the angle between ``v`` and the normal line at contact ``k`` (rad; the
      antipodality is their maximum); also ``angle_min`` and ``n1_dot_n2``;
    - ``tilt_k_near``, ``rough_k_near``, ``hit_k_near``: a plane fitted to the hit pixels within
      :data:`NEAR_RADIUS_PX` of the contact: the angle of its normal to the axis (a normal
      smoothed over ~1 cm, where the single face's normal is scan noise), the rms residual, and
      the share of those pixels that hit;
    - ``tilt_k_disc``, ``rough_k_disc``, ``curv_k_disc``, ``hit_k_disc``: a quadric fitted to
      the whole disc: the same, and its mean curvature ``(z_xx + z_yy)/2`` (1/m; depth is
      positive into the object, so positive = convex toward the jaw: ``1/r`` on a sphere);
    - ``front_k``: the nearest hit in front of the contact plane within the near radius (m,
      negative = surface closer to the jaw than the contact; the sentinel when nothing hits),
      ``step_k``: the share of near pixels off the plane by more than :data:`STEP_M`;

    and ``tilt_max_near``, ``tilt_max_disc``. NaN where a fit has too few hits (the stage fills
    with training medians); rows without contacts give NaN angles.

    ``X``, if given, is ``pfc_features(table)[0]`` (not recomputed). Cost: about 0.2 ms per row,
    vectorised (2 s for the 9757 grasps of the 52 YCB scans on the shared machine).
    """
    from graspforge.stages.models.pfc_model import DISC_SENTINEL_M

    if X is None:
        X, names = pfc_features(table)
    else:
        from graspforge.stages.models.pfc_model import feature_names

        names = feature_names((X.shape[1] - 19) // 2)
    col = {n: i for i, n in enumerate(names)}
    vec = lambda c: X[:, col[f"{c}_x"]:col[f"{c}_z"] + 1].astype(np.float64)  # noqa: E731
    n1, n2, v = vec("n1"), vec("n2"), vec("axis")
    with np.errstate(invalid="ignore"):
        a1 = np.arccos(np.clip(np.abs((n1 * v).sum(1)), 0.0, 1.0))
        a2 = np.arccos(np.clip(np.abs((n2 * v).sum(1)), 0.0, 1.0))
    out = {"angle1": a1, "angle2": a2, "angle_min": np.fmin(a1, a2), "n1_dot_n2": (n1 * n2).sum(1)}
    j1, j2 = col["d1_000"], col["d2_000"]
    nd = j2 - j1
    x, y, pitch = _disc_geometry(nd, patch_width_m)
    near = np.hypot(x, y) <= NEAR_RADIUS_PX * pitch + 1e-12
    sentinel = np.float32(DISC_SENTINEL_M)
    for k, j in (("1", j1), ("2", j2)):
        d32 = X[:, j:j + nd]
        hit = d32 != sentinel
        d = d32.astype(np.float64)
        tilt, rms, _, hf = _disc_fit(d[:, near], hit[:, near], x[near], y[near], False)
        out[f"tilt{k}_near"], out[f"rough{k}_near"], out[f"hit{k}_near"] = tilt, rms, hf
        tilt, rms, curv, hf = _disc_fit(d, hit, x, y, True)
        out[f"tilt{k}_disc"], out[f"rough{k}_disc"] = tilt, rms
        out[f"curv{k}_disc"], out[f"hit{k}_disc"] = curv, hf
        dn, hn = d[:, near], hit[:, near]
        out[f"front{k}"] = np.where(hn, dn, np.inf).min(axis=1).clip(-DISC_SENTINEL_M, DISC_SENTINEL_M)
        out[f"step{k}"] = (hn & (np.abs(dn) > STEP_M)).mean(axis=1)
    out["tilt_max_near"] = np.fmax(out["tilt1_near"], out["tilt2_near"])
    out["tilt_max_disc"] = np.fmax(out["tilt1_disc"], out["tilt2_disc"])
    order = ("angle1", "angle2", "angle_min", "n1_dot_n2",
             *(f"{f}{k}_{r}" for k in "12" for f, r in (("tilt", "near"), ("rough", "near"),
                                                         ("hit", "near"), ("tilt", "disc"),
                                                         ("rough", "disc"), ("curv", "disc"),
                                                         ("hit", "disc"))),
             "front1", "step1", "front2", "step2", "tilt_max_near", "tilt_max_disc")
    return np.stack([out[n] for n in order], axis=1).astype(np.float32), tuple(order)


def forest_features(table: pa.Table, features: str = "a4+summary", *,
                    patch_width_m: float = 0.05) -> tuple[np.ndarray, tuple[str, ...]]:
    """The forest's feature matrix of a ``patch_pairs`` table for one of :data:`FEATURE_SETS`."""
    if features not in FEATURE_SETS:
        raise ValueError(f"features must be one of {list(FEATURE_SETS)}, got {features!r}")
    X, names = pfc_features(table)
    if features == "a4":
        return X, names
    S, snames = summary_features(table, patch_width_m=patch_width_m, X=X)
    if features == "a4+summary":
        return np.concatenate([X, S], axis=1), names + snames
    keep = [names.index(n) for n in ("antipodality", "width", "com_distance")]
    return np.concatenate([X[:, keep], S], axis=1), tuple(names[i] for i in keep) + snames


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
    X, _ = forest_features(t, params.features, patch_width_m=params.patch_width_m)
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
            "tasks": len(items), "n_trees": fp.n_trees, "features": params.features,
            "n_features": int(X.shape[1]), **timing}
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
                 outputs=("pfc_predictions",), params=PfcForestParams, version=2,
                 description="a regression forest predicting PFC from patch features, out of fold (METHODS E)")


STAGE = _declare()
