"""The ``rectangle_forest`` dataset stage: cascaded recognition + rectangle forests (METHODS G3–G5).

Reads the ``regions`` of every frame (object hypotheses and their surfels with pooled region
maps, METHODS G2), the ground-truth ``rectangles`` with their candidates' physical labels
(``candidate_labels``) and the objects' categories, and evaluates the cascade of papers/004
out of fold:

1. **Data.** Training rows are the regions of rendered frames whose object is known (its id
   from the render; its class = its catalog category, or its object id when any object lacks
   one: instance recognition, recorded in ``info.class_source``). A region's rectangle target
   is the positive (feasible) ground-truth rectangle of its object whose centre lies nearest
   the region's centroid, encoded in the region's PCA frame
   (:func:`graspforge.stages.common.rectangle_geometry.encode_targets`); regions of objects
   without a positive rectangle have no target (they still train recognition).
2. **Splits.** ``image``: 5 folds of frames stratified by their objects' categories
   (``group_folds`` with the split seed the scene forest uses, ``Seed("outer-splits")``; the
   stratification makes the assignment differ from the scene forest's, so that baseline is
   scored on its own out-of-fold predictions and ``info.scene_forest_fold_agreement`` says how
   often the two folds agree).
   ``object``: 5 folds of objects stratified by category (unseen instances of seen classes);
   a frame is tested in the fold of its objects, a frame mixing objects of several folds is
   left out of the object split (counted: ``info.object_split_mixed_frames``).
3. **Forests** (:mod:`graspforge.stages.models.joint_forest`): per split and fold a surfel
   forest and an object forest on the joint class + rectangle objective, trees fitted as
   cluster tasks (``Map``), each tree's seed from (seed, model, split, fold, tree): identical
   bytes for any worker count.
4. **Variants** per frame (top-1 = the hypothesis of largest maximum posterior of the
   variant; :mod:`graspforge.stages.models.cascade`): ``surfel_only`` (mean surfel posterior,
   mean surfel rectangle), ``object_only``, ``fused`` (β-weighted), ``fused_mode`` (the fused
   rectangle built from the trees' mixture modes), ``selective`` (G5: the most free of fused,
   object, surfel-mean and each surfel's rectangle whose centre lies on the object: the
   obstacle crop's surface there within 4 cm of the object's median depth). Baselines under
   the same split:
   ``rect_regressor`` (scikit-learn's multi-output random forest on the object rows'
   features, top-1 hypothesis as ``object_only``) and, on the image split, ``scene_forest``
   (the scene forest's out-of-fold best candidate per frame, when that stage ran).
5. **Metrics** (``rectangle_metrics``): rectangle accuracy (share of frames with a positive
   rectangle whose top-1 rectangle is correct by the 30° / Jaccard 0.25 rule), recognition
   accuracy (share of hypotheses whose argmax class is right; map subsets RGB, depth, RGB-D),
   and the physical check no rectangle dataset offers: the top-1 rectangle's best-matching
   candidate (angle rule, largest Jaccard above 0.25) and that candidate's ground truth
   (``feasible_share``: feasible = robust, collision-free, reachable; ``matched_share``:
   a candidate matched at all), over the same frames as the accuracy (those with a positive). 95 % cluster-bootstrap intervals over frames (image split)
   or objects (object split). Sweeps: β (refit-free), ω and depth (refits, image split),
   number of trees (the first k trees of the main forests).
6. **Tests** (``rectangle_comparisons``): exact paired sign-flip tests of per-cluster
   accuracy differences of ``fused`` and ``selective`` against ``object_only`` and
   ``surfel_only``, Holm-adjusted within each split.
7. **Artifact** ``rectangle_model``: the surfel and object forests fitted on every row
   (pickle-free), with the class names and feature names.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from graspforge import schemas
from graspforge import seeds as seeding
from graspforge.stage import Artifact, DatasetOutput
from graspforge.stages.common import rectangle_geometry as rg
from graspforge.stages.common.errors import BadInput
from graspforge.stages.models import cascade
from graspforge.stages.models import joint_forest as jf
from graspforge.stages.models.splits import group_folds
from graspforge.stages.models.statistics import cluster_multiplicities, holm, sign_flip_test

__all__ = ["RectangleForestParams", "run", "load_artifact", "STAGE"]

SPLITS = ("image", "object")
VARIANTS = ("surfel_only", "object_only", "fused", "fused_mode", "selective")
MAP_SUBSETS = ("rgbd", "rgb", "depth")


@dataclass(frozen=True)
class RectangleForestParams:
    """Parameters of the ``rectangle_forest`` stage.

    Attributes
    ----------
    forest : JointForestParams
        Trees of both levels (G3: 50 trees, depth 6, ω = 0.6).
    n_folds : int
        Outer folds of each split.
    splits : tuple of str
        ``"image"`` and/or ``"object"``.
    beta : float
        Object-level weight of the fusion (G4), in [0, 1].
    beta_sweep, omega_sweep, depth_sweep, trees_sweep : tuple
        Settings reported besides the main one: β (no refit), ω and depth (refits, image split
        only), the number of trees (prefixes of the main forests: values ≤ ``forest.n_trees``).
    subsets : tuple of str
        Map subsets fitted besides RGB-D for recognition accuracy: ``"rgb"``, ``"depth"``.
    regressor : bool
        Fit the scikit-learn rectangle-regressor baseline.
    finger_length_m, finger_width_m : float
        Jaw box of the free-space check (G5), m.
    tip_depth_m : float
        How far the fingertips reach beyond the contact line (the Franka hand's 15 mm): the box
        spans ``[−tip_depth_m, finger_length_m − tip_depth_m]`` along the approach reversed.
    max_angle_deg, min_jaccard : float
        The rectangle metric (G1).
    n_resamples : int
        Cluster-bootstrap resamples of every interval.
    """

    forest: jf.JointForestParams = field(default_factory=jf.JointForestParams)
    n_folds: int = 5
    splits: tuple[str, ...] = SPLITS
    beta: float = 0.6
    beta_sweep: tuple[float, ...] = (0.0, 0.25, 0.5, 0.75, 1.0)
    omega_sweep: tuple[float, ...] = (0.0, 0.3, 0.9)
    depth_sweep: tuple[int, ...] = ()
    trees_sweep: tuple[int, ...] = (10, 25)
    subsets: tuple[str, ...] = ("rgb", "depth")
    regressor: bool = True
    finger_length_m: float = 0.045
    finger_width_m: float = 0.02
    tip_depth_m: float = 0.015
    max_angle_deg: float = 30.0
    min_jaccard: float = 0.25
    n_resamples: int = 2000

    def __post_init__(self):
        for name in ("splits", "beta_sweep", "omega_sweep", "depth_sweep", "trees_sweep", "subsets"):
            object.__setattr__(self, name, tuple(getattr(self, name)))
        if not self.n_folds >= 2:
            raise ValueError("n_folds must be >= 2")
        if not self.splits or set(self.splits) - set(SPLITS):
            raise ValueError(f"splits must be a non-empty subset of {SPLITS}")
        if set(self.subsets) - {"rgb", "depth"}:
            raise ValueError("subsets may name only 'rgb' and 'depth' (RGB-D is always fitted)")
        for b in (self.beta, *self.beta_sweep):
            if not 0.0 <= b <= 1.0:
                raise ValueError("beta and beta_sweep values must lie in [0, 1]")
        for w in self.omega_sweep:
            if not 0.0 <= w <= 1.0:
                raise ValueError("omega_sweep values must lie in [0, 1]")
        if any(int(d) != d or d < 1 for d in self.depth_sweep):
            raise ValueError("depth_sweep values must be positive integers")
        if any(int(k) != k or not 1 <= k <= self.forest.n_trees for k in self.trees_sweep):
            raise ValueError(f"trees_sweep values must be integers in [1, forest.n_trees="
                             f"{self.forest.n_trees}] (they are prefixes of the main forests)")
        if not (self.finger_length_m > 0 and self.finger_width_m > 0):
            raise ValueError("finger_length_m and finger_width_m must be > 0")
        if not 0 <= self.tip_depth_m < self.finger_length_m:
            raise ValueError("tip_depth_m must lie in [0, finger_length_m)")
        if not 0 < self.max_angle_deg < 90 or not 0 <= self.min_jaccard < 1:
            raise ValueError("max_angle_deg must lie in (0, 90) and min_jaccard in [0, 1)")
        if not self.n_resamples >= 100:
            raise ValueError("n_resamples must be >= 100")


# -- data -------------------------------------------------------------------------------------
@dataclass
class _Level:
    """The rows of one level (objects or surfels)."""

    X: np.ndarray          # float32 (N, F)
    y: np.ndarray          # int (N,) class code
    T: np.ndarray          # float64 (N, 6) rectangle target, NaN rows: none
    frame: np.ndarray      # int (N,) frame code
    obj: np.ndarray        # int (N,) object code
    centroid: np.ndarray   # (N, 2) px
    axis: np.ndarray       # (N,) rad
    extent: np.ndarray     # (N, 2) px
    parent: np.ndarray     # int (N,): surfels: row of their hypothesis in the object level; objects: own row


@dataclass
class _Data:
    frames: np.ndarray            # frame ids (F,)
    objects: np.ndarray           # object ids (O,)
    classes: list[str]
    class_source: str
    obj_class: np.ndarray         # class code per object (O,)
    obj_category: np.ndarray      # stratum per object (O,)
    objl: _Level
    surf: _Level
    depth: np.ndarray             # object rows: median depth (m)
    crops: list                   # object rows: (crop (c, c) float32 or None, origin (2,), cell px)
    truth: dict                   # frame code -> positive corners (M, 4, 2)
    cands: dict                   # frame code -> (candidate ids, corners (M, 4, 2), labels dict of arrays)
    K: dict                       # frame code -> (3, 3)
    feature_names: list[str]


def _np_list(col: pa.ChunkedArray | pa.Array, width: int | None = None, dtype=np.float64) -> np.ndarray:
    arr = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    flat = np.asarray(pc.list_flatten(arr).to_numpy(zero_copy_only=False), dtype=dtype)
    n = len(arr)
    return flat.reshape(n, -1) if width is None else flat.reshape(n, width)


def _assemble(regions: pa.Table, rectangles: pa.Table, labels: pa.Table, categories: pa.Table | None,
              frames) -> _Data:
    need = {"frame_id", "region_id", "level", "object_id", "parent_region", "centroid_px", "axis_angle",
            "extent_px", "depth_m", "features"}
    missing = need - set(regions.column_names)
    if missing:
        raise BadInput(f"regions lacks columns {sorted(missing)}: rerun the regions stage")
    known = pc.is_valid(regions.column("object_id"))
    reg = regions.filter(known)
    if reg.num_rows == 0:
        raise BadInput("no region belongs to a known object (rendered frames): the rectangle "
                       "forests need rendered scenes to train on")
    reg = reg.sort_by([("frame_id", "ascending"), ("region_id", "ascending")])
    fid = np.asarray(reg.column("frame_id").to_pylist(), dtype=object)
    level = np.asarray(reg.column("level").to_pylist(), dtype=object)
    oid = np.asarray(reg.column("object_id").to_pylist(), dtype=object)
    rid = reg.column("region_id").to_numpy().astype(np.int64)
    par = reg.column("parent_region").to_numpy().astype(np.int64)
    X = _np_list(reg.column("features"), dtype=np.float32)
    cen = _np_list(reg.column("centroid_px"), 2)
    ext = _np_list(reg.column("extent_px"), 2)
    ax = reg.column("axis_angle").to_numpy().astype(np.float64)
    frames_u = np.asarray(sorted(set(fid)), dtype=object)
    fcode = np.searchsorted(frames_u, fid)
    objects_u = np.asarray(sorted(set(oid)), dtype=object)
    ocode = np.searchsorted(objects_u, oid)

    cat = {}
    if categories is not None and categories.num_rows:
        for o, c in zip(categories.column("object_id").to_pylist(), categories.column("category").to_pylist()):
            if c is not None:
                cat[o] = c
    if all(o in cat for o in objects_u):
        names, source = np.asarray([cat[o] for o in objects_u], dtype=object), "category"
    else:
        names, source = objects_u.copy(), "object_id"
    classes = sorted(set(names))
    obj_class = np.searchsorted(np.asarray(classes, dtype=object), names)

    is_obj = level == "object"
    obj_rows = np.flatnonzero(is_obj)
    # the object row of every surfel: same frame, region_id == parent_region
    key_obj = {(fcode[i], rid[i]): k for k, i in enumerate(obj_rows)}
    surf_rows = np.flatnonzero(~is_obj)
    parent = np.asarray([key_obj.get((fcode[i], par[i]), -1) for i in surf_rows], dtype=np.int64)
    keep = parent >= 0
    surf_rows, parent = surf_rows[keep], parent[keep]

    # ground truth: positive rectangles per frame and object; every candidate with its labels
    rect = rectangles.sort_by([("frame_id", "ascending"), ("candidate_id", "ascending")])
    r_f = np.asarray(rect.column("frame_id").to_pylist(), dtype=object)
    in_frames = np.isin(r_f, frames_u)
    r_code = np.where(in_frames, np.searchsorted(frames_u, r_f), -1)
    r_corners = _np_list(rect.column("corners"), 8).reshape(-1, 4, 2) if rect.num_rows else np.zeros((0, 4, 2))
    r_pos = np.asarray(rect.column("positive").to_pylist(), dtype=bool) if rect.num_rows else np.zeros(0, bool)
    r_cid = rect.column("candidate_id").to_numpy() if rect.num_rows else np.zeros(0, np.int64)
    # the candidates' labels by id (a join would need the fixed-size corners list: arrow refuses)
    l_cid = labels.column("candidate_id").to_numpy()
    order = np.argsort(l_cid, kind="stable")
    at = np.searchsorted(l_cid[order], r_cid)
    found = (at < l_cid.size) & (l_cid[order][np.minimum(at, max(l_cid.size - 1, 0))] == r_cid) \
        if l_cid.size else np.zeros(r_cid.size, bool)
    li = np.where(found, order[np.minimum(at, max(l_cid.size - 1, 0))], -1)

    def col(name, default):
        vals = labels.column(name).to_pylist() if name in labels.column_names else [default] * labels.num_rows
        arr = np.asarray([default if v is None else v for v in vals] + [default], dtype=object)
        return arr[li]  # li = -1 -> the appended default

    r_obj = col("object_id", None)
    r_lab = {"feasible": col("feasible", False).astype(bool), "pfc": col("pfc", np.nan).astype(float),
             "collision_free": col("collision_free", False).astype(bool),
             "reachable": col("reachable", False).astype(bool)}
    truth, cands = {}, {}
    for f in np.unique(r_code[r_code >= 0]):
        m = r_code == f
        truth[int(f)] = r_corners[m & r_pos]
        cands[int(f)] = (r_cid[m], r_corners[m], {k: v[m] for k, v in r_lab.items()},
                         r_obj[m & r_pos])

    def targets(rows: np.ndarray) -> np.ndarray:
        T = np.full((rows.shape[0], 6), np.nan)
        for k, i in enumerate(rows):
            got = cands.get(int(fcode[i]))
            if got is None:
                continue
            pos = truth[int(fcode[i])]
            mine = pos[np.asarray(got[3] == oid[i], dtype=bool)] if pos.shape[0] else pos
            if not mine.shape[0]:
                continue
            p = rg.corners_to_params(mine)
            j = int(np.argmin(np.hypot(p[:, 0] - cen[i, 0], p[:, 1] - cen[i, 1])))
            T[k] = rg.encode_targets(p[j:j + 1], cen[i:i + 1], ax[i:i + 1], ext[i:i + 1])[0]
        return T

    def level_of(rows, parents):
        return _Level(X=X[rows], y=obj_class[ocode[rows]], T=targets(rows), frame=fcode[rows],
                      obj=ocode[rows], centroid=cen[rows], axis=ax[rows], extent=ext[rows], parent=parents)

    objl = level_of(obj_rows, np.arange(obj_rows.shape[0]))
    surf = level_of(surf_rows, parent)
    depth = reg.column("depth_m").to_numpy().astype(np.float64)[obj_rows]
    crops = []
    has_crop = "crop" in reg.column_names
    for i in obj_rows:
        if not has_crop or reg.column("crop")[int(i)].as_py() is None:
            crops.append(None)
            continue
        c = np.asarray(reg.column("crop")[int(i)].as_py(), dtype=np.float32)
        side = int(round(math.sqrt(c.shape[0])))
        crops.append((c.reshape(side, side), np.asarray(reg.column("crop_origin_px")[int(i)].as_py(), float),
                      float(reg.column("crop_cell_px")[int(i)].as_py())))
    K = {}
    if frames is not None:
        idx = frames["index"] if isinstance(frames, dict) else frames
        for f, k in zip(idx.column("frame_id").to_pylist(), idx.column("K").to_pylist()):
            if f in set(frames_u) and k is not None:
                K[int(np.searchsorted(frames_u, f))] = np.asarray(k, dtype=np.float64).reshape(3, 3)
    strata = np.asarray([cat.get(o, "") for o in objects_u], dtype=object)
    fnames = _feature_names(X.shape[1])
    return _Data(frames=frames_u, objects=objects_u, classes=classes, class_source=source,
                 obj_class=obj_class, obj_category=strata, objl=objl, surf=surf, depth=depth, crops=crops,
                 truth=truth, cands=cands, K=K, feature_names=fnames)


def _feature_names(n: int) -> list[str]:
    """Names of the regions' ``n`` features: the layout of the regions stage whose thumbnail
    side gives ``n`` values (15 channels × (10 pooled + t² thumbnail)), else generic names."""
    from graspforge.stages.scene.regions import RegionParams, n_region_features, region_feature_names

    t = int(round(math.sqrt(max(n / 15 - 10, 0))))
    if 0 <= t <= 64 and n_region_features(RegionParams(thumbnail_px=t)) == n:
        return region_feature_names(RegionParams(thumbnail_px=t))
    return [f"f{i}" for i in range(n)]


def _subset_columns(names: list[str], subset: str) -> np.ndarray:
    """Feature columns of a map subset (``rgbd``: all)."""
    from graspforge.stages.scene.regions import MAP_GROUPS

    if subset == "rgbd":
        return np.arange(len(names))
    maps = MAP_GROUPS[subset]
    cols = np.asarray([i for i, nm in enumerate(names) if nm.split(".")[0] in maps], dtype=np.int64)
    if cols.size == 0:
        raise BadInput(f"no region feature belongs to the {subset!r} maps: the regions' features "
                       "do not follow the regions stage's layout")
    return cols


# -- fitting as cluster tasks -------------------------------------------------------------------
@dataclass(frozen=True)
class _Spec:
    """One forest to fit: a level, its training rows, feature columns and params."""

    name: str       # "main", "rgb", "depth", "omega=0.3", "depth=4", "final"
    split: str      # "image", "object", "all"
    fold: int
    level: str      # "object" or "surfel"
    params: jf.JointForestParams
    subset: str = "rgbd"


_TREES_PER_TASK = 10


@dataclass(frozen=True)
class _Plan:
    """What every fitting task reads besides the big arrays (one object: ``Client.scatter``
    would split a dict or list into separately keyed pieces)."""

    specs: tuple
    train: tuple
    cols: dict
    n_classes: int
    seed: int


def _fit_chunk(shared, k: int, start: int, stop: int):
    """Cluster task (the engine's ``fn(shared, *item)``): trees ``[start, stop)`` of spec ``k``
    (module level: Dask ships it by name). Tree ``t``'s seed does not depend on the chunking."""
    plan: _Plan = shared["plan"]
    spec: _Spec = plan.specs[k]
    rows = plan.train[k]
    X = shared[f"X_{spec.level}"]
    XT = np.ascontiguousarray(X[rows][:, plan.cols[spec.subset]].T)
    seed = seeding.derive_seed(plan.seed, "rectangle_forest", spec.name, spec.split, spec.fold, spec.level)
    return jf.fit_trees(XT, shared[f"y_{spec.level}"][rows], shared[f"T_{spec.level}"][rows],
                        n_classes=plan.n_classes, params=spec.params, seed=seed, trees=range(start, stop))


# -- evaluation helpers -------------------------------------------------------------------------
def _bootstrap_mean(values: np.ndarray, clusters: np.ndarray, *, n_resamples: int, seed: int, tag: str
                    ) -> tuple[float, float, float, int]:
    """Mean of row values with a 95 % cluster-bootstrap percentile interval."""
    ok = ~np.isnan(values)
    v, c = values[ok], clusters[ok]
    if v.size == 0:
        return float("nan"), float("nan"), float("nan"), 0
    ids, codes = np.unique(c, return_inverse=True)
    sums = np.bincount(codes, weights=v, minlength=ids.size)
    cnts = np.bincount(codes, minlength=ids.size).astype(np.float64)
    rng = seeding.rng(seed, "rectangle_forest", "bootstrap", tag)
    _, M = cluster_multiplicities(ids, n_resamples=n_resamples, rng=rng)
    reps = (M @ sums) / np.maximum(M @ cnts, 1e-12)
    lo, hi = np.percentile(reps, [2.5, 97.5])
    return float(v.mean()), float(lo), float(hi), int(ids.size)


def _decode(level: _Level, rows: np.ndarray, T: np.ndarray) -> np.ndarray:
    return rg.decode_targets(T, level.centroid[rows], level.axis[rows], level.extent[rows])


def _best_match(pred: np.ndarray, corners: np.ndarray, *, max_angle_deg: float, min_jaccard: float) -> int:
    """Index of the candidate rectangle best matching ``pred`` (4, 2): within the angle, the
    largest Jaccard above ``min_jaccard``; −1 if none."""
    if corners.shape[0] == 0:
        return -1
    iou = rg.polygon_iou(pred[None], corners)[0]
    ang = rg.angle_difference(rg.corners_to_params(pred[None])[0, 2], rg.corners_to_params(corners)[:, 2])
    iou = np.where(ang <= math.radians(max_angle_deg), iou, -1.0)
    j = int(np.argmax(iou))
    return j if iou[j] > min_jaccard else -1


#: a selective candidate's centre must lie on its object: the crop's surface there within this
#: much of the object's median depth, m (a rectangle beside the object has empty jaw boxes too)
ON_OBJECT_M = 0.04


def _free_space_scores(rects: np.ndarray, depth: float, crop, K: np.ndarray | None, params
                       ) -> tuple[np.ndarray, np.ndarray]:
    """r^κ (G5) of candidate rectangles (R, 5) of one hypothesis from its obstacle-depth crop,
    and whether each centre lies on the object (see :data:`ON_OBJECT_M`)."""
    n = rects.shape[0]
    if crop is None or K is None:
        return np.ones(n), np.ones(n, dtype=bool)
    c, origin, cell = crop
    fin = np.isfinite(rects).all(axis=1)
    safe = np.where(fin[:, None], rects, 0.0)  # a rectangle-less candidate: never on the object
    col = np.floor((safe[:, 0] - origin[0]) / cell).astype(np.int64)
    row = np.floor((safe[:, 1] - origin[1]) / cell).astype(np.int64)
    inside = (row >= 0) & (row < c.shape[0]) & (col >= 0) & (col < c.shape[1]) & fin
    z_at = np.full(n, np.nan)
    z_at[inside] = c[row[inside], col[inside]]
    on_object = np.isfinite(z_at) & (np.abs(z_at - depth) <= ON_OBJECT_M)
    ii, jj = np.nonzero(np.isfinite(c))
    if ii.size == 0:
        return np.ones(n), on_object
    u = origin[0] + (jj + 0.5) * cell
    v = origin[1] + (ii + 0.5) * cell
    z = c[ii, jj].astype(np.float64)
    pts = np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], axis=1)
    centre, cp, cq = rg.rectangle_contacts(rects, np.full(rects.shape[0], depth), K)
    out_p = cp - centre
    out_q = cq - centre
    out_p /= np.maximum(np.linalg.norm(out_p, axis=1, keepdims=True), 1e-12)
    out_q /= np.maximum(np.linalg.norm(out_q, axis=1, keepdims=True), 1e-12)
    up = np.tile(np.array([0.0, 0.0, -1.0]), (rects.shape[0], 1))  # toward the camera
    m = rg.free_space(pts, np.concatenate([cp, cq]), np.concatenate([out_p, out_q]), np.concatenate([up, up]),
                      finger_width_m=params.finger_width_m, finger_length_m=params.finger_length_m,
                      tip_depth_m=params.tip_depth_m)
    return rg.selective_score(m[:n], m[n:]), on_object


