"""Nested-fold stability screening (METHODS C, papers/000 Eq. 2–7): pure functions.

Everything here is fitted on the rows it is given; the caller passes the training part of an
outer split (object instance or scene) and never held-out scenes. No dask, no paths.

Pipeline and the rules chosen where the paper leaves a choice open:

1. **Stability** (Eq. 2, :func:`stability`): ``S_j = 1 − median_i(MAD_b(x_ij^(b)) /
   (|median_b(x_ij^(b))| + ε_j))`` over candidates ``i`` and replicas ``b``; plain (unscaled)
   MAD as in the paper; NaN replicas ignored per (row, feature), rows with fewer than
   ``min_replicas`` finite replicas ignored per feature. ``S ∈ (−∞, 1]``, **not clipped**
   (how unstable a feature is stays visible; :func:`gate` clips at 0).
   ``ε_j`` (:func:`stability_eps`) is a tenth of the feature's training-fold robust scale
   (``1.4826 · MAD`` over rows, falling back to ``1.2533 · mean |x − median|`` when more than
   half the rows share one value, floored at ``1e-12`` and ``1e-9 · |median|``). Why: the ratio
   is relative dispersion, which explodes for rows whose value is ~0 (signed depth jumps,
   angles near 0, sparse hole ratios). With ``ε = 0.1 · scale`` a row far from zero
   (``|median_b| ≫ 0.1 · scale``) is scored exactly as in Eq. 2, while a row at zero is scored
   as replica dispersion relative to a tenth of the population spread: a feature whose
   replicas move a zero-valued candidate by 10 % of the spread between candidates loses
   ``1.0`` of stability there. Fitted on training rows only (nominal frames, no replicas).
2. **Stability threshold** (:func:`fit_stability_threshold`): Otsu's split of the training
   fold's ``S`` (clipped to [0, 1]) into two classes, then clipped into
   ``[0.5, 0.9]``. The band makes the rule safe at the extremes: ``S < 0.5`` (replica MAD over
   half the value for the median candidate) is never kept, ``S ≥ 0.9`` (under a tenth) always
   is, and all-stable or all-unstable pools (where Otsu would split noise) are not cut in two.
3. **Gate** (Eq. 3, :func:`gate`): ``G_j = max(S_j, 0)^α · (I_j + ε)^(1−α)`` with ``I`` the
   fold-local mutual information (:func:`mutual_information`, nats). Threshold
   (:func:`gate_threshold`): the gate value of a *reference feature* that is just stable
   (``S = s_ref``, normally the stability threshold) and just informative (``I`` = the 95 %
   quantile of the MI of the same features against permuted labels, the estimator's noise
   floor, :func:`mutual_information_null`). A perfectly stable constant feature fails; a
   feature slightly below ``s_ref`` passes if its MI is high enough (the paper's "slightly
   unstable but strongly discriminative" cue, when the hard stability floor is set below
   ``s_ref``).
4. **Correlation groups** (:func:`correlation_groups`): training-fold Spearman ``|ρ|``
   (ranks once, one ``corrcoef``); features are linked when ``|ρ| > threshold`` and they share
   a family; groups are the connected components (single linkage: a chain a–b–c is one group
   even when ``|ρ_ac|`` is below the threshold).
5. **CPI** (Eq. 4, :func:`conditional_permutation_importance`): ``x_j`` permuted within the
   strata of :func:`group_strata` (quantile bins of the other members of ``j``'s group), loss
   increase averaged over repeats; fast engine in :mod:`graspforge.stages.models.cpi`.
6. **Redundancy** (Eq. 5, :func:`redundancy`): greedy, "ranked above" = already placed in the
   final order: at each step every unplaced feature gets ``R_j = CPI_j / (1 + λ · max_{k
   placed} |ρ_jk|)`` and the largest ``R`` is placed next (ties: smaller index). ``R`` along
   the order is non-increasing; features with ``CPI ≤ 0`` are not penalised (``R = CPI``).
7. **Subset size** (Eq. 6–7, :func:`subset_search`, :func:`latency_model`).
8. **Provenance** (:func:`provenance_table`, :data:`PROVENANCE_SCHEMA`): one row per feature,
   with the reason it left or ``"selected"``.
"""
from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence

import numpy as np
import pyarrow as pa

from graspforge.stages.models import cpi as _cpi
from graspforge.stages.models.forest_arrays import ForestArrays
from graspforge import seeds as seeding
from graspforge.stages.common.errors import BadInput

__all__ = [
    "PROVENANCE_SCHEMA",
    "REASONS",
    "conditional_permutation_importance",
    "correlation_groups",
    "fit_stability_threshold",
    "gate",
    "gate_threshold",
    "group_strata",
    "latency_curve",
    "latency_model",
    "mutual_information",
    "mutual_information_null",
    "permutation_indices",
    "provenance_table",
    "redundancy",
    "stability",
    "stability_eps",
    "subset_search",
]

