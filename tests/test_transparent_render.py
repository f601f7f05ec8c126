"""Transparent objects and table backgrounds in rendered scenes (METHODS H1): bit-identity of
the defaults, the invalid / see-through shares against an independent recomputation from the
hit geometry, see-through depths, the frames record, backgrounds."""
from __future__ import annotations

import math

import numpy as np
import pyarrow as pa
import pytest
import trimesh

from graspforge.schemas import FRAMES
from graspforge.stages.scene.rgbd import Frame, frame_from_record, frame_record
from graspforge.stages.scene.render import RenderParams, render_scene, scene_background

#: No sensor holes, no reflective objects, no colour noise, wide range (depth noise kept).
CLEAN = dict(edge_hole_prob=0.0, reflective_hole_prob=0.0, reflective_fraction=0.0,
             color_noise=0.0, depth_range_m=(0.0, 100.0))


def _primitives() -> dict[str, trimesh.Trimesh]:
    return {"box": trimesh.creation.box(extents=(0.08, 0.05, 0.03)),
            "cyl": trimesh.creation.cylinder(radius=0.03, height=0.07, sections=24),
            "ball": trimesh.creation.icosphere(subdivisions=2, radius=0.025)}


def _small(**kw) -> RenderParams:
    base = dict(width=160, height=120, fx=150.0, fy=150.0)
    base.update(kw)
    return RenderParams(**base)


def _same(a: Frame, b: Frame) -> bool:
    return (np.array_equal(a.depth, b.depth, equal_nan=True) and np.array_equal(a.color, b.color)
            and np.array_equal(a.masks, b.masks)
            and all(np.array_equal(x.pose, y.pose) for x, y in zip(a.objects, b.objects)))


def _unit_rays(f: Frame) -> tuple[np.ndarray, np.ndarray]:
    """Base-frame unit rays through the pixel centres (H·W, 3) and their camera z, built here."""
    h, w = f.depth.shape
    u, v = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    r = np.stack([(u - f.K[0, 2]) / f.K[0, 0], (v - f.K[1, 2]) / f.K[1, 1], np.ones_like(u)],
                 axis=-1).reshape(-1, 3)
    n = np.linalg.norm(r, axis=1)
    return (r / n[:, None]) @ f.cam_to_base[:3, :3].T, 1.0 / n


# --------------------------------------------------------------------------- (a) bit-identity


def test_transparent_params_change_nothing_without_a_transparent_object():
    meshes = {"huge": trimesh.creation.box(extents=(0.6, 0.5, 0.05)), **_primitives()}
    ref = render_scene(meshes, scene_id="a", params=_small(), rng=np.random.default_rng(3))
    assert [o.object_id for o in ref.objects] == ["box", "cyl", "ball"]  # "huge" is dropped
    assert ref.info["background"] == "patterned" and not any(o.transparent for o in ref.objects)
    assert ref.depth_true.dtype == np.float32 and ref.depth_true.shape == ref.depth.shape
    for kw in (dict(transparent_p0=0.9, transparent_k=5.0, transparent_p_through=1.0,
                    transparent_noise_scale=10.0, transparent_tint=[1.0, 0.0, 0.0],
                    transparent_alpha=1.0, transparent_specular=3.0),
               dict(transparent_objects=["huge", "not_in_the_scene"]),  # not placed
               dict(transparent_fraction=0.0, backgrounds=("patterned",)),
               dict(background_specular=2.0, background_glare_deg=40.0,
                    background_hole_prob=0.5)):  # only used by a reflective table
        new = render_scene(meshes, scene_id="a", params=_small(**kw),
                           rng=np.random.default_rng(3))
        assert _same(ref, new), kw
        assert np.array_equal(ref.depth_true, new.depth_true, equal_nan=True)
    # a placed transparent object does change the scene
    tr = render_scene(meshes, scene_id="a", params=_small(transparent_objects=("box",)),
                      rng=np.random.default_rng(3))
    assert [o.transparent for o in tr.objects] == [True, False, False]
    assert np.array_equal(tr.masks, ref.masks)  # masks stay ground truth
    assert np.array_equal(tr.depth_true, ref.depth_true, equal_nan=True)
    assert not np.array_equal(tr.depth, ref.depth, equal_nan=True)
    # the depth away from the transparent object keeps every earlier draw
    away = tr.masks != 1
    assert np.array_equal(tr.depth[away], ref.depth[away], equal_nan=True)


