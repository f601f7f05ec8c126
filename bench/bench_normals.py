"""Contact normals: face normal vs smoothed over r = 1, 2, 3 mm (stages/common/normals.py).

Prints figures and ratios; asserts nothing. Usage::

    python bench/bench_normals.py [--contacts 1000000] [--reps 5] [names...]

The process pins itself to one CPU first, so every time is per core. Steps:

1. Agreement with the analytic normal (mean and 95th percentile angle, degrees) on
   scan-like meshes (edges about 2 mm, like the YCB 16k scans: median edge 2.8 mm): a
   sphere of radius 3 cm (icosphere, 4 subdivisions: edges ≈ 2 mm), a cylinder (r 2 cm, h 6 cm;
   near-equilateral 2 mm triangles, Delaunay caps) and a box (4 × 6 × 10 cm, trimesh's box
   re-tessellated to edges ≤ 2.5 mm); clean and with Gaussian vertex noise
   σ = 0.1 and 0.5 mm; 40 000 uniform surface points per mesh. Sphere: radial; cylinder: radial
   on the side and axial on the caps, points within 5 mm of a rim left out (no analytic normal
   on the rim); box: the face's axis normal everywhere (the sharp edges count: that is where
   smoothing must pay).
2. On YCB scans (``prepare_object``, as the pipeline loads them) and on the 025_mug scan
   subdivided twice (262k faces, a stand-in for a dense scan): ``NormalField`` build time
   (median of ``--reps`` fresh builds) next to the embree scene build of a fresh copy of the
   mesh (what the first ray cast pays), query rate of ``at_planar`` at ray-hit contacts vs the
   face-normal lookup (three ``take`` on the per-face normal components, as
   ``robustness._jaw_hits`` does) and vs the ray cast (``cast_first``) that produced the
   contacts; and how far the smoothed normals move from the face normals (mean angle).
3. The recommended default: the mode and radius with the lowest mean error over the analytic
   cases (step 1), printed with the figures behind it.
"""
from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np
import trimesh

from _common import YCB, pin_one_core, ycb_object
from graspforge.stages.common.geometry import cast_first, intersector
from graspforge.stages.common.normals import NormalField

NAMES = ["025_mug", "006_mustard_bottle", "003_cracker_box", "011_banana", "048_hammer"]
RADII = (0.001, 0.002, 0.003)
SIGMAS = (0.0, 0.0001, 0.0005)




def _angle_deg(a, b):
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=1),
                                 np.einsum("ij,ij->i", a, b)))


def _fine(mesh, edge=0.0025):
    v, f = trimesh.remesh.subdivide_to_size(mesh.vertices, mesh.faces, max_edge=edge)
    return trimesh.Trimesh(v, f)


def _scan_cylinder(rad=0.02, h=0.06, edge=0.002):
    """A cylinder tessellated like a scan: near-equilateral triangles of about ``edge``.

    Side: a grid of rings (the rim polygon of ``round(2πr/edge)`` points); caps: the Delaunay
    triangulation of concentric rings sharing the rim polygon.
    """
    from scipy.spatial import Delaunay

    n_rim = int(round(2 * np.pi * rad / edge))
    n_z = int(np.ceil(h / (edge * np.sqrt(3) / 2)))
    th = 2 * np.pi * np.arange(n_rim) / n_rim
    verts, faces = [], []
    for iz in range(n_z + 1):  # side rings, staggered by half a step
        t = th + (np.pi / n_rim) * (iz % 2)
        z = -h / 2 + h * iz / n_z
        verts.append(np.column_stack([rad * np.cos(t), rad * np.sin(t), np.full(n_rim, z)]))
    side = np.concatenate(verts)
    for iz in range(n_z):
        a0, b0 = iz * n_rim, (iz + 1) * n_rim
        i = np.arange(n_rim)
        j = (i + 1) % n_rim
        if iz % 2 == 0:
            faces += [np.column_stack([a0 + i, a0 + j, b0 + i]),
                      np.column_stack([a0 + j, b0 + j, b0 + i])]
        else:
            faces += [np.column_stack([a0 + i, a0 + j, b0 + j]),
                      np.column_stack([a0 + i, b0 + j, b0 + i])]
    meshes = [trimesh.Trimesh(side, np.concatenate(faces), process=False)]
    for ring_idx, z in ((0, -h / 2), (n_z, h / 2)):
        rim = side[ring_idx * n_rim:(ring_idx + 1) * n_rim, :2]
        pts = [rim]
        for k in range(1, int(rad / edge)):
            rr = rad - k * edge
            m = max(6, int(round(2 * np.pi * rr / edge)))
            t = 2 * np.pi * (np.arange(m) + 0.5 * (k % 2)) / m
            pts.append(np.column_stack([rr * np.cos(t), rr * np.sin(t)]))
        pts.append(np.zeros((1, 2)))
        pts = np.concatenate(pts)
        tri = Delaunay(pts).simplices
        meshes.append(trimesh.Trimesh(np.column_stack([pts, np.full(len(pts), z)]), tri,
                                      process=False))
    m = trimesh.util.concatenate(meshes)
    m = trimesh.Trimesh(m.vertices, m.faces, process=True)
    m.merge_vertices()
    trimesh.repair.fix_normals(m)
    return m


