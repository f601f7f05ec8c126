"""Smoothed contact normals (stages/common/normals.py) against analytic shapes."""
import numpy as np
import pytest
import trimesh

from graspforge.stages.common.normals import (NORMAL_MODES, NormalField, contact_normals,
                                              normal_field)

R_SPHERE = 0.03
RADIUS = 0.002


def _angle(a, b):
    """Unsigned angle between rows, rad (atan2 form: exact near 0, unlike arccos)."""
    return np.arctan2(np.linalg.norm(np.cross(a, b), axis=1), np.einsum("ij,ij->i", a, b))


def _sample(mesh, n=20000, seed=0):
    pts, faces = trimesh.sample.sample_surface(mesh, n, seed=seed)
    return np.asarray(pts), np.asarray(faces)


def _noisy_sphere(sigma=0.0005, subdivisions=4, seed=0):
    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=R_SPHERE)
    rng = np.random.default_rng(seed)
    return trimesh.Trimesh(s.vertices + rng.normal(0.0, sigma, s.vertices.shape), s.faces)


def _radial_errors(mesh, field):
    pts, fi = _sample(mesh)
    true = pts / np.linalg.norm(pts, axis=1, keepdims=True)
    return _angle(mesh.face_normals[fi], true), _angle(field.at(pts, fi), true)


@pytest.mark.parametrize("subdivisions", [3, 4])
@pytest.mark.parametrize("radius", [0.001, 0.002, 0.003])
def test_sphere_smoothed_closer_to_radial_than_face(subdivisions, radius):
    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=R_SPHERE)
    face_err, sm_err = _radial_errors(s, NormalField(s, radius))
    assert sm_err.mean() < 0.5 * face_err.mean(), (np.degrees(sm_err.mean()),
                                                   np.degrees(face_err.mean()))


def test_noisy_sphere_smoothed_beats_face_by_a_margin():
    s = _noisy_sphere(sigma=0.0005)
    face_err, sm_err = _radial_errors(s, NormalField(s, RADIUS))
    # measured: face 22.7°, smoothed 7.5° (r = 2 mm)
    assert np.degrees(face_err.mean()) > 15.0
    assert sm_err.mean() < 0.5 * face_err.mean()
    # and larger radii average more noise out
    _, sm3 = _radial_errors(s, NormalField(s, 0.003))
    assert sm3.mean() < sm_err.mean()


def test_cylinder_side_radial_and_caps_axial():
    rad, h = 0.02, 0.06
    c = trimesh.creation.cylinder(radius=rad, height=h, sections=64)
    f = NormalField(c, RADIUS)
    pts, fi = _sample(c, 30000, seed=1)
    n = f.at(pts, fi)
    fn = c.face_normals[fi]
    side = np.abs(fn[:, 2]) < 0.5
    reach = f.radius_m + f.grid_m  # rule: exact farther than r + grid_m from a sharp edge
    # side, away from the rims: no axial component, and closer to radial than the facets
    s_in = side & (np.abs(pts[:, 2]) < h / 2 - reach)
    radial = pts[:, :2] / np.linalg.norm(pts[:, :2], axis=1, keepdims=True)
    radial = np.column_stack([radial, np.zeros(len(pts))])
    assert np.abs(n[s_in, 2]).max() < 1e-9
    e_face, e_sm = _angle(fn[s_in], radial[s_in]), _angle(n[s_in], radial[s_in])
    assert e_sm.mean() < 0.5 * e_face.mean()
    assert e_sm.max() <= e_face.max() + 1e-9
    # caps, away from the rim: exactly axial, away from the cylinder
    cap = ~side
    r_xy = np.linalg.norm(pts[:, :2], axis=1)
    c_in = cap & (r_xy < rad - reach)
    axial = np.column_stack([np.zeros((len(pts), 2)), np.sign(pts[:, 2])])
    assert c_in.sum() > 1000
    assert _angle(n[c_in], axial[c_in]).max() < 1e-9
    # everywhere: on the face's side of the surface
    assert (np.einsum("ij,ij->i", n, fn) > 0).all()