#: Normal-consistency factor of the MAD (``1.4826 · MAD ≈ σ`` for a normal variable).
MAD_TO_SIGMA = 1.4826
#: Normal-consistency factor of the mean absolute deviation about the median.
MEANAD_TO_SIGMA = 1.2533
#: Default ε fraction of the robust scale (:func:`stability_eps`).
EPS_FRACTION = 0.1
#: Replica values per row chunk of :func:`stability` (bounds its temporary copies).
_STABILITY_CHUNK = 1 << 22
#: Band the Otsu stability threshold is clipped into.
STABILITY_BAND = (0.5, 0.9)

#: Reasons a feature carries in the provenance table, in the order they are tested.
REASONS = ("unstable", "gate", "redundant", "beyond_k", "selected")

#: Columns of :func:`provenance_table` (one row per descriptor, in descriptor order).
PROVENANCE_SCHEMA = pa.schema([
    pa.field("feature_index", pa.int32(), nullable=False),
    pa.field("name", pa.string(), nullable=False),
    pa.field("family", pa.string(), nullable=False),
    pa.field("stability", pa.float64()),          # S_j (Eq. 2), NaN without finite replicas
    pa.field("stability_eps", pa.float64()),      # ε_j of Eq. 2
    pa.field("stability_threshold", pa.float64()),
    pa.field("mutual_information", pa.float64()),  # I(x_j; y), nats (null: not computed)
    pa.field("gate", pa.float64()),               # G_j (Eq. 3)
    pa.field("gate_threshold", pa.float64()),
    pa.field("group_id", pa.int32()),             # correlation group
    pa.field("cpi_mean", pa.float64()),           # Eq. 4 (null: not evaluated)
    pa.field("cpi_std", pa.float64()),
    pa.field("cpi_rank", pa.int32()),             # 0-based rank by CPI alone among ranked
    pa.field("redundancy", pa.float64()),         # R_j (Eq. 5)
    pa.field("max_rho_above", pa.float64()),      # max |ρ_jk| over k ranked above j
    pa.field("redundant_with", pa.int32()),       # the k attaining it
    pa.field("rank", pa.int32()),                 # 0-based position in the R order
    pa.field("k_star", pa.int32(), nullable=False),
    pa.field("selected", pa.bool_(), nullable=False),
    pa.field("reason", pa.dictionary(pa.int8(), pa.string()), nullable=False),
])


# --- helpers ------------------------------------------------------------------------------