# -- the stage ------------------------------------------------------------------------------------
def run(regions: pa.Table, rectangles: pa.Table, candidate_labels: pa.Table, categories, frames,
        scene_predictions, *, seed: int, split_seed: int, map, params: RectangleForestParams) -> DatasetOutput:
    """Fit, predict out of fold and evaluate the rectangle forests (see the module docstring)."""
    d = _assemble(regions, rectangles, candidate_labels, categories, frames)
    nF, nC = d.frames.shape[0], len(d.classes)
    # folds of frames (image split) and of objects (object split)
    folds = {}
    if "image" in params.splits:
        # stratified by the frame's categories, so every fold holds each class about equally
        # (unbalanced folds turn a weak learner's class prior against the held-out frames)
        cats_of = {}
        for f, o in zip(d.objl.frame, d.objl.obj):
            cats_of.setdefault(int(f), set()).add(str(d.obj_category[o]) or str(d.objects[o]))
        strata = np.asarray(["+".join(sorted(cats_of.get(f, {""}))) for f in range(nF)], dtype=object)
        ff = group_folds(d.frames, params.n_folds, seed=split_seed, strata=strata)
        folds["image"] = (ff[d.objl.frame], ff[d.surf.frame], ff)
    if "object" in params.splits:
        if d.objects.shape[0] < 2:
            raise BadInput("the object split needs at least 2 objects: add objects or set "
                           "rectangle_forest.splits: [image]")
        of = group_folds(d.objects, params.n_folds, seed=split_seed,
                         strata=d.obj_category if (d.obj_category != "").all() else None)
        o_obj, o_surf = of[d.objl.obj], of[d.surf.obj]
        # a frame's fold: its objects' fold when they agree, else -1 (left out)
        lo = np.full(nF, np.iinfo(np.int64).max)
        hi = np.full(nF, -1)
        np.minimum.at(lo, d.objl.frame, o_obj)
        np.maximum.at(hi, d.objl.frame, o_obj)
        frame_fold = np.where(lo == hi, hi, -1)
        folds["object"] = (o_obj, o_surf, frame_fold)

    # standardised targets (per level, on the finite rows of all data: the scale is a unit choice,
    # not a fitted quantity, so using every row leaks nothing about labels)
    Tstd, tscale = {}, {}
    for name, lv in (("object", d.objl), ("surfel", d.surf)):
        Tstd[name], mu, sd = jf.standardise_targets(lv.T)
        tscale[name] = (mu, sd)
    cols = {s: _subset_columns(d.feature_names, s) for s in ("rgbd", *params.subsets)}

    specs: list[_Spec] = []
    train: list[np.ndarray] = []

    def add(name, split, fold, p, subset="rgbd"):
        for level in ("object", "surfel"):
            lv_fold = folds[split][0 if level == "object" else 1] if split != "all" else None
            rows = (np.flatnonzero(lv_fold != fold) if split != "all"
                    else np.arange((d.objl if level == "object" else d.surf).X.shape[0]))
            specs.append(_Spec(name, split, fold, level, p, subset))
            train.append(rows)

    for split in folds:
        for f in range(params.n_folds):
            add("main", split, f, params.forest)
            for s in params.subsets:
                add(s, split, f, params.forest, s)
            if split == "image":
                for w in params.omega_sweep:
                    add(f"omega={w:g}", split, f, _replace(params.forest, omega=float(w)))
                for dep in params.depth_sweep:
                    add(f"depth={int(dep)}", split, f, _replace(params.forest, max_depth=int(dep)))
    add("final", "all", 0, params.forest)

    shared = {"plan": _Plan(tuple(specs), tuple(train), cols, nC, seed),
              "X_object": d.objl.X, "y_object": d.objl.y, "T_object": Tstd["object"],
              "X_surfel": d.surf.X, "y_surfel": d.surf.y, "T_surfel": Tstd["surfel"]}
    items = [(k, a, min(a + _TREES_PER_TASK, s.params.n_trees)) for k, s in enumerate(specs)
             for a in range(0, s.params.n_trees, _TREES_PER_TASK)]
    chunks = map(_fit_chunk, items, shared)
    trees: dict[int, list] = {}
    for (k, _, _), got in zip(items, chunks):
        trees.setdefault(k, []).extend(got)
    seed_of = {k: seeding.derive_seed(seed, "rectangle_forest", s.name, s.split, s.fold, s.level)
               for k, s in enumerate(specs)}
    forests = {k: jf.assemble_forest(trees[k], target_mean=tscale[s.level][0], target_std=tscale[s.level][1],
                                     n_classes=nC, n_features=int(cols[s.subset].size), params=s.params,
                                     seed=seed_of[k])
               for k, s in enumerate(specs)}
    by_key = {(s.name, s.split, s.fold, s.level): k for k, s in enumerate(specs)}

    pred_rows, metric_rows, comp_rows = [], [], []
    info = {"class_source": d.class_source, "classes": d.classes, "n_frames": int(nF),
            "n_objects": int(d.objects.shape[0]), "n_object_rows": int(d.objl.X.shape[0]),
            "n_surfel_rows": int(d.surf.X.shape[0]), "n_features": int(d.objl.X.shape[1]),
            "frames_with_truth": int(sum(1 for f in range(nF) if d.truth.get(f, np.zeros((0,))).shape[0])),
            "n_trees_fitted": int(sum(s.params.n_trees for s in specs))}
    if "object" in folds:
        info["object_split_mixed_frames"] = int((folds["object"][2] < 0).sum())

    for split, (o_fold, s_fold, frame_fold) in folds.items():
        clusters_of_frame = (d.frames if split == "image" else
                             np.asarray([_frame_object(d, f) for f in range(nF)], dtype=object))
        results = _predict_split(d, split, o_fold, s_fold, frame_fold, forests, by_key, params)
        if split == "image" and scene_predictions is not None and scene_predictions.num_rows:
            got = _scene_forest(d, scene_predictions, frame_fold, params)
            if got is not None:
                results[("scene_forest", "")], info["scene_forest_fold_agreement"] = got
        # rectangle accuracy and physical check per variant and setting
        acc = {}
        has_truth = np.asarray([frame_fold[f] >= 0 and d.truth.get(f, np.zeros((0,))).shape[0] > 0
                                for f in range(nF)])
        for (variant, setting), res in sorted(results.items()):
            correct, feas, matched, rect_top, hyp_top = res
            tag = f"{split}/{variant}/{setting}"
            vals = np.where(has_truth, correct.astype(float), np.nan)
            acc[(variant, setting)] = vals
            # the physical check counts the same frames as the accuracy: where a feasible grasp exists
            for metric, v in (("rectangle_accuracy", vals),
                              ("feasible_share", np.where(has_truth, feas, np.nan)),
                              ("matched_share", np.where(has_truth, matched, np.nan))):
                m, lo, hi, n = _bootstrap_mean(v, clusters_of_frame, n_resamples=params.n_resamples,
                                               seed=seed, tag=f"{tag}/{metric}")
                metric_rows.append({"split": split, "variant": variant, "setting": setting, "metric": metric,
                                    "value": m, "lo": lo, "hi": hi, "n_clusters": n,
                                    "n_rows": int(np.isfinite(v).sum())})
            if setting == "":
                pred_rows += _prediction_rows(d, split, frame_fold, variant, rect_top, hyp_top, correct,
                                              res, params)
        # recognition accuracy per map subset and level
        for subset in ("rgbd", *params.subsets):
            name = "main" if subset == "rgbd" else subset
            rec = _recognition(d, split, o_fold, s_fold, forests, by_key, name, params)
            for variant, ok in rec.items():
                rows = o_fold >= 0
                clusters = (d.frames[d.objl.frame] if split == "image" else d.objects[d.objl.obj])
                m, lo, hi, n = _bootstrap_mean(np.where(rows, ok, np.nan), clusters,
                                               n_resamples=params.n_resamples, seed=seed,
                                               tag=f"{split}/{variant}/{subset}/recognition")
                metric_rows.append({"split": split, "variant": variant, "setting": f"maps={subset}",
                                    "metric": "recognition_accuracy", "value": m, "lo": lo, "hi": hi,
                                    "n_clusters": n, "n_rows": int(rows.sum())})
        # paired tests: fused and selective against object_only and surfel_only (Holm per split)
        fam = []
        for variant in ("fused", "selective"):
            for ref in ("object_only", "surfel_only"):
                a, b = acc[(variant, "")], acc[(ref, "")]
                ok = np.isfinite(a) & np.isfinite(b)
                cl = clusters_of_frame[ok]
                ids, codes = np.unique(cl, return_inverse=True)
                diff = (np.bincount(codes, weights=a[ok] - b[ok], minlength=ids.size)
                        / np.maximum(np.bincount(codes, minlength=ids.size), 1))
                r = sign_flip_test(diff, rng=seeding.rng(seed, "rectangle_forest", split, variant, ref))
                fam.append({"split": split, "variant": variant, "reference": ref,
                            "metric": "rectangle_accuracy", "difference": float(diff.mean()) if diff.size else float("nan"),
                            "p_value": float(r.p_value), "n_clusters": int(ids.size), "method": r.method})
        if fam:
            adj = holm([r["p_value"] for r in fam])
            for r, p in zip(fam, adj):
                r["p_holm"] = float(p)
            comp_rows += fam

    tables = {
        "rectangle_predictions": _table(pred_rows, schemas.RECTANGLE_PREDICTIONS.schema,
                                        ["split", "variant", "frame_id"]),
        "rectangle_metrics": _table(metric_rows, schemas.RECTANGLE_METRICS.schema,
                                    ["split", "metric", "variant", "setting"]),
        "rectangle_comparisons": _table(comp_rows, schemas.RECTANGLE_COMPARISONS.schema,
                                        ["split", "variant", "reference"]),
    }
    files = {}
    for level in ("object", "surfel"):
        for name, data in forests[by_key[("final", "all", 0, level)]].files().items():
            files[f"{level}/{name}"] = data
    meta = {"classes": d.classes, "class_source": d.class_source, "feature_names": d.feature_names,
            "beta": params.beta, "format": "rectangle_forest/1"}
    files["rectangle_model.json"] = json.dumps(meta, sort_keys=True, indent=1).encode()
    return DatasetOutput(tables=tables, artifacts={"rectangle_model": Artifact("rectangle_forest", files)},
                         info=info)


