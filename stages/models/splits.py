"""Outer folds and inner validation splits that never split a cluster (METHODS A5, C, E).

A *group* is the unit that must not be shared between training and held-out rows: a scene
(``frame_id``) for the scene forest, an object (``object_id``) for the patch-pair regression.
Both functions take one group label per row and assign whole groups.

Determinism
-----------
The assignment depends only on ``seed`` and the **set** of group names (and, with ``strata``,
each group's stratum): the unique names are sorted, then shuffled by a generator seeded with
``np.random.SeedSequence(seed, spawn_key=(tag,))`` (``tag`` a stable 32-bit hash naming the
function), so it is the same for any row order, batch size or worker count. Adding or removing
a group may change the assignment of others (the permutation is of the whole sorted set).

Stratification
--------------
With ``strata`` (e.g. scene category; constant within a group), the groups of each stratum
(strata in sorted order) are shuffled separately and dealt round-robin to the folds, the deal
continuing from fold to fold across strata. Every fold then holds ``floor`` or ``ceil`` of
``n_s / n_folds`` groups of each stratum ``s`` and the fold sizes (in groups) differ by at most
one overall. Fold sizes are balanced in groups, not in rows.
"""
from __future__ import annotations

import numpy as np

from graspforge import seeds as seeding
from graspforge.stages.common.errors import BadInput

__all__ = ["group_folds", "inner_split"]


def _rng(seed: int, name: str) -> np.random.Generator:
    try:
        return seeding.rng(seed, name, namespace="graspforge.splits")
    except ValueError as exc:
        raise BadInput(str(exc)) from None


def _labels(values, name: str, n: int | None = None) -> np.ndarray:
    """One label per row as a 1-D numpy array; nulls are refused (np.unique needs an order)."""
    a = np.asarray(values)
    if a.ndim != 1:
        raise BadInput(f"{name} must be one label per row (1-D), got shape {a.shape}")
    if n is not None and a.shape[0] != n:
        raise BadInput(f"{name} has {a.shape[0]} rows, expected {n}")
    if a.dtype == object and any(v is None for v in a):
        raise BadInput(f"{name} holds missing (null) labels")
    if a.dtype.kind == "f" and np.isnan(a).any():
        raise BadInput(f"{name} holds NaN labels")
    return a


def _groups(groups) -> tuple[np.ndarray, np.ndarray]:
    g = _labels(groups, "groups")
    try:
        ids, codes = np.unique(g, return_inverse=True)
    except TypeError as e:                      # mixed, unorderable labels
        raise BadInput(f"groups must be labels of one kind (e.g. all strings): {e}") from None
    if ids.shape[0] < 2:
        raise BadInput(f"need at least 2 distinct groups to split, got {ids.shape[0]}: a split "
                       "by groups cannot hold out anything without emptying the training part")
    return ids, codes.reshape(-1)


def group_folds(groups, n_folds: int, *, seed: int, strata=None) -> np.ndarray:
    """Fold index of every row, whole groups per fold (outer cross-validation by scene or object).

    Parameters
    ----------
    groups : array_like, shape (N,)
        Group label per row (scene ids or object ids; any sortable labels, e.g. strings).
    n_folds : int
        Requested number of folds, at least 2; clipped to the number of distinct groups.
    seed : int
        Non-negative seed; with the set of groups it fixes the assignment.
    strata : array_like, shape (N,), optional
        Stratum per row (e.g. object category), constant within a group; each stratum's groups
        are spread round-robin over the folds (see the module notes).

    Returns
    -------
    numpy.ndarray of int32, shape (N,)
        Fold of each row in ``0 .. min(n_folds, G) − 1``; every fold holds at least one group.

    Raises
    ------
    BadInput
        Fewer than 2 groups, ``n_folds < 2``, or a stratum that varies within a group.
    """
    if isinstance(n_folds, bool) or int(n_folds) != n_folds or n_folds < 2:
        raise BadInput(f"n_folds must be an integer >= 2, got {n_folds!r}")
    ids, codes = _groups(groups)
    G = ids.shape[0]
    k = min(int(n_folds), G)
    rng = _rng(seed, "group_folds")
    if strata is None:
        per = np.zeros(G, dtype=np.int64)
    else:
        s = _labels(strata, "strata", codes.shape[0])
        _, scodes = np.unique(s, return_inverse=True)
        scodes = scodes.reshape(-1)
        per = np.full(G, -1, dtype=np.int64)
        per[codes] = scodes
        if np.any(per[codes] != scodes):
            bad = ids[np.unique(codes[per[codes] != scodes])][:3]
            raise BadInput("strata must be constant within a group; groups with several strata: "
                           + ", ".join(map(str, bad)))
    fold_of = np.empty(G, dtype=np.int32)
    dealt = 0
    for st in np.unique(per):                                 # sorted stratum codes
        members = np.flatnonzero(per == st)                   # sorted group order
        shuffled = members[rng.permutation(members.shape[0])]
        fold_of[shuffled] = (dealt + np.arange(shuffled.shape[0])) % k
        dealt += shuffled.shape[0]
    return fold_of[codes]


def inner_split(groups, *, validation_fraction: float = 0.25, seed: int) -> np.ndarray:
    """Validation mask of an inner split by whole groups (e.g. for calibration or selection).

    Parameters
    ----------
    groups : array_like, shape (N,)
        Group label per row (the training part of an outer fold).
    validation_fraction : float, default 0.25
        Fraction of the **groups** (not rows) held out, in (0, 1). The number of validation
        groups is ``round(validation_fraction · G)`` clipped to ``[1, G − 1]``, so both parts
        hold at least one group.
    seed : int
        Non-negative seed; with the set of groups it fixes the split.

    Returns
    -------
    numpy.ndarray of bool, shape (N,)
        True for rows of validation groups.

    Raises
    ------
    BadInput
        Fewer than 2 groups, or a fraction outside (0, 1).
    """
    f = float(validation_fraction)
    if not 0.0 < f < 1.0:
        raise BadInput(f"validation_fraction must lie in (0, 1), got {validation_fraction!r}")
    ids, codes = _groups(groups)
    G = ids.shape[0]
    n_val = int(min(max(round(f * G), 1), G - 1))
    chosen = _rng(seed, "inner_split").permutation(G)[:n_val]
    is_val = np.zeros(G, dtype=bool)
    is_val[chosen] = True
    return is_val[codes]
