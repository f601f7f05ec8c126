"""Benchmark of the scene descriptors and replicas (prints figures; no assertions).

On a synthetic 640×480 frame built in closed form (table, bin floor, spheres and boxes; see
``tests/_synthetic.py``), pinned to one CPU core:

- candidate generation time;
- descriptor time per frame at 6 and at 60 candidates, total and per group (median over
  repeats; ``seconds[g]`` counts the shared preparation a group needs, ``own`` excludes it);
- replicas per second per core (8 replicas × 60 candidates, descriptors recomputed).

Run from the repository root:  python bench/bench_descriptors.py [repeats]
"""
from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from graspforge.schemas.descriptors import GROUPS, REGISTRY  # noqa: E402
from graspforge.stages.scene.candidates import CandidateParams, generate_candidates  # noqa: E402
from graspforge.stages.scene.descriptors import DescriptorParams, compute_descriptors  # noqa: E402
from graspforge.stages.scene.replicas import ReplicaParams, compute_replicas  # noqa: E402
from tests._synthetic import intrinsics, scene_frame, top_down  # noqa: E402


def frame():
    spheres = [((0.42, 0.06, 0.04), 0.04), ((0.58, -0.06, 0.03), 0.03),
               ((0.50, 0.10, 0.025), 0.025), ((0.62, 0.08, 0.035), 0.035)]
    boxes = [(0.38, 0.44, -0.10, -0.04, 0.05), (0.52, 0.56, -0.02, 0.05, 0.06),
             (0.45, 0.50, -0.12, -0.08, 0.03)]
    shape = (480, 640)
    return scene_frame(shape, spheres=spheres, boxes=boxes, K=intrinsics(shape, 600.0),
                       T=top_down(0.7, tilt_rad=0.1), frame_id="bench")


def main() -> None:
    reps = int(sys.argv[1]) if len(sys.argv) > 1 else 9
    try:
        os.sched_setaffinity(0, {0})
        pinned = "pinned to CPU 0"
    except (AttributeError, OSError):
        pinned = "not pinned"
    fr = frame()
    print(f"frame 640x480, {len(REGISTRY)} descriptors, {pinned}, median of {reps} repeats")
    t = []
    for _ in range(reps):
        t0 = time.perf_counter()
        cands = generate_candidates(fr, params=CandidateParams(n_candidates=60),
                                    rng=np.random.default_rng(0))
        t.append(time.perf_counter() - t0)
    print(f"candidates: {cands.num_rows} in {1e3 * np.median(t):.1f} ms")
    dp = DescriptorParams()
    for n in (6, 60):
        c = cands.slice(0, n)
        compute_descriptors(fr, c, params=dp)  # warm-up
        tot, sec, own = [], {g: [] for g in GROUPS}, {g: [] for g in GROUPS}
        prep = {"geometry": [], "color": [], "depth": []}
        for _ in range(reps):
            t0 = time.perf_counter()
            res = compute_descriptors(fr, c, params=dp)
            tot.append(time.perf_counter() - t0)
            for g in GROUPS:
                sec[g].append(res.seconds[g])
                own[g].append(res.own_seconds[g])
            for k in prep:
                prep[k].append(res.prep_seconds[k])
        print(f"\n{n} candidates: total {1e3 * np.median(tot):.1f} ms/frame "
              f"({1e3 * np.median(tot) / n:.2f} ms/candidate)")
        print("  group  stand-alone ms   own ms")
        for g in GROUPS:
            print(f"  {g:>5}  {1e3 * np.median(sec[g]):14.2f}  {1e3 * np.median(own[g]):7.2f}")
        print("  shared preparation: " + ", ".join(f"{k} {1e3 * np.median(v):.2f} ms"
                                                   for k, v in prep.items()))
    rp = ReplicaParams(n_replicas=8)
    t = []
    for _ in range(max(1, reps // 3)):
        t0 = time.perf_counter()
        vals, _ = compute_replicas(fr, cands, params=rp, descriptor_params=dp,
                                   rng=np.random.default_rng(0))
        t.append(time.perf_counter() - t0)
    m = float(np.median(t))
    print(f"\nreplicas: 8 x {cands.num_rows} candidates in {1e3 * m:.0f} ms -> "
          f"{8 / m:.1f} replicas/s/core ({8 * cands.num_rows / m:.0f} candidate-replicas/s/core)")
    print(f"values {vals.shape} {vals.dtype}")


if __name__ == "__main__":
    main()
