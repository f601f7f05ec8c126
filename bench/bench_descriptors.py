"""Benchmark of the scene descriptors and replicas against the previous implementation, in one
process (prints figures; exits 1 if the values disagree beyond ``--tol``).

The baseline is the implementation at commit ``--baseline`` (default ``1ffe597``, the one
before issue 17's preparations), loaded from git at run time (``git show REV:stages/scene/
descriptors.py`` and ``…/replicas.py`` into temporary modules; the baseline replicas call the
baseline descriptors). Both run on the same frames and candidates, interleaved, in this process,
pinned to one CPU core, with one BLAS thread (``OPENBLAS_NUM_THREADS=1`` unless already set):

- frames: bin scenes rendered here from the shared YCB scans (plain bin, structured-light holes,
  oblique tabletop), the real GraspNet capture (``../shared/data/captures/graspnet_example``,
  loaded and given its support surface as the ``frames`` stage does), and the closed-form
  synthetic frame of ``tests/_synthetic.py``;
- per scene, at 6 and at 60 candidates: p50 and p99 (over frames × repeats) of the wall time of
  all 126 descriptors (the call), the same over the frames' medians (the spread between scenes
  without the machine's scheduling noise), and of each group's stand-alone time
  (``seconds[g]``: own work plus the preparations it needs), baseline, new and the ratio
  baseline / new; the new preparations' medians (``prep_seconds``, the catalog's
  ``params.screening.prep_seconds``);
- replicas: 8 replicas × 60 candidates per frame (default families: every replica perturbs
  colour, depth and hand-eye), replicas/s/core, baseline, new, ratio;
- agreement: the largest absolute difference between baseline and new values over every frame,
  both candidate counts and every replica, and whether they are identical bit for bit.

Run from the repository root:

    python bench/bench_descriptors.py [--repeats 5] [--scenes 6] [--tol 0] [--baseline 1ffe597]
"""
from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # one core: one BLAS thread (before numpy)

import argparse  # noqa: E402
import json  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import types  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from _common import YCB, pin_one_core  # noqa: E402
from graspforge.schemas.descriptors import GROUPS, REGISTRY  # noqa: E402
from graspforge.stages.scene import descriptors as new_desc  # noqa: E402
from graspforge.stages.scene import replicas as new_rep  # noqa: E402
from graspforge.stages.scene.candidates import CandidateParams, generate_candidates  # noqa: E402

CAPS = ROOT.parent / "shared" / "data" / "captures"
OBJECTS = ["005_tomato_soup_can", "006_mustard_bottle", "011_banana", "055_baseball",
           "061_foam_brick", "009_gelatin_box", "014_lemon", "040_large_marker", "003_cracker_box"]
SCENE_KINDS = [("bin", {}), ("structured_light_bin", {"hole_fraction": 0.3}),
               ("oblique_tabletop", {"bin_height": 0.0, "camera_tilt_deg": 40.0})]


def git_module(rev: str, path: str, name: str) -> types.ModuleType:
    """The file ``path`` as it was at commit ``rev``, imported as module ``name``."""
    src = subprocess.run(["git", "show", f"{rev}:{path}"], cwd=ROOT, check=True,
                         capture_output=True, text=True).stdout
    mod = types.ModuleType(name)
    mod.__file__ = f"<git {rev}:{path}>"
    sys.modules[name] = mod  # dataclasses look their module up
    exec(compile(src, mod.__file__, "exec"), mod.__dict__)
    return mod


def rendered_frames(n: int):
    from graspforge.stages.mesh.objects import prepare_object
    from graspforge.stages.scene.render import RenderParams, render_scene
    from graspforge.stages.scene.support import frame_with_support

    meshes = {o: prepare_object((YCB / o / "textured.obj").read_bytes(), "obj", object_id=o,
                                source="ycb", path=o, units="m").mesh
              for o in OBJECTS if (YCB / o / "textured.obj").exists()}
    out = []
    if not meshes:
        return out
    names = sorted(meshes)
    for i in range(n):
        kind, kw = SCENE_KINDS[i % len(SCENE_KINDS)]
        rng = np.random.default_rng(100 + i)
        ids = [names[j] for j in np.sort(rng.choice(len(names), size=min(len(names), int(rng.integers(3, 6))),
                                                    replace=False))]
        f = render_scene({o: meshes[o] for o in ids}, scene_id=f"{kind}-{i}",
                         params=RenderParams(**kw), rng=rng)
        frame_with_support(f, _support_params(), np.random.default_rng(i), kind="rendered")
        out.append((f"rendered/{kind}-{i}", f))
    return out


