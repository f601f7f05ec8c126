"""Real frames before and after the support surface (issue 11): candidates per frame, the share
on the objects, and the time of pose + support + candidates, in one process (prints figures; no
assertions).

    python bench/bench_real_frames.py [--repeats 3] [--seeds 10]

Then rendered scenes (bin, turntable, robot base, oblique tabletop, structured-light holes in a
bin and on a tabletop) through the same logic with their masks ignored: candidate centres on an
object's mask, objects reached.

"before" reproduces the previous rule in-process: the dominant plane as the table
(``estimate_table_frame``), foreground above it, the metric workspace box of
``CandidateParams`` in that estimated base frame, no segmentation (timed with the plane fit,
which the loader does). "after" is the pipeline's
rule: ``frame_with_support`` (support surface, base frame, automatic workspace) then
``generate_candidates``. On objects: the GraspNet frame's workspace mask and, for the RealSense
frames, the projected ``smoothed_object_pc``. Times are medians over repeats, one process; the
ratio after / before is the figure to quote.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from PIL import Image
from scipy import ndimage

from graspforge.stages.scene.candidates import CandidateParams, generate_candidates
from graspforge.stages.scene.captures import CaptureSpec, load_frame, parse_camera_json
from graspforge.stages.scene.support import SupportParams, frame_with_support

CAPS = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "captures"


def _frames():
    out = []
    gn = CAPS / "graspnet_example"
    K, units = parse_camera_json(json.loads((gn / "CAMERA.json").read_text()))
    spec = CaptureSpec(format="png", depth_units_per_meter=units, invalid="zero", K=tuple(K.ravel()))
    files = {"color": (gn / "color.png").read_bytes(), "depth": (gn / "depth.png").read_bytes()}
    mask = np.asarray(Image.open(gn / "workspace_mask.png")) > 0
    out.append(("graspnet", files, spec, mask))
    for p in sorted((CAPS / "realsense_tabletop" / "npz").glob("*.npz")):
        with np.load(p) as z:
            pc, Kr, shape = z["smoothed_object_pc"], z["K"], z["depth"].shape
        u = np.rint(Kr[0, 0] * pc[:, 0] / pc[:, 2] + Kr[0, 2]).astype(int)
        v = np.rint(Kr[1, 1] * pc[:, 1] / pc[:, 2] + Kr[1, 2]).astype(int)
        ok = (u >= 0) & (u < shape[1]) & (v >= 0) & (v < shape[0])
        m = np.zeros(shape, bool)
        m[v[ok], u[ok]] = True
        out.append((f"realsense/{p.stem}", {"npz": p.read_bytes()},
                    CaptureSpec(format="npz", depth_units_per_meter=1.0),
                    ndimage.binary_closing(m, iterations=2)))
    for name, folder, c, d in [("tum", "tum_fr1", "TUM_color.png", "TUM_depth.png")] + [
            (f"icl/{i}", "icl_nuim", f"color/{i:05d}.jpg", f"depth/{i:05d}.png") for i in range(5)]:
        f = CAPS / folder
        K, units = parse_camera_json(json.loads((f / "CAMERA.json").read_text()))
        spec = CaptureSpec(format="png", depth_units_per_meter=units, invalid="zero", K=tuple(K.ravel()))
        out.append((name, {"color": (f / c).read_bytes(), "depth": (f / d).read_bytes()}, spec, None))
    return out


def _before(files, spec, name):
    """The previous rule exactly: load (the loader fits the dominant plane as the table), the
    foreground above it as one mask label, raw depth, no workspace but the metric box, rank
    order (the masked path of today's code is the previous algorithm)."""
    from graspforge.stages.scene.render import backproject

    t0 = time.perf_counter()
    frame = load_frame(files, frame_id=name, spec=spec, rng=np.random.default_rng(0))
    t1 = time.perf_counter()
    T = frame.cam_to_base
    zb = backproject(frame.depth, frame.K) @ T[2, :3] + T[2, 3]
    with np.errstate(invalid="ignore"):
        frame.masks = (np.isfinite(frame.depth) & (zb > CandidateParams().min_height_m)).astype(np.int16)
    frame.info["pose_source"] = "declared"  # the metric box applied, as it did
    tab = generate_candidates(frame, params=CandidateParams(), rng=np.random.default_rng(0))
    return tab, t1 - t0, time.perf_counter() - t1


def _after(files, spec, name):
    """The pipeline: load without a pose, the support surface (pose, workspace), candidates."""
    t0 = time.perf_counter()
    frame = load_frame(files, frame_id=name, spec=spec, rng=np.random.default_rng(0),
                       estimate_pose=False)
    frame_with_support(frame, SupportParams(), np.random.default_rng(0), kind="real")
    t1 = time.perf_counter()
    tab = generate_candidates(frame, params=CandidateParams(), rng=np.random.default_rng(0))
    return tab, t1 - t0, time.perf_counter() - t1


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seeds", type=int, default=10, help="rendered scenes per kind (0: none)")
    args = ap.parse_args()
    print(f"{'':<22}{'before: load + dominant plane':>34}   {'after: load + support surface':>34}")
    print(f"{'frame':<22}{'n':>5}{'on obj':>8}{'frame ms':>10}{'cand ms':>9}   "
          f"{'n':>5}{'on obj':>8}{'frame ms':>10}{'cand ms':>9}{'frame x':>9}{'total x':>9}")
    fr_r, tot_r = [], []
    for name, files, spec, truth in _frames():
        res = {}
        for label, fn in (("before", _before), ("after", _after)):
            runs = [fn(files, spec, name) for _ in range(args.repeats)]
            tab = runs[0][0]
            u, v = (np.rint(tab.column(c).to_numpy()).astype(int) for c in ("u", "v"))
            on = f"{truth[v, u].mean():.0%}" if truth is not None and len(u) else "-"
            res[label] = (tab.num_rows, on, float(np.median([r[1] for r in runs])),
                          float(np.median([r[2] for r in runs])))
        b, a = res["before"], res["after"]
        fr_r.append(a[2] / b[2])
        tot_r.append((a[2] + a[3]) / (b[2] + b[3]))
        print(f"{name:<22}{b[0]:>5}{b[1]:>8}{b[2] * 1e3:>10.0f}{b[3] * 1e3:>9.0f}   "
              f"{a[0]:>5}{a[1]:>8}{a[2] * 1e3:>10.0f}{a[3] * 1e3:>9.0f}{fr_r[-1]:>9.2f}{tot_r[-1]:>9.2f}")
    print(f"median ratio after/before over {len(fr_r)} frames: frames stage (load + pose/support) "
          f"{np.median(fr_r):.2f}, frames + candidates {np.median(tot_r):.2f}")
    if args.seeds:
        rendered(args.seeds)


RENDERED = {
    "bin": {}, "turntable": {"distractor": "turntable"}, "robot_base": {"distractor": "robot_base"},
    "oblique_tabletop": {"bin_height": 0.0, "camera_tilt_deg": 40.0},
    "structured_light_bin": {"hole_fraction": 0.3},
    "structured_light_tabletop": {"hole_fraction": 0.3, "bin_height": 0.0},
}


def rendered(seeds: int) -> None:
    """Rendered scenes through the real-frame logic (``use_masks=False``): share of candidate
    centres on an object's ground-truth mask, and of the placed objects that get a candidate."""
    from graspforge.stages.mesh.objects import prepare_object
    from graspforge.stages.scene.render import RenderParams, render_scene

    ycb = CAPS.parent / "meshes" / "ycb"
    names = ["005_tomato_soup_can", "006_mustard_bottle", "011_banana", "055_baseball",
             "061_foam_brick", "009_gelatin_box", "014_lemon", "040_large_marker"]
    meshes = {n: prepare_object((ycb / n / "textured.obj").read_bytes(), "obj", object_id=n,
                                source="ycb", path=n, units="m").mesh for n in names}
    p = CandidateParams(n_candidates=30, use_masks=False)
    print(f"\nrendered scenes, {seeds} seeds each, 30 candidates, masks ignored (reference: the "
          "same scenes with their ground-truth masks)")
    print(f"{'scene':<28}{'candidates':>11}{'on objects':>12}{'objects reached':>17}{'with masks':>12}")
    for kind, kw in RENDERED.items():
        n = on = objs = reached = ref = 0
        for seed in range(seeds):
            rng = np.random.default_rng(seed)
            ids = [names[i] for i in np.sort(rng.choice(len(names), size=int(rng.integers(3, 7)), replace=False))]
            f = render_scene({o: meshes[o] for o in ids}, scene_id=f"{kind}-{seed}",
                             params=RenderParams(**kw), rng=rng)
            frame_with_support(f, SupportParams(), np.random.default_rng(seed), kind="rendered")
            tab = generate_candidates(f, params=p, rng=np.random.default_rng(seed))
            u, v = (np.rint(tab.column(c).to_numpy()).astype(int) for c in ("u", "v"))
            n, on = n + len(u), on + int((f.masks[v, u] > 0).sum())
            objs, reached = objs + len(f.objects), reached + len(set(f.masks[v, u]) - {0})
            tm = generate_candidates(f, params=CandidateParams(n_candidates=30, spread="always"),
                                     rng=np.random.default_rng(seed))
            ref += len(set(tm.column("object_index").to_pylist()) - {0})
        print(f"{kind:<28}{n:>11}{on / max(n, 1):>12.1%}{f'{reached}/{objs}':>17}{f'{ref}/{objs}':>12}")


if __name__ == "__main__":
    main()
