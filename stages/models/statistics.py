"""Evaluation statistics (METHODS A5 and E): metrics, cluster bootstrap, paired tests, proportions.

Pure numpy/scipy functions over in-memory arrays: no dask, no files. Randomness only comes from
the ``numpy.random.Generator`` a caller passes in, so every result is a pure function of the
inputs and the generator's state.

Contents
--------
Metrics (all accept ``sample_weight``)
    :func:`accuracy`, :func:`precision`, :func:`recall`, :func:`f1`, :func:`confusion_counts`,
    :func:`roc_auc` (binary labels; ties score one half), :func:`weighted_auc` (METHODS A5:
    labels in ``[0, 1]``), :func:`brier`, :func:`mae`, :func:`ece` (equal-width or
    equal-frequency bins).
Cluster bootstrap
    :func:`cluster_multiplicities` (the resampling design: how many times each cluster is drawn in
    each resample, within strata) and :func:`cluster_bootstrap` (point estimate, percentile
    interval, replicates; the named metrics are vectorised over resamples).
Paired comparisons
    :func:`sign_flip_test` (exact two-sided randomisation test on per-cluster differences, Monte
    Carlo beyond ``max_exact`` non-zero clusters), :func:`holm` (Holm–Bonferroni adjusted
    p-values), :func:`per_cluster` (per-cluster sums or means, to build the differences).
Proportions
    :func:`wilson_interval`, :func:`acceptance_table` (coverage and accepted precision at
    acceptance thresholds, with Wilson intervals).

Documented choices
------------------
- **Label metrics from scores.** In :func:`cluster_bootstrap` the label metrics (accuracy,
  precision, recall, F1) binarise the score as ``p >= threshold`` (default 0.5; a 0/1 prediction
  passes unchanged). The metric functions themselves take predicted labels.
- **Zero division.** Precision with no predicted positive, recall with no positive and F1 with
  ``2TP + FP + FN = 0`` are ``zero_division`` (default 0.0, scikit-learn's
  ``zero_division=0``). Metrics with no defined value (AUC with one class only, any metric on
  zero total weight) are ``nan``.
- **AUC.** ``AUC = Σ_{i,j} w⁺_i w⁻_j (1[s_i > s_j] + ½·1[s_i = s_j]) / (Σ w⁺ · Σ w⁻)``: the
  Mann–Whitney form with tied scores counted one half (the average-rank convention; equal to the
  trapezoidal area under the weighted ROC curve, i.e. to
  ``sklearn.metrics.roc_auc_score``). Binary labels use ``w⁺ = w·y``, ``w⁻ = w·(1 − y)``.
- **Weighted AUC of A5.** A label ``y ∈ [0, 1]`` (PFC, a fraction of trials) makes each grasp a
  positive of weight ``y`` and a negative of weight ``1 − y`` (papers/003: "treated as 100
  discrete trials"). The same formula applies, over all ordered pairs *including a grasp with
  itself* (its successes and failures share its score, so they tie and count one half), exactly
  as if every grasp were expanded into its trials. A constant predictor scores 0.5.
- **ECE.** ``ECE = Σ_b (n_b / N) · |acc_b − conf_b|`` where ``n_b`` is the (weighted) number of
  rows in bin ``b``, ``acc_b`` their mean label (fraction of positives) and ``conf_b`` their mean
  score; empty bins contribute nothing. Equivalently ``Σ_b |Σ_{i∈b} w_i (y_i − p_i)| / Σ w``.
  Equal-width bins (``strategy="uniform"``): bin ``k`` is ``[k/B, (k+1)/B)`` with the last bin
  closed at 1 (scores are clipped to ``[0, 1]`` for the binning only). Equal-frequency bins
  (``strategy="quantile"``): the edges are the ``k/B`` quantiles of the scores
  (``numpy.quantile(..., method="inverted_cdf")``, weighted when weights are given) and bin ``k``
  is ``(e_k, e_{k+1}]``; rows with equal scores always share a bin (so with heavy ties some bins
  are empty and the rest are larger). Computationally: the rows of one score value go to bin
  ``min(floor(B · F⁻ / W), B − 1)`` with ``F⁻`` the weight of all strictly smaller scores. In a
  bootstrap the equal-frequency edges are recomputed in every resample (they are part of the
  statistic).
- **Bootstrap.** Clusters (scenes or objects) are drawn whole, with replacement; with
  ``strata`` each stratum (e.g. scene category) is resampled separately and keeps its number of
  clusters. A resample is represented by its multiplicities ``M[b, c]`` (how often cluster ``c``
  is drawn in resample ``b``; one multinomial draw per stratum per resample), which is the same as
  stacking ``M[b, c]`` copies of the cluster's rows: every resampled statistic is a statistic of
  row weights ``w_i · M[b, cluster(i)]``. The interval is the percentile interval
  ``quantile(replicates, [α/2, 1 − α/2])`` (numpy's default linear interpolation); replicates
  that are undefined (``nan``, e.g. a resample with no positive for AUC) are left out and counted
  in ``n_undefined``. The point estimate is the metric on the original data.
- **Sign-flip test.** Statistic ``T = |Σ_c d_c|`` (the same test as ``|mean d|``: ``n`` is
  fixed). The two-sided p-value is the fraction of all ``2^n`` sign assignments, the observed one
  included, with ``T ≥ T_obs`` (a relative tolerance of ``1e-9·Σ|d|`` absorbs rounding in the
  sums). Zero differences are dropped first: flipping them changes nothing, so they scale both
  counts by the same power of two. Up to ``max_exact`` non-zero differences the enumeration is
  exact (meet in the middle: the ``2^h`` signed sums of each half are enumerated by doubling,
  sorted, and pairs counted with binary search, so 30 clusters cost two arrays of 32 768);
  beyond it a Monte-Carlo estimate from ``n_mc`` uniform sign draws with the ``+1`` correction
  ``p = (1 + #{T_b ≥ T_obs}) / (n_mc + 1)`` (Phipson & Smyth 2010), whose standard error is about
  ``sqrt(p(1 − p) / n_mc)``.
- **Holm.** Adjusted ``p̃_(i) = min(1, max_{j ≤ i} (m − j + 1) p_(j))`` over the sorted
  p-values (Holm 1979), returned in the input order; rejecting ``p̃ ≤ α`` is Holm's step-down
  procedure at family-wise level ``α``.
- **Wilson.** Score interval ``(k + z²/2)/(n + z²) ± z/(n + z²)·sqrt(k(n − k)/n + z²/4)`` with
  ``z = Φ⁻¹(1 − α/2)`` (Wilson 1927; Newcombe 1998 method 3, no continuity correction). The
  intervals of :func:`acceptance_table` treat rows as independent; for clustered rows use
  :func:`cluster_bootstrap`.
"""
from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.stats import norm