@pytest.mark.parametrize("fine", [False, True])
def test_box_exact_away_from_edges(fine):
    ext = np.array([0.04, 0.06, 0.1])
    box = trimesh.creation.box(extents=ext)
    if fine:  # a scan-like tessellation (edges ≤ 2 mm) as well as trimesh's 12 triangles
        v, fc = trimesh.remesh.subdivide_to_size(box.vertices, box.faces, max_edge=0.002)
        box = trimesh.Trimesh(v, fc)
    f = NormalField(box, RADIUS)
    assert f._uniform == fine
    pts, fi = _sample(box, 30000, seed=2)
    fn = box.face_normals[fi]
    # face normals are the exact axis normals
    k = np.argmax(np.abs(fn), axis=1)
    exact = np.zeros_like(fn)
    exact[np.arange(len(fn)), k] = np.sign(fn[np.arange(len(fn)), k])
    assert _angle(fn, exact).max() < 1e-12
    n = f.at(pts, fi)
    # distance to the nearest edge of the point's own face: the two in-plane coordinates
    d_edge = np.full(len(pts), np.inf)
    for ax in range(3):
        on = k != ax
        d_edge[on] = np.minimum(d_edge[on], ext[ax] / 2 - np.abs(pts[on, ax]))
    # rule: exact (≤ 1e-9 rad) farther than r + grid_m from every edge (r + one triangle on
    # the fine mesh, whose triangles are ≤ 2 mm = grid_m); within it, a blend with the
    # neighbouring faces' normals that never leaves the face's side
    far = d_edge > f.radius_m + f.grid_m
    assert far.mean() > 0.6
    assert _angle(n[far], exact[far]).max() < 1e-9
    assert (np.einsum("ij,ij->i", n, fn) > 0).all()
    assert np.degrees(_angle(n, exact).max()) < 60.0  # at most the corner's blend (54.7°)


def _thin_wall(gap, edge=0.001):
    b = trimesh.creation.box(extents=(0.05, 0.05, gap))
    v, fc = trimesh.remesh.subdivide_to_size(b.vertices, b.faces, max_edge=edge)
    return trimesh.Trimesh(v, fc)


@pytest.mark.parametrize("gap,radius", [(0.002, 0.002), (0.002, 0.003), (0.0005, 0.002)])
def test_thin_wall_sides_stay_opposite(gap, radius):
    m = _thin_wall(gap)
    f = NormalField(m, radius)
    # a top point and the bottom point right below it, away from the rim
    rng = np.random.default_rng(3)
    xy = rng.uniform(-0.02, 0.02, (2000, 2))
    top = np.column_stack([xy, np.full(len(xy), gap / 2)])
    bot = np.column_stack([xy, np.full(len(xy), -gap / 2)])
    pq = trimesh.proximity.ProximityQuery(m)
    _, _, ft = pq.on_surface(top)
    _, _, fb = pq.on_surface(bot)
    nt, nb = f.at(top, ft), f.at(bot, fb)
    z = np.array([0.0, 0.0, 1.0])
    assert _angle(nt, np.tile(z, (len(xy), 1))).max() < 1e-9
    assert _angle(nb, np.tile(-z, (len(xy), 1))).max() < 1e-9
    assert np.einsum("ij,ij->i", nt, nb).max() < -1 + 1e-12
    # near the rim the other side is inside the ball too: counting it (no side test) bends the
    # normals much further off the sheet's own normal than the side test does
    pts, fi = _sample(m, 20000, seed=4)
    fn = m.face_normals[fi]
    flat = np.abs(fn[:, 2]) > 0.5
    e_side = _angle(f.at(pts, fi), fn)[flat]
    e_none = _angle(NormalField(m, radius, same_side_cos=-2.0).at(pts, fi), fn)[flat]
    assert np.percentile(e_side, 99) < 0.8 * np.percentile(e_none, 99)
    assert (np.einsum("ij,ij->i", f.at(pts, fi), fn) > 0).all()


