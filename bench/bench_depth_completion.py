"""Depth completion with variance (stages/scene/depth_completion.py, METHODS H2): time per frame
against a nearest-valid fill, one core (prints figures; no assertions).

    python bench/bench_depth_completion.py [--repeats 25]

The process pins itself to one CPU first. Frames:

1. synthetic 640 × 480: a tilted table plane with three boxes and 10 % of the pixels in random
   blob holes (discs of radius 2 .. 25 px), sensor noise ``0.5 mm + 0.0019·z²``;
2. real RealSense frames (``../shared/data/captures/realsense_tabletop``, 640 × 480, NaN =
   invalid, about 40 % invalid on some), if present;
3. the real GraspNet example frame (1280 × 720, ``../shared/data/captures/graspnet_example``,
   0 = invalid), its workspace mask as the region, if present and Pillow is installed.

Each frame: median over ``--repeats`` runs of ``complete_depth`` and of the baseline
(``scipy.ndimage.distance_transform_edt(..., return_indices=True)``: every invalid pixel takes
its nearest valid pixel's depth, no σ, no confidence), both in this process, and the ratio
complete / baseline. For the synthetic frame also the fill error of both against the truth.
"""
from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import numpy as np
from scipy import ndimage

from _common import pin_one_core
from graspforge.stages.scene.depth_completion import complete_depth

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "captures"


def _median_ms(fn, reps):
    """(wall median, CPU median, CPU min) in ms; the CPU time (``time.process_time``) of this
    pinned process does not count the time other processes hold the core, so it is the figure
    to read on a busy machine (the wall time is printed beside it; the minimum is the best
    estimate of the uncontended cost where other processes share the memory bus)."""
    fn()  # warm
    ts, cs = [], []
    for _ in range(reps):
        c = time.process_time()
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
        cs.append(time.process_time() - c)
    return statistics.median(ts) * 1e3, statistics.median(cs) * 1e3, min(cs) * 1e3


def nearest_fill(depth):
    """The baseline: each invalid pixel gets the depth of its nearest valid pixel."""
    invalid = ~(np.isfinite(depth) & (depth > 0))
    idx = ndimage.distance_transform_edt(invalid, return_distances=False, return_indices=True)
    return depth[idx[0], idx[1]]


def synthetic_frame(seed=0, h=480, w=640, f=600.0):
    rng = np.random.default_rng(seed)
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rx, ry = (u - (w - 1) / 2) / f, (v - (h - 1) / 2) / f
    n = np.array([0.0, -0.35, -1.0])
    n /= np.linalg.norm(n)
    z = -0.8 / (n[0] * rx + n[1] * ry + n[2])
    for (r0, r1, c0, c1, hgt) in [(120, 260, 80, 250, 0.08), (260, 400, 330, 470, 0.05),
                                  (90, 200, 420, 600, 0.12)]:
        top = -(0.8 - hgt) / (n[0] * rx + n[1] * ry + n[2])
        box = (v >= r0) & (v < r1) & (u >= c0) & (u < c1)
        z = np.where(box, top, z)
    meas = z + rng.normal(0.0, 1.0, z.shape) * (0.0005 + 0.0019 * z * z)
    holes = np.zeros((h, w), dtype=bool)
    while holes.mean() < 0.10:
        r0, c0 = rng.integers(0, h), rng.integers(0, w)
        rad = rng.uniform(2, 25)
        holes |= (v - r0) ** 2 + (u - c0) ** 2 <= rad * rad
    meas[holes] = np.nan
    return meas.astype(np.float32), z, holes


def _report(name, depth, reps, region=None, truth=None):
    (w_c, t_c, m_c) = _median_ms(lambda: complete_depth(depth, region=region), reps)
    (w_b, t_b, m_b) = _median_ms(lambda: nearest_fill(depth), reps)
    inv = ~(np.isfinite(depth) & (depth > 0))
    h, w = depth.shape
    per = 640 * 480 / (h * w)
    print(f"{name:36s} {w:4d}x{h:<4d} invalid {inv.mean() * 100:4.1f} %\n"
          f"    complete_depth CPU median {t_c:6.1f} ms (min {m_c:6.1f}; wall median {w_c:6.1f}); "
          f"per 640x480: {t_c * per:5.1f} ms (min {m_c * per:5.1f})\n"
          f"    nearest fill   CPU median {t_b:6.1f} ms (min {m_b:6.1f}; wall median {w_b:6.1f})"
          f"   ratio complete / nearest: median {t_c / t_b:5.2f}, min {m_c / m_b:5.2f}")
    if truth is not None:
        res = complete_depth(depth, region=region)
        base = nearest_fill(depth)
        e_c = np.abs(res.depth_completed - truth)[inv] * 1e3
        e_b = np.abs(base - truth)[inv] * 1e3
        print(f"{'':34s} fill error in holes, mm: complete_depth median {np.median(e_c):.2f} "
              f"p95 {np.percentile(e_c, 95):.2f}; nearest fill median {np.median(e_b):.2f} "
              f"p95 {np.percentile(e_b, 95):.2f}")
    return t_c, t_b


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=25)
    args = ap.parse_args(argv)
    print(f"depth completion, {pin_one_core()}, median of {args.repeats} runs per frame")
    ref = np.random.default_rng(0).random((480, 640)).astype(np.float32)
    w_r, t_r, m_r = _median_ms(lambda: ndimage.uniform_filter(ref, 9), args.repeats)
    print(f"machine reference: one 9x9 box filter of a 640x480 float32 image, CPU median "
          f"{t_r:.2f} ms (min {m_r:.2f}; wall {w_r:.2f}); about 1.9 ms on an idle core here")

    meas, truth, _ = synthetic_frame()
    _report("synthetic plane + 3 boxes, 10 % blobs", meas, args.repeats, truth=truth)

    rs = sorted((DATA / "realsense_tabletop" / "npz").glob("*.npz"))
    if rs:
        for p in rs[:3]:
            _report(f"RealSense {p.stem}", np.load(p)["depth"], args.repeats)
    else:
        print("RealSense frames: not found, skipped")

    gn = DATA / "graspnet_example"
    try:
        from PIL import Image
    except ImportError:
        print("GraspNet example: Pillow not installed, skipped")
        return
    if not (gn / "depth.png").exists():
        print(f"GraspNet example: not found under {gn}, skipped")
        return
    cam = json.loads((gn / "CAMERA.json").read_text())
    raw = np.asarray(Image.open(gn / "depth.png"))
    depth = np.where(raw > 0, raw / float(cam["depth_png_units_per_meter"]), np.nan).astype(np.float32)
    region = None
    if (gn / "workspace_mask.png").exists():
        region = np.asarray(Image.open(gn / "workspace_mask.png")) > 0
        if region.ndim == 3:
            region = region.any(axis=2)
    _report("GraspNet example (whole image)", depth, args.repeats)
    if region is not None:
        _report("GraspNet example (workspace region)", depth, args.repeats, region=region)


if __name__ == "__main__":
    main()
