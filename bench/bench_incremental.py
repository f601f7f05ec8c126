"""Incremental run after changing 1 % of the 1000-procedural-mesh catalog, against a full run.

Copies the 1000 procedural shapes (``../shared/data/meshes/procedural``) into a temporary
catalog root (symlinks would resolve outside the root, which the catalog refuses), runs the
mesh half (``--only patch_pairs``: objects, grasps, robustness, patches, patch_pairs) into a
fresh store through the command (``graspforge run``, its wall time measured from outside: the
process start counts), then times, in this process, a fresh commit of those 1000 entries the
way it was (the driver reads every marker and unit file and encodes one Parquet part per
dataset) against the commit phase now (the workers' Parquet parts linked) and against the new
commit with no parts yet (encoded on the driver's threads), checking the bytes are the run's.
Then it changes 10 entries: 4 meshes edited (2 rescaled by 1.05, 2 with their
vertices jittered by 0.5 % of their extent), 3 new shapes added (existing ones stretched), 3
removed. It prints what ``graspforge status`` would say, runs again on the same store and
prints the full time, the incremental time, the fraction, the units computed per stage (which
must be exactly the 7 edited or added entries) and a breakdown of where the incremental run's
time goes (catalog read, plan with its file hashing and marker look-ups, cluster start,
compute, commit, manifest). Then one more round through the command (the target: its wall
time against the full run's), and one through the command on a cluster kept running between
runs (``--scheduler``). Finally it rebuilds the changed catalog from scratch
into a second store and compares every committed dataset file byte for byte (OK / MISMATCH),
and times, in this process, the commit's read phase per dataset both ways: every unit file
(the full assembly) against the committed version spliced with the changed units (what an
array dataset's commit job does when the committed version's record in ``cache/_assembled``
allows it), with the Parquet encoding both pay, checking the two give the same bytes. Exit
status 1 on any mismatch.

    python bench/bench_incremental.py [--grasps 20] [--workers 2] [--repeats 1] [--keep DIR]
                                      [--commit-phases 3] [--fresh-commit 3] [--no-verify]
                                      [--no-cli] [--report] [--ab]

``--repeats`` repeats the incremental part (undo the change and redo it needs a fresh store,
so each repeat edits 10 other entries of the same store and runs again); medians are printed.
"""
from __future__ import annotations

import argparse
import shutil
import statistics
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import pyarrow as pa

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_end_to_end import PROCEDURAL, make_procedural_catalog

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # tests.helpers
STAGES = ["patch_pairs"]


def copy_root(dst: Path) -> list[str]:
    """Copy ``random_urdfs/<n>/<n>.obj`` (and the .mtl beside it) into ``dst``; return the ids."""
    ids = []
    for obj in sorted((PROCEDURAL / "random_urdfs").glob("*/*.obj")):
        d = dst / "random_urdfs" / obj.parent.name
        d.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(obj, d / obj.name)
        mtl = obj.with_suffix(".mtl")
        if mtl.exists():
            shutil.copyfile(mtl, d / mtl.name)
        ids.append(obj.stem)
    return ids


def _rewrite_vertices(src: Path, dst: Path, fn) -> None:
    """Write ``src`` to ``dst`` with every ``v x y z`` line's coordinates mapped by ``fn``."""
    lines = src.read_text().splitlines()
    vi = [i for i, ln in enumerate(lines) if ln.startswith("v ")]
    v = np.array([[float(x) for x in lines[i].split()[1:4]] for i in vi])
    v = fn(v)
    for i, row in zip(vi, v):
        lines[i] = "v " + " ".join(f"{x:.6f}" for x in row)
    dst.parent.mkdir(parents=True, exist_ok=True)
    dst.write_text("\n".join(lines) + "\n")


