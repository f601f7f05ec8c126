"""Per-grasp feature table for training: geometry, inscribed-disc depths, labels (METHODS A4)."""
from __future__ import annotations

import numpy as np
import pyarrow as pa

from graspforge.schemas import PATCH_PAIRS

from graspforge.stages.common.tables import column_vec3, fixed_list, table
from graspforge.stages.mesh.patches import PatchArrays, PatchParams

__all__ = ["disc_mask", "join_patch_pairs"]

#: Radius of the inscribed disc, px (METHODS A4).
DISC_RADIUS_PX = 7.5


def disc_mask(size_px: int = 15, radius_px: float = DISC_RADIUS_PX) -> np.ndarray:
    """Pixels whose centre lies within ``radius_px`` of the patch centre, bool (P, P).

    Flattened row-major, it selects the disc pixels in the order of
    :func:`graspforge.schemas.disc_size`.
    """
    c = (size_px - 1) / 2.0
    i, j = np.meshgrid(np.arange(size_px), np.arange(size_px), indexing="ij")
    return (i - c) ** 2 + (j - c) ** 2 <= radius_px**2


def join_patch_pairs(obj_row: dict, grasps: pa.Table, robustness: pa.Table,
                     patches: PatchArrays, *, params: PatchParams = PatchParams()) -> pa.Table:
    """Join one object's grasps, patches and labels into ``patch_pairs`` rows.

    Parameters
    ----------
    obj_row : dict
        The object's ``objects`` row (``com`` is used).
    grasps : pyarrow.Table
        ``grasps`` rows of the object.
    robustness : pyarrow.Table
        ``robustness`` rows; joined on ``grasp_id`` (any order, each grasp exactly once).
    patches : PatchArrays
        Row-aligned with ``grasps``.
    params : PatchParams
        Its ``size_px`` sets the patch shape and so the length of the disc columns.

    Returns
    -------
    pyarrow.Table
        :data:`graspforge.schemas.PATCH_PAIRS` (disc columns sized by ``params``), in the order of ``grasps``. ``d1``/``d2`` are the
        disc pixels (row-major) of each contact's depth patch, misses holding the sentinel;
        ``d*_hit_fraction`` is the fraction of disc pixels that hit; ``com_distance =
        |center − com|``.

    Raises
    ------
    ValueError
        If patches, labels and grasps do not align.
    """
    schema = PATCH_PAIRS.table_schema(params)
    n_disc = schema.field("d1").type.list_size
    g = grasps.num_rows
    gid = np.asarray(grasps.column("grasp_id").to_numpy(zero_copy_only=False), dtype=np.int64)
    if len(patches.grasp_id) != g or not np.array_equal(patches.grasp_id, gid):
        raise ValueError("patches are not row-aligned with the grasps")
    if patches.depth.shape[1:] != (2, params.size_px, params.size_px):
        raise ValueError(f"patch shape {patches.depth.shape[1:]} does not match size_px")
    rid = np.asarray(robustness.column("grasp_id").to_numpy(zero_copy_only=False),
                     dtype=np.int64)
    if len(np.unique(rid)) != len(rid):
        raise ValueError("robustness holds a grasp_id more than once")
    order = np.argsort(rid, kind="stable")
    pos = np.searchsorted(rid[order], gid)
    pos = np.minimum(pos, max(len(rid) - 1, 0))
    if len(rid) != g or (g and not np.array_equal(rid[order][pos], gid)):
        raise ValueError("robustness labels do not match the grasps one to one (grasp_id)")
    take = pa.array(order[pos] if g else np.zeros(0, dtype=np.int64))
    lab = robustness.take(take)

    disc = disc_mask(params.size_px).reshape(-1)
    pp = params.size_px * params.size_px
    flat_d = patches.depth.reshape(g, 2, pp)[:, :, disc].astype(np.float32)
    flat_m = patches.mask.reshape(g, 2, pp)[:, :, disc]
    com = np.asarray(obj_row["com"], dtype=np.float64).reshape(3)
    center = column_vec3(grasps, "center")
    return table({
        "grasp_id": grasps.column("grasp_id").combine_chunks(),
        "object_id": grasps.column("object_id").combine_chunks(),
        "origin": grasps.column("origin").combine_chunks(),
        "c1": grasps.column("c1").combine_chunks(),
        "c2": grasps.column("c2").combine_chunks(),
        "n1": grasps.column("n1").combine_chunks(),
        "n2": grasps.column("n2").combine_chunks(),
        "axis": grasps.column("axis").combine_chunks(),
        "friction": grasps.column("friction").combine_chunks(),
        "width": grasps.column("width").combine_chunks(),
        "antipodality": grasps.column("antipodality").combine_chunks(),
        "com_distance": pa.array(np.linalg.norm(center - com, axis=1)),
        "d1": fixed_list(flat_d[:, 0], n_disc, pa.float32()),
        "d2": fixed_list(flat_d[:, 1], n_disc, pa.float32()),
        "d1_hit_fraction": pa.array(flat_m[:, 0].mean(axis=1) if g else np.zeros(0)),
        "d2_hit_fraction": pa.array(flat_m[:, 1].mean(axis=1) if g else np.zeros(0)),
        "profile": lab.column("profile").combine_chunks(),
        "n_samples": lab.column("n_samples").combine_chunks(),
        "n_success": lab.column("n_success").combine_chunks(),
        "pfc": lab.column("pfc").combine_chunks(),
        "pfc_mean": lab.column("pfc_mean").combine_chunks(),
    }, schema)


# -- the stage ---------------------------------------------------------------------------------
def run(objects, grasps, robustness, patches, *, params: PatchParams) -> pa.Table:
    """The ``patch_pairs`` stage: one training row per grasp (geometry, disc features, labels)."""
    arrays = PatchArrays(grasp_id=patches["grasp_id"], depth=patches["depth"], mask=patches["mask"])
    return join_patch_pairs(objects.to_pylist()[0], grasps, robustness, arrays, params=params)


def _declare():
    from graspforge.stage import Arrays, Stage, Table

    return Stage("patch_pairs", run, per="object",
                 inputs={"objects": Table("objects"), "grasps": Table("grasps"),
                         "robustness": Table("robustness"), "patches": Arrays("patches")},
                 outputs=("patch_pairs",), params=PatchParams, version=1,
                 description="the grasp-level training table joining grasps, labels and patch features (METHODS A4)")


STAGE = _declare()
