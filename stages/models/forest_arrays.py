"""Flat forest arrays, their vectorised traversal and deterministic npz files (private).

Layout (:class:`ForestArrays`): the nodes of all trees are concatenated, tree ``t`` starting at
``roots[t]``; ``left``/``right`` are global node offsets. A leaf points to itself
(``left[i] == right[i] == i``, ``feature[i] == 0``, ``threshold[i] == 0``), so one traversal step
is a no-op on a leaf and a level-synchronous loop of ``max_depth`` steps lands every
(row, tree) pair on its leaf without a branch. ``value`` holds the Laplace-smoothed leaf
probability with the normalised tree weight baked in, so ``p_RF(x) = Σ_t value[leaf_t(x)]``.

Comparisons follow scikit-learn exactly: inputs are cast to float32 and a row goes left iff
``x32 <= threshold`` (float64). For a float32 ``x`` that is the same as ``x32 <= t32`` with
``t32`` the largest float32 not above the threshold, so the hot loops compare in float32.

:func:`traverse_one` and :func:`traverse_batch` run the compiled kernel of
``_forest_kernel.c`` (loaded by ``_kernel.py``) when it is built and not disabled with
``GRASPFORGE_NO_KERNEL=1``, else their numpy implementations :func:`traverse_one_numpy` and
:func:`traverse_batch_numpy` (the reference the kernel is tested against); both give
bit-identical results.
"""
from __future__ import annotations

import io
import zipfile
from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "ForestArrays",
    "floor_float32",
    "read_npz",
    "traverse_batch",
    "traverse_batch_numpy",
    "traverse_one",
    "traverse_one_numpy",
    "npz_bytes",
]

#: Levels evaluated per step by the single-row path (a 2**k - 1 node block per tree and step;
#: 3 or 4; 3 measured slightly faster for 300 trees of depth 18).
BLOCK_LEVELS = 3
#: (row, tree) pairs per chunk of the batch traversal: keeps the state arrays cache-resident.
_PAIRS_PER_CHUNK = 1 << 16
#: Nodes per tree group of the batch traversal (~1 MB of node tables: fits the L2 cache).
_NODES_PER_GROUP = 40_000
#: Rows from which the batch traversal goes group by group.
_GROUPED_MIN_ROWS = 256


def floor_float32(t: np.ndarray) -> np.ndarray:
    """Largest float32 not above each float64 value (so ``x32 <= t`` iff ``x32 <= floor(t)``)."""
    t = np.asarray(t, dtype=np.float64)
    t32 = t.astype(np.float32)
    over = t32.astype(np.float64) > t
    t32[over] = np.nextafter(t32[over], np.float32(-np.inf))
    return t32