def change_one_percent(root: Path, ids: list[str], round_: int) -> dict[str, list[str]]:
    """Edit 4, add 3, remove 3 entries (different ones each round); return the ids."""
    rng = np.random.default_rng(1234 + round_)
    pool = [i for i in ids]
    picks = [pool[(97 * k + 31 + 211 * round_) % len(pool)] for k in range(10)]
    assert len(set(picks)) == 10
    edit, base, remove = picks[:4], picks[4:7], picks[7:]
    obj = lambda i: root / "random_urdfs" / i / f"{i}.obj"  # noqa: E731
    for n, i in enumerate(edit):
        if n < 2:
            _rewrite_vertices(obj(i), obj(i), lambda v: v * 1.05)
        else:
            _rewrite_vertices(obj(i), obj(i), lambda v: v + rng.normal(0, 0.005, v.shape) * np.ptp(v, axis=0))
    added = []
    for n, i in enumerate(base):
        new = f"{1000 + 3 * round_ + n}"
        _rewrite_vertices(obj(i), obj(new), lambda v: v * np.array([1.2, 1.0, 0.8]))
        added.append(new)
    for i in remove:
        shutil.rmtree(root / "random_urdfs" / i)
    ids[:] = sorted(set(ids) - set(remove) | set(added))
    return {"changed": sorted(edit), "new": sorted(added), "removed": sorted(remove)}


class Profile:
    """Wall time of the driver-side pieces of a run, by wrapping the functions the runner calls
    (timing only: every call goes through to the real function)."""

    def __init__(self):
        self.t = defaultdict(float)
        self.n = defaultdict(int)
        self._undo = []

    def wrap(self, owner, name: str, label: str, by_arg: int | None = None):
        fn = getattr(owner, name)

        def timed(*a, **k):
            t0 = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                lab = label if by_arg is None else f"{label}:{a[by_arg].name}"
                self.t[lab] += time.perf_counter() - t0
                self.n[lab] += 1

        setattr(owner, name, timed)
        self._undo.append((owner, name, fn))

    def __enter__(self):
        from graspforge.pipeline import plan, runner
        from graspforge.pipeline.store import Store

        self.wrap(runner, "read_catalog", "read catalog")
        self.wrap(Store, "clean_temporaries", "clean temporaries")
        self.wrap(plan, "sha256_file", "plan: hash entry files")
        self.wrap(runner, "_assemble", "commit: assemble", by_arg=2)
        self.wrap(runner._LazyCluster, "client_started", "cluster start (+ warm-up)")
        self.wrap(Store, "write_manifest", "write manifest")
        self.wrap(Store, "write_current", "write current.json")
        return self

    def __exit__(self, *exc):
        for owner, name, fn in reversed(self._undo):
            setattr(owner, name, fn)


def run(cat: Path, store: Path, workers: int, prof: Profile | None = None):
    from graspforge.pipeline.runner import RunOptions, run_pipeline

    opts = RunOptions(workers=workers, progress=False, dashboard=False, only=STAGES)
    t0 = time.perf_counter()
    if prof is None:
        res = run_pipeline(cat, store, opts)
    else:
        with prof:
            res = run_pipeline(cat, store, opts)
    return res, time.perf_counter() - t0


def run_cli(cat: Path, store: Path, workers: int, report: bool, scheduler: str | None = None) -> tuple[dict, float]:
    """``graspforge run`` as a user types it (a new process: imports, cluster start and
    shutdown, the report unless ``--no-report``); its wall time measured from outside, and the
    manifest it wrote."""
    import json
    import subprocess

    cmd = [sys.executable, "-m", "graspforge", "run", "--catalog", str(cat), "--store", str(store),
           *(["--scheduler", scheduler] if scheduler else ["--workers", str(workers)]),
           "--quiet", *(["--only", *STAGES]), *([] if report else ["--no-report"])]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}")
    cur = json.loads((store / "current.json").read_text())
    runs = sorted((store / "runs").glob("*/manifest.json"))
    return json.loads(runs[-1].read_text()) if runs else cur, wall


