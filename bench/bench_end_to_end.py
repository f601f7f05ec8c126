"""End to end with 1 and 2 workers: the mesh half or the scene half.

``--half mesh`` (default): all 52 YCB scans at 200 grasps each through objects → patch_pairs;
prints labelled patch pairs per second. ``--half scenes``: ``--scenes`` bin scenes rendered from
the YCB scans through frames → candidates → descriptors → replicas → candidate_labels; prints
frames per second and the per-stage unit times. ``--half procedural``: the 1000 procedural
shapes of ``../shared/data/meshes/procedural`` (use ``--grasps 20``) through the mesh half;
prints labelled patch pairs and robustness rows per second and per core. All print, per
worker count, the wall time, its plan / cluster start / compute (cluster up to the last task) /
commit parts (the commit with the time it waited for the Parquet parts and array versions the
workers write), peak resident memory per worker, and the 2-worker speed-up (ratios of the
compute and wall times measured in this process).

    python bench/bench_end_to_end.py [--half mesh|scenes|procedural] [--grasps 200] [--scenes 24] [--repeats 1]
"""
from __future__ import annotations

import argparse
import shutil
import statistics
import sys
import tempfile
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[1]
YCB = REPO.parent / "shared" / "data" / "meshes" / "ycb"


PROCEDURAL = REPO.parent / "shared" / "data" / "meshes" / "procedural"


def make_procedural_catalog(folder: Path, grasps: int, root: Path = PROCEDURAL,
                            name: str = "procedural.yaml") -> Path:
    """The 1000 procedural shapes (unitless: their URDFs scale them by 0.015); ``root`` is a
    folder laid out like ``../shared/data/meshes/procedural`` (``random_urdfs/<n>/<n>.obj``)."""
    cat = {"root": str(root),
           "sources": {"procedural": {"kind": "meshes", "glob": "random_urdfs/*/*.obj", "units": "m",
                                      "scale": 0.015, "id": "{stem}"}},
           "params": {"grasps": {"n_grasps": grasps}, "robustness": {"profile": "dexnet2017"}}}
    path = folder / name
    path.write_text(yaml.safe_dump(cat))
    return path


def make_catalog(folder: Path, grasps: int, scenes: int = 0) -> Path:
    cat = {
        "root": str(YCB),
        "sources": {"ycb": {"kind": "meshes", "glob": "*/textured.obj", "units": "m",
                            "id": "{parent}", "masses": "masses.csv"}},
        "params": {"grasps": {"n_grasps": grasps}},
    }
    if scenes:
        cat["sources"]["bins"] = {"kind": "rendered_scenes", "meshes": "ycb", "scenes": scenes,
                                  "render": {"objects_per_scene": [3, 5], "bin_height": 0.05}}
    path = folder / "catalog.yaml"
    path.write_text(yaml.safe_dump(cat))
    return path


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--grasps", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--half", choices=("mesh", "scenes", "procedural"), default="mesh",
                    help="procedural: the mesh half on the 1000 procedural shapes (use --grasps 20)")
    ap.add_argument("--scenes", type=int, default=24)
    args = ap.parse_args()
    scene_half = args.half == "scenes"
    only = ["replicas", "candidate_labels"] if scene_half else ["patch_pairs"]

    from graspforge.pipeline.runner import RunOptions, run_pipeline

    tmp = Path(tempfile.mkdtemp(prefix="gf-bench-"))
    try:
        cat = (make_procedural_catalog(tmp, args.grasps) if args.half == "procedural"
               else make_catalog(tmp, args.grasps, args.scenes if scene_half else 0))
        results, walls = {}, {}
        for workers in (1, 2):
            compute, wall, rows, mem = [], [], 0, []
            commits, plans, ups, waits = [], [], [], []
            for r in range(args.repeats):
                store = tmp / f"store-{workers}-{r}"
                res = run_pipeline(cat, store, RunOptions(workers=workers, progress=False, dashboard=False,
                                                          only=only))
                m = res.manifest
                compute.append(m["timings"]["compute_s"])
                wall.append(m["timings"]["total_s"])
                rows = m["outputs"]["frames" if scene_half else "patch_pairs"]["rows"]
                rob = 0 if scene_half else m["outputs"]["robustness"]["rows"]
                unit_s = {k: v["unit_seconds_median"] for k, v in m["stages"].items()}
                mem = m["cluster"].get("peak_rss_mib", [])
                n_obj = m["outputs"]["objects"]["rows"]
                commits.append(m["timings"]["commit_s"])
                # of which waiting for the Parquet parts / array versions the workers write
                waits.append(m["timings"].get("commit_wait_s", 0.0))
                plans.append(m["timings"]["plan_s"])
                ups.append(m["timings"]["execute_s"] - m["timings"]["compute_s"])
                n_q = len(m["quarantine"])
                shutil.rmtree(store)
            results[workers] = statistics.median(compute)
            walls[workers] = statistics.median(wall)
            c = results[workers]
            commit, plan_s, up, wait = (statistics.median(x) for x in (commits, plans, ups, waits))
            what = "frames (rendered scenes)" if scene_half else "labelled patch pairs"
            nd = 2 if scene_half else 0
            print(f"workers={workers}: {n_obj} objects ({n_q} quarantined), {rows} {what}"
                  + ("" if scene_half else f", {rob} robustness rows") + "; "
                  f"wall {walls[workers]:.1f} s (plan {plan_s:.1f}, cluster start {up:.1f}, "
                  f"compute {c:.1f}, commit {commit:.2f} of which {wait:.2f} waiting for the workers' parts) "
                  f"-> {rows / c:,.{nd}f} /s ({rows / c / workers:,.{nd}f} /s/core)"
                  + ("" if scene_half else f"; robustness rows {rob / c:,.0f} /s ({rob / c / workers:,.0f} /s/core)")
                  + f"; peak RSS per worker {', '.join(f'{x:.0f}' for x in mem)} MiB", flush=True)
            if scene_half:
                print("  median unit seconds: " + ", ".join(f"{k} {v:.3f}" for k, v in unit_s.items()))
        print(f"2-worker speed-up: compute {results[1] / results[2]:.2f}x, wall {walls[1] / walls[2]:.2f}x "
              f"(1 worker / 2 workers, medians of {args.repeats} repeat(s); /core = per worker process, "
              "one thread each)")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
