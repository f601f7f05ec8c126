"""Grasp coverage of the shared YCB scans: METHODS A2 as revised vs as first written (prints).

For every scan in ``../shared/data/meshes/ycb`` (prepared as the ``objects`` stage does), the
smallest width of its convex hull (over the hull's face normals: an upper bound of the true
minimum width, exact for most shapes) and the grasps ``sample_grasps`` keeps at 200 per object
with the Franka hand, under

- the **baseline**: A2 as first written (``contact_rules=("first_exit",)``,
  ``min_contact_dist=0.01``), run in the same process;
- the **revised** rule (the defaults: both contact rules, 2 mm).

It prints one row per scan (kept grasps of each, the revised pairs by rule, the sampling time
of each, and for an object short of 50 grasps the reason ``grasp_coverage`` would give), then
the summary the issue asks for: every scan whose smallest width is below the opening has ≥ 50
grasps, and every scan with none has a reason. Times are medians of 3 warm calls (embree
scene, fcl BVH and hit tables built first); the ratio is revised / baseline, median over the
scans.

    python bench/bench_coverage.py [--n-grasps 200] [names...]
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time

import numpy as np
from _common import YCB, ycb_object

from graspforge.stages.mesh.grasp_coverage import coverage_reason
from graspforge.stages.mesh.grasps import GraspParams, sample_grasps

MIN_GRASPS = 50


def smallest_width(mesh) -> float:
    """Smallest extent of the convex hull over its face normals, m."""
    hull = mesh.convex_hull
    proj = hull.vertices @ hull.face_normals.T  # (V, F)
    return float((proj.max(axis=0) - proj.min(axis=0)).min())


def _sample(mesh, name, params):
    stats: dict = {}
    t = time.perf_counter()
    g = sample_grasps(mesh, object_id=name, params=params, rng=np.random.default_rng(0), stats=stats)
    return g, stats, time.perf_counter() - t


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("names", nargs="*", help="scan folder names (default: all)")
    ap.add_argument("--n-grasps", type=int, default=200)
    a = ap.parse_args(argv)
    names = a.names or sorted(p.parent.name for p in YCB.glob("*/textured.obj"))
    base = GraspParams(n_grasps=a.n_grasps, contact_rules=("first_exit",), min_contact_dist=0.01,
                       max_rounds=4)
    revised = GraspParams(n_grasps=a.n_grasps)
    w_max = revised.gripper.max_opening_m
    print(f"bench_coverage: {len(names)} YCB scans, {a.n_grasps} grasps/object, Franka hand "
          f"(opening {w_max * 100:.0f} cm); baseline = A2 as first written (first exit, 1 cm, 4 rounds)")
    hdr = (f"{'object':24s} {'min w cm':>8s} | {'base':>5s} {'revised':>7s} {'exit':>5s} "
           f"{'outer':>5s} | {'t base s':>8s} {'t rev s':>7s} | reason (revised, if < {MIN_GRASPS})")
    print(hdr)
    print("-" * len(hdr))
    rows, ratios = [], []
    for name in names:
        try:
            mesh = ycb_object(name).mesh
        except Exception as exc:  # noqa: BLE001 - a scan the objects stage quarantines
            print(f"{name:24s} quarantined: {exc}")
            continue
        width = smallest_width(mesh)
        _sample(mesh, name, revised)  # warm: embree scene, fcl BVH, hit tables built once per mesh
        g0, _, t0 = _sample(mesh, name, base)
        g1, stats, t1 = _sample(mesh, name, revised)
        t0 = statistics.median([t0] + [_sample(mesh, name, base)[2] for _ in range(2)])
        t1 = statistics.median([t1] + [_sample(mesh, name, revised)[2] for _ in range(2)])
        rules = np.asarray(g1.column("contact_rule").to_pylist())
        reason = coverage_reason({**stats}) if g1.num_rows < MIN_GRASPS else ""
        rows.append((name, width, g0.num_rows, g1.num_rows, reason))
        ratios.append(t1 / t0)
        print(f"{name:24s} {width * 100:8.1f} | {g0.num_rows:5d} {g1.num_rows:7d} "
              f"{int((rules == 'first_exit').sum()):5d} {int((rules == 'outermost').sum()):5d} | "
              f"{t0:8.3f} {t1:7.3f} | {reason}")
    fits = [r for r in rows if r[1] < w_max]
    short = [r for r in fits if r[3] < MIN_GRASPS]
    print()
    print(f"scans: {len(rows)}; smallest width below the opening: {len(fits)}")
    print(f"without any grasp: baseline {sum(r[2] == 0 for r in rows)}, revised {sum(r[3] == 0 for r in rows)}")
    print(f"below the opening with < {MIN_GRASPS} grasps: baseline {sum(r[2] < MIN_GRASPS for r in fits)}, "
          f"revised {len(short)} {[r[0] for r in short]}")
    print(f"revised scans without grasps, each with its reason: "
          f"{all(r[4] for r in rows if r[3] == 0)}")
    print(f"sampling time revised / baseline: median {statistics.median(ratios):.2f} "
          f"(range {min(ratios):.2f}-{max(ratios):.2f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
