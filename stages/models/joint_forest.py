"""Joint classification and grasp-rectangle forest (METHODS G3, G4; papers/004), pure numpy.

A helper module (no ``STAGE``): the surfel and object forests of METHODS G4 are built from it.

Objective (METHODS G3)
----------------------
Every tree grows breadth-first to ``max_depth`` with axis-aligned splits, each node taking the
best of a random candidate set under

    I = (1 − ω)·I_y + ω·(1 − e^(−d))·I_r

- ``I_y`` (:func:`class_gain`): information gain of the class labels, in nats.
- ``I_r`` (:func:`rect_gain`): Gaussian differential-entropy gain of the standardised rectangle
  targets, ``log|Λ(X_p)| − Σ_{i∈{L,R}} (|X_i|/|X_p|) log|Λ(X_i)|``, where ``Λ`` is the sample
  covariance (``ddof = 1``, bootstrap draws as frequency weights) plus ``reg·I``. Only rows
  with a finite target enter ``I_r`` (``|X_i|`` counts finite-target draws). A child with
  fewer than 2 finite-target draws takes the parent's ``log|Λ|`` (it adds nothing to the gain);
  a parent with fewer than 2 has ``I_r = 0``.
- ``d`` is the depth of the node being split (root 0), so the rectangle term is off at the
  root (``1 − e^0 = 0``) and grows towards ``ω`` with depth.

Targets are the 6 columns (x, y, cos 2φ, sin 2φ, h, w) of the caller's rectangle parametrisation
(x, y in the region's PCA frame normalised by its extent); a row whose target holds any
non-finite value (a region without ground-truth rectangle, all NaN) counts for ``I_y``, the
class histograms and the stop rule, never for ``I_r`` or the Gaussians. :func:`fit_forest`
standardises the columns on the finite rows (mean, std floored at ``STD_FLOOR``) and all
gains and leaf Gaussians live in those units; predictions come back in the raw units.

Candidates and stop rules
-------------------------
At every splittable node: ``n_features`` distinct features (default ``ceil(sqrt(D))``) drawn
uniformly without replacement, and for each ``n_thresholds`` thresholds drawn uniformly in
``[min, max)`` of that feature over the node's in-bag rows (rounded to float32; a row goes left
iff ``float32(x) <= threshold``). A candidate leaving one side empty is invalid. A node is a
leaf when it is at ``max_depth``, holds fewer than ``min_samples_split`` draws (or a single
distinct row), or no valid candidate has a positive gain ``I``.

Vectorisation: per level, the candidate draws of all splittable nodes come in one call each;
per node, the candidate features' values are gathered along rows of ``X^T`` (the node's rows
sorted), compared against all ``K = n_features·n_thresholds`` thresholds at once, and one
matmul ``(K × rows) @ (rows × (C + 28))`` gives every candidate's left class counts and target
moments (count, ``Σ T``, upper triangle of ``Σ T Tᵀ``; the moments only where ``I_r`` counts);
the gains of all candidates of all nodes of the level are then evaluated together
(``np.linalg.slogdet`` on stacked 6 × 6 covariances). No per-sample Python loop.

Bootstrap: with ``bootstrap=True`` each tree draws ``N`` rows with replacement; a row's draw
count is its weight everywhere (class counts, moments, the ``min_samples_split`` and
``min_rect_samples`` counts are in draws).

Leaves (every node, in fact) keep the class histogram (draws per class), the number of draws,
the finite-target draw count ``n`` and the target Gaussian ``(μ, Λ)``. A node with fewer than
``min_rect_samples`` finite-target draws inherits its parent's ``(μ, Λ)`` (recursively) but
keeps its own ``n``; the root keeps its own (``μ = 0, Λ = I`` without any finite target: its
``n = 0`` gives it no weight).

Prediction (METHODS G4)
-----------------------
- class posterior: the mean over trees of the leaf's normalised class histogram;
- ``rect_mean``: ``Σ_t n_t μ_t / Σ_t n_t`` over the trees' leaves;
- ``rect_mode``: the mode of ``Σ_t n_t N(μ_t, Λ_t)``: the fixed-point (Gaussian mean-shift)
  iteration ``x ← (Σ_t r_t P_t)^{-1} Σ_t r_t P_t μ_t`` with ``P_t = Λ_t^{-1}``,
  ``r_t ∝ n_t N(x; μ_t, Λ_t)``, started from every component mean with ``n_t > 0``; each start
  stops after ``MODE_MAX_ITER`` steps or when it moves less than ``MODE_TOL`` (standardised
  units), a moving start that comes within ``MODE_MERGE`` of an earlier moving start of the
  same row is dropped (both head for the same mode), and the end point of highest mixture
  density is kept (first on ties);
- ``rect_count``: ``Σ_t n_t``. Rows with ``Σ_t n_t = 0`` get NaN rectangles.

The (cos 2φ, sin 2φ) pair of an averaged rectangle is not renormalised: the caller takes
``φ = atan2(sin 2φ, cos 2φ) / 2``.

Both rectangles are computed in the standardised units and mapped back (``x·std + mean``; the
mode of a mixture is equivariant under that affine map).

Determinism
-----------
Tree ``t`` draws from ``graspforge.seeds.rng(seed, "joint_forest", t)`` only (bootstrap, then
per level the candidate features and thresholds of the splittable nodes in node order), so a
forest is the same whether its trees are fitted in one process or spread over workers through
``map``. :meth:`JointForest.files` writes an npz of plain arrays (fixed zip dates) and a JSON
with sorted keys and the npz's sha256: the same forest gives the same bytes. Nothing is pickled.
A row's prediction does not depend on the other rows of the call.
"""
from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field

import numpy as np

from graspforge import seeds as seeding
from graspforge.hashing import sha256_hex
from graspforge.stages.common.errors import BadInput
from graspforge.stages.models.forest_arrays import npz_bytes, read_npz

__all__ = [
    "MODE_MAX_ITER",
    "MODE_MERGE",
    "MODE_TOL",
    "N_TARGETS",
    "SCHEMA_VERSION",
    "STD_FLOOR",
    "JointForest",
    "JointForestParams",
    "JointPrediction",
    "class_gain",
    "fit_forest",
    "fit_tree",
    "mixture_mode",
    "rect_gain",
]