def _support_params():
    from graspforge.stages.scene.support import SupportParams
    return SupportParams()


def graspnet_frame():
    from graspforge.stages.scene.captures import CaptureSpec, load_frame, parse_camera_json
    from graspforge.stages.scene.support import frame_with_support

    gn = CAPS / "graspnet_example"
    if not (gn / "CAMERA.json").exists():
        return []
    K, units = parse_camera_json(json.loads((gn / "CAMERA.json").read_text()))
    spec = CaptureSpec(format="png", depth_units_per_meter=units, invalid="zero", K=tuple(K.ravel()))
    files = {"color": (gn / "color.png").read_bytes(), "depth": (gn / "depth.png").read_bytes()}
    f = load_frame(files, frame_id="graspnet", spec=spec, rng=np.random.default_rng(0),
                   estimate_pose=False)
    frame_with_support(f, _support_params(), np.random.default_rng(0), kind="real")
    return [("real/graspnet", f)]


def synthetic_frame():
    from tests._synthetic import intrinsics, scene_frame, top_down

    spheres = [((0.42, 0.06, 0.04), 0.04), ((0.58, -0.06, 0.03), 0.03),
               ((0.50, 0.10, 0.025), 0.025), ((0.62, 0.08, 0.035), 0.035)]
    boxes = [(0.38, 0.44, -0.10, -0.04, 0.05), (0.52, 0.56, -0.02, 0.05, 0.06),
             (0.45, 0.50, -0.12, -0.08, 0.03)]
    shape = (480, 640)
    return [("synthetic", scene_frame(shape, spheres=spheres, boxes=boxes, K=intrinsics(shape, 600.0),
                                      T=top_down(0.7, tilt_rad=0.1), frame_id="bench"))]


class Agreement:
    def __init__(self):
        self.max_abs, self.n_diff, self.n = 0.0, 0, 0

    def add(self, a: np.ndarray, b: np.ndarray):
        a, b = np.asarray(a, np.float32), np.asarray(b, np.float32)
        self.n += a.size
        self.n_diff += int(np.count_nonzero(a.view(np.uint32) != b.view(np.uint32)))
        if a.size:
            self.max_abs = max(self.max_abs, float(np.max(np.abs(a.astype(np.float64) - b))))