def test_deterministic_and_order_free():
    s = _noisy_sphere(sigma=0.0003, subdivisions=3)
    pts, fi = _sample(s, 5000, seed=5)
    a = NormalField(s, RADIUS).at(pts, fi)
    b = NormalField(s.copy(), RADIUS).at(pts, fi)
    assert np.array_equal(a, b)
    perm = np.random.default_rng(0).permutation(len(pts))
    assert np.array_equal(NormalField(s, RADIUS).at(pts[perm], fi[perm]), a[perm])


def test_shapes_units_and_misses():
    for mesh in (trimesh.creation.box(extents=(0.05, 0.03, 0.02)), _noisy_sphere(subdivisions=3)):
        f = NormalField(mesh, RADIUS)
        pts, fi = _sample(mesh, 1000, seed=6)
        n = f.at(pts, fi)
        assert n.shape == (1000, 3) and n.dtype == np.float64
        assert np.abs(np.linalg.norm(n, axis=1) - 1.0).max() < 1e-12
        # planar layout keeps the input shape
        pl = f.at_planar(tuple(pts.reshape(2, 500, 3)[..., i] for i in range(3)),
                         fi.reshape(2, 500))
        assert all(x.shape == (2, 500) for x in pl)
        assert np.array_equal(np.stack(pl, axis=-1).reshape(-1, 3), n)
        # a miss (face −1) gives NaN, the other rows are unchanged
        fm = fi.copy()
        fm[::7] = -1
        nm = f.at(pts, fm)
        assert np.isnan(nm[::7]).all() and np.array_equal(nm[fm >= 0], n[fm >= 0])
        assert np.isnan(f.face(fm)[::7]).all()
        assert np.array_equal(f.face(fi), mesh.face_normals[fi])
    assert f.at(np.zeros((0, 3)), np.zeros(0, dtype=np.int64)).shape == (0, 3)
    # garbage rows of a caller (NaN points on valid faces, as robustness has for misses) do
    # not raise, on a gridded mesh too
    g = NormalField(trimesh.creation.box(extents=(0.05, 0.03, 0.02)), RADIUS)
    assert not g._uniform
    bad = np.full((4, 3), np.nan)
    assert np.isnan(g.at(bad, np.arange(4))).all()
    assert np.isnan(f.at(bad, np.arange(4))).all()
    # int32 faces (embree's type) work as well
    assert np.array_equal(f.at(pts, fi.astype(np.int32)), n)


def test_contact_normals_modes_and_cache():
    s = trimesh.creation.icosphere(subdivisions=3, radius=R_SPHERE)
    pts, fi = _sample(s, 500, seed=7)
    assert set(NORMAL_MODES) == {"face", "smoothed"}
    assert np.array_equal(contact_normals(s, pts, fi, mode="face"), s.face_normals[fi])
    sm = contact_normals(s, pts, fi, mode="smoothed", radius_m=RADIUS)
    assert np.array_equal(sm, NormalField(s, RADIUS).at(pts, fi))
    assert normal_field(s, RADIUS) is normal_field(s, RADIUS)
    assert normal_field(s, RADIUS) is not normal_field(s, 0.003)
    with pytest.raises(ValueError):
        contact_normals(s, pts, fi, mode="vertex")
    with pytest.raises(ValueError):
        NormalField(s, 0.0)


def test_dense_mesh_merges_samples_and_agrees():
    # 80k faces at ~0.4 mm: samples are merged per r/2 voxel and normal class; the result must
    # stay close to the unmerged field and to the analytic normal
    s = trimesh.creation.icosphere(subdivisions=6, radius=R_SPHERE)
    f = NormalField(s, RADIUS)
    assert f.merge_m > 0 and f.n_samples < len(s.faces) / 2
    g = NormalField(s, RADIUS, merge_m=0.0)
    assert g.n_samples == len(s.faces)
    pts, fi = _sample(s, 5000, seed=8)
    true = pts / np.linalg.norm(pts, axis=1, keepdims=True)
    e_f, e_g = _angle(f.at(pts, fi), true), _angle(g.at(pts, fi), true)
    face = _angle(s.face_normals[fi], true)
    # measured: face 0.29°, unmerged 0.037°, merged (r/3 voxels) 0.105° (mean)
    assert e_f.mean() < 0.5 * face.mean() and e_f.mean() < 4.0 * e_g.mean()
    assert np.degrees(_angle(f.at(pts, fi), g.at(pts, fi)).max()) < 1.0


