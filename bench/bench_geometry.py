"""Benchmark of the geometry stages on YCB meshes (prints figures; no assertions).

Run single-core for per-core figures:  taskset -c 0 python bench/bench_geometry.py [names...]
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

from graspforge.stages.common import collision as _collision
from graspforge.stages.common.geometry import intersector
from graspforge.stages.mesh.grasps import GraspParams, sample_grasps
from graspforge.stages.mesh.objects import prepare_object
from graspforge.stages.mesh.patches import extract_patches
from graspforge.stages.mesh.robustness import RobustnessParams, label_robustness

YCB = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "meshes" / "ycb"
NAMES = sys.argv[1:] or ["006_mustard_bottle", "003_cracker_box", "011_banana", "025_mug",
                         "048_hammer", "021_bleach_cleanser"]


def _best(fn, reps=3):
    best, out = np.inf, None
    for _ in range(reps):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


class _Timed(_collision.Collider):
    total = 0.0
    build = 0.0

    def __init__(self, *a, **k):
        t = time.perf_counter()
        super().__init__(*a, **k)
        _Timed.build += time.perf_counter() - t

    def free(self, *a, **k):
        t = time.perf_counter()
        out = super().free(*a, **k)
        _Timed.total += time.perf_counter() - t
        return out


def main() -> None:
    import graspforge.stages.mesh.grasps as gmod
    # labels/s: one label = one grasp's PFC from N = 100 samples (not samples/s)
    print(f"{'object':22s} faces  grasps  sample_s  fcl_s(build)  robust_s  labels/s  patches_s")
    for name in NAMES:
        p = YCB / name / "textured.obj"
        o = prepare_object(p.read_bytes(), "obj", object_id=name, source="ycb", path=str(p),
                           units="m")
        m = o.mesh
        intersector(m)._scene  # noqa: B018  (embree scene build is cached on the mesh)
        gmod.Collider = _Timed
        _Timed.total = _Timed.build = 0.0
        ts, g = _best(lambda: sample_grasps(m, object_id=name, params=GraspParams(),
                                            rng=np.random.default_rng(0)), reps=1)
        fcl_s, build_s = _Timed.total, _Timed.build
        gmod.Collider = _collision.Collider
        tr, r = _best(lambda: label_robustness(m, g, params=RobustnessParams(),
                                               rng=np.random.default_rng(1)))
        tp, _ = _best(lambda: extract_patches(m, g))
        n = g.num_rows
        print(f"{name:22s} {len(m.faces):5d}  {n:6d}  {ts:8.3f}  {fcl_s:5.3f}({build_s:5.3f})"
              f"  {tr:8.3f}  {n / tr:8.0f}  {tp:9.3f}")


if __name__ == "__main__":
    main()
