"""Compare the committed datasets of two stores byte for byte (a refactor must change nothing).

Usage::

    python bench/compare_stores.py STORE_BEFORE STORE_AFTER [--ignore-version NAME ...]

For every dataset (and model artifact) named by either store's ``current.json`` it compares the
bytes of every file of the committed version (Parquet parts, the Zarr tree, model files), by
path inside the version folder, and prints one row per dataset: same files, same bytes, and
whether the version id is the same (version ids are hashes of unit and stage keys, so a change
that only renames params, e.g. nesting them, changes the id but not the bytes). Exit status 1
if any dataset's content differs, or a dataset exists in one store only (``--allow-new``:
datasets of new stages, only in the after store, are listed but do not fail).

To build the "before" store from an older commit::

    git worktree add /tmp/before <commit>
    python -m venv /tmp/before-venv && /tmp/before-venv/bin/pip install -q /tmp/before
    (cd /tmp && /tmp/before-venv/bin/graspforge run --catalog /tmp/before/catalog/sample.yaml \\
        --store /tmp/store-before --workers 2 --quiet)
    graspforge run --catalog catalog/sample.yaml --store /tmp/store-after --workers 2 --quiet
    python bench/compare_stores.py /tmp/store-before /tmp/store-after --allow-new
"""
from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path


def _files(root: Path, info: dict) -> dict[str, str]:
    """Relative path -> sha256 of every file of a committed dataset version."""
    base = root / info["path"]
    if base.is_file():
        return {base.name: hashlib.sha256(base.read_bytes()).hexdigest()}
    return {str(p.relative_to(base)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(base.rglob("*")) if p.is_file()}


def compare(before: Path, after: Path, allow_new: bool = False) -> tuple[list[dict], bool]:
    a = json.loads((before / "current.json").read_text())["datasets"]
    b = json.loads((after / "current.json").read_text())["datasets"]
    rows, ok = [], True
    for name in sorted(set(a) | set(b)):
        if name not in a or name not in b:
            new = name in b
            rows.append({"dataset": name, "status": "new (only in after)" if new else "only in before"})
            ok &= new and allow_new
            continue
        fa, fb = _files(before, a[name]), _files(after, b[name])
        differ = sorted(k for k in set(fa) | set(fb) if fa.get(k) != fb.get(k))
        same = not differ
        ok &= same
        rows.append({"dataset": name, "files": len(fa), "status": "identical" if same else
                     f"{len(differ)} file(s) differ: {', '.join(differ[:3])}",
                     "version": "same" if a[name]["version"] == b[name]["version"] else "renamed"})
    return rows, ok


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("before", type=Path)
    ap.add_argument("after", type=Path)
    ap.add_argument("--allow-new", action="store_true",
                    help="datasets only the after store has (new stages) do not fail the comparison")
    args = ap.parse_args(argv)
    rows, ok = compare(args.before, args.after, args.allow_new)
    width = max(len(r["dataset"]) for r in rows)
    print(f"{'dataset':<{width}}  files  version  content")
    for r in rows:
        print(f"{r['dataset']:<{width}}  {r.get('files', '-'):>5}  {r.get('version', '-'):<7}  {r['status']}")
    n_same = sum(r["status"] == "identical" for r in rows)
    n_new = sum(r["status"].startswith("new") for r in rows)
    print(f"{n_same}/{len(rows) - n_new} datasets of both stores byte-identical"
          + (f"; {n_new} new in the after store" if n_new else ""))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
