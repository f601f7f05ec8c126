"""Benchmark of the scene-half inputs: rendered bin scenes and real-frame loads (prints figures;
no assertions).

Pinned to one CPU (per-core figures). Run from the repository root:

    python bench/bench_scenes.py [--scenes 20] [--tilt 20]

Rendered: 640x480 scenes of 3-6 YCB objects (prepared from ../shared/data/meshes/ycb/<name>/
textured.obj with ``prepare_object``), median seconds per scene and per phase (place, build =
combined geometry + embree scene, cast = 307k rays + float64 distances, shade, noise), scenes/s.
The first scene of each object pays its stable poses (cached per process afterwards): reported
separately as "cold stable poses". Real: frames/s of ``load_npz_frame`` (RealSense) and
``load_png_frame`` (TUM, ICL-NUIM), with the table-frame estimation, median over repeats.
"""
from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

from graspforge.stages.scene.captures import (CaptureSpec, estimate_table_frame, load_npz_frame,
                                        load_png_frame, parse_camera_json)
from graspforge.stages.mesh.objects import prepare_object
from graspforge.stages.scene.render import RenderParams, choose_objects, render_scene, stable_poses

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
YCB = DATA / "meshes" / "ycb"
CAPS = DATA / "captures"
NAMES = ["002_master_chef_can", "003_cracker_box", "005_tomato_soup_can", "006_mustard_bottle",
         "008_pudding_box", "009_gelatin_box", "011_banana", "014_lemon", "017_orange",
         "021_bleach_cleanser", "025_mug", "026_sponge", "036_wood_block", "037_scissors",
         "040_large_marker", "044_flat_screwdriver", "048_hammer", "055_baseball"]


def _median(xs):
    return float(np.median(np.asarray(xs)))


def bench_render(n_scenes: int, tilt: float) -> None:
    meshes = {}
    for n in NAMES:
        p = YCB / n / "textured.obj"
        if p.exists():
            meshes[n] = prepare_object(p.read_bytes(), "obj", object_id=n, source="ycb",
                                       path=str(p), units="m").mesh
    faces = np.mean([len(m.faces) for m in meshes.values()])
    t = time.perf_counter()
    for m in meshes.values():
        stable_poses(m)
    cold = (time.perf_counter() - t) / len(meshes)
    print(f"objects: {len(meshes)} YCB meshes, {faces:.0f} faces on average; cold stable poses "
          f"{cold * 1e3:.0f} ms per object (once per object per process)")
    params = RenderParams(camera_tilt_deg=tilt)
    rng = np.random.default_rng(0)
    ids = list(meshes)
    rows, asked, placed = [], [], []
    render_scene({ids[0]: meshes[ids[0]]}, scene_id="warm", params=params, rng=rng)  # warm-up
    for i in range(n_scenes):
        chosen = choose_objects(ids, params, rng)
        tm: dict = {}
        t = time.perf_counter()
        f = render_scene({k: meshes[k] for k in chosen}, scene_id=f"s{i}", params=params, rng=rng,
                         timings=tm)
        tm["total"] = time.perf_counter() - t
        rows.append(tm)
        asked.append(len(chosen))
        placed.append(len(f.objects))
    med = {k: _median([r[k] for r in rows]) for k in rows[0]}
    print(f"rendered 640x480, tilt {tilt:g} deg, {n_scenes} scenes, objects asked "
          f"{np.mean(asked):.1f} placed {np.mean(placed):.1f} on average "
          f"(min {min(placed)}, max {max(placed)})")
    print("  median ms/scene: " + "  ".join(f"{k} {v * 1e3:.1f}" for k, v in med.items()))
    print(f"  scenes/s/core: {1.0 / med['total']:.2f}   "
          f"(rays/s in the cast: {640 * 480 / med['cast'] / 1e6:.2f} M)")


def bench_real(reps: int) -> None:
    jobs = []
    npz = CaptureSpec(format="npz")
    for p in sorted((CAPS / "realsense_tabletop" / "npz").glob("*.npz")):
        jobs.append(("realsense npz", lambda b=p.read_bytes(), s=p.stem:
                     load_npz_frame(b, frame_id=s, spec=npz, rng=np.random.default_rng(0))))
    for folder, pairs in (("tum_fr1", [("TUM_color.png", "TUM_depth.png")]),
                          ("icl_nuim", [(f"color/{i:05d}.jpg", f"depth/{i:05d}.png")
                                        for i in range(5)])):
        K, units = parse_camera_json(json.loads((CAPS / folder / "CAMERA.json").read_text()))
        spec = CaptureSpec(format="png", depth_units_per_meter=units, invalid="zero",
                           K=tuple(K.ravel()))
        for c, d in pairs:
            jobs.append((f"{folder} png", lambda c=(CAPS / folder / c).read_bytes(),
                         d=(CAPS / folder / d).read_bytes(), s=spec:
                         load_png_frame(c, d, frame_id="f", spec=s, rng=np.random.default_rng(0))))
    by_kind: dict[str, list[float]] = {}
    fit: list[float] = []
    for kind, job in jobs:
        ts = []
        for _ in range(reps):
            t = time.perf_counter()
            f = job()
            ts.append(time.perf_counter() - t)
        by_kind.setdefault(kind, []).append(_median(ts))
        t = time.perf_counter()
        estimate_table_frame(f.depth, f.K, np.random.default_rng(0))
        fit.append(time.perf_counter() - t)
    for kind, ts in by_kind.items():
        print(f"real {kind:15s}: {len(ts)} frames, median {_median(ts) * 1e3:.1f} ms/frame, "
              f"{1.0 / _median(ts):.1f} frames/s/core (bytes in memory → Frame, incl. table fit)")
    print(f"  of which estimate_table_frame: median {_median(fit) * 1e3:.1f} ms")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenes", type=int, default=20)
    ap.add_argument("--tilt", type=float, default=20.0)
    ap.add_argument("--reps", type=int, default=3)
    a = ap.parse_args()
    try:
        os.sched_setaffinity(0, {0})
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        pass
    bench_render(a.scenes, a.tilt)
    bench_real(a.reps)


if __name__ == "__main__":
    main()
