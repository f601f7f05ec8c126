"""The ``graspforge`` command.

Exit codes: 0 success; 1 the run or query failed (the message says why); 2 bad usage or an
invalid catalog; 3 ``--strict`` and some entries were quarantined (nothing committed); 4 another
run holds the store's lock (nothing was done). ``run --summary-json F`` writes the outcome as
JSON for alerting, whatever the exit code.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import yaml

from graspforge.report.summary import flagged_frames, run_summary

__all__ = ["main"]


def _parse_set(items: list[str]) -> dict[str, dict[str, Any]]:
    """``--set STAGE.PARAM=VALUE`` (``STAGE.GROUP.FIELD=VALUE`` for nested params) as nested
    mappings; values are YAML (``3``, ``0.5``, ``[a, b]``, ``null``)."""
    from .params import dotted, merge

    out: dict[str, dict[str, Any]] = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or "." not in name:
            raise SystemExit(f"--set takes STAGE.PARAM=VALUE (e.g. grasps.n_grasps=50, "
                             f"forest.model.n_trees=100); got {item!r}")
        try:
            out = merge(out, dotted(name, yaml.safe_load(value)))
        except ValueError as exc:
            raise SystemExit(f"--set {item!r}: {exc}") from None
    return out


def _overrides(args) -> dict[str, dict[str, Any]]:
    """The run config's params, then every ``--set``, deep-merged (later wins)."""
    from .params import merge

    layers: list[dict[str, Any]] = []
    if args.config:
        cfg = yaml.safe_load(Path(args.config).read_text()) or {}
        if not isinstance(cfg, dict) or not isinstance(cfg.get("params", {}), dict):
            raise SystemExit(f"{args.config}: a run config is a mapping with an optional 'params' mapping")
        layers.append(cfg.get("params") or {})
        if "seed" in cfg and args.seed is None:
            args.seed = int(cfg["seed"])
    layers.append(_parse_set(args.set or []))
    return merge(*layers)


def _write_summary(path: str | None, status: str, code: int, error: str | None, result=None) -> None:
    """The machine-readable run summary for alerting, written atomically after every run."""
    if not path:
        return
    from .store import atomic_write_bytes

    doc: dict[str, Any] = {"status": status, "exit_code": code, "error": error, "run_id": None,
                           "committed": False, "quarantined": None, "stages": {}, "outputs": {},
                           "manifest": None}
    if result is not None:
        doc.update({"run_id": result.run_id, "committed": result.committed,
                    "quarantined": len(result.quarantined),
                    "frames_flagged": flagged_frames(result),
                    "stages": result.manifest["stages"],
                    "outputs": {k: v["rows"] for k, v in result.manifest["outputs"].items()},
                    "manifest": str(result.manifest_path)})
    atomic_write_bytes(Path(path).expanduser().resolve(), json.dumps(doc, indent=1).encode())


def _cmd_run(args) -> int:
    from .catalog import CatalogError
    from .runner import RunOptions, StoreLocked, StrictFailure, run_pipeline
    from .store import StoreError

    def fail(status: str, code: int, message: str) -> int:
        print(f"error: {message}", file=sys.stderr)
        _write_summary(args.summary_json, status, code, message.splitlines()[0])
        return code

    try:
        overrides = _overrides(args)
        opts = RunOptions(workers=args.workers, scheduler=args.scheduler,
                          seed=args.seed if args.seed is not None else 0,
                          only=args.only, overrides=overrides, batch_size=args.batch_size,
                          strict=args.strict, progress=not args.quiet)
        result = run_pipeline(args.catalog, args.store, opts)
    except CatalogError as exc:
        return fail("invalid_catalog", 2, f"{exc}\nFix the catalog (check it with "
                    f"`graspforge catalog validate {args.catalog}`).")
    except StrictFailure as exc:
        return fail("strict_quarantine", 3, str(exc))
    except StoreLocked as exc:  # another run is active: a scheduler tells this from a failure
        return fail("locked", 4, str(exc))
    except (StoreError, ValueError) as exc:
        return fail("failed", 1, str(exc))
    except OSError as exc:  # not the store's (run_pipeline translates those): an input, the network
        return fail("failed", 1, f"{exc}. Finished units are cached: fix the cause and rerun.")
    except Exception as exc:
        if type(exc).__name__ != "KilledWorker":
            _write_summary(args.summary_json, "crashed", 1, f"{type(exc).__name__}: {exc}")
            raise
        # a task whose workers died allowed-failures times (out of memory, killed): not a bug in
        # the data; what finished is cached, and nothing of this run was committed
        return fail("failed", 1, f"{exc}. Check the workers' memory and logs, then rerun: finished "
                    "units are cached and nothing of this run was committed.")
    print(run_summary(args.store, result))
    if not args.no_report:
        from graspforge.report.html import build_report

        try:
            print(f"  report       {build_report(args.store, result.run_id)}")
        except Exception as exc:  # the run is committed; a report failure must not hide that
            print(f"warning: the report could not be written ({exc}); "
                  f"retry with `graspforge report --store {args.store}`", file=sys.stderr)
    _write_summary(args.summary_json, "ok", 0, None, result)
    return 0


