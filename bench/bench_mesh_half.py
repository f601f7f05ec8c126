"""The mesh half per object, stage by stage, against a baseline revision in the same process.

On the 52 YCB scans of ``../shared/data/meshes/ycb`` at ``--grasps`` per object (200), pinned
to one core, for each scan: ``prepare_object`` (the ``objects`` stage), then ``grasps`` (with
its fcl BVH build and approach checks timed apart), ``robustness``, ``patches`` and
``patch_pairs``, once with this checkout's code and once with the collision module of
``--baseline`` (a git revision; default: the commit before the approach-check proof),
interleaved per object on fresh copies of the mesh so both pay every per-mesh cache. It prints
the median milliseconds per object of each part, the labelled grasps per second per core both
ways and their ratio, and checks that the two give the same grasps table and the same pfc for
every grasp id (exit 1 otherwise).

The 2-worker end-to-end figure (cluster start excluded) is ``python bench/bench_end_to_end.py
--half mesh``.

    python bench/bench_mesh_half.py [--grasps 200] [--baseline REV] [names...]
"""
from __future__ import annotations

import argparse
import importlib.util
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import YCB, pin_one_core  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
#: the last commit before the vectorised collision proof in stages/common/collision.py
DEFAULT_BASELINE = "1ffe597"


def _baseline_collision(rev: str):
    """``stages/common/collision.py`` as it was at ``rev``, imported as its own module."""
    src = subprocess.run(["git", "show", f"{rev}:stages/common/collision.py"], cwd=REPO,
                         check=True, capture_output=True).stdout
    path = Path(tempfile.mkdtemp(prefix="gf-baseline-")) / "collision_baseline.py"
    path.write_bytes(src)
    spec = importlib.util.spec_from_file_location("collision_baseline", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _one(name: str, grasps: int, collider_cls, times: dict) -> tuple:
    """Run the mesh half on one scan with ``collider_cls`` for the approach checks; add each
    part's seconds to ``times``; return the grasps table and the robustness table."""
    import graspforge.stages.mesh.grasps as gm
    from graspforge.stages.mesh.objects import prepare_object
    from graspforge.stages.mesh.patch_pairs import join_patch_pairs
    from graspforge.stages.mesh.patches import PatchParams, extract_patches
    from graspforge.stages.mesh.robustness import RobustnessParams, label_robustness
    from graspforge.seeds import rng as seeded_rng

    def timed(key, fn):
        t = time.perf_counter()
        out = fn()
        times.setdefault(key, []).append(time.perf_counter() - t)
        return out

    data = (YCB / name / "textured.obj").read_bytes()
    obj = timed("objects", lambda: prepare_object(data, "obj", object_id=name, source="ycb",
                                                  path=name, units="m"))
    mesh = obj.mesh
    build, check = [0.0], [0.0]

    class Timed(collider_cls):
        def __init__(self, *a, **k):
            t = time.perf_counter()
            super().__init__(*a, **k)
            build[0] += time.perf_counter() - t

        def free(self, *a, **k):
            t = time.perf_counter()
            out = super().free(*a, **k)
            check[0] += time.perf_counter() - t
            return out

    gm.Collider = Timed
    try:
        g = timed("grasps", lambda: gm.sample_grasps(mesh, object_id=name,
                                                     params=gm.GraspParams(n_grasps=grasps),
                                                     rng=seeded_rng(0, "grasps", name)))
    finally:
        gm.Collider = collider_cls
    times.setdefault("  fcl BVH build", []).append(build[0])
    times.setdefault("  approach checks", []).append(check[0])
    r = timed("robustness", lambda: label_robustness(mesh, g, params=RobustnessParams(),
                                                     rng=seeded_rng(0, "robustness", name)))
    p = timed("patches", lambda: extract_patches(mesh, g, params=PatchParams()))
    timed("patch_pairs", lambda: join_patch_pairs(obj.row, g, r, p, params=PatchParams()))
    return g, r


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--grasps", type=int, default=200)
    ap.add_argument("--baseline", default=DEFAULT_BASELINE)
    ap.add_argument("names", nargs="*")
    args = ap.parse_args()
    pinned = pin_one_core()
    import graspforge.stages.common.collision as current

    base = _baseline_collision(args.baseline)
    names = args.names or sorted(p.parent.name for p in YCB.glob("*/textured.obj"))
    _one(names[0], 20, current.Collider, {})  # warm-up: imports, embree, fcl
    times = {"baseline": {}, "current": {}}
    n_grasps, diffs = 0, []
    for name in names:
        gb, rb = _one(name, args.grasps, base.Collider, times["baseline"])
        gc, rc = _one(name, args.grasps, current.Collider, times["current"])
        n_grasps += gc.num_rows
        if not gb.equals(gc):
            diffs.append(f"{name}: grasps table differs ({gb.num_rows} vs {gc.num_rows} rows)")
        elif rb.column("pfc").to_pylist() != rc.column("pfc").to_pylist():
            diffs.append(f"{name}: pfc differs")
    print(f"{len(names)} YCB scans, {args.grasps} grasps asked per scan, {n_grasps} kept; "
          f"{pinned}; baseline = collision module at {args.baseline}")
    print(f"{'ms per object (median)':28s} {'baseline':>9s} {'current':>9s} {'ratio':>6s}")
    for key in times["current"]:
        b = 1e3 * statistics.median(times["baseline"][key])
        c = 1e3 * statistics.median(times["current"][key])
        print(f"{key:28s} {b:9.1f} {c:9.1f} {b / c if c else float('nan'):6.2f}")
    top = [k for k in times["current"] if not k.startswith(" ")]
    tb = sum(sum(times["baseline"][k]) for k in top)
    tc = sum(sum(times["current"][k]) for k in top)
    print(f"labelled grasps/s/core over the five stages: baseline {n_grasps / tb:,.0f}, "
          f"current {n_grasps / tc:,.0f} ({tb / tc:.2f}x)")
    print("labels: " + ("identical grasps and pfc for every scan" if not diffs else
                        f"{len(diffs)} scan(s) differ: " + "; ".join(diffs)))
    return 1 if diffs else 0


if __name__ == "__main__":
    sys.exit(main())