def _replace(p, **kw):
    import dataclasses

    return dataclasses.replace(p, **kw)


def _frame_object(d: _Data, f: int) -> str:
    """The object cluster of a frame on the object split: its (first) object's id."""
    rows = np.flatnonzero(d.objl.frame == f)
    return str(d.objects[d.objl.obj[rows[0]]]) if rows.size else ""


def _predict_level(forest, level: _Level, rows: np.ndarray, cols: np.ndarray, n_trees: int | None = None,
                   mode: bool = False):
    if n_trees is not None:
        forest = forest.first_trees(n_trees)
    pr = forest.predict(level.X[rows][:, cols], mode=mode)
    rect_mode = _decode(level, rows, pr.rect_mode) if mode else np.full((rows.size, 5), np.nan)
    return pr.proba, _decode(level, rows, pr.rect_mean), rect_mode


def _predict_split(d: _Data, split, o_fold, s_fold, frame_fold, forests, by_key, params):
    """Per (variant, setting): per-frame correct, feasible and matched (floats, NaN: not
    tested), the top-1 rectangle corners (F, 4, 2) and the top-1 hypothesis row (F,)."""
    nF = d.frames.shape[0]
    settings = [("main", "", None, params.beta)]
    settings += [("main", f"beta={b:g}", None, float(b)) for b in params.beta_sweep]
    settings += [("main", f"trees={int(k)}", int(k), params.beta) for k in params.trees_sweep]
    if split == "image":
        settings += [(f"omega={w:g}", f"omega={w:g}", None, params.beta) for w in params.omega_sweep]
        settings += [(f"depth={int(x)}", f"depth={int(x)}", None, params.beta) for x in params.depth_sweep]
    H, S = d.objl.X.shape[0], d.surf.X.shape[0]
    out = {}
    cache = {}  # (forest name, trees) -> predictions: the β sweep only re-fuses them
    for name, setting, n_trees, beta in settings:
        if (name, n_trees) in cache:
            p_o, r_o, m_o, p_s, r_s, m_s = cache[(name, n_trees)]
            _variants(d, frame_fold, params, out, setting, beta, p_o, r_o, m_o, p_s, r_s, m_s)
            continue
        p_o, r_o, m_o = np.zeros((H, len(d.classes))), np.zeros((H, 5)), np.zeros((H, 5))
        p_s, r_s, m_s = np.zeros((S, len(d.classes))), np.zeros((S, 5)), np.zeros((S, 5))
        for f in range(params.n_folds):
            ro, rs = np.flatnonzero(o_fold == f), np.flatnonzero(s_fold == f)
            if ro.size:
                p_o[ro], r_o[ro], m_o[ro] = _predict_level(forests[by_key[(name, split, f, "object")]], d.objl,
                                                           ro, np.arange(d.objl.X.shape[1]), n_trees,
                                                           mode=setting == "")
            if rs.size:
                p_s[rs], r_s[rs], m_s[rs] = _predict_level(forests[by_key[(name, split, f, "surfel")]], d.surf,
                                                           rs, np.arange(d.surf.X.shape[1]), n_trees,
                                                           mode=setting == "")
        cache[(name, n_trees)] = (p_o, r_o, m_o, p_s, r_s, m_s)
        _variants(d, frame_fold, params, out, setting, beta, p_o, r_o, m_o, p_s, r_s, m_s)
        if setting == "" and params.regressor:
            out[("rect_regressor", "")] = _score_frames(d, frame_fold, p_o, _regressor(d, o_fold, params), params)
    return out