@dataclass(frozen=True, eq=False)
class ForestArrays:
    """All trees of a forest as flat arrays (see the module docstring for the layout).

    Attributes
    ----------
    feature : int32 (M,)
        Split feature per node (0 at leaves).
    threshold : float64 (M,)
        Split threshold; a row goes left iff ``float32(x[feature]) <= threshold``.
    left, right : int32 (M,)
        Global child offsets; a leaf points to itself.
    value : float64 (M,)
        ``w_t · p_leaf`` at leaves (``w`` normalised to sum 1), 0 at internal nodes.
    roots : int32 (T,)
        Offset of each tree's root.
    tree_weight : float64 (T,)
        Normalised tree weights ``w_t / Σ w``.
    oob_brier : float64 (T,)
        Class-balanced out-of-bag Brier score of each tree (NaN where it had no OOB rows).
    n_oob : int64 (T,)
        Out-of-bag rows each tree was scored on.
    n_features : int
        Width of the input rows.
    max_depth : int
        Deepest leaf over all trees (steps of the level-synchronous traversal).
    """

    feature: np.ndarray
    threshold: np.ndarray
    left: np.ndarray
    right: np.ndarray
    value: np.ndarray
    roots: np.ndarray
    tree_weight: np.ndarray
    oob_brier: np.ndarray
    n_oob: np.ndarray
    n_features: int
    max_depth: int
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self):
        m = self.feature.shape[0]
        for name in ("threshold", "left", "right", "value"):
            if getattr(self, name).shape != (m,):
                raise ValueError(f"forest arrays: {name} has shape {getattr(self, name).shape}, "
                                 f"expected ({m},)")
        t = self.roots.shape[0]
        for name in ("tree_weight", "oob_brier", "n_oob"):
            if getattr(self, name).shape != (t,):
                raise ValueError(f"forest arrays: {name} has shape {getattr(self, name).shape}, "
                                 f"expected ({t},)")
        for name in ("left", "right", "roots"):
            a = getattr(self, name)
            if a.size and (a.min() < 0 or a.max() >= m):
                raise ValueError(f"forest arrays: {name} points outside the {m} nodes")
        if m and (self.feature.min() < 0 or self.feature.max() >= self.n_features):
            raise ValueError("forest arrays: a split feature is outside the input width")
        if self.max_depth < 0:
            raise ValueError("forest arrays: negative max_depth")

    @property
    def n_trees(self) -> int:
        return int(self.roots.shape[0])

    @property
    def n_nodes(self) -> int:
        return int(self.feature.shape[0])

    def saved(self) -> dict[str, np.ndarray]:
        """The arrays written to ``forest.npz`` (everything but the derived caches)."""
        return {"feature": self.feature, "threshold": self.threshold, "left": self.left,
                "right": self.right, "value": self.value, "roots": self.roots,
                "tree_weight": self.tree_weight, "oob_brier": self.oob_brier,
                "n_oob": self.n_oob, "n_features": np.int64(self.n_features),
                "max_depth": np.int64(self.max_depth)}

    # Derived arrays, built once per object on first use.
    def _batch_tables(self):
        c = self._cache.get("batch")
        if c is None:
            children = np.empty(2 * self.n_nodes, dtype=np.intp)
            children[0::2] = self.left
            children[1::2] = self.right
            c = (self.feature.astype(np.intp), floor_float32(self.threshold), children)
            self._cache["batch"] = c
        return c

    def _block_tables(self):
        c = self._cache.get("block")
        if c is None:
            c = _build_blocks(self, BLOCK_LEVELS)
            self._cache["block"] = c
        return c


def _tree_groups(arrays: ForestArrays) -> list[tuple[int, int]]:
    """Consecutive tree ranges of at most ``_NODES_PER_GROUP`` nodes (one tree at least)."""
    ends = np.r_[arrays.roots[1:], arrays.n_nodes].astype(np.int64)
    groups, start, first = [], 0, 0
    for t in range(arrays.n_trees):
        if t > start and ends[t] - first > _NODES_PER_GROUP:
            groups.append((start, t))
            start, first = t, int(arrays.roots[t])
    groups.append((start, arrays.n_trees))
    return groups


def traverse_batch(arrays: ForestArrays, x32: np.ndarray) -> np.ndarray:
    """``p_RF`` of every row ``(N, F)`` float32: the compiled kernel, else the numpy path."""
    k = _kernel.KERNEL
    if k is not None:
        out = k.batch(arrays, x32)
        if out is not None:
            return out
    return traverse_batch_numpy(arrays, x32)