def test_folded_faces_follow_the_surface():
    # vertex noise comparable to the edge length folds some faces over (their normal points
    # into the sphere): the smoothed normal follows the surface, not the folded face
    s = _noisy_sphere(sigma=0.0001, subdivisions=6)
    pts, fi = _sample(s)
    true = pts / np.linalg.norm(pts, axis=1, keepdims=True)
    face = _angle(s.face_normals[fi], true)
    sm = _angle(NormalField(s, RADIUS).at(pts, fi), true)
    assert np.degrees(face.max()) > 90.0  # some contacts are on folded faces
    assert np.degrees(sm.max()) < 10.0  # measured 3.9°
    assert sm.mean() < 0.1 * face.mean()  # measured 0.96° vs 18.0°


def test_vertex_values_match_the_definition():
    # at a vertex of a fine mesh the field is the area-weighted mean of the normals of the faces
    # whose centroid is within r, on the vertex's side (brute force, no KD-tree)
    s = _noisy_sphere(sigma=0.0002, subdivisions=4, seed=9)
    f = NormalField(s, RADIUS)
    assert f._uniform and f.merge_m == 0
    fn, area, cen = s.face_normals, s.area_faces, s.triangles_center
    vn = np.zeros((len(s.vertices), 3))
    for j in range(3):
        np.add.at(vn, s.faces[:, j], fn * area[:, None])
    rng = np.random.default_rng(10)
    faces = rng.choice(len(s.faces), 50, replace=False)
    corner = rng.integers(0, 3, 50)
    v = s.faces[faces, corner]
    got = f.at(s.vertices[v], faces)
    checked = 0
    for row, vi in enumerate(v):
        # (a face whose corner normals are not pairwise within 90° blends them: skip it)
        c = f.at(s.vertices[s.faces[faces[row]]], np.repeat(faces[row], 3))
        if (c @ c.T).min() <= 0:
            continue
        inball = np.linalg.norm(cen - s.vertices[vi], axis=1) <= RADIUS
        same = fn @ vn[vi] > 0
        want = (fn[inball & same] * area[inball & same, None]).sum(axis=0)
        want /= np.linalg.norm(want)
        assert _angle(got[row:row + 1], want[None])[0] < 1e-9
        checked += 1
    assert checked >= 45


@pytest.mark.parametrize("same_side_cos", [0.0, -0.5])
@pytest.mark.parametrize("shape", ["box", "cylinder"])
def test_gridded_faces_continuous(shape, same_side_cos):
    # large faces are gridded (k > 1): the field must be continuous inside each face (a wrong
    # grid cell or half would jump), and it does vary there (near the edges). (trimesh's box
    # with the default side test is the face normal everywhere: its grid nodes' side is their
    # face's, and a perpendicular face has n·n_f = 0, not > 0.)
    if shape == "box":
        mesh = trimesh.creation.box(extents=(0.04, 0.06, 0.1))
    else:
        mesh = trimesh.creation.cylinder(radius=0.02, height=0.06, sections=32)
    f = NormalField(mesh, RADIUS, same_side_cos=same_side_cos)
    assert not f._uniform
    pts, fi = _sample(mesh, 20000, seed=11)
    tri = mesh.triangles[fi]
    # a second point 1e-7 m away inside the same face (towards its centroid)
    toward = tri.mean(axis=1) - pts
    q = pts + 1e-7 * toward / np.linalg.norm(toward, axis=1, keepdims=True)
    a, b = f.at(pts, fi), f.at(q, fi)
    assert _angle(a, b).max() < 1e-4
    varies = _angle(a, mesh.face_normals[fi]).max() > 0.1
    assert varies == (shape == "cylinder" or same_side_cos < 0)
