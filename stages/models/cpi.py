"""Fast (conditional) permutation importance over flat forest arrays (private).

Engine of :func:`graspforge.stages.models.stability.conditional_permutation_importance`.

The prediction of a row is ``p(x) = Σ_t value[leaf_t(x)]``. Permuting column ``j`` can change
the leaf of a (row, tree) pair only where the pair's path meets a node splitting on ``j``,
and the path is unchanged down to the first such node whose decision flips:

1. **Once per row chunk** (:class:`_Chunk`): traverse every (row, tree) pair on the unpermuted
   rows, recording the node of each level and the leaf values ``V`` ``(rows, T)``; index, per
   feature, the path entries that split on it (one stable radix argsort of the entries' split
   features, entries kept in (pair, level) order).
2. **Per feature and repeat**: compare the permuted value with the thresholds of those entries
   (:func:`_first_flips`); pairs without a flip keep their leaf. From each pair's first
   flipping node the pair descends into the other child (:func:`_descend`, level-synchronous,
   pairs at a leaf dropped every third level). Where that child's subtree never splits on
   ``j`` (:func:`subtree_feature_bits`) the leaf does not depend on the permuted value, so it
   is computed once per entry and reused by the other repeats.
3. The new leaf values are written into ``V``, every row re-summed in the predictor's order
   (per tree group a contiguous ``np.add.reduceat``, then the groups in order from 0.0, which
   the compiled kernel reproduces), ``V`` restored. So the permuted predictions are
   bit-identical to ``predict_proba_fast`` on the permuted matrix (tested, with and without
   the compiled kernel; should that summation order change, they still agree to rounding).

Features no tree splits on never reach this module. Memory is bounded by processing rows in
chunks (``_PATH_ENTRIES`` path entries) and features in batches (``_PRED_BYTES`` of permuted
predictions).
"""
from __future__ import annotations

import numpy as np

from graspforge.stages.models.forest_arrays import ForestArrays, _tree_groups

__all__ = ["cpi_losses", "loss_value", "stratified_permutation", "subtree_feature_bits",
           "used_features"]

#: Path entries (pairs × levels) per row chunk: ~32 MB of int32 node ids, 64 MB of sort index.
_PATH_ENTRIES = 1 << 23
#: Bytes of permuted predictions (features × repeats × rows, float64) held per feature batch.
_PRED_BYTES = 256 << 20
#: Probability clip of the log loss.
LOG_LOSS_EPS = 1e-15


def loss_value(y: np.ndarray, p: np.ndarray, loss: str) -> float:
    """Mean loss of probabilities ``p`` (N,) against 0/1 labels ``y`` (N,) (float64)."""
    if loss == "brier":
        return float(np.mean((p - y) ** 2))
    if loss == "log_loss":
        q = np.clip(p, LOG_LOSS_EPS, 1.0 - LOG_LOSS_EPS)
        return float(-np.mean(y * np.log(q) + (1.0 - y) * np.log(1.0 - q)))
    raise ValueError(f"loss {loss!r}: use 'brier' or 'log_loss'")