def _variants(d: _Data, frame_fold, params, out: dict, setting: str, beta: float, p_o, r_o, m_o, p_s, r_s, m_s):
    """Score the variants of one setting from the levels' predictions (fused with ``beta``)."""
    fused_p, surf_p = cascade.fuse_posteriors(p_o, p_s, d.surf.parent, beta)
    surf_r, fused_r = cascade.fuse_rectangles(r_o, r_s, d.surf.parent, beta)
    if setting != "":
        out[("fused", setting)] = _score_frames(d, frame_fold, fused_p, fused_r, params)
        return
    _, fused_m = cascade.fuse_rectangles(m_o, m_s, d.surf.parent, beta)
    variants = {"surfel_only": (np.nan_to_num(surf_p, nan=-1.0), surf_r),
                "object_only": (p_o, r_o), "fused": (fused_p, fused_r), "fused_mode": (fused_p, fused_m)}
    for variant, (post, rects) in variants.items():
        out[(variant, setting)] = _score_frames(d, frame_fold, post, rects, params)
    sel = _selective(d, fused_r, r_o, surf_r, r_s, params)
    out[("selective", "")] = _score_frames(d, frame_fold, fused_p, sel, params)


def _selective(d: _Data, fused_r, r_o, surf_r, r_s, params) -> np.ndarray:
    """Per hypothesis the most free of (fused, object, surfel mean, each surfel) rectangles."""
    out = fused_r.copy()
    for h in range(fused_r.shape[0]):
        mine = r_s[d.surf.parent == h]
        cand = np.concatenate([fused_r[h:h + 1], r_o[h:h + 1], surf_r[h:h + 1], mine])
        K = d.K.get(int(d.objl.frame[h]))
        score, on_object = _free_space_scores(cand, float(d.depth[h]), d.crops[h], K, params)
        on_object[0] = True  # the fused rectangle is the fallback
        out[h] = cand[cascade.choose_selective(score[None], on_object[None])[0]]
    return out