def _noisy(mesh, sigma, seed=0):
    if sigma == 0:
        return mesh
    rng = np.random.default_rng(seed)
    return trimesh.Trimesh(mesh.vertices + rng.normal(0.0, sigma, mesh.vertices.shape),
                           mesh.faces)


def _truth_sphere(p):
    return p / np.linalg.norm(p, axis=1, keepdims=True), np.ones(len(p), dtype=bool)


def _truth_cylinder(p, rad=0.02, h=0.06):
    rxy = np.linalg.norm(p[:, :2], axis=1)
    dz = h / 2 - np.abs(p[:, 2])
    side = (rad - rxy) < dz  # nearer the side than a cap plane
    n = np.zeros_like(p)
    n[side, :2] = p[side, :2] / rxy[side, None]
    n[~side, 2] = np.sign(p[~side, 2])
    keep = np.where(side, dz > 0.005, (rad - rxy) > 0.005)  # 5 mm off the rims
    return n, keep


def _truth_box(p, ext=np.array([0.04, 0.06, 0.1])):
    d = ext / 2 - np.abs(p)  # distance to each pair of planes
    k = np.argmin(d, axis=1)
    n = np.zeros_like(p)
    n[np.arange(len(p)), k] = np.sign(p[np.arange(len(p)), k])
    return n, np.ones(len(p), dtype=bool)


SHAPES = {
    "sphere r3cm": (lambda: trimesh.creation.icosphere(subdivisions=4, radius=0.03), _truth_sphere),
    "cylinder r2 h6": (_scan_cylinder, _truth_cylinder),
    "box 4x6x10": (lambda: _fine(trimesh.creation.box(extents=(0.04, 0.06, 0.1))), _truth_box),
}


def agreement(n_points=40000):
    """Step 1; returns {(shape, sigma): {mode: mean error}}."""
    print("\n1. Angle to the analytic normal, degrees: mean / p95 (40 000 surface points)")
    modes = ["face"] + [f"r={r * 1e3:.0f}mm" for r in RADII]
    print(f"{'shape':16s} {'sigma':>6s} {'faces':>6s} " + " ".join(f"{m:>13s}" for m in modes)
          + "   build ms (r=1,2,3)")
    table = {}
    for name, (make, truth) in SHAPES.items():
        base = make()
        for sig in SIGMAS:
            mesh = _noisy(base, sig)
            pts, fi = trimesh.sample.sample_surface(mesh, n_points, seed=1)
            # the analytic normal at the noiseless position is what a contact should see;
            # noise moves points by σ, far below the 5 mm bands used above
            true, keep = truth(np.asarray(pts))
            errs = {"face": _angle_deg(mesh.face_normals[fi], true)[keep]}
            builds = []
            for r in RADII:
                f = NormalField(mesh, r)
                builds.append(f.build_s * 1e3)
                errs[f"r={r * 1e3:.0f}mm"] = _angle_deg(f.at(pts, fi), true)[keep]
            table[(name, sig)] = {m: float(e.mean()) for m, e in errs.items()}
            print(f"{name:16s} {sig * 1e3:5.1f}mm {len(mesh.faces):6d} "
                  + " ".join(f"{e.mean():6.2f}/{np.percentile(e, 95):6.2f}" for e in errs.values())
                  + "   " + ", ".join(f"{b:.0f}" for b in builds))
    return table


