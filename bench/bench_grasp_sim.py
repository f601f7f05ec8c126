"""The physics check (METHODS A6) on the 52 shared YCB scans (prints; asserts nothing).

``python bench/bench_grasp_sim.py [--per-object 16] [--grasps 100] [--jobs 2] [names...]``

Per object (one process per job, each pinned to one CPU, so times are per core): prepare the
scan (A1), sample ``--grasps`` antipodal grasps (A2), label their PFC (A3, ``dexnet2016``,
N = 100), decompose the mesh with CoACD (``convex_parts`` defaults) and simulate the A6
protocol (``grasp_sim`` defaults) on ``--per-object`` of them (the stage's own sample). Prints:

- speed: simulated grasps/s/core (the sim's CPU time, ``time.process_time``, of the pinned
  process: the shared machine's load inflates wall times; the wall-time figure is printed too;
  the CoACD time per mesh apart), and the ratio against PFC labelling of the same grasps (PFC
  labels/s/core, same process);
- ROC-AUC of PFC as a score for sim success, with a 95 % cluster-bootstrap interval over
  objects (1000 resamples, :func:`graspforge.stages.models.statistics.cluster_bootstrap`), on
  the grasps that the sim could place (collision excluded: the PFC of A3 ignores the gripper
  body) and on all;
- the sim success rate by PFC decile (equal-frequency edges over the pooled grasps);
- failure modes overall.

``--threshold`` instead measures the analytic box case's soft-contact tolerance: the smallest
pad force (in units of F* = m g / 2μ) at which a 0.5 kg, 5 cm cube survives the lift, by
bisection.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from collections import Counter
from concurrent.futures import ProcessPoolExecutor

import numpy as np
from _common import YCB



def _pin(i: int) -> None:
    try:
        cpus = sorted(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {cpus[i % len(cpus)]})
    except (AttributeError, OSError):  # pragma: no cover
        pass


def _masses() -> dict[str, float]:
    out = {}
    for line in (YCB / "masses.csv").read_text().splitlines()[1:]:
        if line.strip():
            k, v = line.split(",")[:2]
            out[k.strip()] = float(v)
    return out


_WORKER = {"i": 0}


def _init(counter) -> None:
    with counter.get_lock():
        i = counter.value
        counter.value += 1
    _pin(i)


def one_object(args) -> dict:
    name, n_grasps, per_object = args
    import pyarrow as pa

    from graspforge.stages.common.gripper import FRANKA_PANDA
    from graspforge.stages.mesh.convex_parts import ConvexPartsParams, decompose
    from graspforge.stages.mesh.grasp_sim import GraspSimParams, object_mass, select_grasps, simulate_grasps
    from graspforge.stages.mesh.grasps import GraspParams, sample_grasps
    from graspforge.stages.mesh.objects import prepare_object
    from graspforge.stages.mesh.robustness import RobustnessParams, label_robustness
    from graspforge.stages.common.errors import BadInput

    path = YCB / name / "textured.obj"
    try:
        prep = prepare_object(path.read_bytes(), "obj", object_id=name, source="ycb", path=str(path),
                              units="m", mass_kg=_masses().get(name))
    except BadInput as exc:
        return {"name": name, "error": str(exc)}
    mesh = prep.mesh
    rng = np.random.default_rng(0)
    grasps = sample_grasps(mesh, object_id=name, params=GraspParams(n_grasps=n_grasps), rng=rng)
    if grasps.num_rows == 0:
        return {"name": name, "error": "no grasps"}
    sel = grasps.take(pa.array(select_grasps(grasps, per_object)))
    t0, c0 = time.perf_counter(), time.process_time()
    rob = label_robustness(mesh, sel, params=RobustnessParams(), rng=np.random.default_rng(1))
    t_pfc, c_pfc = time.perf_counter() - t0, time.process_time() - c0
    c0 = time.process_time()
    parts = decompose(mesh.vertices, mesh.faces, ConvexPartsParams(enabled=True))
    parts = [p for p in parts if len(p) >= 4]
    t_coacd = time.process_time() - c0
    objects = pa.Table.from_pylist([prep.row])
    prm = GraspSimParams(n_per_object=per_object)
    mass = object_mass(objects, parts, prm.density_kg_m3)
    t0, c0 = time.perf_counter(), time.process_time()
    sim = simulate_grasps(parts, mass, sel, FRANKA_PANDA, prm)
    t_sim, c_sim = time.perf_counter() - t0, time.process_time() - c0
    return {"name": name, "n": sel.num_rows, "parts": len(parts), "mass": mass,
            "pfc": rob.column("pfc").to_numpy(), "success": sim.column("success").to_numpy(zero_copy_only=False),
            "mode": sim.column("failure_mode").to_pylist(),
            "disp": sim.column("displacement_m").to_numpy(),
            "t_pfc": t_pfc, "t_coacd": t_coacd, "t_sim": t_sim, "c_sim": c_sim, "c_pfc": c_pfc}


def threshold() -> None:
    from graspforge.stages.common.gripper import FRANKA_PANDA
    from graspforge.stages.common.physics import GraspSimulator, SimParams

    _pin(0)
    cube = [np.array([[x, y, z] for x in (-0.025, 0.025) for y in (-0.025, 0.025) for z in (-0.025, 0.025)])]
    m, mu = 0.5, 0.5
    f_star = m * 9.81 / (2 * mu)

    def holds(ratio: float, **kw) -> bool:
        prm = SimParams(close_force_n=ratio * f_star, friction=mu, shake_translation_m=0.0,
                        shake_rotation_rad=0.0, **kw)
        return GraspSimulator(cube, m, FRANKA_PANDA, prm).simulate([0, 0, 0], [1, 0, 0], [0, 0, -1]).success

    for label, kw in (("lift 0.1 m in 0.5 s (peak 0.2 g)", {}),
                      ("static hold (no lift, 1 s)", {"lift_m": 0.0, "hold_s": 1.0})):
        lo, hi = 0.25, 4.0
        assert not holds(lo) and holds(hi)
        for _ in range(10):
            mid = 0.5 * (lo + hi)
            lo, hi = (lo, mid) if holds(mid, **kw) else (mid, hi)
        print(f"{label}: holds from F = {hi:.3f} F* (slips at {lo:.3f} F*); analytic: 1 F* static, "
              f"{1 + 0.05 * (np.pi / 0.5) ** 2 / 9.81:.3f} F* at the lift's peak acceleration")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("names", nargs="*")
    ap.add_argument("--per-object", type=int, default=16)
    ap.add_argument("--grasps", type=int, default=100)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--threshold", action="store_true")
    a = ap.parse_args()
    if a.threshold:
        threshold()
        return
    from multiprocessing import Value

    names = a.names or sorted(p.name for p in YCB.iterdir() if (p / "textured.obj").exists())
    t0 = time.perf_counter()
    counter = Value("i", 0)
    with ProcessPoolExecutor(a.jobs, initializer=_init, initargs=(counter,)) as ex:
        res = list(ex.map(one_object, [(n, a.grasps, a.per_object) for n in names]))
    wall = time.perf_counter() - t0
    ok = [r for r in res if "error" not in r]
    for r in res:
        if "error" in r:
            print(f"  skipped {r['name']}: {r['error']}")
    n = sum(r["n"] for r in ok)
    t_sim = sum(r["t_sim"] for r in ok)
    t_coacd = [r["t_coacd"] for r in ok]
    print(f"{len(ok)} objects, {n} simulated grasps, {a.jobs} jobs, wall {wall:.0f} s "
          f"(load average at the end {os.getloadavg()[0]:.1f})")
    c_sim = sum(r["c_sim"] for r in ok)
    c_pfc = sum(r["c_pfc"] for r in ok)
    print(f"sim: {n / c_sim:.1f} grasps/s/core by CPU time ({1e3 * c_sim / n:.1f} ms CPU per grasp; "
          f"by wall time of the pinned process {n / t_sim:.1f}/s, lower under load)")
    print(f"PFC (A3, N=100) on the same grasps: {n / c_pfc:.0f} labels/s/core by CPU time; "
          f"ratio sim/PFC CPU time per grasp: {c_sim / c_pfc:.0f}x")
    print(f"CoACD CPU time per mesh: median {np.median(t_coacd):.2f} s, max {max(t_coacd):.1f} s "
          f"({ok[int(np.argmax(t_coacd))]['name']}), total {sum(t_coacd):.0f} s; "
          f"parts per mesh median {np.median([r['parts'] for r in ok]):.0f}")
    pfc = np.concatenate([r["pfc"] for r in ok])
    succ = np.concatenate([r["success"] for r in ok]).astype(int)
    mode = np.concatenate([np.asarray(r["mode"], dtype=object) for r in ok])
    obj = np.concatenate([[r["name"]] * r["n"] for r in ok])
    print("failure modes:", dict(sorted(Counter(mode).items())), f"success rate {succ.mean():.3f}")
    from graspforge.stages.models.statistics import cluster_bootstrap

    for label, keep in (("all grasps", np.ones(len(pfc), bool)), ("placed (no collision)", mode != "collision")):
        b = cluster_bootstrap("roc_auc", succ[keep], pfc[keep], obj[keep], n_resamples=1000,
                              rng=np.random.default_rng(0))
        print(f"ROC-AUC of PFC for sim success, {label} ({keep.sum()} grasps, "
              f"{len(set(obj[keep]))} objects): {b.estimate:.3f} [95% {b.low:.3f}, {b.high:.3f}]")
    edges = np.quantile(pfc, np.linspace(0, 1, 11))
    dec = np.clip(np.searchsorted(edges, pfc, side="right") - 1, 0, 9)
    print("PFC decile | PFC range | grasps | sim success rate | success rate placed")
    for d in range(10):
        k = dec == d
        kp = k & (mode != "collision")
        sr = succ[k].mean() if k.any() else float("nan")
        sp = succ[kp].mean() if kp.any() else float("nan")
        print(f"{d + 1:>2} | {pfc[k].min() if k.any() else np.nan:.2f}-{pfc[k].max() if k.any() else np.nan:.2f} "
              f"| {k.sum()} | {sr:.3f} | {sp:.3f}")


if __name__ == "__main__":
    sys.exit(main())