def _regressor(d: _Data, o_fold, params) -> np.ndarray:
    """Out-of-fold rectangles of scikit-learn's multi-output forest on the object rows."""
    from sklearn.ensemble import RandomForestRegressor

    H = d.objl.X.shape[0]
    out = np.full((H, 5), np.nan)
    fin = np.isfinite(d.objl.T).all(axis=1)
    for f in range(params.n_folds):
        test = np.flatnonzero(o_fold == f)
        tr = np.flatnonzero((o_fold != f) & fin)
        if not test.size or tr.size < 2:
            continue
        m = RandomForestRegressor(n_estimators=params.forest.n_trees, max_depth=params.forest.max_depth,
                                  max_features="sqrt", random_state=f, n_jobs=1)
        m.fit(d.objl.X[tr], d.objl.T[tr])
        out[test] = _decode(d.objl, test, m.predict(d.objl.X[test]))
    return out


def _score_frames(d: _Data, frame_fold, post, rects, params):
    """Top-1 per frame and its correctness, physical feasibility and match (see module docs)."""
    nF = d.frames.shape[0]
    conf = np.nanmax(post, axis=1) if post.size else np.zeros(0)
    top = cascade.top1_per_frame(conf, d.objl.frame, nF)
    correct = np.zeros(nF)
    feas = np.full(nF, np.nan)
    matched = np.full(nF, np.nan)
    corners = np.full((nF, 4, 2), np.nan)
    for f in range(nF):
        h = top[f]
        if h < 0 or frame_fold[f] < 0 or not np.isfinite(rects[h]).all():
            continue
        c = rg.params_to_corners(rects[h:h + 1])[0]
        corners[f] = c
        truth = d.truth.get(f, np.zeros((0, 4, 2)))
        if truth.shape[0]:
            correct[f] = float(rg.rectangle_matches(c[None], truth, max_angle_deg=params.max_angle_deg,
                                                    min_jaccard=params.min_jaccard).any())
        cand = d.cands.get(f)
        j = -1 if cand is None else _best_match(c, cand[1], max_angle_deg=params.max_angle_deg,
                                               min_jaccard=params.min_jaccard)
        matched[f] = float(j >= 0)
        feas[f] = float(j >= 0 and bool(cand[2]["feasible"][j]))
    return correct, feas, matched, corners, top