def _median(fn, reps):
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def real_scans(names, n_contacts, reps):
    print(f"\n2. YCB scans: build (median of {reps}), query of {n_contacts:,} ray-hit contacts")
    print(f"{'object':22s} {'faces':>7s} {'r mm':>4s} {'nodes':>7s} {'samples':>7s} "
          f"{'build ms':>8s} {'embree ms':>9s} {'smoothed M/s':>12s} {'face M/s':>8s} "
          f"{'ratio':>6s} "
          f"{'cast M/s':>8s} {'query/cast':>10s} {'|sm-face| deg':>13s}")
    meshes = []
    for name in names:
        p = YCB / name / "textured.obj"
        if not p.exists():
            print(f"{name}: not found under {YCB}")
            continue
        meshes.append((name, ycb_object(name).mesh))
    for name, m in list(meshes):
        if name == "025_mug":
            meshes.append(("025_mug x16 (subdiv)", m.subdivide().subdivide()))
    rng = np.random.default_rng(0)
    for name, m in meshes:
        isect = intersector(m)
        # contacts as the stages get them: rays cast at the surface from 1 cm outside
        pts, fi = trimesh.sample.sample_surface(m, n_contacts, seed=2)
        d = -m.face_normals[fi] + 0.3 * rng.normal(size=(n_contacts, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        o = pts - 0.01 * d
        cast_first(isect, o[:1000], d[:1000])  # the scene is built before timing
        t_cast = _median(lambda: cast_first(isect, o, d), 3)
        tri, t, _ = cast_first(isect, o, d)
        hit = tri >= 0
        hp = o[hit] + t[hit, None] * d[hit]
        ht = tri[hit]
        planar = tuple(np.ascontiguousarray(hp[:, i]) for i in range(3))
        fn = tuple(np.ascontiguousarray(m.face_normals[:, i]) for i in range(3))
        t_face = _median(lambda: [c.take(ht, mode="clip") for c in fn], reps)
        # build-time baseline: the embree scene of a fresh copy (what the first cast pays)
        copies = [m.copy() for _ in range(reps)]
        ts = []
        for cp in copies:
            t0 = time.perf_counter()
            cast_first(intersector(cp), o[:1], d[:1])
            ts.append(time.perf_counter() - t0)
        t_scene = statistics.median(ts)
        for r in RADII:
            t_build = _median(lambda: NormalField(m, r), reps)
            f = NormalField(m, r)
            t_sm = _median(lambda: f.at_planar(planar, ht), reps)
            moved = _angle_deg(np.stack(f.at_planar(planar, ht), axis=1),
                               m.face_normals[ht]).mean()
            nh = len(ht)
            print(f"{name:22s} {len(m.faces):7d} {r * 1e3:4.0f} {f.n_nodes:7d} {f.n_samples:7d} "
                  f"{t_build * 1e3:8.0f} {t_scene * 1e3:9.0f} {nh / t_sm / 1e6:12.1f} "
                  f"{nh / t_face / 1e6:8.1f} "
                  f"{t_sm / t_face:5.1f}x {n_contacts / t_cast / 1e6:8.2f} "
                  f"{t_sm / t_cast:9.2f}x {moved:13.2f}")


def recommend(table):
    modes = list(next(iter(table.values())))
    mean = {m: float(np.mean([v[m] for v in table.values()])) for m in modes}
    print("\n3. Mean error over the analytic cases, degrees (all shapes and noise levels):")
    print("   " + ", ".join(f"{m} {e:.2f}" for m, e in mean.items()))
    for label, sel in (("clean", lambda s: s == 0), ("noisy", lambda s: s > 0)):
        sub = {m: np.mean([v[m] for (n, s), v in table.items() if sel(s)]) for m in modes}
        print(f"   {label}: " + ", ".join(f"{m} {e:.2f}" for m, e in sub.items()))
    box = {m: np.mean([v[m] for (n, s), v in table.items() if n.startswith("box")])
           for m in modes}
    print("   box (sharp edges) only: " + ", ".join(f"{m} {e:.2f}" for m, e in box.items()))
    best = min(mean, key=mean.get)
    print(f"   recommended default: {best} (face {mean['face']:.2f}°, {best} {mean[best]:.2f}°)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("names", nargs="*", default=NAMES)
    ap.add_argument("--contacts", type=int, default=1_000_000)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--skip-analytic", action="store_true")
    args = ap.parse_args()
    print(f"bench_normals: {pin_one_core()}; load average {os.getloadavg()[0]:.1f}")
    table = None if args.skip_analytic else agreement()
    real_scans(args.names, args.contacts, args.reps)
    if table:
        recommend(table)


if __name__ == "__main__":
    main()
