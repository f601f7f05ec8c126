"""Benchmark of the confidence-weighted descriptors (METHODS H3) against the existing full
descriptor set, in one process, pinned to one CPU core with one BLAS thread.

Frame: the closed-form 640 x 480 synthetic bin frame of ``bench/bench_descriptors.py``
(spheres and boxes on a table, camera tilted 0.1 rad), with structured-light-like holes
punched into its depth (``--hole-fraction`` of the pixels in blobs); a stand-in completion
fills them (nearest measured pixel, :func:`scipy.ndimage.distance_transform_edt`), with
confidence 1 on measured pixels and ``exp(-distance / 4 px)`` on filled ones (or, with
``--completion stages``, :func:`graspforge.stages.scene.depth_completion.complete_depth`,
untimed). 60 candidates
from :func:`generate_candidates` on the holed frame.

Per repeat (interleaved, after a warm-up): the wall time of
:func:`compute_confidence_descriptors` (all three groups) and its per-group ``seconds``, and of
the baseline :func:`compute_descriptors` (the 126 descriptors, on the holed frame). Prints the
medians in ms and the ratio (added confidence-descriptor time / existing full-set time).

Run from the repository root:

    python bench/bench_confidence_descriptors.py [--repeats 21] [--candidates 60]
"""
from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # one core: one BLAS thread (before numpy)

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from scipy import ndimage  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from _common import pin_one_core  # noqa: E402
from graspforge.schemas.confidence_descriptors import CONFIDENCE_GROUPS, names  # noqa: E402
from graspforge.schemas.descriptors import REGISTRY  # noqa: E402
from graspforge.stages.scene.candidates import CandidateParams, generate_candidates  # noqa: E402
from graspforge.stages.scene.confidence_descriptors import (  # noqa: E402
    ConfidenceDescriptorParams, compute_confidence_descriptors)
from graspforge.stages.scene.descriptors import DescriptorParams, compute_descriptors  # noqa: E402
from graspforge.stages.scene.rgbd import Frame  # noqa: E402


def bench_frame(hole_fraction: float, seed: int = 0, completion: str = "stand-in"):
    """The synthetic frame (holed), the completed depth, confidence and filled mask."""
    from tests._synthetic import intrinsics, scene_frame, top_down

    spheres = [((0.42, 0.06, 0.04), 0.04), ((0.58, -0.06, 0.03), 0.03),
               ((0.50, 0.10, 0.025), 0.025), ((0.62, 0.08, 0.035), 0.035)]
    boxes = [(0.38, 0.44, -0.10, -0.04, 0.05), (0.52, 0.56, -0.02, 0.05, 0.06),
             (0.45, 0.50, -0.12, -0.08, 0.03)]
    shape = (480, 640)
    fr = scene_frame(shape, spheres=spheres, boxes=boxes, K=intrinsics(shape, 600.0),
                     T=top_down(0.7, tilt_rad=0.1), frame_id="bench")
    rng = np.random.default_rng(seed)
    blobs = ndimage.gaussian_filter(rng.random(shape), 3.0)
    holes = blobs > np.quantile(blobs, 1.0 - hole_fraction)
    truth = fr.depth.astype(np.float64)
    raw = fr.depth.copy()
    raw[holes] = np.nan
    holed = Frame(fr.frame_id, fr.color, raw, fr.K, fr.cam_to_base, masks=fr.masks,
                  layout=fr.layout)
    if completion == "stages":
        from graspforge.stages.scene.depth_completion import complete_depth

        comp = complete_depth(raw)
        return holed, comp.depth_completed, comp.confidence, comp.filled
    dist, (iv, iu) = ndimage.distance_transform_edt(holes, return_indices=True)
    completed = truth[iv, iu]  # nearest measured pixel
    conf = np.where(holes, np.exp(-dist / 4.0), 1.0)
    return holed, completed, conf, holes


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=21)
    ap.add_argument("--candidates", type=int, default=60)
    ap.add_argument("--hole-fraction", type=float, default=0.15)
    ap.add_argument("--completion", choices=("stand-in", "stages"), default="stand-in",
                    help="stand-in (nearest measured pixel) or stages/scene/depth_completion.py "
                         "(its time is not counted)")
    args = ap.parse_args()
    pinned = pin_one_core()
    fr, dhat, conf, filled = bench_frame(args.hole_fraction, completion=args.completion)
    cand = generate_candidates(fr, params=CandidateParams(n_candidates=args.candidates),
                               rng=np.random.default_rng(0))
    cp, dp = ConfidenceDescriptorParams(), DescriptorParams()
    print(f"frame {fr.shape[1]}x{fr.shape[0]}, {cand.num_rows} candidates, holes "
          f"{filled.mean():.1%} ({args.completion} completion), {pinned}, OPENBLAS_NUM_THREADS="
          f"{os.environ.get('OPENBLAS_NUM_THREADS')}, {args.repeats} repeats interleaved")
    print(f"confidence descriptors: {len(names())} "
          + ", ".join(f"{g} {len(names([g]))}" for g in CONFIDENCE_GROUPS)
          + f"; baseline descriptors: {len(REGISTRY)}")
    for _ in range(2):  # warm-up (buffer pools, caches)
        compute_confidence_descriptors(fr, cand, dhat, conf, filled, params=cp)
        compute_descriptors(fr, cand, params=dp)
    t_conf, t_base = [], []
    sec = {g: [] for g in CONFIDENCE_GROUPS}
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        vals, s = compute_confidence_descriptors(fr, cand, dhat, conf, filled, params=cp)
        t_conf.append(time.perf_counter() - t0)
        for g in CONFIDENCE_GROUPS:
            sec[g].append(s[g])
        t0 = time.perf_counter()
        compute_descriptors(fr, cand, params=dp)
        t_base.append(time.perf_counter() - t0)
    assert np.all(np.isfinite(vals))
    med = lambda v: 1e3 * float(np.median(v))  # noqa: E731
    p90 = lambda v: 1e3 * float(np.percentile(v, 90))  # noqa: E731
    print(f"\nmedian ms per frame ({cand.num_rows} candidates)      p50      p90")
    print(f"  compute_confidence_descriptors (w, f, c)  {med(t_conf):8.1f} {p90(t_conf):8.1f}")
    for g in CONFIDENCE_GROUPS:
        print(f"    group {g} alone (own + geometry)        {med(sec[g]):8.1f} {p90(sec[g]):8.1f}")
    print(f"  compute_descriptors (126, baseline)       {med(t_base):8.1f} {p90(t_base):8.1f}")
    print(f"\nratio added / existing full set: {med(t_conf) / med(t_base):.2f}x "
          f"(w+f+c {med(t_conf):.1f} ms vs {med(t_base):.1f} ms); "
          + ", ".join(f"{g} {med(sec[g]) / med(t_base):.2f}x" for g in CONFIDENCE_GROUPS))


if __name__ == "__main__":
    main()