def _scene_forest(d: _Data, preds: pa.Table, frame_fold, params):
    """The scene forest's best candidate per frame (its out-of-fold score; the candidate's
    own labels are its physical check), and the share of frames whose fold equals ours."""
    sp = preds.filter(pc.equal(preds.column("model"), "forest"))
    if sp.num_rows == 0:
        return None
    f_ids = np.asarray(sp.column("frame_id").to_pylist(), dtype=object)
    cid = sp.column("candidate_id").to_numpy()
    score = sp.column("score").to_numpy().astype(np.float64)
    fold = sp.column("fold").to_numpy()
    nF = d.frames.shape[0]
    correct, feas, matched = np.zeros(nF), np.full(nF, np.nan), np.full(nF, np.nan)
    corners = np.full((nF, 4, 2), np.nan)
    top = np.full(nF, -1, dtype=np.int64)
    agree = []
    code = {f: i for i, f in enumerate(d.frames)}
    order = np.lexsort((cid, -score, f_ids.astype(str)))
    seen = set()
    for i in order:
        f = code.get(f_ids[i])
        if f is None or f in seen or frame_fold[f] < 0:
            continue
        seen.add(f)
        agree.append(int(fold[i]) == int(frame_fold[f]))
        cand = d.cands.get(f)
        if cand is None:
            continue
        j = np.flatnonzero(cand[0] == cid[i])
        if not j.size:
            continue
        c = cand[1][j[0]]
        corners[f] = c
        truth = d.truth.get(f, np.zeros((0, 4, 2)))
        if truth.shape[0]:
            correct[f] = float(rg.rectangle_matches(c[None], truth, max_angle_deg=params.max_angle_deg,
                                                    min_jaccard=params.min_jaccard).any())
        matched[f], feas[f] = 1.0, float(cand[2]["feasible"][j[0]])
        hyps = np.flatnonzero(d.objl.frame == f)
        top[f] = hyps[0] if hyps.size else -1
    return (correct, feas, matched, corners, top), (float(np.mean(agree)) if agree else float("nan"))