def test_transparent_fraction_is_hashed_from_the_id_and_params_are_checked():
    ids = [f"obj{i}" for i in range(400)]
    meshes = {"box": _primitives()["box"]}
    p = _small(transparent_fraction=0.3)
    from graspforge.stages.scene.render import is_reflective, is_transparent

    tr = np.array([is_transparent(i, p) for i in ids])
    assert 0.22 < tr.mean() < 0.38
    refl = np.array([is_reflective(i, 0.3) for i in ids])
    assert (tr != refl).any()  # its own salt
    f = render_scene(meshes, scene_id="x", params=_small(transparent_fraction=1.0),
                     rng=np.random.default_rng(0))
    assert f.objects[0].transparent
    for bad in (dict(transparent_p0=1.5), dict(transparent_k=0.0), dict(transparent_alpha=-0.1),
                dict(transparent_tint=(0.5, 0.5)), dict(transparent_noise_scale=-1.0),
                dict(background="glossy"), dict(backgrounds=("matte", "x"))):
        with pytest.raises(ValueError):
            _small(**bad)
    assert _small(transparent_objects=["a", "b"]).transparent_objects == ("a", "b")


def test_colour_of_a_transparent_pixel_is_the_tint_at_alpha_one():
    meshes = _primitives()
    p = _small(**CLEAN, transparent_objects=("box",), transparent_alpha=1.0,
               transparent_specular=0.0, transparent_tint=(0.2, 0.6, 1.0))
    f = render_scene(meshes, scene_id="c", params=p, rng=np.random.default_rng(1))
    px = f.color[f.masks == 1]
    assert len(px) > 50
    assert (px == np.rint(np.array([0.2, 0.6, 1.0]) * 255)).all()


# --------------------------------------------------------------------------- (b), (c) shares


def _transparent_scene(seed: int, **kw):
    """A 640 × 480 tabletop scene (no bin: only the table is behind) of three big transparent
    shapes, its frame and its meshes."""
    meshes = {"sphere": trimesh.creation.icosphere(subdivisions=3, radius=0.07),
              "slab": trimesh.creation.box(extents=(0.12, 0.08, 0.05)),
              "drum": trimesh.creation.cylinder(radius=0.045, height=0.10, sections=32)}
    p = RenderParams(**CLEAN, bin_height=0.0, transparent_objects=tuple(meshes), **kw)
    return render_scene(meshes, scene_id=f"t{seed}", params=p, rng=np.random.default_rng(seed)), \
        meshes, p


def _geometry(f: Frame, meshes: dict):
    """Per transparent pixel, recomputed here with trimesh's own ray queries on the posed
    meshes: the entry depth, |cos θ| of the hit face, the local thickness (camera z from entry
    to exit) and the table's depth behind (ray–plane). Pixels where trimesh hits another
    object than the mask says are left out."""
    d, dz = _unit_rays(f)
    c = f.cam_to_base[:3, 3]
    lab = f.masks.reshape(-1)
    out = {k: [] for k in ("pix", "z", "cos", "thick", "zb")}
    for k, obj in enumerate(f.objects, start=1):
        m = meshes[obj.object_id].copy()
        m.apply_transform(obj.pose)
        pix = np.flatnonzero(lab == k)
        dd = d[pix]
        o = np.broadcast_to(c, dd.shape)
        tri, ray = m.ray.intersects_id(o, dd, multiple_hits=False)[:2]
        far = 3.0
        tri2, ray2 = m.ray.intersects_id(o + far * dd, -dd, multiple_hits=False)[:2]
        t_in = np.full(len(pix), np.nan)
        t_out = np.full(len(pix), np.nan)
        cos = np.full(len(pix), np.nan)
        fn, p0 = m.face_normals, m.triangles[:, 0]
        t_in[ray] = np.einsum("ij,ij->i", fn[tri], p0[tri] - c) / np.einsum("ij,ij->i", fn[tri], dd[ray])
        cos[ray] = np.abs(np.einsum("ij,ij->i", fn[tri], dd[ray]))
        t_out[ray2] = far - np.einsum("ij,ij->i", fn[tri2], p0[tri2] - (c + far * dd[ray2])) \
            / np.einsum("ij,ij->i", fn[tri2], -dd[ray2])
        ok = np.isfinite(t_in) & np.isfinite(t_out)
        pix, dd = pix[ok], dd[ok]
        out["pix"].append(pix)
        out["z"].append(t_in[ok] * dz[pix])
        out["cos"].append(cos[ok])
        out["thick"].append((t_out[ok] - t_in[ok]) * dz[pix])
        out["zb"].append((f.layout.table_z - c[2]) / dd[:, 2] * dz[pix])
    return {k: np.concatenate(v) for k, v in out.items()}