#: Width of a rectangle target (x, y, cos 2φ, sin 2φ, h, w).
N_TARGETS = 6
#: Floor of the per-column target std used to standardise.
STD_FLOOR = 1e-9
#: Fixed-point steps of the mixture-mode search, at most, per start.
MODE_MAX_ITER = 100
#: A start stops once its step moves less than this (max abs, standardised units).
MODE_TOL = 1e-5
#: A moving start this close (max abs, standardised units) to an earlier moving start of its
#: row is dropped: both are on their way to the same mode.
MODE_MERGE = 1e-2
#: Version of the layout made by :meth:`JointForest.files`.
SCHEMA_VERSION = "graspforge.joint_forest/1"
_NPZ, _JSON = "joint_forest.npz", "joint_forest.json"
_TRI = np.triu_indices(N_TARGETS)                     # 21 upper-triangle entries of T Tᵀ
_N_MOM = 1 + N_TARGETS + _TRI[0].size                 # m, Σ T, Σ T Tᵀ (upper): 28 columns
#: (row, tree) pairs per chunk of the traversal / rows per chunk of the mode search.
_PAIRS_PER_CHUNK = 1 << 16
_MODE_ROWS = 128


def _is_int(v) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, bool)


@dataclass(frozen=True)
class JointForestParams:
    """Parameters of the joint forest (METHODS G3; paper: 50 trees, depth 6, ω = 0.6).

    Attributes
    ----------
    n_trees : int
        Trees in the forest (≥ 1).
    max_depth : int
        Depth of the deepest split plus one: nodes at this depth are leaves (≥ 1).
    min_samples_split : int
        A node with fewer draws is a leaf (≥ 2).
    n_features : int or None
        Candidate features per node; ``None``: ``ceil(sqrt(D))``; clipped to ``D``.
    n_thresholds : int
        Candidate thresholds per candidate feature, uniform in the node's ``[min, max)``.
    omega : float
        ``ω`` in [0, 1]: weight of the rectangle term. ``ω = 1`` grows no tree at all: the
        objective is ``ω·(1 − e^0)·I_r = 0`` at the root (depth 0).
    reg : float
        ``Λ + reg·I`` (> 0, standardised units).
    bootstrap : bool
        Each tree on a bootstrap resample of the rows (else on all rows once).
    min_rect_samples : int
        A node with fewer finite-target draws inherits its parent's Gaussian (≥ 1).
    """

    n_trees: int = 50
    max_depth: int = 6
    min_samples_split: int = 2
    n_features: int | None = None
    n_thresholds: int = 8
    omega: float = 0.6
    reg: float = 1e-3
    bootstrap: bool = True
    min_rect_samples: int = 2

    def __post_init__(self):
        for name, low in (("n_trees", 1), ("max_depth", 1), ("min_samples_split", 2),
                          ("n_thresholds", 1), ("min_rect_samples", 1)):
            v = getattr(self, name)
            if not _is_int(v) or v < low:
                raise ValueError(f"JointForestParams.{name} must be an integer >= {low}, got {v!r}")
        nf = self.n_features
        if nf is not None and (not _is_int(nf) or nf < 1):
            raise ValueError(f"JointForestParams.n_features must be None or an integer >= 1, "
                             f"got {nf!r}")
        for name in ("omega", "reg"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)) \
                    or not math.isfinite(v):
                raise ValueError(f"JointForestParams.{name} must be a finite number, got {v!r}")
        if not 0.0 <= self.omega <= 1.0:
            raise ValueError(f"JointForestParams.omega must lie in [0, 1], got {self.omega!r}")
        if not self.reg > 0.0:
            raise ValueError(f"JointForestParams.reg must be > 0 (it keeps log|Λ| finite), "
                             f"got {self.reg!r}")
        if not isinstance(self.bootstrap, (bool, np.bool_)):
            raise ValueError(f"JointForestParams.bootstrap must be a bool, got {self.bootstrap!r}")

    def to_json(self) -> dict:
        return asdict(self)

    @classmethod
    def from_json(cls, d: Mapping) -> JointForestParams:
        return cls(**dict(d))


# --- gains ----------------------------------------------------------------------------------


