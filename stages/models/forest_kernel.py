"""Loader of the compiled forest traversal (``stages/models/_forest_kernel.c``) through ctypes (private).

setuptools builds ``_forest_kernel.c`` into ``graspforge/stages/models/_forest_kernel<EXT_SUFFIX>``
at install time (``pyproject.toml``, ``[tool.setuptools] ext-modules``; an editable install
builds it in place, next to this file). It is a plain shared library, not a Python module: it is
found with the import system but loaded with :class:`ctypes.CDLL` (the call releases the GIL).

:data:`KERNEL` is the loaded :class:`Kernel`, or ``None`` when the library is absent, stale
(older than ``_forest_kernel.c`` beside it, as after editing that in an editable install, or
built with another ABI number than :data:`ABI`), refused by the loader, or disabled by
``GRASPFORGE_NO_KERNEL=1``; then :data:`LOAD_ERROR` says why (also logged once, at debug level)
and ``traverse_one``/``traverse_batch`` use their numpy implementations. Both paths give
bit-identical results: the kernel reproduces numpy's summation order, whose variant (see
``_forest_kernel.c``) is probed once per process against numpy itself.
"""
from __future__ import annotations

import ctypes
import importlib.machinery
import importlib.util
import logging
import os
from math import isnan
from pathlib import Path

import numpy as np

from graspforge import seeds as seeding
from graspforge.stages.models import forest_arrays as _fa

__all__ = ["ABI", "ENV_DISABLE", "KERNEL", "LOAD_ERROR", "Kernel", "reload"]

log = logging.getLogger(__name__)

#: Must equal ``GF_KERNEL_ABI`` of the compiled library (a stale build is not used).
ABI = 1
#: Environment variable: ``1`` forces the numpy paths.
ENV_DISABLE = "GRASPFORGE_NO_KERNEL"
_MODULE = __name__.rpartition(".")[0] + "._forest_kernel"
_F32 = np.dtype(np.float32)
_BUF = ctypes.c_char * 0          # an array instance passes as a pointer to its buffer


class _Forest(ctypes.Structure):
    """``gf_forest`` of ``_forest_kernel.c`` (same field order and types)."""

    _fields_ = [("nodes", ctypes.c_void_p), ("value", ctypes.c_void_p),
                ("roots", ctypes.c_void_p), ("depth", ctypes.c_void_p),
                ("slot", ctypes.c_void_p), ("group_start", ctypes.c_void_p),
                ("n_trees", ctypes.c_int64), ("n_groups", ctypes.c_int64),
                ("n_slots", ctypes.c_int64), ("n_features", ctypes.c_int64),
                ("acc0", ctypes.c_double), ("one_sum_first", ctypes.c_int32),
                ("group_sum_first", ctypes.c_int32)]


class _Tables:
    """The kernel's view of one :class:`ForestArrays`: packed arrays, their struct, its pointer.

    ``ref`` is ``None`` when the arrays are not a well-formed forest for the kernel (a depth
    above ``max_depth``, a cycle): the numpy paths then handle it as before.
    """

    __slots__ = ("arrays", "n_features", "ref", "shape1", "struct")

    def __init__(self, arrays: dict | None, struct: _Forest | None, n_features: int):
        self.arrays = arrays                  # keeps the buffers alive
        self.struct = struct
        self.ref = None if struct is None else ctypes.byref(struct)
        self.n_features = n_features
        self.shape1 = (n_features,)

    def __reduce__(self):
        # Raw pointers must not travel (pickled ForestArrays, e.g. to dask workers): a copy's
        # cache entry unpickles as None and is rebuilt on first use.
        return type(None), ()


def _node_depths(a: _fa.ForestArrays):
    """Depth and tree of every node reachable from a root, and each tree's deepest leaf.

    Level by level from the roots. Returns ``(node_depth int32 (M,), tree_of intp (M,),
    tree_depth int32 (T,))`` with -1 at unreached nodes, or ``None`` when the arrays are not
    disjoint trees of depth at most ``a.max_depth`` (a node reached twice, a cycle).
    """
    m, t = a.n_nodes, a.n_trees
    left, right = a.left.astype(np.intp), a.right.astype(np.intp)
    internal = left != np.arange(m)
    if np.any(internal != (right != np.arange(m))):
        return None                           # a node pointing to itself on one side only
    node_depth = np.full(m, -1, dtype=np.int32)
    tree_of = np.full(m, -1, dtype=np.intp)
    tree_depth = np.zeros(t, dtype=np.int32)
    cur = a.roots.astype(np.intp)
    tid = np.arange(t, dtype=np.intp)
    visits = 0
    for d in range(a.max_depth + 1):
        visits += cur.size
        node_depth[cur] = d
        tree_of[cur] = tid
        tree_depth[tid] = d                   # d only grows: the last write is the maximum
        inner = internal[cur]
        cur, tid = cur[inner], tid[inner]
        if cur.size == 0:
            if visits != int((node_depth >= 0).sum()):
                return None                   # shared nodes: not disjoint trees
            return node_depth, tree_of, tree_depth
        cur, tid = np.concatenate([left[cur], right[cur]]), np.concatenate([tid, tid])
    return None