def fresh_commit_ab(src: Path, cat: Path, tmp: Path, repeats: int) -> bool:
    """The commit of the full run's 1000 entries, in this process, three ways, on copies of its
    unit cache (hard links) with no dataset version: the commit as it was (every marker and unit
    file read on the driver, one Parquet part per dataset encoded there); the commit phase of a
    run now (the Parquet parts, which the workers wrote during the compute, linked into the
    version folders; only the array dataset, which a worker also assembles during a real run,
    is built here on the driver's threads); and the same without any part (every part encoded on
    the driver's threads: a store written before parts existed). Checks the new commit's files
    are those of the run's own commit, byte for byte."""
    import subprocess

    from graspforge import schemas
    from graspforge.hashing import digest
    from graspforge.pipeline import runner
    from graspforge.pipeline.catalog import read_catalog
    from graspforge.pipeline.plan import make_plan
    from graspforge.pipeline.store import Store

    def copy(dst: Path, parts: bool) -> Path:
        shutil.rmtree(dst, ignore_errors=True)
        dst.mkdir(parents=True)
        subprocess.run(["cp", "-al", str(src / "cache"), str(dst / "cache")], check=True)
        shutil.rmtree(dst / "cache" / "_assembled", ignore_errors=True)
        if not parts:
            shutil.rmtree(dst / "cache" / "_parts", ignore_errors=True)
        return dst

    def legacy(plan, store):
        for s in plan.stages:
            eids = plan.entries_of(s)
            ms = runner._parallel(lambda e: store.unit_marker(s.name, plan.units[(s.name, e)].key), eids)
            ok = [(e, plan.units[(s.name, e)].key) for e, m in zip(eids, ms) if m is not None and m["status"] == "ok"]
            for name in s.outputs:
                spec = schemas.DATASETS[name]
                version = digest({"dataset": name, "schema": spec.version, "units": ok})[:20]
                runner._assemble(store, s.name, spec, version, ok, plan.params[s.name])

    times = defaultdict(list)
    same = True
    ref = Store(src).current()["datasets"]
    catalog = read_catalog(cat)
    for r in range(repeats):
        for label, parts, fn in [("before: driver reads every unit, one part per dataset", False, legacy),
                                 ("now: parts written by the workers, linked", True, None),
                                 ("now, no parts yet: encoded on the driver's threads", False, None)]:
            store = Store(copy(tmp / "fresh-commit", parts))
            plan = make_plan(catalog, store, seed=0, only=STAGES)
            t0 = time.perf_counter()
            out = fn(plan, store) if fn else runner._commit_datasets(plan, store)[0]
            times[label].append(time.perf_counter() - t0)
            if fn is None and r == 0:
                for name, info in out.items():
                    a = {f: store.read_bytes(f"{info['path']}/{f}") for f in info.get("files", [])
                         if f.endswith(".parquet")}
                    b = {f: Store(src).read_bytes(f"{ref[name]['path']}/{f}") for f in ref[name].get("files", [])
                         if f.endswith(".parquet")}
                    same &= info["path"] == ref[name]["path"] and a == b
    base = statistics.median(times["before: driver reads every unit, one part per dataset"])
    print(f"\nfresh commit of the full run's units in this process (medians of {repeats}):")
    for label, ts in times.items():
        t = statistics.median(ts)
        print(f"  {label:<56} {t:6.2f} s  ({base / t:4.1f}x)")
    print(f"  new commits' files vs the run's own commit: {'identical' if same else 'DIFFERENT'}")
    shutil.rmtree(tmp / "fresh-commit", ignore_errors=True)
    return same


def status(cat: Path, store: Path) -> tuple[dict, dict]:
    """What ``graspforge status`` prints: units to run per stage and the entry changes."""
    from graspforge.pipeline.catalog import read_catalog
    from graspforge.pipeline.plan import entry_changes, make_plan
    from graspforge.pipeline.store import Store

    from graspforge.pipeline.runner import _known_blocked

    plan = make_plan(read_catalog(cat), Store(store), seed=0, only=STAGES)
    missing = defaultdict(set)
    for (st, e), u in plan.missing.items():
        if not _known_blocked(Store(store), plan, u):  # downstream of a quarantined mesh: never run
            missing[st].add(e)
    return entry_changes(plan, Store(store)), missing


def breakdown(m: dict, prof: Profile, wall: float) -> list[tuple[str, float]]:
    t = m["timings"]
    start = prof.t.get("cluster start (+ warm-up)", 0.0)
    hashing = prof.t.get("plan: hash entry files", 0.0)
    assemble = {k.rsplit(":", 1)[1]: v for k, v in prof.t.items() if k.startswith("commit: assemble:")}
    rows = [("read catalog (glob, resolve)", prof.t.get("read catalog", 0.0)),
            ("clean temporaries (walks the store)", prof.t.get("clean temporaries", 0.0)),
            ("plan: hash entry files", hashing),
            ("plan: keys + unit-marker look-ups", t["plan_s"] - hashing),
            ("cluster start (+ warm-up)", start),
            ("execute: compute (cluster up -> last task)", t["compute_s"]),
            ("execute: other", t["execute_s"] - t["compute_s"] - start)]
    rows += [(f"commit: assemble {k} (driver)", v) for k, v in assemble.items()]
    wait = t.get("commit_wait_s", 0.0)  # the parts / array versions the workers write
    rows += [("commit: waiting for the workers' parts", wait),
             ("commit: versions, index, quarantine (driver)", t["commit_s"] - wait - sum(assemble.values())),
             ("dataset stages", t["dataset_stages_s"]),
             ("write manifest + current.json", prof.t.get("write manifest", 0.0)
              + prof.t.get("write current.json", 0.0))]
    rows.append(("other (cluster shutdown, peak-RSS probe, ...)", wall - sum(v for _, v in rows)))
    return rows