def _entropy(counts: np.ndarray) -> np.ndarray:
    """Shannon entropy (nats) of class counts ``(..., C)``; 0 for an empty set."""
    n = counts.sum(axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        p = counts / n[..., None]
        plogp = np.where(counts > 0, p * np.log(np.where(counts > 0, p, 1.0)), 0.0)
    return -plogp.sum(axis=-1)


def _class_gain(parent: np.ndarray, left: np.ndarray) -> np.ndarray:
    """``I_y`` for parent counts ``(..., C)`` broadcast against left counts ``(..., K, C)``."""
    right = parent[..., None, :] - left
    n_p = parent.sum(axis=-1)[..., None]
    with np.errstate(divide="ignore", invalid="ignore"):
        wl = left.sum(axis=-1) / n_p
        wr = right.sum(axis=-1) / n_p
    return _entropy(parent)[..., None] - wl * _entropy(left) - wr * _entropy(right)


def class_gain(y_parent_counts, y_left_counts):
    """Information gain ``I_y`` (nats) of splitting a node into left and right.

    ``H(p) − (n_L/n_p) H(L) − (n_R/n_p) H(R)`` with ``H`` the Shannon entropy of the class
    frequencies and the right counts ``parent − left``.

    Parameters
    ----------
    y_parent_counts : (C,) array of non-negative counts (may be weighted)
    y_left_counts : (C,) or (K, C) array
        Counts of the left child of one or of ``K`` candidate splits (``<= parent``).

    Returns
    -------
    float, or float64 (K,)
        0 when the parent is empty.
    """
    p = np.asarray(y_parent_counts, dtype=np.float64)
    left = np.asarray(y_left_counts, dtype=np.float64)
    if p.ndim != 1 or left.ndim not in (1, 2) or left.shape[-1] != p.shape[0]:
        raise ValueError(f"class_gain: parent counts (C,) and left counts (C,) or (K, C), got "
                         f"{p.shape} and {left.shape}")
    if (p < 0).any() or (left < 0).any() or (left > p).any():
        raise ValueError("class_gain: counts must be non-negative with left <= parent")
    g = _class_gain(p, left.reshape(-1, p.shape[0]))
    g = np.where(p.sum() > 0, g, 0.0)
    return float(g[0]) if left.ndim == 1 else g


def _moment_columns(T: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Per-row moment columns ``[w, w·T, w·T_i T_j (i <= j)]`` ``(n, 28)``; non-finite rows 0."""
    fin = np.isfinite(T).all(axis=1)
    Tz = np.where(fin[:, None], T, 0.0)
    wf = np.where(fin, w, 0.0)
    out = np.empty((T.shape[0], _N_MOM), dtype=np.float64)
    out[:, 0] = wf
    out[:, 1:1 + N_TARGETS] = wf[:, None] * Tz
    out[:, 1 + N_TARGETS:] = wf[:, None] * Tz[:, _TRI[0]] * Tz[:, _TRI[1]]
    return out


def _gaussian(mom: np.ndarray, reg: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(m, μ, Λ)`` from moment columns ``(..., 28)``: ``Λ`` the ``ddof=1`` covariance + reg·I.

    ``μ`` is NaN where ``m = 0``; the covariance part is NaN where ``m < 2``.
    """
    m = mom[..., 0]
    S = mom[..., 1:1 + N_TARGETS]
    Q = np.zeros(mom.shape[:-1] + (N_TARGETS, N_TARGETS))
    Q[..., _TRI[0], _TRI[1]] = mom[..., 1 + N_TARGETS:]
    Q[..., _TRI[1], _TRI[0]] = mom[..., 1 + N_TARGETS:]
    with np.errstate(divide="ignore", invalid="ignore"):
        mu = S / m[..., None]
        cov = (Q - S[..., :, None] * mu[..., None, :]) / (m - 1.0)[..., None, None]
    cov = np.where((m >= 2)[..., None, None], cov, np.nan)
    cov = cov + reg * np.eye(N_TARGETS)
    return m, mu, cov


def _logdet(mom: np.ndarray, reg: float) -> np.ndarray:
    """``log|Λ|`` from moment columns ``(..., 28)``; NaN where fewer than 2 draws."""
    m, _, cov = _gaussian(mom, reg)
    ok = m >= 2
    safe = np.where(ok[..., None, None], cov, np.eye(N_TARGETS))
    _, ld = np.linalg.slogdet(safe)
    return np.where(ok, ld, np.nan)


def _rect_gain(parent: np.ndarray, left: np.ndarray, reg: float) -> np.ndarray:
    """``I_r`` from parent moments ``(..., 28)`` and left moments ``(..., K, 28)``."""
    right = parent[..., None, :] - left
    m_p = parent[..., 0]
    ld_p = _logdet(parent, reg)
    ld_pk = ld_p[..., None]
    ld_l = _logdet(left, reg)
    ld_r = _logdet(right, reg)
    ld_l = np.where(left[..., 0] >= 2, ld_l, ld_pk)      # a child with < 2 draws: parent's
    ld_r = np.where(right[..., 0] >= 2, ld_r, ld_pk)
    with np.errstate(divide="ignore", invalid="ignore"):
        g = ld_pk - (left[..., 0] * ld_l + right[..., 0] * ld_r) / m_p[..., None]
    return np.where((m_p >= 2)[..., None], g, 0.0)


def rect_gain(T, left_mask, reg, *, weights=None):
    """Gaussian differential-entropy gain ``I_r`` of splitting rows ``T`` by ``left_mask``.

    ``I_r = log|Λ_p| − Σ_{i∈{L,R}} (m_i/m_p) log|Λ_i|`` over the rows with a finite target,
    ``Λ`` the sample covariance (``ddof = 1``; with ``weights``, frequency weights as in
    ``np.cov(fweights=...)``) plus ``reg·I``, ``m`` the (weighted) row counts. A child with
    fewer than 2 finite rows takes ``log|Λ_p|``; a parent with fewer than 2 gives 0.

    Parameters
    ----------
    T : float (n, 6)
        Targets (standardised units in the forest); rows with any non-finite value are left out.
    left_mask : bool (n,) or (K, n)
        Rows going left, for one or ``K`` candidate splits.
    reg : float
        Ridge added to every covariance (> 0).
    weights : int or float (n,), optional
        Row multiplicities (bootstrap draws); default 1.

    Returns
    -------
    float, or float64 (K,)
    """
    T = np.asarray(T, dtype=np.float64)
    mask = np.asarray(left_mask, dtype=bool)
    if T.ndim != 2 or T.shape[1] != N_TARGETS:
        raise ValueError(f"rect_gain: T must be (n, {N_TARGETS}), got {T.shape}")
    if mask.shape[-1:] != (T.shape[0],) or mask.ndim not in (1, 2):
        raise ValueError(f"rect_gain: left_mask must be ({T.shape[0]},) or (K, {T.shape[0]}), "
                         f"got {mask.shape}")
    if not reg > 0:
        raise ValueError("rect_gain: reg must be > 0")
    w = np.ones(T.shape[0]) if weights is None else np.asarray(weights, dtype=np.float64)
    if w.shape != (T.shape[0],) or (w < 0).any():
        raise ValueError("rect_gain: weights must be non-negative, one per row")
    mom = _moment_columns(T, w)
    left = mask.reshape(-1, T.shape[0]).astype(np.float64) @ mom
    g = _rect_gain(mom.sum(axis=0), left, float(reg))
    return float(g[0]) if mask.ndim == 1 else g


# --- input checks ---------------------------------------------------------------------------


def _check_inputs(X, y, T, n_classes):
    if not _is_int(n_classes) or n_classes < 1:
        raise ValueError(f"n_classes must be an integer >= 1, got {n_classes!r}")
    X = np.asarray(X)
    if X.ndim != 2 or X.shape[0] < 1 or X.shape[1] < 1:
        raise BadInput(f"X must be 2-D (rows, features) and non-empty, got shape {X.shape}")
    x32 = np.ascontiguousarray(X, dtype=np.float32)
    if not np.isfinite(x32).all():
        raise BadInput("X holds NaN or infinite values (or values beyond float32)")
    n = x32.shape[0]
    y = np.asarray(y)
    if y.shape != (n,):
        raise BadInput(f"y has shape {y.shape}, expected ({n},)")
    if y.dtype.kind not in "iub":
        if y.dtype.kind != "f" or not np.all(np.isfinite(y) & (y == np.round(y))):
            raise BadInput("y must hold integer class labels")
    y = y.astype(np.int64)
    if y.min() < 0 or y.max() >= n_classes:
        raise BadInput(f"y must hold labels in [0, {n_classes}), got [{y.min()}, {y.max()}]")
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (n, N_TARGETS):
        raise BadInput(f"T has shape {T.shape}, expected ({n}, {N_TARGETS})")
    return x32, y, np.ascontiguousarray(T)


# --- one tree -------------------------------------------------------------------------------


def fit_tree(X, y, T, *, n_classes: int, params: JointForestParams, seed: int,
             tree: int) -> dict[str, np.ndarray]:
    """Fit tree ``tree`` of a joint forest (the unit of work :func:`fit_forest` fans out).

    Its generator is ``graspforge.seeds.rng(seed, "joint_forest", tree)``: the bootstrap, then
    per level the candidate features and thresholds of the splittable nodes.

    Parameters
    ----------
    X : (N, D) array, cast to float32, finite
    y : int (N,)
        Class labels in ``[0, n_classes)``.
    T : float64 (N, 6)
        Rectangle targets in the units the gains are computed in (:func:`fit_forest` passes
        them standardised); rows with a non-finite value have no target.
    n_classes : int
    params : JointForestParams
    seed : int
        Non-negative forest seed.
    tree : int
        Index of the tree (non-negative).

    Returns
    -------
    dict of str -> ndarray, ``M`` nodes in breadth-first order (node 0 the root):
        ``feature`` int32 (M,) split feature (0 at leaves); ``threshold`` float32 (M,) (left iff
        ``float32(x) <= threshold``; 0 at leaves); ``left``, ``right`` int32 (M,) child ids (a
        leaf points to itself); ``depth`` int32 (M,); ``n_samples`` int64 (M,) draws;
        ``class_counts`` int64 (M, C) draws per class; ``rect_count`` int64 (M,) finite-target
        draws; ``rect_mean`` float64 (M, 6) and ``rect_cov`` float64 (M, 6, 6) the node's
        Gaussian (``Λ`` including ``reg·I``; inherited below ``min_rect_samples``).
    """
    if not isinstance(params, JointForestParams):
        raise ValueError("params must be a JointForestParams")
    seeding.check_seed(seed)
    if not _is_int(tree) or tree < 0:
        raise ValueError(f"tree must be a non-negative integer, got {tree!r}")
    x32, y, T = _check_inputs(X, y, T, n_classes)
    return _fit_tree(np.ascontiguousarray(x32.T), y, T, int(n_classes), params, int(seed),
                     int(tree))


def _fit_tree(xT: np.ndarray, y: np.ndarray, T: np.ndarray, C: int,
              params: JointForestParams, seed: int, tree: int) -> dict[str, np.ndarray]:
    """:func:`fit_tree` on the transposed features ``xT`` float32 (D, N), C-contiguous."""
    rng = seeding.rng(seed, "joint_forest", tree)
    D, n = xT.shape
    if params.bootstrap:
        counts = np.bincount(rng.integers(0, n, size=n), minlength=n)
    else:
        counts = np.ones(n, dtype=np.int64)
    rows = np.flatnonzero(counts)
    w = counts[rows].astype(np.float64)
    # Per-row statistics whose segment sums give a node's class counts and target moments.
    Z = np.zeros((rows.size, C + _N_MOM))
    Z[np.arange(rows.size), y[rows]] = w
    Z[:, C:] = _moment_columns(T[rows], w)
    k = min(D, params.n_features if params.n_features is not None else math.ceil(math.sqrt(D)))
    nt = params.n_thresholds
    K = k * nt
    omega = float(params.omega)

    feature, threshold, left, right, depth, stats, parent = [], [], [], [], [], [], []
    nid = np.zeros(rows.size, dtype=np.intp)         # node of each active row, within its level
    level_ids = np.array([0])                         # global ids of the level's nodes
    level_parent = np.array([-1])
    next_id = 1
    for d in range(params.max_depth + 1):
        nl = level_ids.size
        starts = np.searchsorted(nid, np.arange(nl))  # rows are sorted by node, none empty
        st = np.add.reduceat(Z, starts, axis=0)       # (nl, C + 28)
        stats.append(st)
        depth.append(np.full(nl, d))
        parent.append(level_parent)
        lv_feat = np.zeros(nl, dtype=np.int32)
        lv_thr = np.zeros(nl, dtype=np.float32)
        lv_left = level_ids.astype(np.int64).copy()
        lv_right = level_ids.astype(np.int64).copy()
        distinct = np.diff(np.r_[starts, rows.size])
        can = (st[:, :C].sum(axis=1) >= params.min_samples_split) & (distinct >= 2)
        if d == params.max_depth:
            can[:] = False
        cj = np.flatnonzero(can)
        split_nodes = np.zeros(0, dtype=np.intp)
        if cj.size:
            ns = cj.size
            feats = np.argsort(rng.random((ns, D)), axis=1, kind="stable")[:, :k]   # (ns, k)
            u = rng.random((ns, k, nt))
            pos = np.full(nl, -1, dtype=np.intp)
            pos[cj] = np.arange(ns)
            sel = can[nid]
            sid = pos[nid[sel]]                                          # sorted
            srows = rows[sel]
            Zs = Z[sel]
            s_starts = np.searchsorted(sid, np.arange(ns))
            s_ends = np.r_[s_starts[1:], sid.size]
            wr = omega * (1.0 - math.exp(-d))
            ncol = C + _N_MOM if wr > 0.0 else C          # moments only where I_r counts
            thr = np.empty((ns, k, nt), dtype=np.float32)
            lsum = np.empty((ns, K, ncol))
            go_left = []
            for j in range(ns):                           # per node: gather, thresholds, matmul
                a, b = s_starts[j], s_ends[j]
                # (k, m) values of the node's rows (sorted) along k rows of X^T: cache-friendly
                g = xT[feats[j][:, None], srows[None, a:b]]
                lo = g.min(axis=1).astype(np.float64)
                hi = g.max(axis=1).astype(np.float64)
                thr[j] = lo[:, None] + u[j] * (hi - lo)[:, None]
                gl = (g[:, None, :] <= thr[j][:, :, None]).reshape(K, b - a)
                go_left.append(gl)
                lsum[j] = gl.astype(np.float64) @ Zs[a:b, :ncol]
            par = st[cj]
            n_left = lsum[..., :C].sum(axis=-1)
            n_right = par[:, :C].sum(axis=-1)[:, None] - n_left
            gain = (1.0 - omega) * _class_gain(par[:, :C], lsum[..., :C]) if omega < 1.0 \
                else np.zeros((ns, K))
            if wr > 0.0:
                gain = gain + wr * _rect_gain(par[:, C:], lsum[..., C:], float(params.reg))
            gain = np.where((n_left > 0) & (n_right > 0) & np.isfinite(gain), gain, -np.inf)
            best = np.argmax(gain, axis=1)
            ok = gain[np.arange(ns), best] > 0.0
            split_nodes = cj[ok]
            if split_nodes.size:
                bj = best[ok]
                lv_feat[split_nodes] = feats[ok, bj // nt]
                lv_thr[split_nodes] = thr[ok, bj // nt, bj % nt]
                kids = next_id + 2 * np.arange(split_nodes.size)
                lv_left[split_nodes] = kids
                lv_right[split_nodes] = kids + 1
                next_id += 2 * split_nodes.size
                # rows of the split nodes go to their children (within-level ids 2r, 2r + 1)
                rank = np.full(ns, -1, dtype=np.intp)
                rank[np.flatnonzero(ok)] = np.arange(split_nodes.size)
                rr = rank[sid]
                keep = rr >= 0
                lm = np.concatenate([go_left[j][best[j]] for j in np.flatnonzero(ok)])
                new_nid = 2 * rr[keep] + (~lm)
                order = np.argsort(new_nid, kind="stable")
                rows = srows[keep][order]
                Z = Zs[keep][order]
                nid = new_nid[order]
                new_ids = np.empty(2 * split_nodes.size, dtype=np.int64)
                new_ids[0::2], new_ids[1::2] = kids, kids + 1
                new_parent = np.repeat(level_ids[split_nodes], 2)
        feature.append(lv_feat)
        threshold.append(lv_thr)
        left.append(lv_left)
        right.append(lv_right)
        if split_nodes.size == 0:
            break
        level_ids, level_parent = new_ids, new_parent

    stats = np.concatenate(stats)
    parent = np.concatenate(parent)
    depth = np.concatenate(depth).astype(np.int32)
    m, mu, cov = _gaussian(stats[:, C:], float(params.reg))
    own = np.flatnonzero(m == 1)
    cov[own] = float(params.reg) * np.eye(N_TARGETS)                # one draw: Λ = reg·I
    if m[0] == 0:
        mu[0], cov[0] = 0.0, np.eye(N_TARGETS)
    for d in range(1, int(depth.max()) + 1):                       # parents before children
        inh = np.flatnonzero((depth == d) & (m < params.min_rect_samples))
        mu[inh] = mu[parent[inh]]
        cov[inh] = cov[parent[inh]]
    return {
        "feature": np.concatenate(feature).astype(np.int32),
        "threshold": np.concatenate(threshold).astype(np.float32),
        "left": np.concatenate(left).astype(np.int32),
        "right": np.concatenate(right).astype(np.int32),
        "depth": depth,
        "n_samples": np.rint(stats[:, :C].sum(axis=1)).astype(np.int64),
        "class_counts": np.rint(stats[:, :C]).astype(np.int64),
        "rect_count": np.rint(m).astype(np.int64),
        "rect_mean": np.ascontiguousarray(mu),
        "rect_cov": np.ascontiguousarray(cov),
    }


# --- the forest -----------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class JointPrediction:
    """What :meth:`JointForest.predict` returns for ``N`` rows.

    Attributes
    ----------
    proba : float64 (N, C)
        Class posterior: the mean over trees of the leaves' normalised class histograms.
    rect_mean : float64 (N, 6)
        Leaf-count-weighted mean of the trees' leaf Gaussians, raw target units (NaN where
        ``rect_count == 0``).
    rect_mode : float64 (N, 6)
        Mode of the leaf-count-weighted mixture of the trees' leaf Gaussians, raw units.
    rect_count : int64 (N,)
        Summed finite-target draw counts ``Σ_t n_t`` of the leaves reached.
    """

    proba: np.ndarray
    rect_mean: np.ndarray
    rect_mode: np.ndarray
    rect_count: np.ndarray


_TREE_KEYS = ("feature", "threshold", "left", "right", "depth", "n_samples", "class_counts",
              "rect_count", "rect_mean", "rect_cov")
_DTYPES = {"feature": np.int32, "threshold": np.float32, "left": np.int32, "right": np.int32,
           "depth": np.int32, "n_samples": np.int64, "class_counts": np.int64,
           "rect_count": np.int64, "rect_mean": np.float64, "rect_cov": np.float64,
           "roots": np.int32, "target_mean": np.float64, "target_std": np.float64}


@dataclass(frozen=True, eq=False)
class JointForest:
    """A fitted joint forest: all trees' nodes as flat arrays (tree ``t`` from ``roots[t]``).

    ``left``/``right`` are global node ids, a leaf pointing to itself; ``rect_mean`` and
    ``rect_cov`` are in standardised target units (``target_mean``/``target_std`` map them
    back). See :func:`fit_tree` for the per-node arrays.
    """

    arrays: dict
    params: JointForestParams
    seed: int
    n_classes: int
    n_features: int
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self):
        a = self.arrays
        missing = [k for k in _DTYPES if k not in a]
        if missing:
            raise ValueError(f"joint forest: missing arrays {missing}")
        M = a["feature"].shape[0]
        shapes = {"threshold": (M,), "left": (M,), "right": (M,), "depth": (M,),
                  "n_samples": (M,), "class_counts": (M, self.n_classes), "rect_count": (M,),
                  "rect_mean": (M, N_TARGETS), "rect_cov": (M, N_TARGETS, N_TARGETS),
                  "target_mean": (N_TARGETS,), "target_std": (N_TARGETS,)}
        for k, dt in _DTYPES.items():
            if a[k].dtype != dt:
                raise ValueError(f"joint forest: {k} is {a[k].dtype}, expected {np.dtype(dt)}")
            if k in shapes and a[k].shape != shapes[k]:
                raise ValueError(f"joint forest: {k} has shape {a[k].shape}, expected {shapes[k]}")
        if a["roots"].ndim != 1 or a["roots"].size < 1:
            raise ValueError("joint forest: roots must be a non-empty 1-D array")
        for k in ("left", "right", "roots"):
            if a[k].size and (a[k].min() < 0 or a[k].max() >= M):
                raise ValueError(f"joint forest: {k} points outside the {M} nodes")
        if M and (a["feature"].min() < 0 or a["feature"].max() >= self.n_features):
            raise ValueError("joint forest: a split feature is outside the input width")
        if (a["n_samples"] < 1).any():
            raise ValueError("joint forest: a node without samples")

    @property
    def n_trees(self) -> int:
        return int(self.arrays["roots"].shape[0])

    @property
    def n_nodes(self) -> int:
        return int(self.arrays["feature"].shape[0])

    @property
    def max_depth(self) -> int:
        return int(self.arrays["depth"].max())

    def first_trees(self, k: int) -> "JointForest":
        """The forest of its first ``k`` trees (the number-of-trees sweep without refitting)."""
        k = int(k)
        if not 1 <= k <= self.n_trees:
            raise ValueError(f"first_trees: k must lie in [1, {self.n_trees}], got {k}")
        if k == self.n_trees:
            return self
        a = self.arrays
        stop = int(a["roots"][k])
        arrays = {n: (v[:k] if n == "roots" else v if n in ("target_mean", "target_std") else v[:stop])
                  for n, v in a.items()}
        return JointForest(arrays=arrays, params=self.params, seed=self.seed, n_classes=self.n_classes,
                           n_features=self.n_features)

    # derived tables, built once per object
    def _tables(self):
        c = self._cache.get("t")
        if c is None:
            a = self.arrays
            children = np.empty(2 * self.n_nodes, dtype=np.intp)
            children[0::2] = a["left"]
            children[1::2] = a["right"]
            hist = a["class_counts"] / a["n_samples"][:, None].astype(np.float64)
            prec = np.linalg.inv(a["rect_cov"])
            prec = 0.5 * (prec + np.swapaxes(prec, 1, 2))
            _, ld = np.linalg.slogdet(a["rect_cov"])
            pmu = np.einsum("mjk,mk->mj", prec, a["rect_mean"])
            mupmu = np.einsum("mj,mj->m", a["rect_mean"], pmu)
            c = (a["feature"].astype(np.intp), a["threshold"], children, hist, prec, ld, pmu, mupmu)
            self._cache["t"] = c
        return c

    def apply(self, X) -> np.ndarray:
        """Global leaf id of every (row, tree): int (N, T), ``X`` (N, D) cast to float32."""
        x32 = _as_x32(X, self.n_features)
        feature, thr, children = self._tables()[:3]
        roots = self.arrays["roots"].astype(np.intp)
        n, f = x32.shape
        t = roots.size
        out = np.empty((n, t), dtype=np.intp)
        xflat = x32.reshape(-1)
        rows = max(1, _PAIRS_PER_CHUNK // t)
        for s in range(0, n, rows):
            nc = min(rows, n - s)
            node = np.broadcast_to(roots, (nc, t)).copy()
            base = (np.arange(s, s + nc, dtype=np.intp) * f)[:, None]
            for _ in range(self.max_depth):
                xv = xflat[feature[node] + base]
                go = xv > thr[node]                                       # True: right
                node = children[2 * node + go]
            out[s:s + nc] = node
        return out

    def predict(self, X, *, mode: bool = True) -> JointPrediction:
        """Class posterior and rectangle (mean and mixture mode) of every row.

        Parameters
        ----------
        X : (N, D) array
            Cast to float32; must be finite.
        mode : bool
            Search the mixture mode (most of the time of a call); ``False`` leaves
            ``rect_mode`` NaN.

        Returns
        -------
        JointPrediction
        """
        leaves = self.apply(X)
        _, _, _, hist, prec, ld, pmu, mupmu = self._tables()
        a = self.arrays
        n = leaves.shape[0]
        proba = np.empty((n, self.n_classes))
        mean = np.empty((n, N_TARGETS))
        out = np.full((n, N_TARGETS), np.nan)
        count = np.empty(n, dtype=np.int64)
        for s in range(0, n, _MODE_ROWS):                               # rows in chunks
            lf = leaves[s:s + _MODE_ROWS]
            proba[s:s + _MODE_ROWS] = hist[lf].mean(axis=1)
            cnt = a["rect_count"][lf]                                    # (n, T)
            count[s:s + _MODE_ROWS] = cnt.sum(axis=1)
            wt = cnt.astype(np.float64)
            mu = a["rect_mean"][lf]                                      # (n, T, 6)
            with np.errstate(invalid="ignore", divide="ignore"):
                mean[s:s + _MODE_ROWS] = (wt[:, :, None] * mu).sum(axis=1) / wt.sum(axis=1)[:, None]
            if mode:
                out[s:s + _MODE_ROWS] = _mode_search(wt, mu, prec[lf], ld[lf], pmu[lf], mupmu[lf])
        sd, m0 = a["target_std"], a["target_mean"]
        return JointPrediction(proba=proba, rect_mean=mean * sd + m0, rect_mode=out * sd + m0,
                               rect_count=count)

    # --- files ------------------------------------------------------------------------------

    def files(self) -> dict[str, bytes]:
        """``joint_forest.npz`` (plain arrays) and ``joint_forest.json`` (schema, params, seed,
        sizes, the npz's sha256), in write order (the JSON last). Same forest, same bytes."""
        arrs = {k: self.arrays[k] for k in _DTYPES}
        arrs["n_features"] = np.int64(self.n_features)
        arrs["n_classes"] = np.int64(self.n_classes)
        npz = npz_bytes(arrs)
        meta = {"schema_version": SCHEMA_VERSION, "params": self.params.to_json(),
                "seed": int(self.seed), "n_classes": int(self.n_classes),
                "n_features": int(self.n_features), "n_trees": self.n_trees,
                "n_nodes": self.n_nodes, "max_depth": self.max_depth,
                "files": {_NPZ: sha256_hex(npz)}}
        return {_NPZ: npz, _JSON: (json.dumps(meta, indent=2, sort_keys=True) + "\n").encode()}

    @classmethod
    def from_files(cls, files: Mapping[str, bytes]) -> JointForest:
        """Decode :meth:`files` (no pickle), checking the schema version and the checksum.

        Raises
        ------
        ValueError
            A file missing, an unknown schema, a checksum mismatch or malformed arrays.
        """
        missing = [n for n in (_NPZ, _JSON) if n not in files]
        if missing:
            raise ValueError(f"joint forest: missing {', '.join(missing)}")
        meta = json.loads(files[_JSON])
        if meta.get("schema_version") != SCHEMA_VERSION:
            raise ValueError(f"joint forest: schema {meta.get('schema_version')!r}, this code "
                             f"reads {SCHEMA_VERSION!r}")
        got = sha256_hex(files[_NPZ])
        if got != meta["files"][_NPZ]:
            raise ValueError(f"joint forest: {_NPZ} sha256 {got} does not match "
                             f"{meta['files'][_NPZ]} in {_JSON}; the file is corrupted or replaced")
        raw = read_npz(files[_NPZ])
        arrays = {k: raw[k] for k in _DTYPES if k in raw}
        return cls(arrays=arrays, params=JointForestParams.from_json(meta["params"]),
                   seed=int(meta["seed"]), n_classes=int(raw["n_classes"]),
                   n_features=int(raw["n_features"]))


def _as_x32(X, n_features: int) -> np.ndarray:
    X = np.asarray(X)
    if X.ndim != 2 or X.shape[1] != n_features:
        raise BadInput(f"X must be (rows, {n_features}), got shape {X.shape}")
    x32 = np.ascontiguousarray(X, dtype=np.float32)
    if not np.isfinite(x32).all():
        raise BadInput("X holds NaN or infinite values (or values beyond float32)")
    return x32


# --- mixture mode ---------------------------------------------------------------------------


def _mode_search(w, mu, prec, ld, pmu, mupmu) -> np.ndarray:
    """Mode of ``Σ_t w_t N(μ_t, Λ_t)`` per row (see the module docstring).

    Shapes: ``w`` (N, T) weights, ``mu`` (N, T, 6), ``prec`` (N, T, 6, 6) = Λ⁻¹, ``ld`` (N, T)
    = log|Λ|, ``pmu`` (N, T, 6) = Λ⁻¹μ, ``mupmu`` (N, T) = μᵀΛ⁻¹μ. Returns (N, 6), NaN for a
    row without positive weight.
    """
    n, t, q = mu.shape
    row_live = (w > 0).any(axis=1)
    with np.errstate(divide="ignore"):
        # a row without weight is computed with equal weights (kept finite), its result NaN
        logw = np.where(row_live[:, None], np.log(w), 0.0) - 0.5 * ld    # (N, T)
    pcat = np.ascontiguousarray(prec.transpose(0, 2, 1, 3).reshape(n, q, t * q))
    pflat = prec.reshape(n, t, q * q)
    pmu_t = np.ascontiguousarray(pmu.transpose(0, 2, 1))                 # (N, 6, T)

    def log_terms(x, i):                                                 # (n_i, S, T)
        xp = np.matmul(x, pcat[i]).reshape(x.shape[0], -1, t, q)
        quad = np.einsum("nstk,nsk->nst", xp, x) - 2.0 * np.matmul(x, pmu_t[i]) \
            + mupmu[i][:, None, :]
        return logw[i][:, None, :] - 0.5 * quad

    x = mu.copy()                                                        # starts (N, S=T, 6)
    live = w > 0                                                         # (N, S) candidates
    done = ~live
    tri = np.tri(t, t, -1, dtype=bool)                                   # u < s
    for _ in range(MODE_MAX_ITER):
        act = ~done
        cnt = act.sum(axis=1)
        if not cnt.any():
            break
        # Rows go in buckets by their own number of moving starts (padded to a power of two),
        # the moving starts packed first: a row's arithmetic never depends on other rows.
        size = np.minimum(1 << np.ceil(np.log2(np.maximum(cnt, 1))).astype(np.int64), t)
        for sz in np.unique(size[cnt > 0]):
            i = np.flatnonzero((cnt > 0) & (size == sz))
            idx = np.argsort(~act[i], axis=1, kind="stable")[:, :sz]    # (n_i, sz)
            val = np.take_along_axis(act[i], idx, axis=1)
            xi = x[i[:, None], idx]
            lt = log_terms(xi, i)
            r = np.exp(lt - lt.max(axis=2, keepdims=True))
            A = np.matmul(r, pflat[i]).reshape(i.size, sz, q, q)
            b = np.matmul(r, pmu[i])
            xn = np.linalg.solve(A, b[..., None])[..., 0]
            step = np.abs(xn - xi).max(axis=2)
            upd = val & np.isfinite(step)
            xn = np.where(upd[..., None], xn, xi)
            still = upd & (step >= MODE_TOL)
            # a moving start within MODE_MERGE of an earlier moving one of its row is dropped
            near = np.abs(xn[:, :, None, :] - xn[:, None, :, :]).max(axis=3) < MODE_MERGE
            dup = still & (near & tri[:sz, :sz] & still[:, None, :]).any(axis=2)
            x[i[:, None], idx] = xn
            done[i[:, None], idx] = ~still | dup
            live[i[:, None], idx] &= ~dup
    lt = log_terms(x, slice(None))
    top = lt.max(axis=2, keepdims=True)
    with np.errstate(invalid="ignore"):
        dens = (top[..., 0] + np.log(np.exp(lt - top).sum(axis=2)))
    dens = np.where(live, dens, -np.inf)
    best = np.argmax(dens, axis=1)
    out = x[np.arange(n), best]
    out[~row_live] = np.nan
    return out


def mixture_mode(weights, means, covs) -> np.ndarray:
    """Mode of the Gaussian mixture ``Σ_t w_t N(μ_t, Λ_t)`` of each row (the search of
    :meth:`JointForest.predict`'s ``rect_mode``, exposed for tests and fusion).

    Parameters
    ----------
    weights : float (N, T) non-negative
    means : float (N, T, q)
    covs : float (N, T, q, q) symmetric positive definite

    Returns
    -------
    float64 (N, q)
        NaN for a row whose weights are all 0.
    """
    w = np.asarray(weights, dtype=np.float64)
    mu = np.asarray(means, dtype=np.float64)
    cov = np.asarray(covs, dtype=np.float64)
    if mu.ndim != 3 or w.shape != mu.shape[:2] or cov.shape != mu.shape + (mu.shape[2],):
        raise ValueError(f"mixture_mode: weights (N, T), means (N, T, q), covs (N, T, q, q); "
                         f"got {w.shape}, {mu.shape}, {cov.shape}")
    if (w < 0).any() or not np.isfinite(w).all():
        raise ValueError("mixture_mode: weights must be finite and non-negative")
    prec = np.linalg.inv(cov)
    prec = 0.5 * (prec + np.swapaxes(prec, -1, -2))
    _, ld = np.linalg.slogdet(cov)
    pmu = np.einsum("ntjk,ntk->ntj", prec, mu)
    mupmu = np.einsum("ntj,ntj->nt", mu, pmu)
    return _mode_search(w, mu, prec, ld, pmu, mupmu)


# --- fitting the forest ---------------------------------------------------------------------


def _fit_tree_task(shared: dict, tree: int, n_classes: int, params: JointForestParams,
                   seed: int) -> dict[str, np.ndarray]:
    """One tree as a cluster task: ``map``'s ``fn(shared, *item)`` (module level: picklable)."""
    return _fit_tree(shared["XT"], shared["y"], shared["T"], n_classes, params, seed, tree)


def _standardise(T: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    fin = np.isfinite(T).all(axis=1)
    if fin.any():
        mean = T[fin].mean(axis=0)
        std = np.maximum(T[fin].std(axis=0), STD_FLOOR)
    else:
        mean, std = np.zeros(N_TARGETS), np.ones(N_TARGETS)
    Ts = np.where(fin[:, None], (T - mean) / std, np.nan)
    return np.ascontiguousarray(Ts), mean, std


def fit_forest(X, y, T, *, n_classes: int, params: JointForestParams, seed: int,
               map=None) -> JointForest:
    """Fit the joint forest of METHODS G3 (see the module docstring).

    Parameters
    ----------
    X : (N, D) array
        Features, cast to float32 once; finite.
    y : int (N,)
        Class labels in ``[0, n_classes)``.
    T : float64 (N, 6)
        Raw rectangle targets; a row with any non-finite value (all NaN: no ground-truth
        rectangle) has no target. Standardised here on the finite rows (stored with the forest).
    n_classes : int
    params : JointForestParams
    seed : int
        Non-negative seed; tree ``t`` draws from ``seeds.rng(seed, "joint_forest", t)``.
    map : callable, optional
        The engine's ``map(fn, items, shared)`` → ``[fn(shared, *item) for item in items]``
        (possibly on a cluster, results in item order); one item per tree, ``shared`` holding
        ``XT`` (the float32 features transposed, (D, N)), ``y`` and the standardised ``T``. ``None``: trees fitted here, in order. The
        result is bit-identical either way.

    Returns
    -------
    JointForest
    """
    if not isinstance(params, JointForestParams):
        raise ValueError("params must be a JointForestParams")
    seed = seeding.check_seed(seed)
    x32, y, T = _check_inputs(X, y, T, n_classes)
    Ts, mean, std = _standardise(T)
    C = int(n_classes)
    n_features = int(x32.shape[1])
    xT = np.ascontiguousarray(x32.T)      # a node gathers its rows along feature rows of X^T
    del x32
    if map is None:
        trees = [_fit_tree(xT, y, Ts, C, params, seed, t) for t in range(params.n_trees)]
    else:
        items = [(t, C, params, seed) for t in range(params.n_trees)]
        trees = list(map(_fit_tree_task, items, {"XT": xT, "y": y, "T": Ts}))
    if len(trees) != params.n_trees:
        raise ValueError(f"map returned {len(trees)} trees, expected {params.n_trees}")
    return assemble_forest(trees, target_mean=mean, target_std=std, n_classes=C,
                           n_features=n_features, params=params, seed=seed)


def standardise_targets(T) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Targets standardised on their finite rows: ``(T_std (N, 6), mean (6,), std (6,))``,
    rows without a target stay NaN (what :func:`fit_forest` does before fitting)."""
    return _standardise(np.asarray(T, dtype=np.float64).reshape(-1, N_TARGETS))


def fit_trees(XT: np.ndarray, y: np.ndarray, T_std: np.ndarray, *, n_classes: int,
              params: JointForestParams, seed: int, trees) -> list[dict[str, np.ndarray]]:
    """Trees ``trees`` (indices) of one forest, from features already transposed (``XT``
    float32 (D, N), as :func:`fit_forest` passes them) and standardised targets: the unit of
    work of a caller that batches trees of many forests into its own cluster tasks. Tree ``t``
    is bit-identical to tree ``t`` of :func:`fit_forest` on the same data and seed."""
    xT = np.ascontiguousarray(XT, dtype=np.float32)
    return [_fit_tree(xT, np.asarray(y), np.asarray(T_std, dtype=np.float64), int(n_classes), params,
                      seeding.check_seed(seed), int(t)) for t in trees]


def assemble_forest(trees: list[dict[str, np.ndarray]], *, target_mean, target_std, n_classes: int,
                    n_features: int, params: JointForestParams, seed: int) -> JointForest:
    """A :class:`JointForest` from its trees (in order) and the targets' standardisation."""
    sizes = np.array([tr["feature"].shape[0] for tr in trees], dtype=np.int64)
    offs = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    arrays = {k: np.concatenate([tr[k] for tr in trees]) for k in _TREE_KEYS}
    shift = np.repeat(offs, sizes)
    arrays["left"] = (arrays["left"] + shift).astype(np.int32)
    arrays["right"] = (arrays["right"] + shift).astype(np.int32)
    arrays["roots"] = offs.astype(np.int32)
    arrays["target_mean"] = np.asarray(target_mean, dtype=np.float64)
    arrays["target_std"] = np.asarray(target_std, dtype=np.float64)
    arrays = {k: np.ascontiguousarray(v, dtype=_DTYPES[k]) for k, v in arrays.items()}
    return JointForest(arrays=arrays, params=params, seed=int(seed), n_classes=int(n_classes),
                       n_features=int(n_features))