def build_tables(a: _fa.ForestArrays, one_first: int, group_first: int) -> _Tables:
    """Pack ``a`` for the kernel (once per arrays object; ~0.1 s for 300 trees of depth 18)."""
    depths = _node_depths(a)
    if depths is None:
        log.debug("forest kernel: the arrays are not disjoint trees of depth <= max_depth=%d; "
                  "numpy path used", a.max_depth)
        return _Tables(None, None, a.n_features)
    node_depth, tree_of, tree_depth = depths
    m, k = a.n_nodes, _fa.BLOCK_LEVELS
    nodes = np.empty((m, 4), dtype=np.int32)
    nodes[:, 0] = a.feature
    nodes[:, 1] = _fa.floor_float32(a.threshold).view(np.int32)
    nodes[:, 2] = a.left
    nodes[:, 3] = a.right
    # Single-row sum layout of traverse_one: the (n_steps, n_init) exit values, n_init the trees
    # whose root is not a leaf; a leaf at depth d >= 1 exits at block step (d - 1) // k.
    roots = a.roots.astype(np.intp)
    root_leaf = a.left[roots] == roots
    acc0 = float(a.value[roots[root_leaf]].sum())
    n_init = int((~root_leaf).sum())
    n_steps = max(-(-a.max_depth // k), 1)
    col = np.cumsum(~root_leaf) - 1                    # tree -> column among the n_init trees
    is_leaf = (a.left == np.arange(m)) & (node_depth >= 1)
    slot = np.full(m, -1, dtype=np.int32)
    leaves = np.flatnonzero(is_leaf)
    slot[leaves] = (node_depth[leaves] - 1) // k * n_init + col[tree_of[leaves]]
    groups = a._cache.get("groups")
    if groups is None:
        groups = a._cache["groups"] = _fa._tree_groups(a)
    group_start = np.array([g0 for g0, _ in groups] + [a.n_trees], dtype=np.int64)
    arrs = {"nodes": nodes, "value": np.ascontiguousarray(a.value, dtype=np.float64),
            "roots": np.ascontiguousarray(a.roots, dtype=np.int32), "depth": tree_depth,
            "slot": slot, "group_start": group_start}
    ptr = {name: v.ctypes.data for name, v in arrs.items()}
    struct = _Forest(n_trees=a.n_trees, n_groups=len(groups), n_slots=n_steps * n_init,
                     n_features=a.n_features, acc0=acc0, one_sum_first=one_first,
                     group_sum_first=group_first, **ptr)
    return _Tables(arrs, struct, a.n_features)


class Kernel:
    """The loaded library: :meth:`one` and :meth:`batch` mirror ``traverse_one``/``_batch``."""

    def __init__(self, path: str):
        lib = ctypes.CDLL(path)
        self.path = path
        lib.gf_abi_version.restype = ctypes.c_int
        abi = lib.gf_abi_version()
        if abi != ABI:
            raise ImportError(f"stale build (ABI {abi}, expected {ABI}): reinstall graspforge")
        lib.gf_forest_struct_size.restype = ctypes.c_int64
        if lib.gf_forest_struct_size() != ctypes.sizeof(_Forest):
            raise ImportError("gf_forest layout differs from the ctypes structure")
        lib.gf_numpy_sum.restype = ctypes.c_double
        lib.gf_numpy_sum.argtypes = [ctypes.c_void_p, ctypes.c_int64, ctypes.c_int32]
        self._sum = lib.gf_numpy_sum
        # No argtypes on the single-row entry: both arguments are ctypes objects already
        # (a byref struct and a buffer-sharing array), the cheapest call ctypes has.
        self._one = lib.gf_predict_one
        self._one.restype = ctypes.c_double
        self._batch = lib.gf_predict_batch
        self._batch.restype = ctypes.c_int
        self._batch.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int64,
                                ctypes.c_void_p]
        self.lib = lib
        self.one_sum_first, self.group_sum_first, self.exact = self._probe_sum_modes()

    def _probe_sum_modes(self) -> tuple[int, int, bool]:
        """Which summation of ``_forest_kernel.c`` numpy's own reductions use, on test data.

        The single-row path sums a 2-D array with ``ndarray.sum()``, the batch path uses
        ``np.add.reduceat(..., axis=1)``; each is matched against both modes.
        """
        rng = seeding.rng(20240917)
        ok_one, ok_grp = {0: True, 1: True}, {0: True, 1: True}
        for n in (1, 2, 3, 7, 8, 9, 15, 16, 17, 100, 127, 128, 129, 130, 200, 257, 300, 1000,
                  1801, 5000):
            a = np.ascontiguousarray(rng.random((3, n)) * 10.0 ** rng.integers(-6, 7, (3, n)))
            total = float(a.sum())
            red = np.add.reduceat(a, [0], axis=1)[:, 0]
            for mode in (0, 1):
                ok_one[mode] &= self._sum(a.ctypes.data, a.size, mode) == total
                for r in range(3):
                    ok_grp[mode] &= self._sum(a[r].ctypes.data, n, mode) == red[r]
        one = 0 if ok_one[0] else 1 if ok_one[1] else 0
        grp = 1 if ok_grp[1] else 0 if ok_grp[0] else 1
        exact = (ok_one[0] or ok_one[1]) and (ok_grp[0] or ok_grp[1])
        if not exact:
            log.debug("forest kernel: numpy %s sums in an unknown order; kernel results may "
                      "differ from the numpy path in the last bits", np.__version__)
        return one, grp, exact

    def tables(self, arrays: _fa.ForestArrays) -> _Tables:
        c = arrays._cache.get("kernel")
        if c is None:
            c = arrays._cache["kernel"] = build_tables(arrays, self.one_sum_first,
                                                       self.group_sum_first)
        return c

    def one(self, arrays: _fa.ForestArrays, x32: np.ndarray) -> float | None:
        """``p_RF`` of one float32 row, or ``None`` where the kernel cannot take this forest."""
        c = arrays._cache.get("kernel") or self.tables(arrays)
        if c.ref is None:
            return None
        if x32.dtype is _F32 and x32.shape == c.shape1 and x32.flags.c_contiguous:
            try:
                xb = _BUF.from_buffer(x32)           # shares the row's memory (kept alive by xb)
            except TypeError:                        # read-only
                xb = _BUF.from_buffer(x32.copy())
        else:   # (from_buffer does not check contiguity itself)
            x = np.array(x32, dtype=np.float32, order="C")    # a fresh, writable copy
            if x.shape != c.shape1:
                raise ValueError(f"row of shape {x32.shape}, the forest expects {c.shape1}")
            xb = _BUF.from_buffer(x)
        r = self._one(c.ref, xb)
        if isnan(r):
            raise MemoryError("forest kernel: no memory for the single-row sum")
        return r

    def batch(self, arrays: _fa.ForestArrays, x32: np.ndarray) -> np.ndarray | None:
        """``p_RF`` of float32 rows ``(N, F)``, or ``None`` where the kernel cannot take them."""
        c = arrays._cache.get("kernel") or self.tables(arrays)
        if c.ref is None:
            return None
        x = np.ascontiguousarray(x32, dtype=np.float32)
        if x.ndim != 2 or x.shape[1] != c.n_features:
            raise ValueError(f"rows of shape {x32.shape}, the forest expects (N, {c.n_features})")
        n = x.shape[0]
        out = np.zeros(n, dtype=np.float64)
        if n == 0:
            return out
        if self._batch(ctypes.addressof(c.struct), x.ctypes.data, n, out.ctypes.data) != 0:
            raise MemoryError("forest kernel: no memory for the batch traversal")
        return out


def _library_path() -> str | None:
    try:
        spec = importlib.util.find_spec(_MODULE)
    except (ImportError, ValueError):
        spec = None
    if spec is not None and spec.origin and os.path.isfile(spec.origin):
        return spec.origin
    here = Path(__file__).resolve().parent
    for suffix in importlib.machinery.EXTENSION_SUFFIXES:
        p = here / ("_forest_kernel" + suffix)
        if p.is_file():
            return str(p)
    return None


def _load() -> tuple[Kernel | None, str | None]:
    if os.environ.get(ENV_DISABLE, "").strip() not in ("", "0"):
        return None, f"disabled by {ENV_DISABLE}={os.environ[ENV_DISABLE]}"
    path = _library_path()
    if path is None:
        return None, (f"compiled library {_MODULE} not found (built by `pip install` with a C "
                      "compiler)")
    src = Path(__file__).with_name("_forest_kernel.c")
    try:
        if src.is_file() and src.stat().st_mtime > os.stat(path).st_mtime + 1.0:
            return None, (f"compiled library {path} is older than {src.name}: rebuild it with "
                          "`pip install -e .`")
        return Kernel(path), None
    except (OSError, AttributeError, ImportError) as e:
        return None, f"compiled library {path} not usable: {e}"


def reload() -> Kernel | None:
    """(Re)load the library, re-reading ``GRASPFORGE_NO_KERNEL``; returns :data:`KERNEL`."""
    global KERNEL, LOAD_ERROR
    KERNEL, LOAD_ERROR = _load()
    if KERNEL is None:
        log.debug("forest kernel not loaded, numpy traversal used: %s", LOAD_ERROR)
    return KERNEL


KERNEL: Kernel | None = None
LOAD_ERROR: str | None = None
reload()
