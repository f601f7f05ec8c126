"""Tests of the group-preserving splits (stages/models/splits.py).

Every property is checked on the group ids themselves (sets of names per fold), never against
values produced by the code under test.
"""
from __future__ import annotations

import numpy as np
import pytest
from graspforge.stages.common.errors import BadInput
from graspforge.stages.models.splits import group_folds, inner_split


def _rows(n_groups=23, seed=0, reps=(1, 9)):
    """Rows of ``n_groups`` named groups, uneven sizes, rows not grouped by group."""
    rng = np.random.default_rng(seed)
    names = np.array([f"scene_{i:03d}" for i in rng.permutation(1000)[:n_groups]])
    groups = np.repeat(names, rng.integers(*reps, n_groups))
    return groups[rng.permutation(groups.shape[0])]


def _fold_of_group(groups, folds):
    out = {}
    for g, f in zip(groups, folds):
        out.setdefault(g, set()).add(int(f))
    return out


def test_folds_never_share_a_group():
    groups = _rows()
    folds = group_folds(groups, 5, seed=7)
    assert folds.dtype == np.int32 and folds.shape == groups.shape
    assert set(folds.tolist()) == set(range(5))
    for a in range(5):
        for b in range(a + 1, 5):
            assert not set(groups[folds == a]) & set(groups[folds == b])
    # and every group lies in exactly one fold
    assert all(len(fs) == 1 for fs in _fold_of_group(groups, folds).values())
    # fold sizes (in groups) differ by at most one: 23 groups in 5 folds -> 4 or 5 each
    sizes = [len(set(groups[folds == f])) for f in range(5)]
    assert sorted(sizes) == [4, 4, 5, 5, 5]


def test_folds_deterministic_and_independent_of_row_order_and_duplication():
    groups = _rows(seed=1)
    ref = _fold_of_group(groups, group_folds(groups, 4, seed=3))
    perm = np.random.default_rng(5).permutation(groups.shape[0])
    shuffled = _fold_of_group(groups[perm], group_folds(groups[perm], 4, seed=3))
    assert shuffled == ref
    # the same set of groups with other row multiplicities (e.g. another batch) gives the same
    one_row_each = np.unique(groups)[::-1]
    assert _fold_of_group(one_row_each, group_folds(one_row_each, 4, seed=3)) == ref
    # python lists work too, and a different seed gives a different assignment
    assert _fold_of_group(groups, group_folds(list(groups), 4, seed=3)) == ref
    assert _fold_of_group(groups, group_folds(groups, 4, seed=4)) != ref


def test_n_folds_clipped_to_number_of_groups():
    groups = np.array(["b", "a", "c", "a", "b"])
    folds = group_folds(groups, 10, seed=0)
    assert sorted(set(folds.tolist())) == [0, 1, 2]
    assert len({frozenset(groups[folds == f]) for f in range(3)}) == 3
    assert all(len(groups[folds == f]) > 0 for f in range(3))


def test_strata_are_spread_over_folds():
    rng = np.random.default_rng(2)
    sizes = {"bottle": 10, "box": 7, "mug": 5}           # groups per category
    names, cats = [], []
    for cat, k in sizes.items():
        for i in range(k):
            n_rows = int(rng.integers(1, 6))
            names += [f"{cat}_{i}"] * n_rows
            cats += [cat] * n_rows
    perm = rng.permutation(len(names))
    groups, strata = np.array(names)[perm], np.array(cats)[perm]
    folds = group_folds(groups, 4, seed=11, strata=strata)
    for cat, k in sizes.items():
        per_fold = [len(set(groups[(folds == f) & (strata == cat)])) for f in range(4)]
        assert sum(per_fold) == k
        assert max(per_fold) - min(per_fold) <= 1, (cat, per_fold)
    totals = [len(set(groups[folds == f])) for f in range(4)]
    assert max(totals) - min(totals) <= 1
    assert all(len(fs) == 1 for fs in _fold_of_group(groups, folds).values())
    # row order does not matter with strata either
    p2 = np.random.default_rng(9).permutation(len(groups))
    assert (_fold_of_group(groups[p2], group_folds(groups[p2], 4, seed=11, strata=strata[p2]))
            == _fold_of_group(groups, folds))


def test_group_folds_bad_input():
    with pytest.raises(BadInput, match="at least 2 distinct groups"):
        group_folds(["only", "only"], 3, seed=0)
    with pytest.raises(BadInput, match="constant within a group"):
        group_folds(["a", "a", "b"], 2, seed=0, strata=["x", "y", "x"])
    with pytest.raises(BadInput, match="n_folds"):
        group_folds(["a", "b"], 1, seed=0)
    with pytest.raises(BadInput, match="null"):
        group_folds(np.array(["a", None, "b"], dtype=object), 2, seed=0)
    with pytest.raises(BadInput, match="strata has 2 rows"):
        group_folds(["a", "b", "c"], 2, seed=0, strata=["x", "y"])
    with pytest.raises(BadInput, match="seed"):
        group_folds(["a", "b"], 2, seed=-1)


def test_inner_split_by_whole_groups():
    groups = _rows(n_groups=8, seed=4)
    val = inner_split(groups, validation_fraction=0.25, seed=1)
    assert val.dtype == bool and val.shape == groups.shape
    v, t = set(groups[val]), set(groups[~val])
    assert not v & t and v | t == set(groups)
    assert len(v) == 2                                   # round(0.25 · 8)
    perm = np.random.default_rng(0).permutation(groups.shape[0])
    assert set(groups[perm][inner_split(groups[perm], validation_fraction=0.25, seed=1)]) == v
    assert any(set(groups[inner_split(groups, seed=s)]) != v for s in range(2, 6))


@pytest.mark.parametrize("n_groups, fraction, n_val", [(2, 0.1, 1), (2, 0.9, 1), (3, 0.99, 2),
                                                       (10, 0.5, 5), (10, 0.01, 1)])
def test_inner_split_keeps_a_group_on_each_side(n_groups, fraction, n_val):
    groups = np.array([f"o{i}" for i in range(n_groups)] * 2)
    val = inner_split(groups, validation_fraction=fraction, seed=0)
    assert len(set(groups[val])) == n_val and len(set(groups[~val])) == n_groups - n_val


def test_inner_split_bad_input():
    with pytest.raises(BadInput, match="at least 2 distinct groups"):
        inner_split(["a"], seed=0)
    for f in (0.0, 1.0, -0.2):
        with pytest.raises(BadInput, match="validation_fraction"):
            inner_split(["a", "b"], validation_fraction=f, seed=0)