@pytest.fixture(scope="module")
def shares():
    rows = []
    for seed in (0, 1):
        f, meshes, p = _transparent_scene(seed)
        g = _geometry(f, meshes)
        rows.append((f, p, g))
    return rows


@pytest.mark.parametrize("kw", [{}, dict(transparent_p0=0.05, transparent_k=3.0,
                                         transparent_p_through=0.6)])
def test_invalid_and_see_through_shares_match_the_hit_geometry(kw, shares):
    meas_inv, exp_inv, meas_thr, exp_thr = [], [], [], []
    for seed, (f0, _, g) in zip((0, 1), shares):
        f, _, p = _transparent_scene(seed, **kw) if kw else (f0, None, RenderParams(**CLEAN))
        assert np.array_equal(f.masks, f0.masks)  # the draws after placement do not move it
        # the recomputed entry depth is the frame's noise-free depth
        np.testing.assert_allclose(f.depth_true.reshape(-1)[g["pix"]], g["z"], atol=2e-5)
        assert (g["thick"] > 0).all()
        dep = f.depth.reshape(-1)[g["pix"]].astype(np.float64)
        p0, k = p.transparent_p0, p.transparent_k
        p_inv = p0 + (1 - p0) * (1 - g["cos"]) ** k
        meas_inv.append(np.isnan(dep))
        exp_inv.append(p_inv)
        sb = p.noise_a + p.noise_b * g["zb"] ** 2
        clear = g["zb"] - g["z"] > 0.04  # the two branches cannot be confused there
        with np.errstate(invalid="ignore"):
            thr = np.isfinite(dep) & (np.abs(dep - g["zb"]) < 5 * sb)
        meas_thr.append(thr[clear])
        exp_thr.append(((1 - p_inv) * p.transparent_p_through)[clear])
    mi, ei = np.concatenate(meas_inv), np.concatenate(exp_inv)
    mt, et = np.concatenate(meas_thr), np.concatenate(exp_thr)
    assert len(mi) > 40000 and len(mt) > 20000
    assert ei.std() > 0.05  # the expectation does depend on the view angle here
    assert abs(mi.mean() - ei.mean()) < 0.02, (mi.mean(), ei.mean())
    assert abs(mt.mean() - et.mean()) < 0.02, (mt.mean(), et.mean())
    if not kw:  # the defaults: about a third invalid, a quarter see-through
        assert 0.25 < mi.mean() < 0.42 and 0.18 < mt.mean() < 0.32