def _recognition(d: _Data, split, o_fold, s_fold, forests, by_key, name, params) -> dict:
    """Per object row: is the argmax class right (object_only, surfel_only, fused)."""
    H, S, C = d.objl.X.shape[0], d.surf.X.shape[0], len(d.classes)
    subset = "rgbd" if name == "main" else name
    cols_all = _subset_columns(d.feature_names, subset)
    p_o, p_s = np.zeros((H, C)), np.zeros((S, C))
    for f in range(params.n_folds):
        ro, rs = np.flatnonzero(o_fold == f), np.flatnonzero(s_fold == f)
        if ro.size:
            p_o[ro] = forests[by_key[(name, split, f, "object")]].predict(d.objl.X[ro][:, cols_all], mode=False).proba
        if rs.size:
            p_s[rs] = forests[by_key[(name, split, f, "surfel")]].predict(d.surf.X[rs][:, cols_all], mode=False).proba
    fused, surf = cascade.fuse_posteriors(p_o, p_s, d.surf.parent, params.beta)
    truth = d.objl.y
    return {"object_only": (p_o.argmax(axis=1) == truth).astype(float),
            "surfel_only": np.where(np.isnan(surf).any(axis=1), np.nan,
                                    (np.nan_to_num(surf).argmax(axis=1) == truth).astype(float)),
            "fused": (fused.argmax(axis=1) == truth).astype(float)}