from graspforge.stages.common.errors import BadInput

__all__ = [
    "METRICS",
    "AcceptanceRow",
    "BootstrapResult",
    "SignFlipResult",
    "acceptance_table",
    "accuracy",
    "brier",
    "cluster_bootstrap",
    "cluster_multiplicities",
    "confusion_counts",
    "ece",
    "f1",
    "holm",
    "mae",
    "per_cluster",
    "precision",
    "recall",
    "roc_auc",
    "sign_flip_test",
    "weighted_auc",
    "wilson_interval",
]

#: Metric names that :func:`cluster_bootstrap` computes vectorised over resamples.
METRICS = ("accuracy", "precision", "recall", "f1", "roc_auc", "weighted_auc", "brier", "mae",
           "ece_uniform", "ece_quantile")

_LABEL_METRICS = ("accuracy", "precision", "recall", "f1")
_CHUNK_ELEMS = 250_000        # rows × resamples per block of the row-weight metrics (cache-sized)


# --------------------------------------------------------------------------------------------
# input checks
# --------------------------------------------------------------------------------------------

def _vec(x, name: str, n: int | None = None, dtype=float) -> np.ndarray:
    a = np.asarray(x, dtype=dtype)
    if a.ndim != 1:
        raise BadInput(f"{name} must be one-dimensional, got shape {a.shape}")
    if n is not None and a.shape[0] != n:
        raise BadInput(f"{name} has {a.shape[0]} rows, expected {n}")
    if dtype is float and not np.all(np.isfinite(a)):
        raise BadInput(f"{name} holds non-finite values")
    return a


def _weights(sample_weight, n: int) -> np.ndarray:
    if sample_weight is None:
        return np.ones(n)
    w = _vec(sample_weight, "sample_weight", n)
    if np.any(w < 0):
        raise BadInput("sample_weight must be non-negative")
    return w


def _binary(y, name: str = "y_true") -> np.ndarray:
    a = _vec(y, name)
    if not np.all((a == 0) | (a == 1)):
        raise BadInput(f"{name} must hold 0/1 labels")
    return a


def _unit(y, name: str, n: int | None = None) -> np.ndarray:
    a = _vec(y, name, n)
    if np.any((a < 0) | (a > 1)):
        raise BadInput(f"{name} must lie in [0, 1]")
    return a


