"""Stacked rigid–deformable layouts (METHODS I1): the support graph and the heights of built
stacks against hand-computed geometry, sheets, trials of one layout, and the frame record."""
from __future__ import annotations

import dataclasses

import numpy as np
import pyarrow as pa
import pytest
import trimesh

from graspforge.schemas import FRAMES
from graspforge.stages.scene import stacking
from graspforge.stages.scene.render import RenderParams, render_scene
from graspforge.stages.scene.rgbd import frame_from_record, frame_record

BOX = (0.06, 0.04, 0.03)  # extents, m: lies flat (its largest face down)


def _box() -> trimesh.Trimesh:
    return trimesh.creation.box(extents=BOX)


def _params(**kw) -> RenderParams:
    base = dict(width=160, height=120, fx=150.0, fy=150.0, bin_height=0.05, pack=False,
                fold_amplitude_m=(0.0, 0.0), deformable_kinds=("cloth",), sheet_grid=24,
                object_classes=(("box", "box", "wood"),))
    base.update(kw)
    return RenderParams(**base)


def _build(layout, seed=0, **kw):
    p = _params(**kw)
    return stacking.build_stacked({"box": _box()}, layout, p, np.random.default_rng(seed)), p


def _bottom(item) -> float:
    v = np.asarray(item.mesh.vertices) @ item.pose[:3, :3].T + item.pose[:3, 3]
    return float(v[:, 2].min())


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_rigid_on_flat_cloth_rests_on_it_at_the_sheet_height(seed):
    items, p = _build("rigid_on_deformable", seed)
    assert [it.deformable for it in items] == [True, False]
    sheet, box = items
    assert sheet.rests_on == () and box.rests_on == (1,)
    # no folds: the sheet is flat at table + thickness; the box sits on it (plus the rest gap)
    z = np.asarray(sheet.mesh.vertices)[:, 2]
    assert np.allclose(z, p.table_z + p.sheet_thickness_m, atol=1e-12)
    assert _bottom(box) == pytest.approx(p.table_z + p.sheet_thickness_m + stacking.REST_GAP_M,
                                         abs=1e-9)
    # the box's footprint centre lies inside the sheet's footprint
    c = (box.pose[:3, :3] @ np.zeros(3) + box.pose[:3, 3])[:2]
    sv = np.asarray(sheet.mesh.vertices)[:, :2]
    assert (sv.min(axis=0) < c).all() and (c < sv.max(axis=0)).all()


@pytest.mark.parametrize("seed", [0, 3])
def test_cloth_draped_over_a_box_lies_on_its_top_and_rests_on_it(seed):
    items, p = _build("deformable_on_rigid", seed, sheet_grid=64)
    box, sheet = items
    assert not box.deformable and sheet.deformable
    assert box.rests_on == () and sheet.rests_on == (1,)
    assert _bottom(box) == pytest.approx(p.table_z + stacking.REST_GAP_M, abs=1e-9)
    R, t = box.pose[:3, :3], box.pose[:3, 3]
    up = int(np.argmax(np.abs(R[2])))  # the box axis that stands vertical in its stable pose
    flat = [i for i in range(3) if i != up]
    top = p.table_z + stacking.REST_GAP_M + BOX[up]
    # sheet vertices well inside the box's top face (2.5 cells from its rim) lie exactly on it
    v = np.asarray(sheet.mesh.vertices)
    local = (v - t) @ R
    cell = max(stacking.SHEET_SIZES_M["cloth"]) * 1.15 / (p.sheet_grid - 1)
    inner = np.all([np.abs(local[:, i]) < BOX[i] / 2 - 2.5 * cell for i in flat], axis=0)
    assert inner.sum() >= 1
    assert np.allclose(v[inner, 2], top + p.sheet_thickness_m, atol=1e-6)
    # and never below the surface under it: no vertex inside the box's footprint lies lower
    in_box = np.all([np.abs(local[:, i]) < BOX[i] / 2 for i in flat], axis=0)
    assert (v[in_box, 2] >= top + p.sheet_thickness_m - 1e-9).all()


def test_adjacent_touches_nothing_and_multi_layer_has_three_layers():
    items, _ = _build("adjacent", 0)
    assert [it.rests_on for it in items] == [(), ()]
    sv = np.asarray(items[0].mesh.vertices)[:, :2]
    bv = np.asarray(items[1].mesh.vertices) @ items[1].pose[:3, :3].T + items[1].pose[:3, 3]
    from graspforge.stages.scene.render import _polygon, _separated

    assert _separated(_polygon(sv), _polygon(bv[:, :2]), 0.0)
    items, _ = _build("multi_layer", 0)
    assert [it.deformable for it in items] == [True, False, True]
    assert items[1].rests_on == (1,) and 2 in items[2].rests_on