def _prediction_rows(d: _Data, split, frame_fold, variant, corners, top, correct, res, params) -> list[dict]:
    _, feas, matched, _, _ = res
    rows = []
    for f in range(d.frames.shape[0]):
        h = int(top[f])
        if h < 0 or frame_fold[f] < 0 or not np.isfinite(corners[f]).all():
            continue
        truth = d.truth.get(f, np.zeros((0, 4, 2)))
        rows.append({"frame_id": str(d.frames[f]), "split": split, "fold": int(frame_fold[f]), "variant": variant,
                     "object_id": str(d.objects[d.objl.obj[h]]), "corners": [float(x) for x in corners[f].reshape(8)],
                     "n_truth": int(truth.shape[0]),
                     "correct": bool(correct[f]) if truth.shape[0] else None,
                     "matched": bool(matched[f]) if np.isfinite(matched[f]) else None,
                     "feasible": bool(feas[f]) if np.isfinite(feas[f]) else None})
    return rows


def _table(rows: list[dict], schema: pa.Schema, keys: list[str]) -> pa.Table:
    t = pa.Table.from_pylist(rows, schema=schema) if rows else schema.empty_table()
    return t.sort_by([(k, "ascending") for k in keys]) if t.num_rows else t


def load_artifact(name: str, files: dict[str, bytes], where: str = "") -> dict:
    """Decode the ``rectangle_model`` artifact: {"object", "surfel": JointForest, "meta": dict}."""
    meta = json.loads(files["rectangle_model.json"])
    out = {"meta": meta}
    for level in ("object", "surfel"):
        pre = f"{level}/"
        out[level] = jf.JointForest.from_files({k[len(pre):]: v for k, v in files.items() if k.startswith(pre)})
    return out


def _declare():
    from graspforge.stage import Dataset, Map as MapInput, Seed, Stage

    return Stage("rectangle_forest", run, per="dataset",
                 inputs={"regions": Dataset("regions"), "rectangles": Dataset("rectangles"),
                         "candidate_labels": Dataset("candidate_labels"),
                         "categories": Dataset("object_categories", optional=True),
                         "frames": Dataset("frames", optional=True),
                         "scene_predictions": Dataset("scene_predictions", optional=True),
                         "seed": Seed(), "split_seed": Seed("outer-splits"), "map": MapInput()},
                 outputs=("rectangle_predictions", "rectangle_metrics", "rectangle_comparisons",
                          "rectangle_model"),
                 params=RectangleForestParams, version=2, load=load_artifact,
                 description="cascaded surfel + object forests of grasp rectangles, fused and selective, "
                             "out of fold (METHODS G3-G5)")


STAGE = _declare()