def _nanmedian(a: np.ndarray, axis: int) -> tuple[np.ndarray, np.ndarray]:
    """Median along ``axis`` ignoring NaN (sort once; NaN sort last) and the finite count.

    All-NaN slices give NaN. Returns (median, count) with ``axis`` removed.
    """
    s = np.sort(a, axis=axis)
    cnt = np.sum(~np.isnan(a), axis=axis)
    s = np.moveaxis(s, axis, -1)
    lo = np.maximum((cnt - 1) // 2, 0)[..., None]
    hi = np.maximum(cnt // 2, 0)[..., None]
    m = 0.5 * (np.take_along_axis(s, lo, -1)[..., 0] + np.take_along_axis(s, hi, -1)[..., 0])
    return np.where(cnt > 0, m, np.nan), cnt


def _median_impute(X: np.ndarray) -> np.ndarray:
    X = np.array(X, dtype=np.float64)
    if X.ndim != 2:
        raise BadInput(f"X must be 2-D (rows, features), got shape {X.shape}")
    bad = ~np.isfinite(X)
    if bad.any():
        med, _ = _nanmedian(np.where(bad, np.nan, X), axis=0)
        med = np.where(np.isfinite(med), med, 0.0)
        X[bad] = np.broadcast_to(med, X.shape)[bad]
    return X


def _labels(y, n: int) -> np.ndarray:
    y = np.asarray(y)
    if y.shape != (n,):
        raise BadInput(f"y has shape {y.shape}, expected ({n},)")
    if not np.isin(y, (0, 1)).all():
        raise BadInput("y must hold 0/1 labels")
    return y.astype(np.int64)


# --- 1. stability -------------------------------------------------------------------------


def stability_eps(X_train, *, fraction: float = EPS_FRACTION, floor: float = 1e-12) -> np.ndarray:
    """Per-feature ε of Eq. 2, fitted on training rows (see the module docstring).

    ``ε_j = max(fraction · scale_j, floor, 1e-9 · |median_j|)`` with ``scale_j = 1.4826 ·
    median_i |x_ij − median x_j|``, or ``1.2533 · mean_i |x_ij − median x_j|`` where that MAD
    is 0 (more than half the rows tie), or 0 for a constant / all-NaN feature. NaN and
    infinite values are ignored.

    Parameters
    ----------
    X_train : (N, D) array
        Nominal descriptor values of the training rows.
    fraction : float
        Fraction of the robust scale (default 0.1).
    floor : float
        Absolute floor (same unit as each feature).

    Returns
    -------
    float64 (D,)
    """
    X = np.array(X_train, dtype=np.float64)
    if X.ndim != 2:
        raise BadInput(f"X_train must be 2-D (rows, features), got shape {X.shape}")
    if not fraction > 0 or not floor > 0:
        raise ValueError("fraction and floor must be positive")
    X[~np.isfinite(X)] = np.nan
    med, cnt = _nanmedian(X, axis=0)
    dev = np.abs(X - med)
    mad, _ = _nanmedian(dev, axis=0)
    with np.errstate(invalid="ignore"):
        meanad = np.nansum(dev, axis=0) / np.maximum(cnt, 1)
    scale = np.where(mad > 0, MAD_TO_SIGMA * mad, MEANAD_TO_SIGMA * meanad)
    scale = np.where(np.isfinite(scale), scale, 0.0)
    rel = np.where(np.isfinite(med), 1e-9 * np.abs(med), 0.0)
    return np.maximum(np.maximum(fraction * scale, floor), rel)


def stability(replicas, *, eps, min_replicas: int = 2) -> np.ndarray:
    """Perturbation stability ``S_j`` of Eq. 2.

    ``r_ij = MAD_b(x_ij^(b)) / (|median_b(x_ij^(b))| + ε_j)``, ``S_j = 1 − median_i r_ij``.
    Non-finite replica values are ignored per (row, feature); a row enters feature ``j``'s
    median only with at least ``min_replicas`` finite replicas. The MAD is the plain median
    absolute deviation (no 1.4826 factor), as in the paper.

    Parameters
    ----------
    replicas : (N, B, D) array
        Descriptor ``j`` of candidate ``i`` recomputed on replica ``b`` (the nominal frame may
        be one of the ``B``).
    eps : float (D,) or scalar
        ``ε_j > 0`` (:func:`stability_eps`).
    min_replicas : int
        Finite replicas a row needs (default 2: one value has no dispersion).

    Returns
    -------
    float64 (D,)
        ``S ∈ (−∞, 1]``, not clipped (1: identical replicas); NaN for a feature without any
        qualifying row.
    """
    R = np.asarray(replicas)
    if R.ndim != 3:
        raise BadInput(f"replicas must be 3-D (rows, replicas, features), got shape {R.shape}")
    n, b, d = R.shape
    eps = np.broadcast_to(np.asarray(eps, dtype=np.float64), (d,))
    if not (np.isfinite(eps).all() and (eps > 0).all()):
        raise ValueError("eps must be finite and positive")
    if min_replicas < 1:
        raise ValueError("min_replicas must be >= 1")
    ratio = np.empty((n, d))
    step = max(1, _STABILITY_CHUNK // max(1, b * d))     # bounds the sort copies
    for s in range(0, n, step):
        c = np.array(R[s:s + step], dtype=np.float64)      # a copy: NaN written in
        c[~np.isfinite(c)] = np.nan
        med, cnt = _nanmedian(c, axis=1)                                 # (n_c, D)
        mad, _ = _nanmedian(np.abs(c - med[:, None, :]), axis=1)         # (n_c, D)
        r = mad / (np.abs(med) + eps)
        r[cnt < min_replicas] = np.nan
        ratio[s:s + step] = r
    typical, _ = _nanmedian(ratio, axis=0)
    return 1.0 - typical


def fit_stability_threshold(S, *, band: tuple[float, float] = STABILITY_BAND) -> float:
    """Stability threshold of the training fold: Otsu's split of ``S``, clipped into ``band``.

    The finite ``S`` (clipped to [0, 1]) are sorted and split into a low and a high class at
    the cut that maximises the between-class variance ``w_0 w_1 (m_0 − m_1)²`` (exact Otsu on
    the values, ties to the lower cut); the threshold is the midpoint of the two values around
    the cut, clipped into ``band``. With fewer than two distinct values it is ``band[0]``.
    A feature is stable iff ``S_j ≥ threshold`` (NaN never is).

    Parameters
    ----------
    S : float (D,)
    band : (lo, hi)
        Default (0.5, 0.9): see the module docstring.

    Returns
    -------
    float
    """
    lo, hi = band
    if not 0.0 <= lo <= hi <= 1.0:
        raise ValueError("band must satisfy 0 <= lo <= hi <= 1")
    s = np.asarray(S, dtype=np.float64)
    s = np.sort(np.clip(s[np.isfinite(s)], 0.0, 1.0))
    if s.size < 2 or s[0] == s[-1]:
        return float(lo)
    n = s.size
    c = np.cumsum(s)
    k = np.arange(1, n)                       # size of the low class
    m0 = c[:-1] / k
    m1 = (c[-1] - c[:-1]) / (n - k)
    between = (k / n) * (1 - k / n) * (m0 - m1) ** 2
    between[s[1:] == s[:-1]] = -np.inf        # only cut between distinct values
    i = int(np.argmax(between))
    return float(np.clip(0.5 * (s[i] + s[i + 1]), lo, hi))


# --- 2. mutual information and the gate ---------------------------------------------------


def mutual_information(X, y, *, seed: int, n_neighbors: int = 3) -> np.ndarray:
    """Fold-local ``I(x_j; y)`` (nats): scikit-learn's ``mutual_info_classif``.

    Continuous features (kNN estimator, ``n_neighbors``), ``random_state=seed`` (it adds a
    tiny jitter to break ties); non-finite values are imputed with the column's median over
    the given rows (0 for an all-NaN column).

    Parameters
    ----------
    X : (N, D) array
        Training rows.
    y : int (N,)
        0/1 labels.
    seed : int
    n_neighbors : int

    Returns
    -------
    float64 (D,), ≥ 0
    """
    from sklearn.feature_selection import mutual_info_classif

    Xi = _median_impute(X)
    y = _labels(y, Xi.shape[0])
    mi = mutual_info_classif(Xi, y, discrete_features=False, n_neighbors=n_neighbors,
                             random_state=int(seed))
    return np.maximum(np.asarray(mi, dtype=np.float64), 0.0)


def mutual_information_null(X, y, *, seed: int, n_neighbors: int = 3,
                            n_permutations: int = 1) -> np.ndarray:
    """MI of every feature against permuted labels: the estimator's noise floor.

    Permutation ``p`` of ``y`` is drawn from ``SeedSequence([seed, 1, p])``; the MI itself
    uses ``random_state=seed`` like :func:`mutual_information`.

    Returns
    -------
    float64 (n_permutations, D)
    """
    Xi = _median_impute(X)
    y = _labels(y, Xi.shape[0])
    out = []
    for p in range(n_permutations):
        rng = seeding.rng((int(seed), 1, p))
        out.append(mutual_information(Xi, rng.permutation(y), seed=seed,
                                      n_neighbors=n_neighbors))
    return np.asarray(out).reshape(n_permutations, Xi.shape[1])


def gate(S, mi, *, alpha: float = 0.5, eps: float = 1e-6) -> np.ndarray:
    """Soft gate of Eq. 3: ``G_j = max(S_j, 0)^α · (max(I_j, 0) + ε)^(1−α)``.

    Parameters
    ----------
    S : float (D,)
        Stability (NaN → G = 0).
    mi : float (D,)
        Mutual information, nats.
    alpha : float in [0, 1]
    eps : float > 0

    Returns
    -------
    float64 (D,)
    """
    if not 0.0 <= alpha <= 1.0 or not eps > 0:
        raise ValueError("alpha must lie in [0, 1] and eps be positive")
    s = np.asarray(S, dtype=np.float64)
    s = np.where(np.isfinite(s), np.maximum(s, 0.0), 0.0)
    i = np.maximum(np.nan_to_num(np.asarray(mi, dtype=np.float64), nan=0.0), 0.0)
    return s ** alpha * (i + eps) ** (1.0 - alpha)


def gate_threshold(s_ref: float, mi_null, *, alpha: float = 0.5, eps: float = 1e-6,
                   quantile: float = 0.95) -> float:
    """Gate threshold: ``G`` of a feature with ``S = s_ref`` and ``I = q_quantile(mi_null)``.

    Parameters
    ----------
    s_ref : float
        Reference stability (normally :func:`fit_stability_threshold`'s value).
    mi_null : float array
        Null MI values (:func:`mutual_information_null`), pooled over features and
        permutations.
    alpha, eps : as in :func:`gate`
    quantile : float
        Quantile of the null MI (default 0.95).

    Returns
    -------
    float
        Keep feature ``j`` iff ``G_j ≥`` this.
    """
    null = np.asarray(mi_null, dtype=np.float64).reshape(-1)
    null = null[np.isfinite(null)]
    i0 = float(np.quantile(null, quantile)) if null.size else 0.0
    return float(gate(np.array([s_ref]), np.array([i0]), alpha=alpha, eps=eps)[0])


# --- 3. correlation groups and strata -----------------------------------------------------


def _spearman_abs(X: np.ndarray) -> np.ndarray:
    from scipy.stats import rankdata

    ranks = rankdata(X, axis=0)                                   # average ranks for ties
    d = X.shape[1]
    if X.shape[0] < 2:
        rho = np.zeros((d, d))
    else:
        with np.errstate(invalid="ignore", divide="ignore"):
            rho = np.corrcoef(ranks, rowvar=False).reshape(d, d)
    rho = np.abs(np.nan_to_num(rho, nan=0.0))                     # constant columns: 0
    np.fill_diagonal(rho, 1.0)
    return np.minimum(rho, 1.0)


def correlation_groups(X, families, *, threshold: float = 0.8) -> tuple[np.ndarray, np.ndarray]:
    """Correlation groups: Spearman ``|ρ| > threshold`` AND same family, connected components.

    Parameters
    ----------
    X : (N, D) array
        Training rows (non-finite values imputed with the column median first).
    families : str (D,)
        Physical origin / family of each feature (e.g. the registry's ``origin``, or its group
        letter a/d/g/q/r for coarser groups).
    threshold : float
        Link when ``|ρ| > threshold`` (strictly).

    Returns
    -------
    group_id : int64 (D,)
        0..G−1, numbered by each group's smallest feature index.
    rho_abs : float64 (D, D)
        Training-fold ``|ρ|`` (diagonal 1; a constant column has 0 off the diagonal).
    """
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import connected_components

    Xi = _median_impute(X)
    fam = np.asarray(families).astype(str)
    d = Xi.shape[1]
    if fam.shape != (d,):
        raise BadInput(f"families has shape {fam.shape}, expected ({d},)")
    rho = _spearman_abs(Xi)
    adj = (rho > threshold) & (fam[:, None] == fam[None, :])
    _, lab = connected_components(csr_matrix(adj), directed=False)
    # Renumber by first appearance (smallest member index).
    _, first = np.unique(lab, return_index=True)
    rank = np.empty(first.size, dtype=np.int64)
    rank[np.argsort(first)] = np.arange(first.size)
    return rank[lab], rho


def group_strata(X, members, j: int, *, n_bins: int = 4, max_partners: int | None = 3,
                 rho_abs=None) -> np.ndarray:
    """Strata of rows for permuting ``x_j``: joint quantile bins of ``j``'s group partners.

    Each partner ``k ∈ members \\ {j}`` is cut at its ``1/n_bins … (n_bins−1)/n_bins``
    quantiles over the given rows (duplicate edges merged, so ties may give fewer bins; a
    value equal to an edge goes to the upper bin; NaN to the top bin); the stratum is the
    joint code of the partners' bins, renumbered 0..S−1. Without partners every row is in
    stratum 0. With more than ``max_partners`` partners only the ``max_partners`` most
    correlated with ``j`` (``|ρ|`` from ``rho_abs`` or the group's own Spearman) are used, so
    strata do not shrink to single rows (``n_bins^m`` cells).

    Parameters
    ----------
    X : (N, D) array
    members : sequence of int
        Feature indices of ``j``'s group (``j`` may be among them).
    j : int
    n_bins : int
    max_partners : int or None
    rho_abs : (D, D) array, optional

    Returns
    -------
    int64 (N,)
    """
    X = np.asarray(X)
    partners = np.array([k for k in np.asarray(members, dtype=np.int64).reshape(-1) if k != j],
                        dtype=np.int64)
    n = X.shape[0]
    if partners.size == 0 or n_bins <= 1:
        return np.zeros(n, dtype=np.int64)
    if max_partners is not None and partners.size > max_partners:
        if rho_abs is None:
            cols = np.concatenate([[j], partners])
            r = _spearman_abs(_median_impute(X[:, cols]))[0, 1:]
        else:
            r = np.asarray(rho_abs)[j, partners]
        keep = np.argsort(-r, kind="stable")[:max_partners]
        partners = np.sort(partners[keep])
    P = np.asarray(X[:, partners], dtype=np.float64)
    q = np.arange(1, n_bins) / n_bins
    code = np.zeros(n, dtype=np.int64)
    for c in range(P.shape[1]):
        col = P[:, c]
        fin = col[np.isfinite(col)]
        edges = np.unique(np.quantile(fin, q)) if fin.size else np.zeros(0)
        b = np.searchsorted(edges, col, side="right")
        b[~np.isfinite(col)] = edges.size            # NaN / inf to the top bin
        # Renumber after each partner so the joint code stays below N (no overflow).
        code = np.unique(code * (n_bins + 1) + b, return_inverse=True)[1].astype(np.int64)
    return code.reshape(n)


# --- 4. conditional permutation importance ------------------------------------------------


def permutation_indices(strata, *, seed: int, feature: int, repeat: int) -> np.ndarray:
    """The permutation :func:`conditional_permutation_importance` applies to ``x_feature``.

    ``x_perm = x[perm]``, rows moved only within their stratum, drawn from
    ``graspforge.seeds.rng((seed, feature, repeat))`` (entropy words ``[seed, feature, repeat]``) (so it does not depend on
    which other features or repeats are evaluated, or in which order).

    Returns
    -------
    intp (N,)
    """
    rng = seeding.rng((int(seed), int(feature), int(repeat)))
    return _cpi.stratified_permutation(np.asarray(strata), rng)


def conditional_permutation_importance(
        arrays: ForestArrays, X, y, groups, *, n_repeats: int, seed: int,
        conditional: bool = True, loss: str = "brier", n_bins: int = 4,
        max_partners: int | None = 3, rho_abs=None,
        features: Sequence[int] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Conditional permutation importance of Eq. 4 (``conditional=False``: marginal ablation).

    ``CPI_j = mean_r [L(y, f(X with x_j ← x_j[perm_jr])) − L(y, f(X))]``, ``f`` the forest's
    raw probability (:func:`~graspforge.stages.models.balanced_forest.predict_proba_fast`), ``perm_jr`` from
    :func:`permutation_indices` on the strata of :func:`group_strata` (one stratum for all
    rows when ``conditional=False``). Equal, bit for bit, to permuting the column and calling
    ``predict_proba_fast`` on the whole matrix, but only (row, tree) pairs whose path meets a
    ``j`` split whose decision the permuted value flips are re-traversed, from that node (see
    :mod:`graspforge.stages.models.cpi`). A feature no tree splits on gets exactly 0 without work.

    Parameters
    ----------
    arrays : ForestArrays
        ``Forest.arrays``.
    X : (N, F) array
        Evaluation rows (cast to float32 like the predictor; must be finite). Use rows the
        forest was not fitted on (out-of-fold), or importance measures memorisation.
    y : int (N,)
        0/1 labels.
    groups : int (F,)
        Correlation group of each feature (:func:`correlation_groups`).
    n_repeats : int
    seed : int
    conditional : bool
    loss : "brier" or "log_loss"
        Mean Brier score, or mean log loss with ``p`` clipped to ``[1e-15, 1 − 1e-15]``.
    n_bins, max_partners, rho_abs
        Passed to :func:`group_strata` (strata are computed once per feature and call).
    features : sequence of int, optional
        Evaluate only these features (others get NaN); a feature's result does not depend on
        the others, so callers can fan features out.

    Returns
    -------
    mean : float64 (F,)
    std : float64 (F,)
        Over repeats, ``ddof=0`` (as scikit-learn's ``permutation_importance``).
    """
    from graspforge.stages.models.balanced_forest import predict_proba_fast

    if n_repeats < 1:
        raise ValueError("n_repeats must be >= 1")
    if loss not in ("brier", "log_loss"):
        raise ValueError(f"loss {loss!r}: use 'brier' or 'log_loss'")
    Xa = np.asarray(X)
    p_base = predict_proba_fast(arrays, Xa)              # validates shape and finiteness
    x32 = np.ascontiguousarray(Xa, dtype=np.float32)
    n, f = x32.shape
    yf = _labels(y, n).astype(np.float64)
    groups = np.asarray(groups).reshape(-1)
    if groups.shape != (f,):
        raise BadInput(f"groups has shape {groups.shape}, expected ({f},)")
    if features is None:
        todo = np.arange(f)
    else:
        todo = np.unique(np.asarray(features, dtype=np.int64))
        if todo.size and (todo.min() < 0 or todo.max() >= f):
            raise BadInput("features holds an index outside the input width")
    mean = np.full(f, np.nan)
    std = np.full(f, np.nan)
    used = _cpi.used_features(arrays)
    unused = todo[~used[todo]]
    mean[unused] = 0.0
    std[unused] = 0.0
    work = todo[used[todo]]
    base = _cpi.loss_value(yf, p_base, loss)
    one = np.zeros(n, dtype=np.int64)

    def perms(j):
        if conditional:
            strata = group_strata(Xa, np.flatnonzero(groups == groups[j]), j, n_bins=n_bins,
                                  max_partners=max_partners, rho_abs=rho_abs)
        else:
            strata = one
        return [permutation_indices(strata, seed=seed, feature=j, repeat=r)
                for r in range(n_repeats)]

    losses = _cpi.cpi_losses(arrays, x32, yf, p_base, work, perms, n_repeats=n_repeats,
                             loss=loss)
    diff = losses - base
    mean[work] = diff.mean(axis=1)
    std[work] = diff.std(axis=1)
    return mean, std


# --- 5. redundancy, subset size, latency --------------------------------------------------


def _redundancy_full(cpi, rho_abs, lam):
    cpi = np.asarray(cpi, dtype=np.float64).reshape(-1)
    d = cpi.size
    rho = np.asarray(rho_abs, dtype=np.float64)
    if rho.shape != (d, d):
        raise BadInput(f"rho_abs has shape {rho.shape}, expected ({d}, {d})")
    if lam < 0:
        raise ValueError("lam must be >= 0")
    R = np.full(d, np.nan)
    partner = np.full(d, -1, dtype=np.int64)
    penalty = np.full(d, np.nan)
    live = np.flatnonzero(np.isfinite(cpi))
    best = np.zeros(d)                      # max |ρ| to anything placed so far
    arg = np.full(d, -1, dtype=np.int64)
    remaining = np.ones(d, dtype=bool)
    remaining[~np.isfinite(cpi)] = False
    order = []
    for _ in range(live.size):
        score = np.where(cpi > 0, cpi / (1.0 + lam * best), cpi)
        score = np.where(remaining, score, -np.inf)
        k = int(np.argmax(score))           # first maximum: ties to the smaller index
        R[k], penalty[k], partner[k] = score[k], best[k], arg[k]
        order.append(k)
        remaining[k] = False
        upd = np.abs(rho[:, k]) > best
        best = np.where(upd, np.abs(rho[:, k]), best)
        arg = np.where(upd, k, arg)
    nan_tail = np.flatnonzero(~np.isfinite(cpi))
    return R, np.array(order + list(nan_tail), dtype=np.int64), penalty, partner


def redundancy(cpi, rho_abs, *, lam: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Redundancy-penalised score of Eq. 5 and the greedy order it induces.

    Greedy: at each step every unplaced feature gets ``R_j = CPI_j / (1 + λ · max_{k placed}
    |ρ_jk|)`` (``R_j = CPI_j`` when ``CPI_j ≤ 0``: a useless feature is not made "less
    useless" by a penalty) and the largest is placed next; the first feature is the largest
    CPI. So "ranked above j" means "before j in the returned order", and ``R`` is
    non-increasing along it. Ties go to the smaller index.

    Parameters
    ----------
    cpi : float (D,)
        NaN: not ranked (R NaN, placed at the end in index order).
    rho_abs : float (D, D)
        Training-fold ``|ρ|`` (:func:`correlation_groups`).
    lam : float ≥ 0

    Returns
    -------
    R : float64 (D,)
    order : int64 (D,)
        Feature indices, best first.
    """
    R, order, _, _ = _redundancy_full(cpi, rho_abs, lam)
    return R, order


def subset_search(e_val, t_inf, k_values, p: int, *, beta: float, gamma: float,
                  t_inf_p: float | None = None, tie_tol: float = 0.0) -> tuple[int, np.ndarray]:
    """Subset size of Eq. 6–7: ``J(k) = E_val(k) + β T_inf(k)/T_inf(p) + γ k/p``, argmin.

    Parameters
    ----------
    e_val : float (K,)
        Validation error of the forest on the first ``k`` features of the order.
    t_inf : float (K,)
        Measured inference time (s) of those subsets (:func:`latency_model`).
    k_values : int (K,)
    p : int
        Size of the full (stable) pool.
    beta, gamma : float
    t_inf_p : float, optional
        ``T_inf(p)``; by default the ``t_inf`` entry with ``k == p`` (required then).
    tie_tol : float
        ``k*`` is the smallest ``k`` with ``J(k) ≤ min J + tie_tol`` (0: exact ties only).

    Returns
    -------
    k_star : int
    J : float64 (K,)
    """
    e = np.asarray(e_val, dtype=np.float64).reshape(-1)
    t = np.asarray(t_inf, dtype=np.float64).reshape(-1)
    k = np.asarray(k_values, dtype=np.int64).reshape(-1)
    if not (e.shape == t.shape == k.shape) or e.size == 0:
        raise BadInput("e_val, t_inf and k_values must be non-empty and of equal length")
    if p < 1:
        raise ValueError("p must be >= 1")
    if t_inf_p is None:
        at = np.flatnonzero(k == p)
        if at.size == 0:
            raise BadInput("k_values does not contain p; pass t_inf_p")
        t_inf_p = float(t[at[0]])
    if not t_inf_p > 0:
        raise ValueError("T_inf(p) must be positive")
    J = e + beta * t / t_inf_p + gamma * k / p
    if not np.isfinite(J).any():
        raise BadInput("J(k) is not finite for any k")
    ok = np.isfinite(J) & (J <= np.nanmin(J) + tie_tol)
    return int(k[ok].min()), J


def latency_model(group_seconds: Mapping[str, float], groups_needed: Iterable[str],
                  forest_seconds: float, *,
                  shared: Mapping[str, tuple[float, Iterable[str]]] | None = None) -> float:
    """``T_inf = Σ_{g needed} t_g + Σ_{shared s used by a needed g} t_s + t_forest`` (s).

    Parameters
    ----------
    group_seconds : dict group → seconds
        Measured descriptor time of each group alone (its own work).
    groups_needed : iterable of group names
        Groups the feature subset needs (duplicates counted once).
    forest_seconds : float
        Measured forest scoring time of the subset.
    shared : dict name → (seconds, groups), optional
        Shared setup (e.g. depth integral images used by d, g, q, r) counted once if any of
        its groups is needed.

    Returns
    -------
    float
    """
    need = set(groups_needed)
    missing = need - set(group_seconds)
    if missing:
        raise BadInput(f"no measured time for groups {sorted(missing)}")
    t = sum(float(group_seconds[g]) for g in sorted(need))
    for sec, members in (shared or {}).values():
        if need & set(members):
            t += float(sec)
    return t + float(forest_seconds)


def latency_curve(order, feature_group, k_values, group_seconds: Mapping[str, float],
                  forest_seconds, *, shared=None) -> np.ndarray:
    """``T_inf(k)`` for nested prefixes ``order[:k]`` (:func:`latency_model` per ``k``).

    Parameters
    ----------
    order : int (D',)
        Feature order (:func:`redundancy`).
    feature_group : str (D,)
        Descriptor group of each feature.
    k_values : int (K,)
    group_seconds, shared : as in :func:`latency_model`
    forest_seconds : float or float (K,)
        Forest scoring time per subset.

    Returns
    -------
    float64 (K,)
    """
    order = np.asarray(order, dtype=np.int64)
    fg = np.asarray(feature_group).astype(str)
    ks = np.asarray(k_values, dtype=np.int64).reshape(-1)
    fs = np.broadcast_to(np.asarray(forest_seconds, dtype=np.float64), ks.shape)
    return np.array([latency_model(group_seconds, set(fg[order[:k]]), fs[i], shared=shared)
                     for i, k in enumerate(ks)])


# --- 6. provenance ------------------------------------------------------------------------


def provenance_table(names, families, *, stability, eps, stability_threshold: float,
                     mi, gate, gate_threshold: float, group_id, cpi_mean, cpi_std, rho_abs,
                     k_star: int, lam: float = 1.0) -> pa.Table:
    """One row per feature: the screening numbers and why it left (:data:`PROVENANCE_SCHEMA`).

    Reasons, tested in this order:

    - ``"unstable"``: ``S_j < stability_threshold`` or NaN;
    - ``"gate"``: ``G_j < gate_threshold`` (or not gated: NaN ``G``);
    - features passing both are ranked by :func:`redundancy` on their ``cpi_mean`` (a passing
      feature without CPI is ranked last); the first ``k_star`` are ``"selected"``;
    - ``"redundant"``: beyond ``k_star`` in the R order but within ``k_star`` by CPI alone
      (the redundancy penalty pushed it out; ``redundant_with`` names the feature whose
      ``|ρ|`` did);
    - ``"beyond_k"``: beyond ``k_star`` by CPI as well.

    Parameters
    ----------
    names, families : str (D,)
    stability, eps, mi, gate, group_id, cpi_mean, cpi_std : (D,)
        As computed by this module (NaN where not computed).
    stability_threshold, gate_threshold : float
    rho_abs : float (D, D)
    k_star : int
    lam : float
        λ of Eq. 5 (must be the one the order was fitted with).

    Returns
    -------
    pyarrow.Table
    """
    names = [str(x) for x in names]
    d = len(names)
    fam = [str(x) for x in families]
    S = np.asarray(stability, dtype=np.float64)
    G = np.asarray(gate, dtype=np.float64)
    cm = np.asarray(cpi_mean, dtype=np.float64)
    rho = np.asarray(rho_abs, dtype=np.float64)
    if len(fam) != d or S.shape != (d,) or G.shape != (d,) or cm.shape != (d,):
        raise BadInput("provenance inputs must all have one entry per feature")
    stable = np.isfinite(S) & (S >= stability_threshold)
    gated = stable & np.isfinite(G) & (G >= gate_threshold)
    pool = np.flatnonzero(gated)
    sub_cpi = np.where(np.isfinite(cm[pool]), cm[pool], -np.inf)
    R_sub, order_sub, pen_sub, partner_sub = _redundancy_full(
        np.where(np.isfinite(sub_cpi), sub_cpi, np.nan), rho[np.ix_(pool, pool)], lam)
    # Pool features without CPI go last, by index (they carry NaN CPI in the table).
    rank = np.full(d, -1, dtype=np.int64)
    rank[pool[order_sub]] = np.arange(pool.size)
    cpi_order = pool[np.lexsort((pool, -sub_cpi))]
    cpi_rank = np.full(d, -1, dtype=np.int64)
    cpi_rank[cpi_order] = np.arange(pool.size)
    R = np.full(d, np.nan)
    R[pool] = R_sub
    pen = np.full(d, np.nan)
    pen[pool] = pen_sub
    partner = np.full(d, -1, dtype=np.int64)
    partner[pool] = np.where(partner_sub >= 0, pool[np.maximum(partner_sub, 0)], -1)
    reason = np.empty(d, dtype=object)
    reason[~stable] = "unstable"
    reason[stable & ~gated] = "gate"
    sel = gated & (rank < k_star)
    reason[sel] = "selected"
    out = gated & ~sel
    reason[out & (cpi_rank < k_star)] = "redundant"
    reason[out & (cpi_rank >= k_star)] = "beyond_k"

    def opt(a, m=None):
        a = np.asarray(a, dtype=np.float64)
        return pa.array(a, mask=~np.isfinite(a) if m is None else m)

    def opt_int(a):
        a = np.asarray(a, dtype=np.int64)
        return pa.array(a.astype(np.int32), mask=a < 0)

    cols = {
        "feature_index": pa.array(np.arange(d, dtype=np.int32)),
        "name": pa.array(names, pa.string()),
        "family": pa.array(fam, pa.string()),
        "stability": pa.array(S),
        "stability_eps": pa.array(np.asarray(eps, dtype=np.float64)),
        "stability_threshold": pa.array(np.full(d, float(stability_threshold))),
        "mutual_information": opt(mi),
        "gate": opt(G),
        "gate_threshold": pa.array(np.full(d, float(gate_threshold))),
        "group_id": opt_int(group_id),
        "cpi_mean": opt(cm),
        "cpi_std": opt(cpi_std),
        "cpi_rank": opt_int(cpi_rank),
        "redundancy": opt(R),
        "max_rho_above": opt(pen),
        "redundant_with": opt_int(partner),
        "rank": opt_int(rank),
        "k_star": pa.array(np.full(d, int(k_star), dtype=np.int32)),
        "selected": pa.array(sel),
        "reason": pa.array(list(reason), pa.string()).dictionary_encode().cast(
            PROVENANCE_SCHEMA.field("reason").type),
    }
    return pa.Table.from_arrays([cols[f.name] for f in PROVENANCE_SCHEMA],
                                schema=PROVENANCE_SCHEMA)
