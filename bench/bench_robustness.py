"""Robustness-label throughput on YCB scans vs a per-sample reference (prints; asserts nothing).

Per core: the script pins itself to one CPU (the first it may use) before timing, so
``python bench/bench_robustness.py [names...]`` gives per-core figures (``taskset -c 0`` works
too). Figures are medians of repeated ``time.perf_counter`` timings:

- ``label_robustness`` at N = 100 (profile ``dexnet2016``) on 200 sampled grasps per object,
  *warm* (embree scene of the mesh already built, as in the pipeline where the grasps stage
  built it) and *cold* (a fresh copy of the mesh: scene build, per-mesh tables and the centre
  of mass inside the timing);
- a straightforward per-sample reference (Python loop; per sample: scipy rotations, one
  ``intersects_first`` call for the 2 jaw rays, float64 hit distance, the A3 force-closure
  test with ``arccos``/``atan`` on the contact points) on a few grasps, its labels/s and the
  ratio vectorised/reference, and the ratio against Dex-Net 1.0's reported 1.6 s per label;
- agreement: the reference fed the SAME perturbation draws as ``label_robustness``
  (``draw_perturbations(grasp_keys(ids, base))``); per-sample and per-grasp mismatches are
  printed (expected 0; a non-zero count can only come from float ties at a jaw-ray edge or
  at the friction-cone boundary);
- ``extract_patches`` patch pairs/s (warm and cold) and ``sample_grasps`` time (cold: fresh
  mesh; warm: scene already built).
"""
from __future__ import annotations

import math
import statistics
import sys
import time

import numpy as np
from scipy.spatial.transform import Rotation

from _common import pin_one_core, ycb_object
from graspforge.stages.common.geometry import center_of_mass, intersector
from graspforge.stages.common.tables import column_vec3
from graspforge.stages.mesh.grasps import GraspParams, sample_grasps
from graspforge.stages.mesh.patches import extract_patches
from graspforge.stages.mesh.robustness import (PROFILES, RobustnessParams, draw_perturbations,
                                          grasp_keys, label_robustness)

NAMES = sys.argv[1:] or ["006_mustard_bottle", "003_cracker_box", "011_banana", "048_hammer",
                         "021_bleach_cleanser"]
N_GRASPS = 200
N_REF = 5          # grasps timed with the reference
N_AGREE = 20       # grasps checked for agreement (same draws)
DEXNET1_S_PER_LABEL = 1.6
OPENING = RobustnessParams().max_opening_m
WARM_REPS, COLD_REPS, REF_REPS = 9, 5, 3




def _median_time(fn, reps, setup=None):
    ts = []
    for _ in range(reps):
        arg = setup() if setup else None
        t = time.perf_counter()
        fn(arg) if setup else fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def _fresh(mesh):
    """A copy of the mesh with no cached scene, tables or centre of mass."""
    return mesh.copy()


# ---------------------------------------------------------------- per-sample reference (A3)

def _ref_jaw(mesh, tri, o, d):
    """Contact of one jaw from embree's first-hit triangle: (point, normal) or None."""
    if tri < 0:
        return None
    n = mesh.face_normals[tri]
    denom = float(n @ d)
    if denom == 0.0:
        return None
    t = float(n @ (mesh.vertices[mesh.faces[tri, 0]] - o)) / denom
    if not (t >= -1e-9 and t <= OPENING and denom < 0):  # within the stroke, facing the jaw
        return None
    return o + t * d, n


def _ref_sample(mesh, isect, com, center, axis, gt, gr, ot, orot, mu):
    """One Monte-Carlo sample of A3, written out per sample."""
    c = center + gt
    v = Rotation.from_rotvec(gr).apply(axis)
    ro_inv = Rotation.from_rotvec(orot).inv()
    c = ro_inv.apply(c - com - ot) + com
    v = ro_inv.apply(v)
    o1, o2 = c - 0.5 * OPENING * v, c + 0.5 * OPENING * v
    tris = isect.intersects_first(np.array([o1, o2]), np.array([v, -v]))
    a = _ref_jaw(mesh, int(tris[0]), o1, v)
    b = _ref_jaw(mesh, int(tris[1]), o2, -v)
    if a is None or b is None:
        return False
    (c1, n1), (c2, n2) = a, b
    dd = c2 - c1
    dist = math.sqrt(float(dd @ dd))
    if dist <= 1e-9:
        return False
    lim = math.atan(mu)
    ang1 = math.acos(min(1.0, abs(float(n1 @ dd)) / dist))
    ang2 = math.acos(min(1.0, abs(float(n2 @ -dd)) / dist))
    return ang1 <= lim and ang2 <= lim


def _ref_label(mesh, grasps, base, prof):
    """Per-sample reference: FC per (grasp, sample), bool (G, N), from the same draws."""
    isect = intersector(mesh)
    com, _ = center_of_mass(mesh)
    pert = draw_perturbations(grasp_keys(grasps.column("grasp_id").to_numpy(), base), prof)
    centers, axes = column_vec3(grasps, "center"), column_vec3(grasps, "axis")
    out = np.zeros((grasps.num_rows, prof.n_samples), dtype=bool)
    for i in range(grasps.num_rows):
        for k in range(prof.n_samples):
            out[i, k] = _ref_sample(mesh, isect, com, centers[i], axes[i],
                                    pert.grasp_trans[i, k], pert.grasp_rot[i, k],
                                    pert.object_trans[i, k], pert.object_rot[i, k],
                                    float(pert.mu[i, k]))
    return out


