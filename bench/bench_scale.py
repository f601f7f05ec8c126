"""Scale: the mesh half on catalogs of 1,000, 3,000 and 10,000 objects, 2 workers.

The objects are the 1000 procedural shapes of ``../shared/data/meshes/procedural`` at several
scales (one catalog source per scale factor, ids ``s<k>-<stem>``; the shapes' URDF scale
0.015 times 0.55, 0.65, …, 1.45), so the catalog grows without new files. Each size runs
in a fresh process (``--one``): the mesh half (``--only patch_pairs``, ``grasps.n_grasps``
= ``--grasps``) into a fresh store on a LocalCluster of ``--workers`` workers. It prints, per
size, the wall time (cluster start excluded and included), wall time per 1,000 objects,
plan and commit time (and per 1,000 objects), and the driver process's peak resident memory;
then the ratio of the largest size's per-1,000 figures to the smallest's (flat is 1.0).

    python bench/bench_scale.py [--sizes 1000,3000,10000] [--grasps 20] [--workers 2]
"""
from __future__ import annotations

import argparse
import json
import resource
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[1]
PROCEDURAL = REPO.parent / "shared" / "data" / "meshes" / "procedural"
URDF_SCALE = 0.015


def make_catalog(folder: Path, n: int, grasps: int) -> Path:
    """A catalog of the first ``n`` objects of the shapes × scale factors (k = 0, 1, …)."""
    shapes = sorted((PROCEDURAL / "random_urdfs").glob("*/*.obj"))
    per = len(shapes)
    sources = {}
    for k in range(-(-n // per)):
        take = min(per, n - k * per)
        factor = 0.55 + 0.1 * k
        # a glob per source: whole folders of the first `take` shapes, so sizes are exact
        glob = "random_urdfs/*/*.obj" if take == per else None
        if glob is None:
            sel = folder / f"subset-{k}"
            for obj in shapes[:take]:
                d = sel / "random_urdfs" / obj.parent.name
                d.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(obj, d / obj.name)
            glob = f"subset-{k}/random_urdfs/*/*.obj"
        sources[f"procedural_s{k}"] = {"kind": "meshes", "glob": glob, "units": "m",
                                       "scale": round(URDF_SCALE * factor, 6), "id": f"s{k}-{{stem}}"}
    # the shapes' folder linked in beside the subsets (it resolves outside the root: allowed)
    (folder / "random_urdfs").symlink_to(PROCEDURAL / "random_urdfs")
    cat = {"root": str(folder), "allow_outside_root": True, "sources": sources,
           "params": {"grasps": {"n_grasps": grasps}, "robustness": {"profile": "dexnet2017"}}}
    path = folder / "catalog.yaml"
    path.write_text(yaml.safe_dump(cat))
    return path


def one(n: int, grasps: int, workers: int) -> dict:
    """Run one size in this process; the figures as a dict."""
    sys.path.insert(0, str(REPO))
    from graspforge.pipeline.runner import RunOptions, run_pipeline

    tmp = Path(tempfile.mkdtemp(prefix=f"gf-scale-{n}-"))
    try:
        cat = make_catalog(tmp, n, grasps)
        res = run_pipeline(cat, tmp / "store", RunOptions(workers=workers, progress=False,
                                                           dashboard=False, only=["patch_pairs"]))
        t = res.manifest["timings"]
        return {"n": n, "objects": res.manifest["outputs"]["objects"]["rows"],
                "rows": res.manifest["outputs"]["patch_pairs"]["rows"],
                "quarantined": len(res.manifest["quarantine"]),
                "total_s": t["total_s"], "plan_s": t["plan_s"], "commit_s": t["commit_s"],
                "cluster_start_s": t["execute_s"] - t["compute_s"], "compute_s": t["compute_s"],
                "driver_peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0}
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="1000,3000,10000")
    ap.add_argument("--grasps", type=int, default=20)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--one", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one:
        print(json.dumps(one(args.one, args.grasps, args.workers)))
        return 0
    rows = []
    for n in (int(s) for s in args.sizes.split(",")):
        out = subprocess.run([sys.executable, __file__, "--one", str(n), "--grasps", str(args.grasps),
                              "--workers", str(args.workers)], check=True, capture_output=True,
                             text=True).stdout
        r = json.loads(out.strip().splitlines()[-1])
        rows.append(r)
        k = r["n"] / 1000.0
        wall = r["total_s"] - r["cluster_start_s"]
        print(f"{r['n']:6d} objects ({r['quarantined']} quarantined, {r['rows']} patch pairs): "
              f"wall {r['total_s']:.1f} s ({wall:.1f} s without cluster start {r['cluster_start_s']:.1f}) "
              f"= {wall / k:.1f} s per 1,000; plan {r['plan_s']:.2f} s ({r['plan_s'] / k:.2f} per 1,000), "
              f"commit {r['commit_s']:.2f} s ({r['commit_s'] / k:.2f} per 1,000); "
              f"driver peak RSS {r['driver_peak_rss_mib']:.0f} MiB", flush=True)
    if len(rows) > 1:
        a, b = rows[0], rows[-1]
        per = lambda r, key: r[key] / (r["n"] / 1000.0)  # noqa: E731
        wall = lambda r: (r["total_s"] - r["cluster_start_s"]) / (r["n"] / 1000.0)  # noqa: E731
        print(f"largest / smallest, per 1,000 objects: wall {wall(b) / wall(a):.2f}, "
              f"plan {per(b, 'plan_s') / max(per(a, 'plan_s'), 1e-9):.2f}, "
              f"commit {per(b, 'commit_s') / max(per(a, 'commit_s'), 1e-9):.2f}; "
              f"driver peak RSS {b['driver_peak_rss_mib'] / a['driver_peak_rss_mib']:.2f}x "
              "(flat in the catalog size is 1.0)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