def traverse_batch_numpy(arrays: ForestArrays, x32: np.ndarray) -> np.ndarray:
    """``p_RF`` of every row: level-synchronous over (rows × trees) at once.

    Trees are taken in consecutive groups of about ``_NODES_PER_GROUP`` nodes, so the node
    tables a group's depth loop gathers from stay in the L2 cache; within a group, rows go in
    chunks of about ``_PAIRS_PER_CHUNK`` (row, tree) pairs, each an ``(n_rows, n_trees)`` node
    index array advanced ``max_depth`` times (leaves point to themselves).

    Parameters
    ----------
    arrays : ForestArrays
    x32 : float32 (N, F), C-contiguous, finite

    Returns
    -------
    float64 (N,)
        ``Σ_t value[leaf_t(x)]``: summed over the trees of each group, then over groups in
        order, so a row's result does not depend on the other rows of the call.
    """
    feature, thr32, children = arrays._batch_tables()
    groups = arrays._cache.get("groups")
    if groups is None:
        groups = arrays._cache["groups"] = _tree_groups(arrays)
    n, f = x32.shape
    out = np.zeros(n, dtype=np.float64)
    if n == 0 or arrays.n_trees == 0:
        return out
    # Few rows: one pass over all trees (the depth loop's call overhead dominates); many rows:
    # one pass per group (cache-resident node tables). Both sum a row's leaf values the same
    # way (add.reduceat per group, then the groups in order), so results are bit-identical.
    starts = np.array([g0 for g0, _ in groups], dtype=np.intp)
    passes = groups if n >= _GROUPED_MIN_ROWS else [(0, arrays.n_trees)]
    xflat = x32.reshape(-1)
    roots_all = arrays.roots.astype(np.intp)
    for g0, g1 in passes:
        roots = roots_all[g0:g1]
        seg = starts[(starts >= g0) & (starts < g1)] - g0
        t = g1 - g0
        rows = max(1, _PAIRS_PER_CHUNK // t)
        for s in range(0, n, rows):
            nc = min(rows, n - s)
            node = np.broadcast_to(roots, (nc, t)).copy()                   # (nc, t)
            base = (np.arange(s, s + nc, dtype=np.intp) * f)[:, None]      # row offsets
            fi = np.empty((nc, t), dtype=np.intp)
            xv = np.empty((nc, t), dtype=np.float32)
            tv = np.empty((nc, t), dtype=np.float32)
            go = np.empty((nc, t), dtype=bool)
            nxt = np.empty((nc, t), dtype=np.intp)
            # Indices are in range by construction (checked in ForestArrays.__post_init__), so
            # mode="clip" only skips numpy's buffered bounds check.
            for _ in range(arrays.max_depth):
                np.take(feature, node, out=fi, mode="clip")
                fi += base
                np.take(xflat, fi, out=xv, mode="clip")
                np.take(thr32, node, out=tv, mode="clip")
                np.greater(xv, tv, out=go)                                  # True: right
                node += node
                node += go
                np.take(children, node, out=nxt, mode="clip")
                node, nxt = nxt, node
            per_group = np.add.reduceat(arrays.value.take(node), seg, axis=1)
            acc = out[s:s + nc]
            for j in range(per_group.shape[1]):
                acc += per_group[:, j]
    return out


def _outcome_table(k: int) -> np.ndarray:
    """Exit slot of a complete ``k``-level block for every pattern of its ``2**k - 1`` tests.

    Slots are in heap order (root 0, children ``2i+1``, ``2i+2``); bit ``i`` of the pattern is
    "go right at slot i". Returns uint8 ``(2**(2**k - 1),)`` with values in ``[0, 2**k)``.
    """
    s = 2 ** k - 1
    codes = np.arange(2 ** s, dtype=np.int64)
    i = np.zeros_like(codes)
    for _ in range(k):
        bit = (codes >> i) & 1
        i = 2 * i + 1 + bit
    return (i - s).astype(np.uint8)


def _build_blocks(arrays: ForestArrays, k: int):
    """Tables of the single-row path: every tree cut into complete ``k``-level blocks.

    A block rooted at an internal node lists the ``2**k - 1`` nodes below it in heap order
    (a leaf repeats itself, as it points to itself), padded with one always-false test to
    ``2**k`` slots (so the test bits of a step pack into whole bytes), and the ``2**k`` nodes
    ``k`` levels down. An exit at a leaf adds the leaf's value and moves to an absorbing block
    ``Z`` (all tests false, exits to itself with value 0); an exit at an internal node moves to
    that node's block.
    """
    left, right = arrays.left.astype(np.intp), arrays.right.astype(np.intp)
    m = arrays.n_nodes
    is_leaf = left == np.arange(m)
    s = 2 ** k - 1
    roots = arrays.roots.astype(np.intp)
    root_leaf = is_leaf[roots]
    acc0 = float(arrays.value[roots[root_leaf]].sum())
    node2block = np.full(m, -1, dtype=np.intp)
    slot_parts, exit_parts = [], []
    cur, nb = roots[~root_leaf], 0
    while cur.size:
        node2block[cur] = np.arange(nb, nb + cur.size)
        nb += cur.size
        slots = np.empty((cur.size, 2 * s + 1), dtype=np.intp)
        slots[:, 0] = cur
        for i in range(s):
            slots[:, 2 * i + 1] = left[slots[:, i]]
            slots[:, 2 * i + 2] = right[slots[:, i]]
        slot_parts.append(slots[:, :s])
        exits = slots[:, s:]
        exit_parts.append(exits)
        cur = exits[~is_leaf[exits]]
    z = nb
    if nb:
        slots = np.concatenate(slot_parts)
        exits = np.concatenate(exit_parts)
    else:
        slots = np.zeros((0, s), dtype=np.intp)
        exits = np.zeros((0, 2 ** k), dtype=np.intp)
    thr32 = floor_float32(arrays.threshold)
    bfeat = np.zeros((nb + 1, s + 1), dtype=np.intp)
    bthr = np.full((nb + 1, s + 1), np.inf, dtype=np.float32)
    bfeat[:nb, :s] = arrays.feature[slots]
    bthr[:nb, :s] = thr32[slots]
    leaf_exit = is_leaf[exits]
    bnext = np.full((nb + 1, 2 ** k), z, dtype=np.intp)
    bnext[:nb] = np.where(leaf_exit, z, node2block[exits])
    bval = np.zeros((nb + 1, 2 ** k), dtype=np.float64)
    bval[:nb] = np.where(leaf_exit, arrays.value[exits], 0.0)
    init = node2block[roots[~root_leaf]]
    n_steps = -(-arrays.max_depth // k)
    if k not in (3, 4):
        raise ValueError("the single-row path packs 8 or 16 tests per block: k must be 3 or 4")
    return (init, bfeat, bthr, bnext.reshape(-1), bval.reshape(-1), _outcome_table(k), k, acc0,
            max(n_steps, 1), np.ascontiguousarray(bfeat[init]), np.ascontiguousarray(bthr[init]))


def traverse_one(arrays: ForestArrays, x32: np.ndarray) -> float:
    """``p_RF`` of one float32 row ``(F,)``: the compiled kernel, else the numpy path."""
    k = _kernel.KERNEL
    if k is not None:
        r = k.one(arrays, x32)
        if r is not None:
            return r
    return traverse_one_numpy(arrays, x32)


def traverse_one_numpy(arrays: ForestArrays, x32: np.ndarray) -> float:
    """``p_RF`` of one float32 row ``(F,)``: ``BLOCK_LEVELS`` levels of all trees per step.

    The first step reads the root blocks' tests from contiguous precomputed copies; the exit
    slots of every step are recorded and their leaf values summed once at the end.
    """
    init, bfeat, bthr, bnext, bval, table, k, acc0, n_steps, feat0, thr0 = \
        arrays._block_tables()
    if init.size == 0:
        return acc0
    code_dtype = "<u2" if k == 4 else np.uint8
    exits = np.empty((n_steps, init.size), dtype=np.intp)
    tests = np.greater(x32.take(feat0), thr0)
    code = np.packbits(tests.reshape(-1), bitorder="little").view(code_dtype)
    np.add(table.take(code), init << k, out=exits[0])
    b = bnext.take(exits[0])
    for s in range(1, n_steps):
        tests = np.greater(x32.take(bfeat.take(b, axis=0)), bthr.take(b, axis=0))
        code = np.packbits(tests.reshape(-1), bitorder="little").view(code_dtype)
        np.add(table.take(code), b << k, out=exits[s])
        b = bnext.take(exits[s])
    return acc0 + float(bval.take(exits).sum())


# --- deterministic npz files --------------------------------------------------------------


def npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    """An ``.npz`` whose bytes depend only on the arrays (fixed zip dates, sorted names).

    ``np.savez`` stamps the current time into the zip, so two saves of the same forest would
    get different checksums; this writer does not. Object arrays are refused (no pickle).
    """
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name in sorted(arrays):
            a = np.asarray(arrays[name])
            if a.dtype.hasobject:
                raise ValueError(f"{name}: object arrays cannot be saved without pickle")
            buf = io.BytesIO()
            if not a.flags.c_contiguous:
                a = a.copy(order="C")
            np.lib.format.write_array(buf, a, allow_pickle=False)
            info = zipfile.ZipInfo(name + ".npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            zf.writestr(info, buf.getvalue())
    return out.getvalue()


def read_npz(data: bytes) -> dict[str, np.ndarray]:
    """Every array of an ``.npz`` (bytes) read with ``allow_pickle=False``."""
    with np.load(io.BytesIO(data), allow_pickle=False) as z:
        return {name: z[name] for name in z.files}


# Last: _kernel reads this module's helpers (floor_float32, _tree_groups, BLOCK_LEVELS).
from graspforge.stages.models import forest_kernel as _kernel