def _cmd_status(args) -> int:
    from .catalog import CatalogError, read_catalog
    from .plan import make_plan
    from .store import Store

    try:
        plan = make_plan(read_catalog(args.catalog), Store(args.store), seed=args.seed or 0,
                         only=args.only, overrides=_overrides(args))
    except (CatalogError, ValueError) as exc:  # a bad catalog, an unknown stage or param
        print(f"error: {exc}", file=sys.stderr)
        return 2
    from .plan import dataset_stage_status, entry_changes

    todo = plan.summary()
    w = max([12, *(len(n) for n in todo)])
    print(f"{'stage':<{w}} {'units':>6} {'cached':>7} {'to run':>7}")
    for name, s in todo.items():
        print(f"{name:<{w}} {s['units']:>6} {s['cached']:>7} {s['to_compute']:>7}")
    store = Store(args.store)
    ch = entry_changes(plan, store)
    print()
    if ch["run"] is None:
        print(f"entries: nothing committed yet: all {len(plan.entries)} are new")
    else:
        print(f"entries vs committed run {ch['run']}: {len(ch['new'])} new, {len(ch['changed'])} changed, "
              f"{len(ch['removed'])} removed")
        for kind in ("new", "changed", "removed"):
            for e in ch[kind][:20]:
                print(f"  {kind:<8} {e}")
            if len(ch[kind]) > 20:
                print(f"  {kind:<8} … {len(ch[kind]) - 20} more")
    for name, state in dataset_stage_status(plan, store, ch).items():
        print(f"dataset stage {name:<11} {state}")
    return 0


def _cmd_query(args) -> int:
    from .query import QueryError, format_result, run_query
    from .store import Store

    try:
        cols, rows = run_query(Store(args.store), args.sql)
    except QueryError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    print(format_result(cols, rows, args.format))
    return 0