def _div(num, den, zero_division: float):
    num = np.asarray(num, dtype=float)
    den = np.asarray(den, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.where(den > 0, num / np.where(den > 0, den, 1.0), zero_division)
    return out if out.ndim else float(out)


# --------------------------------------------------------------------------------------------
# metrics
# --------------------------------------------------------------------------------------------

def confusion_counts(y_true, y_pred, sample_weight=None) -> tuple[float, float, float, float]:
    """Weighted confusion counts of binary labels.

    Parameters
    ----------
    y_true, y_pred : array_like, shape (N,)
        0/1 true and predicted labels.
    sample_weight : array_like, shape (N,), optional
        Non-negative row weights (default 1).

    Returns
    -------
    (tp, fp, fn, tn) : tuple of float
    """
    y = _binary(y_true)
    yh = _binary(y_pred, "y_pred")
    if yh.shape != y.shape:
        raise BadInput(f"y_pred has {yh.shape[0]} rows, expected {y.shape[0]}")
    w = _weights(sample_weight, y.shape[0])
    tp = float(np.sum(w * y * yh))
    fp = float(np.sum(w * (1 - y) * yh))
    fn = float(np.sum(w * y * (1 - yh)))
    tn = float(np.sum(w * (1 - y) * (1 - yh)))
    return tp, fp, fn, tn


def _from_counts(name: str, tp, fp, fn, tn, zero_division: float):
    if name == "accuracy":
        return _div(tp + tn, tp + fp + fn + tn, np.nan)
    if name == "precision":
        return _div(tp, tp + fp, zero_division)
    if name == "recall":
        return _div(tp, tp + fn, zero_division)
    if name == "f1":
        return _div(2 * tp, 2 * tp + fp + fn, zero_division)
    raise KeyError(name)


def accuracy(y_true, y_pred, sample_weight=None) -> float:
    """Fraction of correct labels, ``(TP + TN) / N`` (weighted).

    Parameters
    ----------
    y_true, y_pred : array_like, shape (N,)
        0/1 labels.
    sample_weight : array_like, shape (N,), optional

    Returns
    -------
    float
        ``nan`` when the total weight is zero.
    """
    return _from_counts("accuracy", *confusion_counts(y_true, y_pred, sample_weight), np.nan)


def precision(y_true, y_pred, sample_weight=None, *, zero_division: float = 0.0) -> float:
    """``TP / (TP + FP)``; ``zero_division`` when nothing is predicted positive.

    Parameters
    ----------
    y_true, y_pred : array_like, shape (N,)
        0/1 labels.
    sample_weight : array_like, shape (N,), optional
    zero_division : float, default 0.0

    Returns
    -------
    float
    """
    return _from_counts("precision", *confusion_counts(y_true, y_pred, sample_weight),
                        zero_division)


def recall(y_true, y_pred, sample_weight=None, *, zero_division: float = 0.0) -> float:
    """``TP / (TP + FN)``; ``zero_division`` when there is no positive.

    Parameters
    ----------
    y_true, y_pred : array_like, shape (N,)
        0/1 labels.
    sample_weight : array_like, shape (N,), optional
    zero_division : float, default 0.0

    Returns
    -------
    float
    """
    return _from_counts("recall", *confusion_counts(y_true, y_pred, sample_weight), zero_division)


def f1(y_true, y_pred, sample_weight=None, *, zero_division: float = 0.0) -> float:
    """F1 score ``2TP / (2TP + FP + FN)``; ``zero_division`` when the denominator is zero.

    Parameters
    ----------
    y_true, y_pred : array_like, shape (N,)
        0/1 labels.
    sample_weight : array_like, shape (N,), optional
    zero_division : float, default 0.0

    Returns
    -------
    float
    """
    return _from_counts("f1", *confusion_counts(y_true, y_pred, sample_weight), zero_division)


class _ScoreLevels:
    """Rows sorted once by score and grouped into runs of equal score (shared by AUC and ECE)."""

    def __init__(self, score: np.ndarray):
        self.order = np.argsort(score, kind="stable")
        s = score[self.order]
        new = np.empty(s.shape[0], dtype=bool)
        new[:1] = True
        new[1:] = s[1:] != s[:-1]
        self.starts = np.flatnonzero(new)
        self.ties = self.starts.shape[0] < s.shape[0]
        self.sorted = s

    def reduce(self, a: np.ndarray) -> np.ndarray:
        """Sum a ``(..., N)`` array in sorted row order over each run of equal scores."""
        if not self.ties:
            return a
        return np.add.reduceat(a, self.starts, axis=-1)


def _auc_from_levels(wp: np.ndarray, wn: np.ndarray) -> np.ndarray:
    """AUC from per-level positive/negative weights, ``(..., U)`` in increasing score order."""
    below = np.cumsum(wn, axis=-1) - wn                       # negative weight strictly below
    num = np.sum(wp * (below + 0.5 * wn), axis=-1)
    den = np.sum(wp, axis=-1) * np.sum(wn, axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(den > 0, num / np.where(den > 0, den, 1.0), np.nan)


def _auc(score: np.ndarray, pos_w: np.ndarray, neg_w: np.ndarray) -> float:
    lv = _ScoreLevels(score)
    return float(_auc_from_levels(lv.reduce(pos_w[lv.order]), lv.reduce(neg_w[lv.order])))


def roc_auc(y_true, y_score, sample_weight=None) -> float:
    """Area under the ROC curve of binary labels, ties counted one half (average rank).

    Parameters
    ----------
    y_true : array_like, shape (N,)
        0/1 labels.
    y_score : array_like, shape (N,)
        Scores, higher meaning more likely positive.
    sample_weight : array_like, shape (N,), optional

    Returns
    -------
    float
        ``Σ w⁺_i w⁻_j (1[s_i > s_j] + ½·1[s_i = s_j]) / (Σw⁺ Σw⁻)``; ``nan`` if a class has no
        weight. One sort, ``O(N log N)``.
    """
    y = _binary(y_true)
    s = _vec(y_score, "y_score", y.shape[0])
    w = _weights(sample_weight, y.shape[0])
    return _auc(s, w * y, w * (1 - y))


def weighted_auc(y_true, y_score, sample_weight=None) -> float:
    """AUC of METHODS A5 for labels in ``[0, 1]`` (a PFC is a fraction of successful trials).

    Each row is a positive of weight ``w·y`` and a negative of weight ``w·(1 − y)``; the AUC is
    that of :func:`roc_auc` over those weights, all ordered pairs included (a row against itself
    ties and counts one half), i.e. the AUC after expanding every grasp into its trials. Binary
    ``y`` gives :func:`roc_auc`.

    Parameters
    ----------
    y_true : array_like, shape (N,)
        Labels in ``[0, 1]``.
    y_score : array_like, shape (N,)
        Predicted scores (e.g. predicted PFC).
    sample_weight : array_like, shape (N,), optional

    Returns
    -------
    float
    """
    y = _unit(y_true, "y_true")
    s = _vec(y_score, "y_score", y.shape[0])
    w = _weights(sample_weight, y.shape[0])
    return _auc(s, w * y, w * (1 - y))


def brier(y_true, y_prob, sample_weight=None) -> float:
    """Brier score ``Σ w (p − y)² / Σ w``.

    Parameters
    ----------
    y_true : array_like, shape (N,)
        Labels in ``[0, 1]`` (0/1 for classification).
    y_prob : array_like, shape (N,)
        Predicted probabilities.
    sample_weight : array_like, shape (N,), optional

    Returns
    -------
    float
    """
    y = _vec(y_true, "y_true")
    p = _vec(y_prob, "y_prob", y.shape[0])
    w = _weights(sample_weight, y.shape[0])
    return float(_div(np.sum(w * (p - y) ** 2), np.sum(w), np.nan))


def mae(y_true, y_pred, sample_weight=None) -> float:
    """Mean absolute error ``Σ w |ŷ − y| / Σ w``.

    Parameters
    ----------
    y_true, y_pred : array_like, shape (N,)
    sample_weight : array_like, shape (N,), optional

    Returns
    -------
    float
    """
    y = _vec(y_true, "y_true")
    p = _vec(y_pred, "y_pred", y.shape[0])
    w = _weights(sample_weight, y.shape[0])
    return float(_div(np.sum(w * np.abs(p - y)), np.sum(w), np.nan))


def _uniform_bins(p: np.ndarray, n_bins: int) -> np.ndarray:
    return np.minimum((np.clip(p, 0.0, 1.0) * n_bins).astype(np.int64), n_bins - 1)


def _quantile_bins(cum_w: np.ndarray, w_level: np.ndarray, total: float, n_bins: int) -> np.ndarray:
    """Equal-frequency bin of each score level: ``#{k ∈ 1..B−1 : k·W ≤ B·F⁻}``.

    ``F⁻`` is the weight strictly below the level (``cum_w − w_level``), ``W`` the total.
    """
    below = n_bins * (cum_w - w_level)
    return np.searchsorted(np.arange(1, n_bins) * float(total), below, side="right")


def ece(y_true, y_prob, sample_weight=None, *, n_bins: int = 10,
        strategy: str = "uniform") -> float:
    """Expected calibration error ``Σ_b (n_b/N) |acc_b − conf_b|``.

    Parameters
    ----------
    y_true : array_like, shape (N,)
        Labels in ``[0, 1]`` (0/1 outcomes; ``acc_b`` is their weighted mean in bin ``b``).
    y_prob : array_like, shape (N,)
        Predicted probabilities (``conf_b`` is their weighted mean in bin ``b``).
    sample_weight : array_like, shape (N,), optional
    n_bins : int, default 10
    strategy : {"uniform", "quantile"}
        Equal-width bins ``[k/B, (k+1)/B)`` (last closed) or equal-frequency bins
        ``(e_k, e_{k+1}]`` with ``e_k`` the inverted-CDF ``k/B`` quantile (ties share a bin). See
        the module notes.

    Returns
    -------
    float
        ``Σ_b |Σ_{i∈b} w_i (y_i − p_i)| / Σ_i w_i``; ``nan`` for zero total weight.
    """
    y = _vec(y_true, "y_true")
    p = _vec(y_prob, "y_prob", y.shape[0])
    w = _weights(sample_weight, y.shape[0])
    n_bins = _check_bins(n_bins)
    total = np.sum(w)
    if strategy == "uniform":
        b = _uniform_bins(p, n_bins)
        diff = np.bincount(b, weights=w * (y - p), minlength=n_bins)
    elif strategy == "quantile":
        lv = _ScoreLevels(p)
        wl = lv.reduce(w[lv.order])
        dl = lv.reduce((w * (y - p))[lv.order])
        b = _quantile_bins(np.cumsum(wl), wl, total, n_bins)
        diff = np.bincount(b, weights=dl, minlength=n_bins)
    else:
        raise BadInput(f"strategy must be 'uniform' or 'quantile', got {strategy!r}")
    return float(_div(np.sum(np.abs(diff)), total, np.nan))


def _check_bins(n_bins) -> int:
    if int(n_bins) != n_bins or n_bins < 1:
        raise BadInput(f"n_bins must be a positive integer, got {n_bins!r}")
    return int(n_bins)


# --------------------------------------------------------------------------------------------
# cluster bootstrap
# --------------------------------------------------------------------------------------------

def _codes(clusters, n: int) -> tuple[np.ndarray, np.ndarray]:
    c = np.asarray(clusters)
    if c.ndim != 1 or c.shape[0] != n:
        raise BadInput(f"clusters must be one label per row ({n}), got shape {c.shape}")
    if n == 0:
        raise BadInput("no rows")
    ids, codes = np.unique(c, return_inverse=True)
    return ids, codes.reshape(-1)


def _cluster_strata(strata, codes: np.ndarray, n_clusters: int) -> np.ndarray:
    """Stratum code per cluster (``(C,)`` int); a cluster must lie in one stratum."""
    s = np.asarray(strata)
    if s.ndim != 1 or s.shape[0] != codes.shape[0]:
        raise BadInput(f"strata must be one label per row ({codes.shape[0]}), got shape {s.shape}")
    _, scodes = np.unique(s, return_inverse=True)
    scodes = scodes.reshape(-1)
    per = np.full(n_clusters, -1, dtype=np.int64)
    per[codes] = scodes
    if np.any(per[codes] != scodes):
        raise BadInput("a cluster spans several strata: strata must be constant within a cluster")
    return per


def cluster_multiplicities(clusters, *, n_resamples: int = 1000, rng: np.random.Generator,
                           strata=None) -> tuple[np.ndarray, np.ndarray]:
    """Draw the resampling design of a (stratified) cluster bootstrap.

    Parameters
    ----------
    clusters : array_like, shape (N,)
        Cluster label of each row (scene or object id; any sortable labels).
    n_resamples : int, default 1000
        Number of resamples ``B``.
    rng : numpy.random.Generator
        The only source of randomness: one ``rng.integers(0, n_s, size=(B, n_s))`` call per
        stratum (the indices of the drawn clusters, counted into multiplicities), strata in sorted
        label order.
    strata : array_like, shape (N,), optional
        Stratum of each row (e.g. scene category), constant within a cluster. Each stratum's
        ``n_s`` clusters are resampled ``n_s`` times with replacement, uniformly.

    Returns
    -------
    cluster_ids : numpy.ndarray, shape (C,)
        The sorted unique cluster labels (column order of ``M``).
    M : numpy.ndarray of int64, shape (B, C)
        ``M[b, c]``: how many times cluster ``c`` is drawn in resample ``b``. Each row sums to
        ``C`` and, within a stratum, to the stratum's number of clusters.
    """
    if int(n_resamples) != n_resamples or n_resamples < 1:
        raise BadInput(f"n_resamples must be a positive integer, got {n_resamples!r}")
    B = int(n_resamples)
    ids, codes = _codes(clusters, np.asarray(clusters).shape[0])
    C = ids.shape[0]
    per = np.zeros(C, dtype=np.int64) if strata is None else _cluster_strata(strata, codes, C)
    M = np.zeros((B, C), dtype=np.int64)
    for s in range(int(per.max()) + 1):
        members = np.flatnonzero(per == s)
        k = members.shape[0]
        if k:
            # k uniform draws with replacement per resample, counted: Multinomial(k, 1/k each)
            draws = rng.integers(0, k, size=(B, k)) + (np.arange(B) * k)[:, None]
            M[:, members] = np.bincount(draws.reshape(-1), minlength=B * k).reshape(B, k)
    return ids, M


@dataclass(frozen=True)
class BootstrapResult:
    """Outcome of :func:`cluster_bootstrap`.

    Attributes
    ----------
    estimate : float
        The metric on the original rows.
    low, high : float
        Percentile interval ``quantile(replicates, [α/2, 1 − α/2])`` over defined replicates
        (``nan`` if none is defined).
    alpha : float
    replicates : numpy.ndarray, shape (B,)
        The metric in every resample (``nan`` where undefined).
    n_undefined : int
        Number of ``nan`` replicates left out of the interval.
    cluster_ids : numpy.ndarray, shape (C,)
        Sorted unique cluster labels (column order of ``multiplicities``).
    multiplicities : numpy.ndarray of int64, shape (B, C), or None
        The resampling design (kept when ``return_multiplicities`` or when it was passed in).
    """

    estimate: float
    low: float
    high: float
    alpha: float
    replicates: np.ndarray
    n_undefined: int
    cluster_ids: np.ndarray
    multiplicities: np.ndarray | None = None


def _replicates(metric: str, y: np.ndarray, p: np.ndarray, w: np.ndarray, codes: np.ndarray,
                C: int, M: np.ndarray, threshold: float, n_bins: int,
                zero_division: float) -> np.ndarray:
    """The named metric for every row of ``M`` (``(B, C)``), vectorised; returns ``(B,)``."""
    Mf = M.astype(float)
    if metric in _LABEL_METRICS:
        yh = (p >= threshold).astype(float)
        S = np.stack([np.bincount(codes, weights=w * a, minlength=C) for a in
                      (y * yh, (1 - y) * yh, y * (1 - yh), (1 - y) * (1 - yh))], axis=1)
        R = Mf @ S                                               # (B, 4): tp, fp, fn, tn
        return _from_counts(metric, R[:, 0], R[:, 1], R[:, 2], R[:, 3], zero_division)
    if metric in ("brier", "mae"):
        loss = (p - y) ** 2 if metric == "brier" else np.abs(p - y)
        S = np.stack([np.bincount(codes, weights=w * loss, minlength=C),
                      np.bincount(codes, weights=w, minlength=C)], axis=1)
        R = Mf @ S
        return _div(R[:, 0], R[:, 1], np.nan)
    if metric == "ece_uniform":
        b = _uniform_bins(p, n_bins)
        D = np.bincount(codes * n_bins + b, weights=w * (y - p),
                        minlength=C * n_bins).reshape(C, n_bins)
        W = np.bincount(codes, weights=w, minlength=C)
        return _div(np.abs(Mf @ D).sum(axis=1), Mf @ W, np.nan)
    if metric in ("roc_auc", "weighted_auc"):
        return _auc_replicates(y, p, w, codes, Mf)
    if metric == "ece_quantile":
        return _ece_quantile_replicates(y, p, w, codes, Mf, n_bins)
    raise BadInput(f"unknown metric {metric!r}; named metrics are {METRICS}")


def _blocks(n_rows: int, n_resamples: int):
    """Slices of resamples such that a block's row-weight matrix stays cache-sized."""
    step = max(1, _CHUNK_ELEMS // max(n_rows, 1))
    for b0 in range(0, n_resamples, step):
        yield slice(b0, min(b0 + step, n_resamples))


def _auc_replicates(y, p, w, codes, Mf) -> np.ndarray:
    """AUC for every resample (row of ``Mf``), one sort of the scores done once.

    The positive copies (``w·y > 0``) and the negative copies (``w·(1 − y) > 0``) of the rows are
    separated; the negatives are sorted by score once and every positive gets, once, the
    positions ``lo`` / ``hi`` of its score among them. A resample's numerator is then
    ``Σ_pos W⁺_i (F⁻[lo_i] + ½ (F⁻[hi_i] − F⁻[lo_i]))`` with ``F⁻`` the cumulative resampled
    negative weight: a gather, a cumulative sum and two gathers per resample. A row with a
    fractional label is in both sets and meets its own negative copy as a tie (A5).
    """
    pw, nw = w * y, w * (1 - y)
    order = np.argsort(p, kind="stable")
    ip, ineg = order[pw[order] > 0], order[nw[order] > 0]     # both sorted by score
    sn = p[ineg]
    lo = np.searchsorted(sn, p[ip], side="left")
    hi = np.searchsorted(sn, p[ip], side="right")
    ties = bool(np.any(hi > lo))
    cpos, cneg, wpos, wneg = codes[ip], codes[ineg], pw[ip], nw[ineg]
    unit_neg = bool(np.all(wneg == 1))
    unit_pos = bool(np.all(wpos == 1))
    C = Mf.shape[1]
    Ppos = np.bincount(cpos, weights=wpos, minlength=C)
    Pneg = np.bincount(cneg, weights=wneg, minlength=C)
    den = (Mf @ Ppos) * (Mf @ Pneg)
    num = np.empty(Mf.shape[0])
    for sl in _blocks(ineg.shape[0] + ip.shape[0], Mf.shape[0]):
        Mb = Mf[sl]
        Wn = np.take(Mb, cneg, axis=1)
        if not unit_neg:
            Wn *= wneg
        F = np.zeros((Wn.shape[0], Wn.shape[1] + 1))
        np.cumsum(Wn, axis=1, out=F[:, 1:])
        G = np.take(F, lo, axis=1)
        if ties:
            G += np.take(F, hi, axis=1)
            G *= 0.5
        Wp = np.take(Mb, cpos, axis=1)
        if not unit_pos:
            Wp *= wpos
        num[sl] = np.vecdot(Wp, G)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(den > 0, num / np.where(den > 0, den, 1.0), np.nan)


def _ece_quantile_replicates(y, p, w, codes, Mf, n_bins: int) -> np.ndarray:
    """Equal-frequency ECE for every resample, edges recomputed per resample.

    Rows are sorted by score once (runs of equal score form levels). Per resample: the level
    weights ``W_u`` and level sums ``D_u = Σ w (y − p)``, their exclusive cumulative sums, the
    first level of each bin by a binary search of ``k·W`` in ``n_bins·F⁻`` (the bin rule of
    :func:`ece`), and the bin sums of ``D`` by one ``np.add.reduceat``.
    """
    lv = _ScoreLevels(p)
    cs = codes[lv.order]
    ws = w[lv.order]
    unit = bool(np.all(ws == 1))
    diff = (w * (y - p))[lv.order]
    U = lv.starts.shape[0]
    ks = np.arange(1, n_bins, dtype=float)
    out = np.empty(Mf.shape[0])
    for sl in _blocks(2 * cs.shape[0], Mf.shape[0]):
        Mb = Mf[sl]
        Wr = np.take(Mb, cs, axis=1)
        nb = Wr.shape[0]
        Dl = lv.reduce(Wr * diff)
        Wl = lv.reduce(Wr if unit else Wr * ws)
        Fw = np.cumsum(Wl, axis=1)
        total = Fw[:, -1].copy()
        Fw -= Wl                                              # weight strictly below each level
        Fw *= n_bins
        # first level of bin k (k = 1..B-1): the smallest u with B·F⁻_u >= k·W (rule of ece())
        q = ks[None, :] * total[:, None]
        if nb == 1:
            first = np.searchsorted(Fw[0], q[0], side="left")[None, :]
        else:
            span = float(n_bins) * float(total.max(initial=0.0)) + 1.0
            offs = np.arange(nb) * span
            first = (np.searchsorted((Fw + offs[:, None]).reshape(-1), (q + offs[:, None]).reshape(-1),
                                     side="left").reshape(nb, n_bins - 1)
                     - (np.arange(nb) * U)[:, None])
        starts = np.concatenate([np.zeros((nb, 1), dtype=np.int64),
                                 np.clip(first, 0, U)], axis=1)  # (nb, B) first level per bin
        ends = np.concatenate([starts[:, 1:], np.full((nb, 1), U, dtype=np.int64)], axis=1)
        # one zero pad column per row keeps every start index (≤ U) inside the row
        Dp = np.zeros((nb, U + 1))
        Dp[:, :U] = Dl
        flat = (starts + (np.arange(nb) * (U + 1))[:, None]).reshape(-1)
        sums = np.add.reduceat(Dp.reshape(-1), flat)
        sums[(ends <= starts).reshape(-1)] = 0.0              # empty bins (reduceat gives a[i])
        out[sl] = _div(np.abs(sums.reshape(nb, n_bins)).sum(axis=1), total, np.nan)
    return out


def _rows_of(M_row: np.ndarray, order: np.ndarray, starts: np.ndarray,
             sizes: np.ndarray) -> np.ndarray:
    """Row indices of one resample: cluster ``c``'s rows repeated ``M_row[c]`` times."""
    cl = np.repeat(np.arange(M_row.shape[0]), M_row)
    lens = sizes[cl]
    offs = np.cumsum(lens) - lens
    pos = np.arange(int(lens.sum())) - np.repeat(offs, lens) + np.repeat(starts[cl], lens)
    return order[pos]


def cluster_bootstrap(metric: str | Callable, y, p, clusters, *, n_resamples: int = 1000,
                      rng: np.random.Generator | None = None, strata=None, alpha: float = 0.05,
                      sample_weight=None, threshold: float = 0.5, n_bins: int = 10,
                      zero_division: float = 0.0, multiplicities: np.ndarray | None = None,
                      return_multiplicities: bool = False,
                      weights_to_fn: bool = False) -> BootstrapResult:
    """Cluster (optionally stratified) bootstrap of a metric: estimate and percentile interval.

    Parameters
    ----------
    metric : str or callable
        A name from :data:`METRICS` (vectorised: per-cluster sufficient statistics for the label
        metrics, Brier, MAE and equal-width ECE, so a resample is a ``(C,)`` weighted sum; for AUC
        and equal-frequency ECE the rows are sorted by score once and each block of resamples
        becomes a matrix of row weights ``M[b, cluster(i)]·w_i``), or a callable. A callable is
        called once per resample (a Python loop) as ``fn(y_b, p_b)`` on the explicitly stacked
        rows (``fn(y_b, p_b, sample_weight=w_b)`` when ``sample_weight`` is given), or as
        ``fn(y, p, w)`` with the row multiplicities as weights when ``weights_to_fn``.
    y : array_like, shape (N,)
        Labels: 0/1 for the label metrics, ``roc_auc`` and ECE; ``[0, 1]`` for ``weighted_auc``;
        any real for ``mae``. Callables receive it unchanged.
    p : array_like, shape (N,) (any leading-axis array for a callable)
        Scores / probabilities / predictions. The label metrics use ``p >= threshold``.
    clusters : array_like, shape (N,)
        Cluster label per row; clusters are resampled whole.
    n_resamples : int, default 1000
    rng : numpy.random.Generator
        Required unless ``multiplicities`` is given.
    strata : array_like, shape (N,), optional
        Stratum per row, constant within a cluster (see :func:`cluster_multiplicities`).
    alpha : float, default 0.05
        ``1 − alpha`` percentile interval.
    sample_weight : array_like, shape (N,), optional
        Row weights, multiplied by the cluster multiplicities.
    threshold : float, default 0.5
        Decision threshold of the label metrics.
    n_bins : int, default 10
        ECE bins.
    zero_division : float, default 0.0
        Value of precision / recall / F1 when undefined.
    multiplicities : numpy.ndarray, shape (B, C), optional
        A design from :func:`cluster_multiplicities` on the same ``clusters`` (to share the
        resamples between metrics or between two methods for paired differences).
    return_multiplicities : bool, default False
        Keep the ``(B, C)`` design in the result.
    weights_to_fn : bool, default False
        See ``metric``.

    Returns
    -------
    BootstrapResult
    """
    yv = np.asarray(y, dtype=float)
    pv = np.asarray(p) if callable(metric) else _vec(p, "p", yv.shape[0])
    if yv.ndim != 1 or pv.shape[:1] != yv.shape:
        raise BadInput(f"y and p must have the same number of rows, got {yv.shape} and {pv.shape}")
    n = yv.shape[0]
    if not (0 < alpha < 1):
        raise BadInput(f"alpha must lie in (0, 1), got {alpha!r}")
    w = _weights(sample_weight, n)
    ids, codes = _codes(clusters, n)
    C = ids.shape[0]
    if multiplicities is None:
        if rng is None:
            raise BadInput("rng is required to draw the resamples")
        _, M = cluster_multiplicities(clusters, n_resamples=n_resamples, rng=rng, strata=strata)
        keep = return_multiplicities
    else:
        M = np.asarray(multiplicities)
        if M.ndim != 2 or M.shape[1] != C or np.any(M < 0):
            raise BadInput(f"multiplicities must be a non-negative (B, {C}) array, got {M.shape}")
        keep = True
    ones = np.ones((1, C), dtype=np.int64)

    if callable(metric):
        order = np.argsort(codes, kind="stable")
        sizes = np.bincount(codes, minlength=C)
        starts = np.cumsum(sizes) - sizes

        def one(m_row):
            if weights_to_fn:
                return float(metric(yv, pv, m_row[codes] * w))
            rows = _rows_of(m_row, order, starts, sizes)
            if sample_weight is None:
                return float(metric(yv[rows], pv[rows]))
            return float(metric(yv[rows], pv[rows], sample_weight=w[rows]))

        est = one(ones[0])
        reps = np.array([one(m) for m in M], dtype=float)
    else:
        if metric not in METRICS:
            raise BadInput(f"unknown metric {metric!r}; named metrics are {METRICS}")
        if metric in _LABEL_METRICS or metric in ("roc_auc", "ece_uniform", "ece_quantile"):
            _binary(yv, "y")
        elif metric == "weighted_auc" or metric == "brier":
            _unit(yv, "y")
        else:
            _vec(yv, "y")
        nb = _check_bins(n_bins)
        args = (yv, pv, w, codes, C)
        est = float(_replicates(metric, *args, ones, threshold, nb, zero_division)[0])
        reps = np.asarray(_replicates(metric, *args, M, threshold, nb, zero_division), dtype=float)

    ok = np.isfinite(reps)
    if ok.any():
        low, high = np.quantile(reps[ok], [alpha / 2, 1 - alpha / 2])
    else:
        low = high = np.nan
    return BootstrapResult(estimate=est, low=float(low), high=float(high), alpha=float(alpha),
                           replicates=reps, n_undefined=int((~ok).sum()), cluster_ids=ids,
                           multiplicities=M if keep else None)


def per_cluster(values, clusters, *, reduce: str = "mean") -> tuple[np.ndarray, np.ndarray]:
    """Per-cluster sums or means of a row quantity (e.g. outcomes, to build paired differences).

    Parameters
    ----------
    values : array_like, shape (N,)
    clusters : array_like, shape (N,)
    reduce : {"mean", "sum"}

    Returns
    -------
    cluster_ids : numpy.ndarray, shape (C,)
        Sorted unique cluster labels.
    out : numpy.ndarray, shape (C,)
    """
    v = _vec(values, "values")
    ids, codes = _codes(clusters, v.shape[0])
    s = np.bincount(codes, weights=v, minlength=ids.shape[0])
    if reduce == "sum":
        return ids, s
    if reduce == "mean":
        return ids, s / np.bincount(codes, minlength=ids.shape[0])
    raise BadInput(f"reduce must be 'mean' or 'sum', got {reduce!r}")


# --------------------------------------------------------------------------------------------
# paired comparisons
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class SignFlipResult:
    """Outcome of :func:`sign_flip_test`.

    Attributes
    ----------
    p_value : float
    statistic : float
        Observed ``|Σ d|`` (over all clusters; zeros add nothing).
    n_nonzero : int
        Clusters with ``d ≠ 0`` (the ones whose signs are flipped).
    method : str
        ``"exact"`` or ``"monte_carlo"`` (or ``"trivial"`` when every ``d`` is zero: p = 1).
    n_draws : int
        Monte-Carlo sign draws (0 when exact).
    """

    p_value: float
    statistic: float
    n_nonzero: int
    method: str
    n_draws: int


def _signed_sums(a: np.ndarray) -> np.ndarray:
    """All ``2^len(a)`` values of ``Σ ± a_i`` (enumerated by doubling)."""
    s = np.zeros(1)
    for v in a:
        s = np.concatenate([s + v, s - v])
    return s


def sign_flip_test(d, *, max_exact: int = 30, n_mc: int = 100_000,
                   rng: np.random.Generator | None = None, method: str = "auto") -> SignFlipResult:
    """Two-sided paired sign-flip (randomisation) test of per-cluster differences.

    Under the null, each cluster's difference is symmetric about zero, so its sign is
    exchangeable. Statistic ``T = |Σ d_c|`` (equivalently ``|mean d|``).

    Parameters
    ----------
    d : array_like, shape (n,)
        Per-cluster differences (e.g. method A minus method B, per scene or layout; see
        :func:`per_cluster`).
    max_exact : int, default 30
        With ``method="auto"``, exact enumeration up to this many non-zero differences
        (meet-in-the-middle: memory and time ``O(2^{n/2} n)``), Monte Carlo beyond.
    n_mc : int, default 100000
        Monte-Carlo sign draws (standard error of p about ``sqrt(p(1−p)/n_mc)``: ≤ 0.0016).
    rng : numpy.random.Generator, optional
        Required for the Monte-Carlo path.
    method : {"auto", "exact", "monte_carlo"}

    Returns
    -------
    SignFlipResult
        Exact: ``#{signs: T ≥ T_obs} / 2^n``. Monte Carlo: ``(1 + #{T_b ≥ T_obs}) / (n_mc + 1)``.
    """
    dv = _vec(d, "d")
    nz = dv[dv != 0]
    n = nz.shape[0]
    t_obs = abs(float(np.sum(dv)))
    if n == 0:
        return SignFlipResult(1.0, t_obs, 0, "trivial", 0)
    a = np.abs(nz)
    tol = 1e-9 * float(a.sum())
    if t_obs <= tol:  # Σd = 0: every sign pattern reaches |T| >= T_obs (and hi/lo would overlap)
        return SignFlipResult(1.0, t_obs, n, "exact" if n <= max_exact or method == "exact"
                              else "monte_carlo", 0)
    if method == "auto":
        method = "exact" if n <= max_exact else "monte_carlo"
    if method == "exact":
        if n > 44:
            raise BadInput(f"exact enumeration of 2^{n} sign patterns is too large; use Monte Carlo")
        h = n // 2
        s1 = _signed_sums(a[:h])
        s2 = np.sort(_signed_sums(a[h:]))
        thr = t_obs - tol
        # count pairs with s1 + s2 >= thr or s1 + s2 <= -thr (disjoint since thr > 0)
        hi = s2.shape[0] - np.searchsorted(s2, thr - s1, side="left")
        lo = np.searchsorted(s2, -thr - s1, side="right")
        count = int(hi.sum() + lo.sum())
        return SignFlipResult(count / float(2 ** n), t_obs, n, "exact", 0)
    if method != "monte_carlo":
        raise BadInput(f"method must be 'auto', 'exact' or 'monte_carlo', got {method!r}")
    if rng is None:
        raise BadInput("rng is required for the Monte-Carlo sign-flip test")
    if int(n_mc) != n_mc or n_mc < 1:
        raise BadInput(f"n_mc must be a positive integer, got {n_mc!r}")
    n_mc = int(n_mc)
    step = max(1, 4_000_000 // n)
    hits = 0
    for b0 in range(0, n_mc, step):
        k = min(step, n_mc - b0)
        signs = rng.integers(0, 2, size=(k, n), dtype=np.int8) * 2 - 1
        hits += int(np.count_nonzero(np.abs(signs @ a) >= t_obs - tol))
    return SignFlipResult((1 + hits) / (n_mc + 1), t_obs, n, "monte_carlo", n_mc)


def holm(p_values) -> np.ndarray:
    """Holm–Bonferroni step-down adjusted p-values.

    Parameters
    ----------
    p_values : array_like, shape (m,)
        Unadjusted p-values of one family, in ``[0, 1]``.

    Returns
    -------
    numpy.ndarray, shape (m,)
        ``p̃_(i) = min(1, max_{j≤i} (m − j + 1) p_(j))`` in the input order (ties in the input
        get equal adjusted values); reject where ``p̃ ≤ α``.
    """
    p = _unit(p_values, "p_values")
    m = p.shape[0]
    order = np.argsort(p, kind="stable")
    adj = np.minimum(1.0, np.maximum.accumulate((m - np.arange(m)) * p[order]))
    out = np.empty(m)
    out[order] = adj
    return out


# --------------------------------------------------------------------------------------------
# proportions
# --------------------------------------------------------------------------------------------

def wilson_interval(k, n, *, alpha: float = 0.05) -> tuple[np.ndarray | float, np.ndarray | float]:
    """Wilson score interval of a binomial proportion.

    Parameters
    ----------
    k : int or array_like
        Successes (broadcast with ``n``).
    n : int or array_like
        Trials; ``n = 0`` gives ``(nan, nan)``.
    alpha : float, default 0.05
        ``z = scipy.stats.norm.ppf(1 − alpha/2)``.

    Returns
    -------
    (low, high) : floats or numpy.ndarray
        ``(k + z²/2)/(n + z²) ∓ z/(n + z²)·sqrt(k(n − k)/n + z²/4)``, clipped to ``[0, 1]``;
        exactly 0 (1) for ``k = 0`` (``k = n``).
    """
    k_a = np.asarray(k, dtype=float)
    n_a = np.asarray(n, dtype=float)
    if np.any(k_a < 0) or np.any(k_a > n_a):
        raise BadInput("need 0 <= k <= n")
    if not (0 < alpha < 1):
        raise BadInput(f"alpha must lie in (0, 1), got {alpha!r}")
    z = norm.ppf(1 - alpha / 2)
    z2 = z * z
    with np.errstate(divide="ignore", invalid="ignore"):
        centre = (k_a + z2 / 2) / (n_a + z2)
        half = z / (n_a + z2) * np.sqrt(k_a * (n_a - k_a) / n_a + z2 / 4)
        # k = 0 and k = n have exact limits 0 and 1 (the formula gives them up to rounding)
        low = np.where(k_a == 0, 0.0, np.clip(centre - half, 0.0, 1.0))
        high = np.where(k_a == n_a, 1.0, np.clip(centre + half, 0.0, 1.0))
        low = np.where(n_a > 0, low, np.nan)
        high = np.where(n_a > 0, high, np.nan)
    if low.ndim == 0:
        return float(low), float(high)
    return low, high


@dataclass(frozen=True)
class AcceptanceRow:
    """Coverage and accepted precision at one acceptance threshold (see :func:`acceptance_table`).

    Attributes
    ----------
    threshold : float
    n : int
        Rows considered.
    n_accepted : int
        Rows with ``score >= threshold`` (and the gate, if any).
    n_correct : int
        Accepted rows with label 1.
    coverage, coverage_low, coverage_high : float
        ``n_accepted / n`` and its Wilson interval.
    precision, precision_low, precision_high : float
        ``n_correct / n_accepted`` and its Wilson interval (``nan`` when nothing is accepted).
    """

    threshold: float
    n: int
    n_accepted: int
    n_correct: int
    coverage: float
    coverage_low: float
    coverage_high: float
    precision: float
    precision_low: float
    precision_high: float


def acceptance_table(y_true, score, *, thresholds: Sequence[float] = (0.60, 0.72, 0.82),
                     gate=None, alpha: float = 0.05) -> list[AcceptanceRow]:
    """Coverage (fraction accepted) and precision among accepted at acceptance thresholds.

    Parameters
    ----------
    y_true : array_like, shape (N,)
        0/1 outcomes (grasp success / feasibility).
    score : array_like, shape (N,)
        Calibrated probability; a row is accepted when ``score >= threshold`` (METHODS D).
    thresholds : sequence of float, default (0.60, 0.72, 0.82)
        The acceptance levels of papers/000.
    gate : array_like of bool, shape (N,), optional
        Further acceptance conditions (clearance, reach), ANDed with the threshold.
    alpha : float, default 0.05
        Wilson interval level (rows treated as independent).

    Returns
    -------
    list of AcceptanceRow
        One per threshold, in the given order.
    """
    y = _binary(y_true)
    s = _vec(score, "score", y.shape[0])
    g = np.ones(y.shape[0], dtype=bool) if gate is None else np.asarray(gate, dtype=bool)
    if g.shape != y.shape:
        raise BadInput(f"gate must have shape {y.shape}, got {g.shape}")
    n = int(y.shape[0])
    rows = []
    for t in thresholds:
        acc = (s >= t) & g
        k = int(acc.sum())
        c = int((acc & (y == 1)).sum())
        cl, ch = wilson_interval(k, n, alpha=alpha)
        pl, ph = wilson_interval(c, k, alpha=alpha) if k else (np.nan, np.nan)
        rows.append(AcceptanceRow(float(t), n, k, c, k / n if n else np.nan, cl, ch,
                                  c / k if k else np.nan, float(pl), float(ph)))
    return rows