def test_the_outlines_cut_gloves_and_masks():
    u, v = np.meshgrid(np.linspace(-1, 1, 41), np.linspace(-1, 1, 41), indexing="ij")
    cloth, glove, mask = (stacking.sheet_outline(k, u, v) for k in ("cloth", "glove", "mask"))
    assert cloth.all()
    assert not mask[0, 0] and not mask[-1, -1] and mask[20, 20]  # corners rounded off
    # a glove's fingertips are apart: between two fingers at the far end there is a gap
    assert glove[38, 23] and not glove[38, 20]  # u = 0.9: on a finger (v = 0.15), between two (v = 0)
    assert 0.4 < glove.mean() < cloth.mean()
    with pytest.raises(ValueError, match="unknown deformable kind"):
        stacking.sheet_outline("towel", u, v)


def test_layout_is_deterministic_and_trials_share_it():
    meshes = {"box": _box(), "cyl": trimesh.creation.cylinder(radius=0.02, height=0.05)}
    p = _params(layout="rigid_on_deformable", layout_seed=11,
                object_classes=(("box", "hammer", "metal"), ("cyl", "bottle", "plastic")),
                material_looks=True)
    a = render_scene(dict(meshes), scene_id="s-t0", params=p, rng=np.random.default_rng(1))
    b = render_scene(dict(meshes), scene_id="s-t1", params=p, rng=np.random.default_rng(2))
    assert [o.object_id for o in a.objects] == [o.object_id for o in b.objects]
    for oa, ob in zip(a.objects, b.objects):
        assert np.array_equal(oa.pose, ob.pose) and oa.rests_on == ob.rests_on
    assert np.array_equal(a.masks, b.masks)  # masks are noise-free ground truth
    assert not np.array_equal(a.depth, b.depth, equal_nan=True)  # independent sensor noise
    c = render_scene(dict(meshes), scene_id="s-t0", params=p, rng=np.random.default_rng(1))
    assert np.array_equal(a.depth, c.depth, equal_nan=True) and np.array_equal(a.color, c.color)
    assert [(o.object_class, o.material, o.deformable) for o in a.objects] == [
        ("cloth", "fabric", True), ("hammer", "metal", False), ("bottle", "plastic", False)][:len(a.objects)]


def test_metal_glare_holes_only_on_metal_and_only_with_material_looks():
    meshes = {"box": _box()}
    kw = dict(layout="scatter", noise_a=0.0, noise_b=0.0, edge_hole_prob=0.0, color_noise=0.0,
              reflective_fraction=0.0, metal_glare=0.0, light_elevation_deg=(89.0, 89.0))
    off = render_scene(dict(meshes), scene_id="m", params=_params(**kw, object_classes=(("box", "tool", "metal"),)),
                       rng=np.random.default_rng(0))
    on = render_scene(dict(meshes), scene_id="m", params=_params(**kw, material_looks=True,
                                                                 object_classes=(("box", "tool", "metal"),)),
                      rng=np.random.default_rng(0))
    wood = render_scene(dict(meshes), scene_id="m", params=_params(**kw, material_looks=True),
                        rng=np.random.default_rng(0))
    obj = on.masks == 1
    assert obj.sum() > 50
    assert np.isfinite(off.depth[obj]).all() and np.isfinite(wood.depth[obj]).all()
    # threshold 0: every metal pixel facing the light at all is a hole
    assert np.isnan(on.depth[obj]).mean() > 0.9
    assert np.array_equal(np.isnan(on.depth[~obj]), np.isnan(off.depth[~obj]))


def test_frame_record_round_trips_sheets_and_the_support_graph():
    meshes = {"box": _box()}
    f = render_scene(meshes, scene_id="r", params=_params(layout="multi_layer"),
                     rng=np.random.default_rng(4))
    assert len(f.sheets) == 2 and f.info["layout"] == "multi_layer"
    row, arrays = frame_record(f, source="s", kind="rendered")
    assert set(arrays) == {a.name for a in FRAMES.arrays} and set(row) == set(FRAMES.schema.names)
    back = pa.Table.from_pylist([row], schema=FRAMES.schema).to_pylist()[0]
    g = frame_from_record(back, {k: v.copy() for k, v in arrays.items()})
    assert [dataclasses.astuple(o)[2:] for o in g.objects] == [dataclasses.astuple(o)[2:] for o in f.objects]
    assert g.info["layout"] == "multi_layer"
    for k, m in f.sheets.items():
        assert np.array_equal(g.sheets[k].vertices, m.vertices)
        assert np.array_equal(g.sheets[k].faces, m.faces)
    # a scatter frame stores empty sheet arrays and restores none
    s = render_scene(meshes, scene_id="q", params=_params(), rng=np.random.default_rng(4))
    row, arrays = frame_record(s, source="s", kind="rendered")
    assert arrays["sheet_vertices"].shape == (0, 3) and row["sheet_vertex_counts"] == [0]
    assert frame_from_record(row, arrays).sheets == {}


def test_render_params_reject_unknown_layouts_and_kinds():
    with pytest.raises(ValueError, match="layout must be"):
        RenderParams(layout="pile")
    with pytest.raises(ValueError, match="deformable_kinds"):
        RenderParams(deformable_kinds=("towel",))
    with pytest.raises(ValueError, match="layout_seed"):
        RenderParams(layout_seed=-1)
