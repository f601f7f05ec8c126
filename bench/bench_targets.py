"""First-target preselection (METHODS I2–I4): time per frame of the ``targets`` stage's work on
rendered stacked layouts, one core (prints figures; no assertions).

    python bench/bench_targets.py [--frames 8] [--repeats 5] [--width 480 --height 360]

The process pins itself to one CPU first. Frames: stacked layouts (the four interaction types
in turn) of shared YCB tools and parts with procedural sheets, rendered like
``catalog/targets.yaml``. Per frame, medians over ``--repeats`` runs (CPU time of this pinned
process; wall beside it) of:

- the simulated detector (``simulate_detections``);
- the selection under ``ours`` only (``select_target`` once);
- the whole stage's work (detector + all 15 variants, ``frame_targets``);
- the baseline in the same process: the render of that frame (``render_scene``), so the ratio
  says what the stage adds to making the frame at all.
"""
from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from _common import YCB, pin_one_core
from graspforge.stages.scene.detections import DetectorParams, simulate_detections
from graspforge.stages.scene.render import RenderParams, render_scene
from graspforge.stages.scene.stacking import LAYOUT_TYPES
from graspforge.stages.scene.target_selection import SelectionParams, select_target
from graspforge.stages.scene.targets import TargetParams, frame_targets

OBJECTS = [("048_hammer", "hammer", "metal"), ("044_flat_screwdriver", "screwdriver", "metal"),
           ("051_large_clamp", "clamp", "plastic"), ("061_foam_brick", "foam_brick", "foam"),
           ("005_tomato_soup_can", "can", "metal"), ("011_banana", "fruit", "plastic"),
           ("025_mug", "mug", "ceramic")]


def _ms(fn, reps):
    fn()
    ts, cs = [], []
    for _ in range(reps):
        c, t = time.process_time(), time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
        cs.append(time.process_time() - c)
    return statistics.median(cs) * 1e3, statistics.median(ts) * 1e3


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--width", type=int, default=480)
    ap.add_argument("--height", type=int, default=360)
    args = ap.parse_args(argv)
    import trimesh

    print(f"targets stage, {pin_one_core()}, {args.width}x{args.height}, median of {args.repeats} runs")
    meshes = {o: trimesh.load(YCB / o / "textured.obj", force="mesh") for o, _, _ in OBJECTS}
    classes = tuple(OBJECTS)
    rows = []
    for i in range(args.frames):
        rng = np.random.default_rng(i)
        pick = [OBJECTS[j][0] for j in rng.choice(len(OBJECTS), size=3, replace=False)]
        p = RenderParams(width=args.width, height=args.height, fx=args.width * 0.9375,
                         fy=args.width * 0.9375, bin_height=0.05, pack=False, material_looks=True,
                         reflective_fraction=0.0, layout=LAYOUT_TYPES[i % 4], object_classes=classes,
                         layout_seed=i)
        sub = {o: meshes[o] for o in pick}
        f = render_scene(dict(sub), scene_id=f"b{i}", params=p, rng=np.random.default_rng(100 + i))
        dets = simulate_detections(f, DetectorParams(), np.random.default_rng(i))
        depth_mm = np.nan_to_num(f.depth.astype(np.float64) * 1000.0)
        m = np.stack([d.mask for d in dets]) if dets else np.zeros((0,) + f.depth.shape, bool)
        cl, ma = [d.object_class for d in dets], [d.material for d in dets]
        cf = [d.confidence for d in dets]
        r_ms, r_w = _ms(lambda: render_scene(dict(sub), scene_id=f"b{i}", params=p,
                                             rng=np.random.default_rng(100 + i)), args.repeats)
        d_ms, _ = _ms(lambda: simulate_detections(f, DetectorParams(), np.random.default_rng(i)), args.repeats)
        o_ms, _ = _ms(lambda: select_target(m, depth_mm, cl, ma, cf, SelectionParams()), args.repeats)
        a_ms, a_w = _ms(lambda: (simulate_detections(f, DetectorParams(), np.random.default_rng(i)),
                                 frame_targets(f, dets, TargetParams())), args.repeats)
        rows.append((d_ms, o_ms, a_ms, r_ms))
        print(f"frame {i} {p.layout:20s} objects {len(f.objects)} detections {len(dets)}: detector "
              f"{d_ms:6.1f} ms, ours {o_ms:6.1f} ms, stage (15 variants) {a_ms:7.1f} ms (wall {a_w:7.1f}); "
              f"render {r_ms:6.1f} ms; stage / render {a_ms / r_ms:4.2f}")
    d, o, a, r = (statistics.median(x) for x in zip(*rows))
    print(f"median over frames: detector {d:.1f} ms, ours {o:.1f} ms, stage {a:.1f} ms, render {r:.1f} ms; "
          f"stage / render {a / r:.2f}, stage / ours {a / o:.1f}")


if __name__ == "__main__":
    main()
