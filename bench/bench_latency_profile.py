"""The measured latency profile screening's J(k) reads (METHODS C: T_inf is MEASURED).

On the frames and candidates of a built store (the default run's, by default), pinned to one
CPU core, median over frames of ``repeats`` runs each:

- every descriptor group's own time per scene and the shared preparations (geometry, colour, depth);
- the scoring time per scene of the store's fitted forest (``forest_model``) with the
  compiled kernel, against scikit-learn-free numpy traversal as the in-process baseline.

Prints the figures, the ratio, and a ``params.screening`` YAML block to paste into a catalog
(the values in ``catalog/sample.yaml`` came from this script). Fixed numbers, not this run's
own timings, keep the selection deterministic: two runs of the same catalog select the same
features whatever the machine's load.

Run from the repository root after a default run:

    python bench/bench_latency_profile.py --store store [--repeats 3]
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from graspforge.pipeline.store import Store  # noqa: E402
from graspforge.stages.scene.descriptors import DescriptorParams, compute_descriptors  # noqa: E402
from graspforge.stages.models.balanced_forest import predict_proba_fast  # noqa: E402
from graspforge.stages.scene.rgbd import frame_from_record  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--store", default="store")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--frames", type=int, default=24)
    ap.add_argument("--groups", help="also the per-scene latency of only these descriptor groups "
                    "(comma-separated, e.g. r,q: the groups a frozen feature set needs)")
    args = ap.parse_args()
    try:
        os.sched_setaffinity(0, {0})
        pinned = "pinned to CPU 0"
    except (AttributeError, OSError):
        pinned = "not pinned"
    store = Store(args.store)
    cur = store.current()["datasets"]
    frames = store.read_dataset("frames", cur["frames"])
    cands = store.read_dataset("candidates", cur["candidates"]).to_pandas()
    desc = store.read_dataset("descriptors", cur["descriptors"]).to_pandas()
    from graspforge.stages.models.forest import load_artifact

    model = load_artifact("forest_model", store.read_dataset("forest_model", cur["forest_model"]))
    med = np.load(store.root / cur["forest_model"]["path"] / "medians.npy")
    import pyarrow as pa

    index = frames["index"].to_pylist()
    rendered = [r for r in index if r["kind"] == "rendered"][: args.frames]
    own: dict[str, list[float]] = {}
    prep: dict[str, list[float]] = {}
    scene_all, scene_sub = [], []
    from graspforge.stages.scene.descriptors import GROUP_PREPS

    sub = args.groups.split(",") if args.groups else None
    kernel_s, numpy_s, per_frame = [], [], []
    names = list(model.feature_names)
    os.environ.pop("GRASPFORGE_NO_KERNEL", None)
    from graspforge.stages.models import forest_arrays as fa

    for rec in rendered:
        fid = rec["frame_id"]
        fr = frame_from_record(rec, {k: frames["arrays"][fid][k][...] for k in frames["arrays"][fid].array_keys()})
        c = pa.Table.from_pandas(cands[cands.frame_id == fid].reset_index(drop=True), preserve_index=False)
        runs = [compute_descriptors(fr, c, params=DescriptorParams()) for _ in range(args.repeats)]
        per_frame.append(c.num_rows)
        for g in runs[0].own_seconds:
            own.setdefault(g, []).append(float(np.median([r.own_seconds[g] for r in runs])))
        for p in runs[0].prep_seconds:
            prep.setdefault(p, []).append(float(np.median([r.prep_seconds[p] for r in runs])))
        x = desc[desc.frame_id == fid][names].to_numpy(np.float32)
        x = np.where(np.isfinite(x), x, med[None, :]).astype(np.float32)
        predict_proba_fast(model.forest.arrays, x)  # warm (kernel tables)
        tk, tn = [], []
        for _ in range(max(5, args.repeats)):
            t0 = time.perf_counter()
            predict_proba_fast(model.forest.arrays, x)
            tk.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            fa.traverse_batch_numpy(model.forest.arrays, x)
            tn.append(time.perf_counter() - t0)
        kernel_s.append(float(np.median(tk)))
        numpy_s.append(float(np.median(tn)))
        r0 = runs[len(runs) // 2]
        scene_all.append(sum(r0.own_seconds.values()) + sum(r0.prep_seconds.values()) + kernel_s[-1])
        if sub:
            scene_sub.append(sum(r0.own_seconds[g] for g in sub)
                             + sum(r0.prep_seconds[q] for q in {q for g in sub for q in GROUP_PREPS[g]})
                             + kernel_s[-1])
    gs = {g: float(np.median(v)) for g, v in sorted(own.items())}
    ps = {p: float(np.median(v)) for p, v in sorted(prep.items())}
    fk, fn = float(np.median(kernel_s)), float(np.median(numpy_s))
    print(f"{len(rendered)} rendered frames, median {int(np.median(per_frame))} candidates each, {pinned}")
    print("descriptor group own time per scene (ms): "
          + ", ".join(f"{g} {1e3 * v:.2f}" for g, v in gs.items()))
    print("shared preparation per scene (ms): " + ", ".join(f"{p} {1e3 * v:.2f}" for p, v in ps.items()))
    print(f"forest scoring per scene ({model.forest.arrays.n_trees} trees): kernel {1e3 * fk:.3f} ms, "
          f"numpy traversal {1e3 * fn:.3f} ms (numpy/kernel {fn / fk:.1f}x)")
    total = sum(gs.values()) + sum(ps.values()) + fk
    print(f"all 126 descriptors + forest: {1e3 * total:.1f} ms per scene (sum of medians)")
    pct = lambda v, q: 1e3 * float(np.percentile(v, q))  # noqa: E731
    print(f"per scene, all groups + forest: p50 {pct(scene_all, 50):.1f} ms, p99 {pct(scene_all, 99):.1f} ms")
    if sub:
        print(f"per scene, groups {','.join(sub)} + forest: p50 {pct(scene_sub, 50):.1f} ms, "
              f"p99 {pct(scene_sub, 99):.1f} ms (all/subset at p50 "
              f"{np.percentile(scene_all, 50) / np.percentile(scene_sub, 50):.2f}x)")
    print("\nparams:\n  screening:")
    print("    group_seconds: {" + ", ".join(f"{g}: {v:.5f}" for g, v in gs.items()) + "}")
    print("    prep_seconds: {" + ", ".join(f"{p}: {v:.5f}" for p, v in ps.items()) + "}")
    print(f"    forest_seconds: {fk:.6f}")


if __name__ == "__main__":
    main()
