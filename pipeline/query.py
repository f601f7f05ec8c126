"""Read-only SQL over the committed datasets (DuckDB).

Every committed Parquet dataset is a view named after it (array datasets expose their row
index). The connection can read only the committed dataset folders (``allowed_directories``
with external access off and the configuration locked) and only SELECT-like statements are
accepted, so a query can neither write files nor read anything else on the machine.

On an object store (``s3://…``) DuckDB gets no filesystem at all: each committed dataset is a
``pyarrow.dataset`` over the store's fsspec filesystem, registered as an Arrow view (a
replacement scan, which works with external access off), and ``allowed_directories`` is empty.
"""
from __future__ import annotations

from typing import Any

from .store import Store

__all__ = ["QueryError", "connect_readonly", "run_query", "format_result", "run_history"]

_ALLOWED = {"SELECT", "EXPLAIN"}


class QueryError(ValueError):
    pass


def run_history(store: Store):
    """One row per run manifest in the store (the ``runs`` view): when, what, how long, outcome."""
    import pyarrow as pa

    rows = []
    current = store.current().get("committed_by")
    for run in store.runs():
        m = store.read_json(f"runs/{run}/manifest.json")
        t = m.get("timings", {})
        rows.append({
            "run_id": run, "started": m.get("started"), "finished": m.get("finished"),
            "committed": bool(m.get("committed")), "current": run == current,
            "catalog": m.get("catalog"), "seed": m.get("seed"),
            "entries": len(m.get("inputs", {})), "quarantined": len(m.get("quarantine", [])),
            "units_computed": sum(int(v.get("computed", 0)) for v in m.get("stages", {}).values()),
            "total_s": t.get("total_s"), "compute_s": t.get("compute_s"),
            "workers": (m.get("cluster") or {}).get("workers"),
            "graspforge": (m.get("versions") or {}).get("graspforge")})
    schema = pa.schema([("run_id", pa.string()), ("started", pa.string()), ("finished", pa.string()),
                        ("committed", pa.bool_()), ("current", pa.bool_()), ("catalog", pa.string()),
                        ("seed", pa.int64()), ("entries", pa.int64()), ("quarantined", pa.int64()),
                        ("units_computed", pa.int64()), ("total_s", pa.float64()),
                        ("compute_s", pa.float64()), ("workers", pa.int64()), ("graspforge", pa.string())])
    return pa.Table.from_pylist(rows, schema=schema)


def connect_readonly(store: Store):
    """An in-memory DuckDB connection with one view per committed dataset."""
    import duckdb

    current = store.current()
    if not current:
        raise QueryError(f"nothing is committed in {store.root} yet: run `graspforge run` first")
    con = duckdb.connect(":memory:")
    dirs = []
    for name, info in sorted(current["datasets"].items()):
        if info["format"] not in ("parquet", "zarr"):
            continue  # model artifacts are not tables
        if not store.is_local:  # Arrow objects: DuckDB itself opens no file and no URL
            con.register(name, store.parquet_dataset(info))
            continue
        path = store.root / info["path"]
        glob = path / ("index.parquet" if info["format"] == "zarr" else "*.parquet")
        con.execute(f"CREATE VIEW \"{name}\" AS SELECT * FROM read_parquet('{glob.as_posix()}')")
        dirs.append(str(path) + "/")
    con.register("runs_arrow", run_history(store))  # in memory: no file access needed
    con.execute("CREATE VIEW runs AS SELECT * FROM runs_arrow")
    con.execute("SET allowed_directories = " + "[" + ", ".join(f"'{d}'" for d in dirs) + "]")
    con.execute("SET enable_external_access = false")
    con.execute("SET lock_configuration = true")
    return con


def run_query(store: Store, sql: str):
    """Run one read-only statement; return (column names, rows)."""
    import duckdb

    try:
        statements = duckdb.extract_statements(sql)
    except duckdb.Error as exc:
        raise QueryError(f"cannot parse the query: {exc}") from None
    if len(statements) != 1:
        raise QueryError("give exactly one SQL statement")
    kind = statements[0].type.name
    if kind not in _ALLOWED:
        raise QueryError(f"{kind} statements are not allowed: the query command is read-only "
                         "(use SELECT; views: " + ", ".join(sorted(store.current().get("datasets", {}))) + ")")
    con = connect_readonly(store)
    try:
        rel = con.execute(sql)
        cols = [d[0] for d in rel.description]
        return cols, rel.fetchall()
    except duckdb.Error as exc:
        raise QueryError(str(exc)) from None
    finally:
        con.close()


def format_result(cols: list[str], rows: list[tuple[Any, ...]], fmt: str = "table") -> str:
    """Render rows as an aligned text table, CSV or JSON (one object per row)."""
    import csv
    import io
    import json

    if fmt == "json":
        return json.dumps([dict(zip(cols, r)) for r in rows], default=str, indent=1)
    if fmt == "csv":
        buf = io.StringIO()
        w = csv.writer(buf)
        w.writerow(cols)
        w.writerows(rows)
        return buf.getvalue().rstrip("\n")
    cells = [[_cell(v) for v in r] for r in rows]
    widths = [max([len(c)] + [len(r[i]) for r in cells]) for i, c in enumerate(cols)]
    line = "  ".join(c.ljust(w) for c, w in zip(cols, widths))
    out = [line, "  ".join("-" * w for w in widths)]
    out += ["  ".join(v.ljust(w) for v, w in zip(r, widths)) for r in cells]
    out.append(f"({len(rows)} row{'s' if len(rows) != 1 else ''})")
    return "\n".join(out)


def _cell(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    if isinstance(v, (list, tuple)) and len(v) > 6:
        return "[" + ", ".join(_cell(x) for x in v[:3]) + f", … ({len(v)})]"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_cell(x) for x in v) + "]"
    return str(v)