def commit_phases(store_root: Path, repeats: int) -> bool:
    """In this process, per dataset of the committed (incremental) store: reading every unit
    file (the full assembly) vs splicing the committed version (``runner._unit_tables`` /
    ``_unit_arrays``), and the Parquet encoding both then pay; checks the two give identical
    bytes (Parquet) or arrays (Zarr). The units of each dataset come from the commit's record
    (``cache/_assembled``), so this needs no plan."""
    from graspforge import schemas
    from graspforge.pipeline import runner
    from graspforge.pipeline.registry import stages
    from graspforge.pipeline.store import Store, write_parquet_bytes

    store = Store(store_root)
    stage_of = {o: st.name for st in stages().values() for o in st.outputs}
    ok_all = True
    print(f"\ncommit phases per dataset (medians of {repeats}; 'full' reads every unit file, 'splice' "
          "slices every unit from the committed version, which holds them all):")
    for name, info in sorted(store.current()["datasets"].items()):
        spec = schemas.DATASETS.get(name)
        rec = store.unit_marker(runner._ASSEMBLED, runner._assembly_key(spec, info["version"])) if spec else None
        if rec is None:
            continue
        ok = [tuple(u) for u in rec["units"]]
        stage = stage_of[name]
        if spec.format == "parquet":
            def full():
                return runner._parallel(lambda k: store.read_unit_table(stage, k), [k for _, k in ok])

            def splice():
                return runner._unit_tables(store, stage, spec, ok)
        else:
            def full():
                return runner._parallel(lambda k: store.read_unit_arrays(stage, k), [k for _, k in ok])

            def splice():
                return runner._unit_arrays(store, stage, spec, ok)
        tf, a = _median_time(full, repeats)
        ts, b = _median_time(splice, repeats)
        if spec.format == "parquet":
            def enc(ts_):
                return write_parquet_bytes(pa.concat_tables(
                    [x.combine_chunks().select(spec.schema.names).cast(spec.schema) for x in ts_]))
            tw, ba = _median_time(lambda: enc(a), repeats)
            same = ba == enc(b)
        else:
            tw = float("nan")
            same = all(np.array_equal(x[k], y[k]) for x, y in zip(a, b) for k in y)
        ok_all &= same
        print(f"  {name:<12} {len(ok):>5} units: full read {tf:6.2f} s, splice read {ts:6.2f} s "
              f"({tf / ts:5.1f}x faster), Parquet encode {tw:6.2f} s; {'identical' if same else 'DIFFERENT'}")
    return ok_all


def _median_time(fn, repeats: int):
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts), out