def pct(v, q):
    return 1e3 * float(np.percentile(np.asarray(v), q))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--scenes", type=int, default=6, help="rendered scenes (0: none)")
    ap.add_argument("--replica-repeats", type=int, default=1)
    ap.add_argument("--tol", type=float, default=0.0,
                    help="largest absolute difference accepted (0: bitwise identical)")
    ap.add_argument("--baseline", default="1ffe597", help="git revision of the baseline")
    args = ap.parse_args()
    pinned = pin_one_core()
    base_desc = git_module(args.baseline, "stages/scene/descriptors.py", "_baseline_descriptors")
    base_rep = git_module(args.baseline, "stages/scene/replicas.py", "_baseline_replicas")
    base_rep.compute_descriptors = base_desc.compute_descriptors
    t0 = time.perf_counter()
    frames = rendered_frames(args.scenes) + graspnet_frame() + synthetic_frame()
    cands = {}
    for name, f in frames:
        c = generate_candidates(f, params=CandidateParams(n_candidates=60), rng=np.random.default_rng(0))
        cands[name] = c
    print(f"{len(frames)} frames ({', '.join(n for n, _ in frames)}) built in "
          f"{time.perf_counter() - t0:.0f} s; candidates: "
          + ", ".join(str(c.num_rows) for c in cands.values()))
    print(f"{len(REGISTRY)} descriptors, {pinned}, OPENBLAS_NUM_THREADS="
          f"{os.environ.get('OPENBLAS_NUM_THREADS')}, baseline = git {args.baseline}, "
          f"{args.repeats} repeats per frame, interleaved")
    dp = new_desc.DescriptorParams()
    agree = Agreement()
    impls = (("base", base_desc), ("new", new_desc))
    for n in (6, 60):
        wall = {k: [] for k, _ in impls}
        frame_med = {k: [] for k, _ in impls}  # per frame, the median over repeats
        sec = {k: {g: [] for g in GROUPS} for k, _ in impls}
        prep = {"geometry": [], "color": [], "depth": []}
        for name, f in frames:
            c = cands[name].slice(0, n)
            for _, mod in impls:  # warm-up
                mod.compute_descriptors(f, c, params=dp)
            vals = {}
            runs = {k: [] for k, _ in impls}
            for _ in range(args.repeats):
                for k, mod in impls:
                    t0 = time.perf_counter()
                    res = mod.compute_descriptors(f, c, params=dp)
                    runs[k].append(time.perf_counter() - t0)
                    for g in GROUPS:
                        sec[k][g].append(res.seconds[g])
                    if k == "new":
                        for p in prep:
                            prep[p].append(res.prep_seconds[p])
                    vals[k] = res.values
            for k, _ in impls:
                wall[k] += runs[k]
                frame_med[k].append(float(np.median(runs[k])))
            agree.add(vals["base"], vals["new"])
        print(f"\n{n} candidates per frame: ms per scene        base p50   p99     new p50   p99"
              f"   ratio p50  new p99/p50")
        rows = [("all groups", wall["base"], wall["new"]),
                ("all groups, per-frame medians", frame_med["base"], frame_med["new"])] + [
            (f"group {g} alone", sec["base"][g], sec["new"][g]) for g in GROUPS]
        for label, b, a in rows:
            print(f"  {label:<36}{pct(b, 50):8.1f}{pct(b, 99):7.1f}   {pct(a, 50):8.1f}{pct(a, 99):7.1f}"
                  f"   {pct(b, 50) / pct(a, 50):8.2f}x  {pct(a, 99) / pct(a, 50):10.2f}")
        if n == 60:
            print("  per frame (median ms):  " + ", ".join(
                f"{name} {f.shape[1]}x{f.shape[0]} {1e3 * b:.1f} -> {1e3 * a:.1f}"
                for (name, f), b, a in zip(frames, frame_med["base"], frame_med["new"])))
        print("  new shared preparations (median ms): "
              + ", ".join(f"{p} {pct(v, 50):.2f}" for p, v in prep.items()))
        if n == 60:
            print("  prep_seconds: {" + ", ".join(f"{p}: {np.median(v):.5f}" for p, v in prep.items())
                  + "}")
    rp = new_rep.ReplicaParams(n_replicas=8)
    tb, tn = [], []
    for name, f in frames:
        c = cands[name]
        for _ in range(args.replica_repeats):
            out = {}
            for k, mod in (("base", base_rep), ("new", new_rep)):
                t0 = time.perf_counter()
                out[k] = mod.compute_replicas(f, c, params=rp, descriptor_params=dp,
                                              rng=np.random.default_rng(7))
                (tb if k == "base" else tn).append(time.perf_counter() - t0)
            agree.add(out["base"][0], out["new"][0])
            if not out["base"][1].equals(out["new"][1]):
                print(f"replica_params differ on {name}")
                agree.n_diff += 1
                agree.max_abs = float("inf")
    rb, rn = 8 / np.median(tb), 8 / np.median(tn)
    print(f"\nreplicas (8 x 60 candidates per frame, median over {len(tb)} frame runs): "
          f"base {rb:.1f} replicas/s/core ({1e3 * np.median(tb):.0f} ms/frame), "
          f"new {rn:.1f} replicas/s/core ({1e3 * np.median(tn):.0f} ms/frame), ratio {rn / rb:.2f}x")
    ok = agree.max_abs <= args.tol
    print(f"\nagreement over {agree.n} values (descriptors at 6 and 60 candidates, replicas): "
          f"max |base - new| = {agree.max_abs:.3g}, {agree.n_diff} values not bitwise identical "
          f"-> {'OK' if ok else 'FAIL'} (tolerance {args.tol:g})")
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