def _vec_per_sample(mesh, grasps, base, prof):
    """The vectorised path's per-sample FC (public pieces of the same model)."""
    from graspforge.stages.mesh.robustness import force_closure, perturb_lines
    pert = draw_perturbations(grasp_keys(grasps.column("grasp_id").to_numpy(), base), prof)
    com, _ = center_of_mass(mesh)
    pc, pv = perturb_lines(column_vec3(grasps, "center"), column_vec3(grasps, "axis"), pert, com)
    fc = force_closure(intersector(mesh), pc.reshape(-1, 3), pv.reshape(-1, 3),
                       pert.mu.reshape(-1), OPENING)
    return fc.reshape(grasps.num_rows, prof.n_samples)


# ---------------------------------------------------------------- main

def main() -> None:
    print(f"bench_robustness: {pin_one_core()}; N = 100 (dexnet2016), {N_GRASPS} grasps/object")
    prof = PROFILES["dexnet2016"]
    params = RobustnessParams()
    seed = 1
    base = int(np.random.default_rng(seed).integers(0, 2**63))  # what label_robustness draws
    hdr = (f"{'object':20s} {'faces':>6s} {'G':>4s} | {'labels/s warm':>13s} {'cold':>7s} | "
           f"{'ref labels/s':>12s} {'vec/ref':>7s} {'vs DexNet1':>10s} | "
           f"{'mismatch smp':>12s} {'grasp':>5s} | {'patch/s warm':>12s} {'cold':>7s} | "
           f"{'sample_s cold':>13s} {'warm':>6s}")
    print(hdr)
    print("-" * len(hdr))
    rows = []
    for name in NAMES:
        obj = ycb_object(name)
        mesh = obj.mesh

        def sample(m):
            return sample_grasps(m, object_id=name, params=GraspParams(n_grasps=N_GRASPS),
                                 rng=np.random.default_rng(0))

        fresh = _fresh(mesh)
        t = time.perf_counter()
        g = sample(fresh)
        t_sample_cold = time.perf_counter() - t
        intersector(mesh)._scene  # noqa: B018  (warm from here on: the scene is built)
        t_sample_warm = _median_time(lambda: sample(mesh), 1)
        n = g.num_rows
        if n == 0:
            print(f"{name:20s} no grasps")
            continue

        def label(m):
            return label_robustness(m, g, params=params, rng=np.random.default_rng(seed))

        label(mesh)
        t_warm = _median_time(lambda: label(mesh), WARM_REPS)
        t_cold = _median_time(label, COLD_REPS, setup=lambda: _fresh(mesh))
        extract_patches(mesh, g)
        tp_warm = _median_time(lambda: extract_patches(mesh, g), WARM_REPS)
        tp_cold = _median_time(lambda m: extract_patches(m, g), COLD_REPS,
                               setup=lambda: _fresh(mesh))

        # reference: timing on N_REF grasps, agreement on N_AGREE grasps (same draws)
        g_ref = g.slice(0, min(N_REF, n))
        t_ref = _median_time(lambda: _ref_label(mesh, g_ref, base, prof), REF_REPS)
        ref_rate = g_ref.num_rows / t_ref
        g_ag = g.slice(0, min(N_AGREE, n))
        ref = _ref_label(mesh, g_ag, base, prof)
        vec = _vec_per_sample(mesh, g_ag, base, prof)
        s_lab = label(mesh).slice(0, g_ag.num_rows).column("n_success").to_numpy()
        mism_smp = int((ref != vec).sum())
        mism_grasp = int((ref.sum(axis=1) != s_lab).sum())

        rate_w, rate_c = n / t_warm, n / t_cold
        rows.append((rate_w, rate_c, ref_rate, n / tp_warm, n / tp_cold))
        print(f"{name:20s} {len(mesh.faces):6d} {n:4d} | {rate_w:13.0f} {rate_c:7.0f} | "
              f"{ref_rate:12.1f} {rate_w / ref_rate:7.0f}x {rate_w * DEXNET1_S_PER_LABEL:9.0f}x | "
              f"{mism_smp:5d}/{ref.size:<6d} {mism_grasp:5d} | {n / tp_warm:12.0f} "
              f"{n / tp_cold:7.0f} | {t_sample_cold:13.3f} {t_sample_warm:6.3f}")
    if rows:
        med = np.median(np.array(rows), axis=0)
        print("-" * len(hdr))
        dn = DEXNET1_S_PER_LABEL
        print(f"median over objects: labels/s/core warm {med[0]:.0f}, cold {med[1]:.0f}; "
              f"reference {med[2]:.1f} labels/s (vectorised/reference {med[0] / med[2]:.0f}x); "
              f"vs Dex-Net 1.0's {dn} s/label: {med[0] * dn:.0f}x warm, {med[1] * dn:.0f}x "
              f"cold; patch pairs/s/core warm "
              f"{med[3]:.0f}, cold {med[4]:.0f}")
        print("(a label = one grasp's PFC from N = 100 samples = 200 jaw rays; "
              "mismatch smp = per-sample FC, reference vs vectorised, same draws; "
              "grasp = grasps whose label_robustness S differs from the reference's)")


if __name__ == "__main__":
    main()