class FullCommit:
    """The commit as before the splice: every unit file read (the committed version's record is
    ignored), for an A/B in the same process."""

    def __enter__(self):
        from graspforge.pipeline import runner

        self.runner, self.real = runner, runner._committed_rows
        runner._committed_rows = lambda *a, **k: None
        return self

    def __exit__(self, *exc):
        self.runner._committed_rows = self.real


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--grasps", type=int, default=20)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--keep", type=Path, default=None, help="work in this folder and keep it")
    ap.add_argument("--ab", action="store_true",
                    help="also run each round on a twin store whose array datasets are committed by "
                         "reading every unit file instead of splicing the committed version")
    ap.add_argument("--commit-phases", type=int, default=3, metavar="REPEATS",
                    help="time the commit's read phase both ways in process (0: skip)")
    ap.add_argument("--no-verify", action="store_true", help="skip the clean rebuild comparison")
    ap.add_argument("--fresh-commit", type=int, default=3, metavar="REPEATS",
                    help="time a fresh commit of the full run's units old way vs new way in process (0: skip)")
    ap.add_argument("--no-cli", action="store_true",
                    help="run the full run in process, and skip the incremental round through the CLI")
    ap.add_argument("--report", action="store_true",
                    help="CLI runs write their HTML report too (default --no-report)")
    args = ap.parse_args()
    args.no_ab = not args.ab

    from tests.helpers import dataset_files

    tmp = args.keep or Path(tempfile.mkdtemp(prefix="gf-bench-inc-"))
    tmp.mkdir(parents=True, exist_ok=True)
    ok_all = True
    try:
        root = tmp / "root"
        ids = copy_root(root)
        cat = make_procedural_catalog(tmp, args.grasps, root=root)
        store = tmp / "store"
        if args.no_cli:
            res, full_wall = run(cat, store, args.workers)
            m = res.manifest
        else:  # through the command, as a user runs it: the wall time includes the process
            m, full_wall = run_cli(cat, store, args.workers, args.report)
        full_compute = m["timings"]["compute_s"]
        print(f"full run{'' if args.no_cli else ' (CLI)'}: {len(ids)} entries, "
              f"{m['outputs']['robustness']['rows']} robustness rows, "
              f"{args.workers} worker(s): wall {full_wall:.1f} s (compute {full_compute:.1f}, "
              f"commit {m['timings']['commit_s']:.2f}, plan {m['timings']['plan_s']:.1f})", flush=True)
        if args.fresh_commit:
            ok_all &= fresh_commit_ab(store, cat, tmp, args.fresh_commit)
        twin = tmp / "store-fullcommit"  # the same store, committed the old way each round
        if not args.no_ab:
            shutil.copytree(store, twin, symlinks=True)

        inc_walls, fractions, ab = [], [], []
        for r in range(args.repeats):
            ch = change_one_percent(root, ids, r)
            seen, missing = status(cat, store)
            expect = set(ch["changed"]) | set(ch["new"])
            print(f"\nround {r}: edited {', '.join(ch['changed'])}; added {', '.join(ch['new'])}; "
                  f"removed {', '.join(ch['removed'])}")
            st_ok = all(seen[k] == ch[k] for k in ("new", "changed", "removed"))
            st_ok &= all(v == expect for v in missing.values()) and len(missing) == 5
            print(f"  status: {len(seen['new'])} new, {len(seen['changed'])} changed, "
                  f"{len(seen['removed'])} removed; to run per stage: "
                  + ", ".join(f"{k} {len(v)}" for k, v in missing.items())
                  + f"  [{'OK' if st_ok else 'MISMATCH'}]")
            twin_res = None
            if not args.no_ab and r % 2 == 1:  # alternate which variant runs first
                with FullCommit():
                    twin_res = run(cat, twin, args.workers)
            prof = Profile()
            res, wall = run(cat, store, args.workers, prof)
            if not args.no_ab and r % 2 == 0:
                with FullCommit():
                    twin_res = run(cat, twin, args.workers)
            m = res.manifest
            computed = {k: v["computed"] + v["quarantined"] for k, v in m["stages"].items()}
            c_ok = all(v == len(expect) for v in computed.values())
            print(f"  incremental run: wall {wall:.2f} s = {wall / full_wall:.1%} of the full run; "
                  "units computed: " + ", ".join(f"{k} {v}" for k, v in computed.items())
                  + f"  [{'OK' if c_ok else 'MISMATCH'}]")
            for label, secs in breakdown(m, prof, wall):
                print(f"    {label:<46} {secs:7.2f} s  {secs / wall:6.1%}")
            if twin_res is not None:
                tm, tw = twin_res[0].manifest, twin_res[1]
                ab.append((m["timings"]["commit_s"], tm["timings"]["commit_s"], wall, tw))
                print(f"  A/B on an identical store: commit {m['timings']['commit_s']:.2f} s spliced vs "
                      f"{tm['timings']['commit_s']:.2f} s reading every unit "
                      f"({tm['timings']['commit_s'] / m['timings']['commit_s']:.1f}x); run wall {wall:.2f} vs "
                      f"{tw:.2f} s ({tw / wall:.2f}x)")
            inc_walls.append(wall)
            fractions.append(wall / full_wall)
            ok_all &= st_ok and c_ok

        if not args.no_cli:  # one more round through the command: the process and cluster start count
            ch = change_one_percent(root, ids, args.repeats)
            m, wall = run_cli(cat, store, args.workers, args.report)
            computed = {k: v["computed"] + v["quarantined"] for k, v in m["stages"].items()}
            c_ok = all(v == len(ch["changed"]) + len(ch["new"]) for v in computed.values())
            t = m["timings"]
            print(f"\nround {args.repeats} through the CLI (`graspforge run ... --only {' '.join(STAGES)}`"
                  f"{'' if args.report else ' --no-report'}): wall {wall:.2f} s = {wall / full_wall:.1%} of the "
                  f"full CLI run ({full_wall:.1f} s); in the run: plan {t['plan_s']:.2f}, execute {t['execute_s']:.2f} "
                  f"(compute {t['compute_s']:.2f}), commit {t['commit_s']:.2f}, total {t['total_s']:.2f} s; "
                  f"process start + exit {wall - t['total_s']:.2f} s; units computed: "
                  + ", ".join(f"{k} {v}" for k, v in computed.items()) + f"  [{'OK' if c_ok else 'MISMATCH'}]")
            ok_all &= c_ok
            if not args.no_ab:  # keep the twin in step for the clean-rebuild comparison
                with FullCommit():
                    run(cat, twin, args.workers)
            # and once more with a cluster that stays up between runs (`--scheduler`, what a
            # scheduled job can reuse): no cluster start, warm workers
            from distributed import Client, LocalCluster

            with LocalCluster(n_workers=args.workers, threads_per_worker=1, processes=True,
                              dashboard_address=None) as lc, Client(lc) as client:
                from graspforge.pipeline.runner import _warm_up

                client.run(_warm_up)  # as the first run on that cluster did
                ch = change_one_percent(root, ids, args.repeats + 1)
                m, wall = run_cli(cat, store, args.workers, args.report, scheduler=lc.scheduler_address)
            computed = {k: v["computed"] + v["quarantined"] for k, v in m["stages"].items()}
            c_ok = all(v == len(ch["changed"]) + len(ch["new"]) for v in computed.values())
            t = m["timings"]
            print(f"round {args.repeats + 1} through the CLI on a running cluster (`--scheduler`): wall "
                  f"{wall:.2f} s = {wall / full_wall:.1%} of the full CLI run; in the run: total {t['total_s']:.2f} s "
                  f"(execute {t['execute_s']:.2f}, commit {t['commit_s']:.2f}); units computed: "
                  + ", ".join(f"{k} {v}" for k, v in computed.items()) + f"  [{'OK' if c_ok else 'MISMATCH'}]")
            ok_all &= c_ok
            if not args.no_ab:
                with FullCommit():
                    run(cat, twin, args.workers)

        print(f"\nincremental (1 % changed) median wall {statistics.median(inc_walls):.2f} s; "
              f"full {full_wall:.1f} s; fraction {statistics.median(fractions):.1%} "
              f"(median of {args.repeats})")
        if ab:
            med = [statistics.median(x) for x in zip(*ab)]
            print(f"A/B medians: commit spliced {med[0]:.2f} s vs full read {med[1]:.2f} s "
                  f"({med[1] / med[0]:.1f}x); incremental wall {med[2]:.2f} vs {med[3]:.2f} s "
                  f"({med[3] / med[2]:.2f}x; as a fraction of the full run {med[2] / full_wall:.1%} vs "
                  f"{med[3] / full_wall:.1%})")

        if not args.no_verify:
            clean = tmp / "store-clean"
            _, clean_wall = run(cat, clean, args.workers)
            b = dataset_files(clean)
            for label, st in [("incremental store (spliced commits)", store)] + \
                    ([("incremental store (full-read commits)", twin)] if not args.no_ab else []):
                a = dataset_files(st)
                same = a == b
                diff = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
                print(f"clean rebuild of the changed catalog vs the {label}: {len(a)} files, "
                      f"{sum(map(len, a.values())) / 2**20:.1f} MiB: "
                      + ("OK (byte for byte)" if same else f"MISMATCH ({len(diff)} files: {diff[:5]})"))
                ok_all &= same
            print(f"clean rebuild wall {clean_wall:.1f} s; incremental / clean rebuild of the same catalog: "
                  f"{statistics.median(inc_walls) / clean_wall:.1%}")
        if args.commit_phases:
            ok_all &= commit_phases(store, args.commit_phases)
    finally:
        if args.keep is None:
            shutil.rmtree(tmp, ignore_errors=True)
    return 0 if ok_all else 1


if __name__ == "__main__":
    sys.exit(main())