def test_see_through_depth_is_behind_the_object_and_the_rest_near_the_true_depth(shares):
    for f, p, g in shares:
        dep = f.depth.reshape(-1)[g["pix"]].astype(np.float64)
        zt = f.depth_true.reshape(-1)[g["pix"]].astype(np.float64)
        valid = np.isfinite(dep)
        sb = p.noise_a + p.noise_b * g["zb"] ** 2
        st = p.transparent_noise_scale * (p.noise_a + p.noise_b * g["z"] ** 2)
        thr = valid & (np.abs(dep - g["zb"]) < 5 * sb)
        rest = valid & ~thr
        assert thr.sum() > 1000 and rest.sum() > 1000
        # see-through: farther than the noise-free depth by at least the local thickness
        assert (dep[thr] - zt[thr] >= g["thick"][thr] - 5 * sb[thr]).all()
        big = thr & (g["thick"] > 0.02)
        assert big.sum() > 500 and (dep[big] - zt[big] > 0.015).all()
        # the others: the true depth with the inflated noise (σ·noise_scale)
        res = (dep[rest] - zt[rest]) / st[rest]
        assert (np.abs(res) < 6).all()
        assert 0.85 < res.std() < 1.15


# --------------------------------------------------------------------------- (d) record


def test_frame_record_round_trips_the_new_fields_bitwise():
    meshes = _primitives()
    f = render_scene(meshes, scene_id="r", params=_small(transparent_objects=("cyl",),
                                                         background="matte"),
                     rng=np.random.default_rng(5))
    names = {a.name for a in FRAMES.arrays}
    assert FRAMES.version == "1.3"

    def trip(fr):
        row, arrays = frame_record(fr, source="s", kind="rendered")
        assert set(arrays) == names and set(row) == set(FRAMES.schema.names)
        for k in ("depth_true", "depth_completed", "depth_sigma", "confidence"):
            assert arrays[k].dtype == np.float32 and arrays[k].shape == fr.depth.shape
        back = pa.Table.from_pylist([row], schema=FRAMES.schema).to_pylist()[0]
        return row, arrays, frame_from_record(back, {k: v.copy() for k, v in arrays.items()})

    row, arrays, g = trip(f)
    assert row["transparent"] == [False, True, False] and row["has_depth_true"]
    assert not row["has_completion"] and row["background"] == "matte"
    assert np.isnan(arrays["confidence"]).all()
    assert [o.transparent for o in g.objects] == [False, True, False]
    assert g.depth_true.view(np.uint32).tolist() == f.depth_true.view(np.uint32).tolist()
    assert g.depth_completed is None and g.depth_sigma is None and g.confidence is None
    assert g.info["background"] == "matte"
    # completion set: all three come back bit for bit (NaNs included)
    rng = np.random.default_rng(0)
    h = f.copy()
    vals = {}
    for k in ("depth_completed", "depth_sigma", "confidence"):
        a = rng.standard_normal(f.depth.shape).astype(np.float32)
        a[rng.random(a.shape) < 0.1] = np.nan
        setattr(h, k, a)
        vals[k] = a
    c = h.copy()
    assert c.depth_sigma is not h.depth_sigma and np.array_equal(c.depth_sigma, h.depth_sigma,
                                                                 equal_nan=True)
    row, _, g = trip(h)
    assert row["has_completion"]
    for k, a in vals.items():
        assert np.array_equal(getattr(g, k).view(np.uint32), a.view(np.uint32))
    # a real-like frame: nothing set, None stays None
    r = Frame("real", f.color, f.depth, f.K, f.cam_to_base)
    row, arrays, g = trip(r)
    assert not row["has_depth_true"] and row["background"] is None and row["transparent"] == []
    assert g.depth_true is None and g.confidence is None and "background" not in g.info
    # rows and arrays written before the new columns existed still load
    row, arrays = frame_record(f, source="s", kind="rendered")
    for k in ("transparent", "has_depth_true", "has_completion", "background"):
        del row[k]
    old = frame_from_record(row, {k: arrays[k] for k in ("color", "depth", "masks", "workspace",
                                                         "support")})
    assert [o.transparent for o in old.objects] == [False] * 3 and old.depth_true is None


# --------------------------------------------------------------------------- (e) backgrounds


def _table_pixels(f: Frame) -> np.ndarray:
    d, dz = _unit_rays(f)
    z = f.depth_true.reshape(-1).astype(np.float64)
    pz = f.cam_to_base[2, 3] + z / dz * d[:, 2]
    with np.errstate(invalid="ignore"):
        return ((f.masks.reshape(-1) == 0) & (np.abs(pz - f.layout.table_z) < 1e-5)).reshape(
            f.depth.shape)


