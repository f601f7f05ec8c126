"""Approximate convex decomposition of each mesh for the physics check (METHODS A6).

The ``convex_parts`` stage runs CoACD (Wei et al., SIGGRAPH 2022; the ``coacd`` package) on the
prepared mesh and stores the parts' vertices as unit arrays, so the decomposition is cached per
mesh by the store (a new sample size or friction of :mod:`grasp_sim` reuses it).

**The physics switch.** ``enabled`` (default False) is the catalog switch of the whole A6
check: off, this stage returns no parts without running CoACD, and ``grasp_sim`` then writes no
rows. It lives here, not on ``grasp_sim``, because ``grasp_sim`` reads this stage's unit: a
switch on the downstream stage could not stop the upstream one (``ParamsOf`` would be a cycle).
Turn it on with ``params: {convex_parts: {enabled: true}}`` (or ``--set
convex_parts.enabled=true``).

CoACD settings (chosen for speed; on the 52 shared YCB scans, 16k faces each, a median of
2.5 s of CPU per scan, at most 24 s (a cup), median 6 parts: ``bench/bench_grasp_sim.py``):
concavity ``threshold`` 0.1, at most 8 hulls, manifold pre-processing always on at CoACD's
default resolution 50 (scans are often not watertight; the remeshed surface then lies up to
about 1 mm outside the scan, 2 mm at resolution 30, which made tight grasps collide), 200
Hausdorff samples (``resolution``), a shallow MCTS (20 iterations, 5 nodes, depth
1), hull merging on, CoACD's decimation off (it is the slow step: a minute on the baseball),
each part's hull thinned to at most 64 vertices instead, ``seed`` fixed. CoACD is
deterministic for a fixed seed (checked: two runs give identical vertices).

Rows: one per part (``convex_parts`` dataset); arrays: ``vertices`` float64 (V, 3) of all parts
concatenated, m, object frame, and ``offsets`` int64 (K + 1,), part k = ``vertices[o[k]:o[k+1]]``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyarrow as pa

from graspforge.schemas import CONVEX_PARTS
from graspforge.stages.common.errors import BadInput
from graspforge.stages.common.physics import hull_volumes
from graspforge.stages.common.tables import table

__all__ = ["ConvexPartsParams", "decompose", "parts_from_arrays", "run", "STAGE"]


@dataclass(frozen=True)
class ConvexPartsParams:
    """CoACD settings (see the module docstring) and the A6 physics switch.

    Attributes
    ----------
    enabled : bool
        The physics switch: off (default), no decomposition and no ``grasp_sim`` rows.
    threshold : float
        CoACD concavity threshold (larger: fewer, coarser parts).
    max_convex_hull : int
        At most this many parts.
    preprocess_resolution : int
        Voxel resolution of CoACD's manifold pre-processing (always on).
    resolution : int
        Surface samples of CoACD's concavity metric.
    mcts_iterations, mcts_nodes, mcts_max_depth : int
        CoACD's cutting-plane tree search.
    max_ch_vertex : int
        Each part's hull thinned to at most this many vertices (farthest-point sampling).
    seed : int
        CoACD's random seed.
    """

    enabled: bool = False
    threshold: float = 0.1
    max_convex_hull: int = 8
    preprocess_resolution: int = 50
    resolution: int = 200
    mcts_iterations: int = 20
    mcts_nodes: int = 5
    mcts_max_depth: int = 1
    max_ch_vertex: int = 64
    seed: int = 0

    def __post_init__(self) -> None:
        if not isinstance(self.enabled, bool):
            raise ValueError(f"enabled must be true or false, got {self.enabled!r}")
        if not (0.01 <= float(self.threshold) <= 1.0):
            raise ValueError(f"threshold must lie in [0.01, 1], got {self.threshold!r}")
        for f in ("max_convex_hull", "preprocess_resolution", "resolution", "mcts_iterations",
                  "mcts_nodes", "mcts_max_depth", "max_ch_vertex"):
            v = getattr(self, f)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{f} must be a positive integer, got {v!r}")
        if self.max_ch_vertex < 4:
            raise ValueError(f"max_ch_vertex must be at least 4, got {self.max_ch_vertex}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {self.seed!r}")


def _reduce(points: np.ndarray, k: int) -> np.ndarray:
    """A part's convex-hull vertices, thinned to at most ``k`` by farthest-point sampling
    (from the vertex of largest x; ties by index): deterministic, an inner approximation."""
    from scipy.spatial import ConvexHull

    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    try:
        pts = pts[np.sort(ConvexHull(pts).vertices)]
    except Exception:  # noqa: BLE001 - flat or degenerate: dropped by the caller (< 4 points)
        return pts[:0]
    if len(pts) <= k:
        return pts
    chosen = [int(np.argmax(pts[:, 0]))]
    d = np.linalg.norm(pts - pts[chosen[0]], axis=1)
    for _ in range(k - 1):
        i = int(np.argmax(d))
        chosen.append(i)
        d = np.minimum(d, np.linalg.norm(pts - pts[i], axis=1))
    return pts[np.sort(chosen)]


def decompose(vertices: np.ndarray, faces: np.ndarray, params: ConvexPartsParams) -> list[np.ndarray]:
    """CoACD parts of a mesh: a list of float64 (V_k, 3) hull-vertex arrays (m), in CoACD's
    order, each thinned to ``max_ch_vertex`` vertices (CoACD's own decimation is not used: it
    takes about a minute on a 16k-face scan where the decomposition takes a second)."""
    import coacd

    coacd.set_log_level("error")
    mesh = coacd.Mesh(np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64))
    parts = coacd.run_coacd(
        mesh, threshold=float(params.threshold), max_convex_hull=int(params.max_convex_hull),
        preprocess_mode="on", preprocess_resolution=int(params.preprocess_resolution),
        resolution=int(params.resolution), mcts_nodes=int(params.mcts_nodes),
        mcts_iterations=int(params.mcts_iterations), mcts_max_depth=int(params.mcts_max_depth),
        merge=True, decimate=False, seed=int(params.seed))
    return [_reduce(v, int(params.max_ch_vertex)) for v, _ in parts]


def parts_from_arrays(arrays: dict) -> list[np.ndarray]:
    """The parts' vertex arrays from this stage's unit arrays."""
    v = np.asarray(arrays["vertices"], dtype=np.float64).reshape(-1, 3)
    o = np.asarray(arrays["offsets"], dtype=np.int64)
    return [v[o[k]:o[k + 1]] for k in range(len(o) - 1)]


# -- the stage ---------------------------------------------------------------------------------
def run(entry, mesh, *, params: ConvexPartsParams):
    """The ``convex_parts`` stage: CoACD parts of one prepared mesh (nothing when disabled)."""
    from graspforge.stage import UnitOutput

    oid = entry.entry_id
    parts: list[np.ndarray] = []
    if params.enabled:
        if len(mesh.faces) == 0 or len(mesh.vertices) < 4:
            raise BadInput(f"{oid}: the mesh has no faces to decompose into convex parts")
        parts = [p for p in decompose(mesh.vertices, mesh.faces, params) if len(p) >= 4]
        if not parts:
            raise BadInput(f"{oid}: CoACD found no solid convex part (a flat or empty mesh); "
                           "the physics check needs a volume")
    vols = hull_volumes(parts)
    counts = np.array([len(p) for p in parts], dtype=np.int64)
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    verts = np.concatenate(parts) if parts else np.zeros((0, 3))
    k = len(parts)
    rows = table({"object_id": pa.array([oid] * k, type=pa.string()),
                  "part_index": pa.array(np.arange(k, dtype=np.int32)),
                  "n_vertices": pa.array(counts.astype(np.int32)),
                  "volume_m3": pa.array(vols.astype(np.float64))}, CONVEX_PARTS.schema)
    return UnitOutput(table=rows, arrays={"vertices": np.ascontiguousarray(verts, dtype=np.float64),
                                          "offsets": offsets})


def _load(table_, arrays) -> list[np.ndarray]:
    return parts_from_arrays(arrays)


def _declare():
    from graspforge.stage import Entry, Loaded, Stage

    return Stage("convex_parts", run, per="object",
                 inputs={"entry": Entry(), "mesh": Loaded("objects")},
                 outputs=("convex_parts",), params=ConvexPartsParams, version=1, load=_load,
                 load_cache=16,
                 description="approximate convex decomposition (CoACD) for the physics check; "
                             "its `enabled` is the A6 switch (METHODS A6)")


STAGE = _declare()