def _cmd_gc(args) -> int:
    from .runner import StoreLocked, _lock
    from .store import Store, StoreError

    store = Store(args.store)
    if not store.exists("current.json"):
        print(f"error: {store.location} has no committed run; nothing to prune", file=sys.stderr)
        return 1
    try:
        with _lock(store):
            out = store.gc(args.keep)
    except (StoreError, StoreLocked, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    for rel in out["removed"]:
        print(f"removed  {rel}")
    print(f"{len(out['removed'])} dataset version(s) removed, {out['bytes_freed'] / 2**20:.1f} MiB freed; "
          f"kept what current.json and the last {args.keep} run(s) name")
    return 0


def _cmd_report(args) -> int:
    from graspforge.report.html import build_report

    try:
        path = build_report(args.store, args.run_id, out=args.out)
    except (FileNotFoundError, KeyError, ValueError) as exc:
        print(f"error: {exc.args[0] if exc.args else exc}", file=sys.stderr)
        return 1
    print(path)
    return 0


def _cmd_catalog(args) -> int:
    from .catalog import Catalog, validate_catalog

    if args.action == "validate":
        spec = validate_catalog(args.catalog)
        if spec.problems:
            print(f"{args.catalog}: {len(spec.problems)} problem(s)")
            for p in spec.problems:
                print(f"  - {p}")
            return 2
        n_user = len(spec.grasp_sources)
        n_scenes = sum(s.scenes for s in spec.scene_sources)
        print(f"{args.catalog}: ok — {len(spec.meshes)} mesh entries in "
              f"{len({e.source for e in spec.meshes})} source(s), {n_user} grasp source(s), "
              f"{n_scenes} rendered scene(s), {len(spec.frames)} real frame(s)"
              + (f"; {len(spec.ignored)} matched file(s) are not meshes and were ignored" if spec.ignored else ""))
        return 0
    try:
        cat = Catalog(args.catalog, store=args.store)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.action == "list":
        for name in cat.list():
            print(name)
        return 0
    try:
        print(json.dumps(cat.describe(args.name), indent=1, default=str))
    except KeyError as exc:
        print(f"error: {exc.args[0]}", file=sys.stderr)
        return 1
    return 0


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="graspforge", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)

    def common(sp, store_required=True):
        sp.add_argument("--catalog", required=True, help="catalog YAML")
        sp.add_argument("--store", required=store_required, help="store folder")
        sp.add_argument("--config", help="run config YAML (params, seed)")
        sp.add_argument("--set", action="append", metavar="STAGE.PARAM=VALUE",
                        help="override one parameter, e.g. grasps.n_grasps=50 (repeatable)")
        sp.add_argument("--seed", type=int, default=None, help="run seed (default 0)")
        sp.add_argument("--only", nargs="+", metavar="STAGE", help="run these stages and what they need")

    r = sub.add_parser("run", help="run the pipeline")
    common(r)
    r.add_argument("--workers", type=int, help="LocalCluster worker processes (default: cores)")
    r.add_argument("--scheduler", help="use an existing Dask scheduler: an address (tcp://host:8786) "
                   "or a scheduler file (dask scheduler --scheduler-file F)")
    r.add_argument("--batch-size", type=int, help="entries per task (default: auto)")
    r.add_argument("--strict", action="store_true", help="fail (exit 3) if any entry is quarantined")
    r.add_argument("--quiet", action="store_true", help="no progress bars")
    r.add_argument("--summary-json", help="also write a machine-readable run summary here")
    r.add_argument("--no-report", action="store_true", help="do not write the run's HTML report")
    r.set_defaults(func=_cmd_run)

    s = sub.add_parser("status", help="what a run would compute")
    common(s)
    s.set_defaults(func=_cmd_status)

    q = sub.add_parser("query", help="read-only SQL over the committed datasets")
    q.add_argument("--store", required=True)
    q.add_argument("--format", choices=("table", "csv", "json"), default="table")
    q.add_argument("sql")
    q.set_defaults(func=_cmd_query)

    g = sub.add_parser("gc", help="delete dataset versions no recent run names (keeps the last N runs)")
    g.add_argument("--store", required=True)
    g.add_argument("--keep", type=int, default=3, help="runs whose outputs stay readable (default 3)")
    g.set_defaults(func=_cmd_gc)

    rp = sub.add_parser("report", help="write the HTML report of a run (default: the committed one)")
    rp.add_argument("run_id", nargs="?", help="run id (see store/runs/); default: the run that committed")
    rp.add_argument("--store", required=True)
    rp.add_argument("--out", help="output file (default: store/runs/RUN/report.html)")
    rp.set_defaults(func=_cmd_report)

    c = sub.add_parser("catalog", help="list, describe or validate a catalog")
    c.add_argument("action", choices=("list", "describe", "validate"))
    c.add_argument("catalog")
    c.add_argument("name", nargs="?", help="source or dataset (describe)")
    c.add_argument("--store", help="store whose committed datasets to include")
    c.set_defaults(func=_cmd_catalog)

    d = sub.add_parser("dag", help="the stages and what connects them (Mermaid + table, from the declarations)")
    d.add_argument("--output", help="write the page here (e.g. docs/dag.md) instead of printing it")
    d.set_defaults(func=_cmd_dag)
    return p


def _cmd_dag(args) -> int:
    from .dag import dag_markdown
    from .store import atomic_write_bytes

    page = dag_markdown()
    if args.output:
        atomic_write_bytes(Path(args.output).resolve(), page.encode())
        print(f"wrote {args.output}")
    else:
        print(page, end="")
    return 0


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if getattr(args, "action", None) == "describe" and not args.name:
        print("error: catalog describe needs a NAME", file=sys.stderr)
        return 2
    return args.func(args)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