def _light(seed: int, params: RenderParams) -> np.ndarray:
    """The scene's light, reimplemented from the docstring: its first draw."""
    az, el = np.random.default_rng(seed).random(2)
    az *= 2 * math.pi
    lo, hi = params.light_elevation_deg
    el = math.radians(lo + el * (hi - lo))
    return np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])


def test_matte_table_is_plain_and_keeps_the_depth():
    meshes = _primitives()
    pat = render_scene(meshes, scene_id="m", params=_small(**CLEAN), rng=np.random.default_rng(2))
    mat = render_scene(meshes, scene_id="m", params=_small(**CLEAN, background="matte"),
                       rng=np.random.default_rng(2))
    tab = _table_pixels(mat)
    assert tab.sum() > 1000
    assert len(np.unique(mat.color[tab], axis=0)) == 1
    assert len(np.unique(pat.color[tab], axis=0)) == 2  # the two-tone checker
    assert np.array_equal(pat.depth, mat.depth, equal_nan=True)  # no draw changes
    assert np.array_equal(pat.color[~tab], mat.color[~tab])
    assert mat.info["background"] == "matte"


def test_reflective_table_has_glare_and_random_holes():
    base = _small(**CLEAN, background="reflective", background_glare_deg=8.0)
    cam_down = np.array([0.0, 0.0, -1.0])
    # a seed whose light is high enough for a glare spot inside the image
    seed = next(s for s in range(200)
                if math.degrees(math.acos(np.clip(_light(s, base) @ -cam_down, -1, 1))) < 12)
    meshes = _primitives()
    f = render_scene(meshes, scene_id="g", params=_small(**{**CLEAN, "background": "reflective",
                                                              "background_glare_deg": 8.0,
                                                              "background_hole_prob": 0.0}),
                     rng=np.random.default_rng(seed))
    tab = _table_pixels(f)
    d, _ = _unit_rays(f)
    mirror = d * np.array([1.0, 1.0, -1.0])
    ang = np.degrees(np.arccos(np.clip(mirror @ _light(seed, base), -1, 1))).reshape(tab.shape)
    holes = np.isnan(f.depth)
    inside, outside = tab & (ang < 7.5), tab & (ang > 8.5)
    assert inside.sum() > 100
    assert holes[inside].all() and not holes[outside].any()
    # the highlight: brighter table near the glare
    lum = f.color.astype(float).sum(axis=2)
    assert lum[inside].mean() > lum[tab & (ang > 30)].mean() + 30
    # random holes on top
    g = render_scene(meshes, scene_id="g", params=_small(**{**CLEAN, "background": "reflective",
                                                              "background_glare_deg": 8.0,
                                                              "background_hole_prob": 0.1}),
                     rng=np.random.default_rng(seed))
    share = np.isnan(g.depth)[outside].mean()
    assert 0.07 < share < 0.13
    assert np.array_equal(np.isnan(g.depth)[inside], holes[inside])
    assert not np.isnan(g.depth)[~tab & np.isfinite(f.depth)].any()
    assert np.array_equal(g.color, f.color)  # the holes draw after the colour


def test_per_scene_background_is_chosen_from_the_scene_id():
    p = _small(**CLEAN, backgrounds=("matte", "reflective", "patterned"))
    ids = [f"scene_{i}" for i in range(60)]
    got = [scene_background(i, p) for i in ids]
    assert got == [scene_background(i, p) for i in ids]  # deterministic
    assert set(got) == {"matte", "reflective", "patterned"}
    assert scene_background("scene_0", _small(background="matte")) == "matte"
    meshes = _primitives()
    for sid in ids[:6]:
        f = render_scene(meshes, scene_id=sid, params=p, rng=np.random.default_rng(4))
        assert f.info["background"] == scene_background(sid, p)
        one = render_scene(meshes, scene_id=sid, params=_small(**CLEAN, background=f.info["background"]),
                           rng=np.random.default_rng(4))
        assert _same(f, one)