def stratified_permutation(strata: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Row permutation that only moves rows within their stratum.

    ``x_perm = x[perm]``. One stratum: ``rng.permutation(N)``. Several: one ``rng.random(N)``
    draw ``u``; target rows are listed by stratum (stable by index), source rows by
    ``stratum + u`` (stratum, then the random key), so each stratum's rows receive a uniformly
    random arrangement of that stratum's values.

    Parameters
    ----------
    strata : int (N,), values in [0, N)
    rng : numpy.random.Generator

    Returns
    -------
    intp (N,)
    """
    strata = np.asarray(strata)
    n = strata.shape[0]
    if n == 0 or strata.min() == strata.max():
        return rng.permutation(n).astype(np.intp)
    u = rng.random(n)
    small = strata.astype(np.int16 if strata.max() < np.iinfo(np.int16).max else np.int64)
    tgt = np.argsort(small, kind="stable")               # radix sort for int16
    src = np.argsort(strata + u)                          # keys distinct with probability 1
    perm = np.empty(n, dtype=np.intp)
    perm[tgt] = src
    return perm


def used_features(arrays: ForestArrays) -> np.ndarray:
    """Bool (F,): whether any internal node of any tree splits on the feature."""
    internal = arrays.left != np.arange(arrays.n_nodes)
    used = np.zeros(arrays.n_features, dtype=bool)
    used[arrays.feature[internal]] = True
    return used


def _groups(arrays: ForestArrays) -> list[tuple[int, int]]:
    g = arrays._cache.get("groups")
    if g is None:
        g = arrays._cache["groups"] = _tree_groups(arrays)
    return g


def _row_sums(sub: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """``Σ_t value`` per row of ``sub`` (rows, T) in traverse_batch's order.

    Per tree group a contiguous ``np.add.reduceat`` segment, then the groups added in order
    starting from 0.0 (what the numpy path does, and what the compiled kernel reproduces).
    """
    per_group = np.add.reduceat(sub, starts, axis=1)
    out = np.zeros(sub.shape[0], dtype=np.float64)
    for g in range(per_group.shape[1]):
        out += per_group[:, g]
    return out


class _Chunk:
    """Base traversal of a row chunk and its per-feature index of path hits.

    ``x32c`` must be a writable C-contiguous block owned by the caller: :func:`cpi_losses`
    overwrites column ``j`` with the permuted values while it re-traverses (and restores it).
    """

    def __init__(self, arrays: ForestArrays, x32c: np.ndarray, n_features: int):
        feature, thr32, children = self.tables = arrays._batch_tables()
        nc, f = x32c.shape
        t = arrays.n_trees
        depth = max(arrays.max_depth, 1)
        roots = arrays.roots.astype(np.intp)
        node = np.broadcast_to(roots, (nc, t)).copy()
        nxt = np.empty_like(node)
        path = np.empty((depth, nc * t), dtype=np.int32)      # level-major: contiguous writes
        base = (np.arange(nc, dtype=np.intp) * f)[:, None]
        fi = np.empty((nc, t), dtype=np.intp)
        xv = np.empty((nc, t), dtype=np.float32)
        tv = np.empty((nc, t), dtype=np.float32)
        go = np.empty((nc, t), dtype=bool)
        self.x = x32c
        xflat = x32c.reshape(-1)
        for lvl in range(depth):
            path[lvl] = node.reshape(-1)
            np.take(feature, node, out=fi, mode="clip")
            fi += base
            np.take(xflat, fi, out=xv, mode="clip")
            np.take(thr32, node, out=tv, mode="clip")
            np.greater(xv, tv, out=go)
            node += node
            node += go
            np.take(children, node, out=nxt, mode="clip")
            node, nxt = nxt, node
        self.leaf = node.reshape(-1)                                       # (nc*T,)
        self.values = arrays.value.take(node)                              # (nc, T)
        # Split feature of every path entry (sentinel n_features at leaves), entries in
        # (pair, level) order: entry e = pair * depth + level.
        internal = self.internal = arrays.left != np.arange(arrays.n_nodes)
        key_dtype = np.int16 if n_features < np.iinfo(np.int16).max else np.int32
        fkey = np.where(internal, arrays.feature, n_features).astype(key_dtype)
        keys = np.ascontiguousarray(fkey.take(path).T).reshape(-1)
        self.order = np.argsort(keys, kind="stable")        # radix sort; (pair, level) kept
        counts = np.bincount(keys, minlength=n_features + 1)
        self.bounds = np.concatenate([[0], np.cumsum(counts)])
        self.path_flat = np.ascontiguousarray(path.T).reshape(-1)          # (pair, level)
        self.depth, self.n_trees, self.n_rows, self.n_cols = depth, t, nc, f
        self.xflat = xflat

    def hits(self, j: int):
        """Every path entry splitting on ``j``, in (pair, level) order, or None.

        Returns ``(pair, row, node, level, thr32, go)``: the entry's pair id and row, its
        node and level, the node's threshold and the base decision (True: right).
        """
        e = self.order[self.bounds[j]:self.bounds[j + 1]]
        if e.size == 0:
            return None
        thr32 = self.tables[1]
        pair = e // self.depth
        row = pair // self.n_trees
        node = self.path_flat.take(e).astype(np.intp)
        thr = thr32.take(node)
        go = self.xflat.take(row * self.n_cols + j) > thr
        return pair, row, node, e % self.depth, thr, go


def subtree_feature_bits(arrays: ForestArrays) -> np.ndarray:
    """uint64 (M, W): bit ``j`` set iff the subtree below node ``m`` (itself included) splits
    on feature ``j`` (``W = ceil(F / 64)`` words). Bottom-up over the levels, once per forest.
    """
    c = arrays._cache.get("cpi_subtree_bits")
    if c is not None:
        return c
    m, f = arrays.n_nodes, arrays.n_features
    w = max(1, -(-f // 64))
    left, right = arrays.left.astype(np.intp), arrays.right.astype(np.intp)
    internal = left != np.arange(m)
    levels = []
    cur = arrays.roots.astype(np.intp)
    while cur.size:
        cur = cur[internal[cur]]
        if cur.size == 0:
            break
        levels.append(cur)
        cur = np.concatenate([left[cur], right[cur]])
        if len(levels) > arrays.max_depth + 1:
            raise ValueError("forest arrays: a path is deeper than max_depth (a cycle?)")
    bits = np.zeros((m, w), dtype=np.uint64)
    feat = arrays.feature.astype(np.int64)
    for nodes in reversed(levels):                       # children are done before parents
        own = np.zeros((nodes.size, w), dtype=np.uint64)
        fj = feat[nodes]
        own[np.arange(nodes.size), fj // 64] = np.left_shift(np.uint64(1),
                                                             (fj % 64).astype(np.uint64))
        bits[nodes] = own | bits[left[nodes]] | bits[right[nodes]]
    arrays._cache["cpi_subtree_bits"] = bits
    return bits


def _first_flips(chunk: _Chunk, hit, vperm_rows: np.ndarray):
    """Entries where each pair's path first changes when ``x_j`` ← ``vperm_rows``.

    The base path is kept down to the first node splitting on ``j`` whose decision flips
    (decisions at earlier ``j`` nodes are unchanged, the other features are untouched).

    Returns
    -------
    (entry, child) or None: the hit-entry index of each flipped pair's first flipping node
    (in pair order) and the child the permuted value goes to.
    """
    children = chunk.tables[2]
    pair, rows_e, node, _, thr, go = hit
    go_new = vperm_rows.take(rows_e) > thr
    flip = np.flatnonzero(go_new != go)
    if flip.size == 0:
        return None
    fp = pair.take(flip)
    first = np.empty(flip.size, dtype=bool)
    first[0] = True
    np.not_equal(fp[1:], fp[:-1], out=first[1:])
    flip = flip[first]
    child = node.take(flip)
    child += child
    child += go_new.take(flip)
    return flip, children.take(child)


def _descend(chunk: _Chunk, start: np.ndarray, start_lvl: np.ndarray,
             rows: np.ndarray) -> np.ndarray:
    """Leaves reached from nodes ``start`` (at levels ``start_lvl``) by rows ``rows``.

    Level-synchronous with the pairs sorted by start level (a pair is stepped from its own
    level on: the active pairs are a prefix), pairs that reached a leaf dropped every third
    level. Reads ``chunk.xflat`` (column ``j`` holding the permuted values).
    """
    feature, thr32, children = chunk.tables
    depth = chunk.depth
    m = start.size
    if m == 0:
        return start.copy()
    o = np.argsort(start_lvl.astype(np.int16), kind="stable")   # radix sort of small ints
    lvl_sorted = start_lvl.take(o)
    cur = start.take(o)
    res = np.empty(m, dtype=np.intp)
    res[o] = cur
    l0 = int(lvl_sorted[0])
    if l0 >= depth:
        return res
    n_active = np.searchsorted(lvl_sorted, np.arange(depth), side="right")
    idx = o.copy()                             # position in res of each live entry
    nxt = cur.copy()                           # the inactive tail must hold start nodes in both
    rowbase = rows.take(o) * chunk.n_cols
    fi = np.empty(m, dtype=np.intp)
    xv = np.empty(m, dtype=np.float32)
    tv = np.empty(m, dtype=np.float32)
    gb = np.empty(m, dtype=bool)
    xflat, internal = chunk.xflat, chunk.internal
    removed = 0
    for level in range(l0, depth):
        k = int(n_active[level]) - removed
        if k == 0:
            continue
        nd, f_, x_, t_, g_ = cur[:k], fi[:k], xv[:k], tv[:k], gb[:k]
        np.take(feature, nd, out=f_, mode="clip")
        f_ += rowbase[:k]
        np.take(xflat, f_, out=x_, mode="clip")
        np.take(thr32, nd, out=t_, mode="clip")
        np.greater(x_, t_, out=g_)
        nd += nd
        nd += g_
        np.take(children, nd, out=nxt[:k], mode="clip")
        cur, nxt = nxt, cur
        if (level - l0) % 3 == 2 and level < depth - 1:
            alive = internal.take(cur[:k])
            na = int(np.count_nonzero(alive))
            if na < 0.8 * k:
                dead = np.flatnonzero(~alive)
                res[idx.take(dead)] = cur.take(dead)
                keep = np.concatenate([np.flatnonzero(alive), np.arange(k, cur.size)])
                cur, rowbase, idx = cur.take(keep), rowbase.take(keep), idx.take(keep)
                nxt = cur.copy()
                removed += k - na
    res[idx] = cur
    return res


def cpi_losses(arrays: ForestArrays, x32: np.ndarray, y: np.ndarray, p_base: np.ndarray,
               features: np.ndarray, perms, *, n_repeats: int, loss: str) -> np.ndarray:
    """Loss of the forest on ``x32`` with column ``j`` permuted, per feature and repeat.

    Parameters
    ----------
    arrays : ForestArrays
    x32 : float32 (N, F), finite (copied; not modified)
    y : float64 (N,)
    p_base : float64 (N,)
        ``predict_proba_fast(arrays, x32)``.
    features : int (K,)
        Features to evaluate (an unused one simply reproduces the base loss).
    perms : callable (j) -> sequence of ``n_repeats`` intp (N,) permutations
    n_repeats : int
    loss : "brier" or "log_loss"

    Returns
    -------
    float64 (K, R)
        ``L(y, f(X with x_j ← x_j[perm]))``.
    """
    x32 = np.array(x32, dtype=np.float32, order="C", copy=True)
    n, f = x32.shape
    features = np.asarray(features, dtype=np.intp)
    n_rep = int(n_repeats)
    out = np.empty((features.size, n_rep))
    if features.size == 0 or n_rep == 0:
        return out
    t = arrays.n_trees
    depth = max(arrays.max_depth, 1)
    chunk_rows = max(1, _PATH_ENTRIES // (t * depth))
    batch = max(1, _PRED_BYTES // max(1, n_rep * n * 8))
    starts = np.array([g0 for g0, _ in _groups(arrays)], dtype=np.intp)
    value = arrays.value
    bits = subtree_feature_bits(arrays)
    for b0 in range(0, features.size, batch):
        fb = features[b0:b0 + batch]
        vperm = np.empty((fb.size, n_rep, n), dtype=np.float32)
        for a, j in enumerate(fb):
            ps = perms(int(j))
            if len(ps) != n_rep:
                raise ValueError(f"perms({int(j)}) gave {len(ps)} permutations, expected {n_rep}")
            col = x32[:, j]
            for r, perm in enumerate(ps):
                vperm[a, r] = col.take(perm)
        pred = np.broadcast_to(p_base, (fb.size, n_rep, n)).copy()
        for s in range(0, n, chunk_rows):
            e = min(n, s + chunk_rows)
            chunk = _Chunk(arrays, x32[s:e], f)
            for a, j in enumerate(fb):
                hit = chunk.hits(int(j))
                if hit is None:
                    continue
                orig = chunk.x[:, j].copy()
                # Leaves below a flipped child whose subtree never splits on j do not depend
                # on the permuted value: computed once per (entry) and reused across repeats.
                cache = np.full(hit[0].size, -1, dtype=np.intp)
                word, bit = divmod(int(j), 64)
                jbit = np.uint64(1) << np.uint64(bit)
                for r in range(n_rep):
                    v = vperm[a, r, s:e]
                    ff = _first_flips(chunk, hit, v)
                    if ff is None:
                        continue
                    entry, child = ff
                    indep = (bits[child, word] & jbit) == 0
                    cached = cache.take(entry)
                    todo = np.flatnonzero(~indep | (cached < 0))
                    if todo.size:
                        chunk.x[:, j] = v
                        ent_t = entry.take(todo)
                        leaves = _descend(chunk, child.take(todo), hit[3].take(ent_t) + 1,
                                          hit[1].take(ent_t))
                        cached[todo] = leaves
                        keep = indep.take(todo)
                        cache[ent_t[keep]] = leaves[keep]
                    pair = hit[0].take(entry)
                    # pair ids are flat indices of chunk.values (row * T + tree): write the new
                    # leaf values in, sum every row in the predictor's order, restore.
                    vflat = chunk.values.reshape(-1)
                    old = vflat.take(pair)
                    vflat[pair] = value.take(cached)
                    pred[a, r, s:e] = _row_sums(chunk.values, starts)
                    vflat[pair] = old
                chunk.x[:, j] = orig
        for a in range(fb.size):
            for r in range(n_rep):
                out[b0 + a, r] = loss_value(y, pred[a, r], loss)
    return out
