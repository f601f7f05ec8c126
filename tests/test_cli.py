"""The graspforge command as users type it (real subprocesses, the embedded LocalCluster)."""
from __future__ import annotations

import json
import subprocess
import sys

import yaml

from tests.helpers import BUNDLED, write_catalog, ycb


def gf(*args, check=True):
    p = subprocess.run([sys.executable, "-m", "graspforge", *map(str, args)], capture_output=True,
                       text=True, timeout=600)
    if check:
        assert p.returncode == 0, p.stdout + p.stderr
    return p


def test_validate_ok_and_problems(tmp_path):
    p = gf("catalog", "validate", BUNDLED / "sample.yaml")
    assert "ok" in p.stdout and "7 mesh entries" in p.stdout
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump({"sources": {"x": {"kind": "meshes", "glob": "../../*", "units": "parsec"}}}))
    p = gf("catalog", "validate", bad, check=False)
    assert p.returncode == 2 and "units must be one of" in p.stdout


def test_run_embedded_cluster_then_query_status_describe(tmp_path):
    cat = write_catalog(tmp_path / "cat", {"061_foam_brick": ycb("061_foam_brick")},
                        params={"grasps": {"n_grasps": 10}})
    store = tmp_path / "store"
    p = gf("run", "--catalog", cat, "--store", store, "--workers", "1", "--summary-json", tmp_path / "s.json")
    assert "objects      1" in p.stdout and "quarantined  0" in p.stdout and str(store) in p.stdout
    assert "dashboard" in p.stdout  # the Dask dashboard address is shown
    summary = json.loads((tmp_path / "s.json").read_text())
    assert summary["committed"] and summary["outputs"]["objects"] == 1
    assert summary["status"] == "ok" and summary["exit_code"] == 0 and summary["error"] is None

    q = gf("query", "--store", store, "--format", "json", "SELECT count(*) AS n FROM robustness")
    n = json.loads(q.stdout)[0]["n"]
    assert n == summary["outputs"]["robustness"] > 0
    q = gf("query", "--store", store, "DROP VIEW robustness", check=False)
    assert q.returncode == 1 and "read-only" in q.stderr

    def stage_rows(out):
        return [line for line in out.split("\n\n")[0].splitlines()[1:]]

    s = gf("status", "--catalog", cat, "--store", store)
    assert all(line.split()[-1] == "0" for line in stage_rows(s.stdout))
    assert "0 new, 0 changed, 0 removed" in s.stdout
    # one object: the regression is skipped (needs 2 objects), and stays so
    assert "dataset stage pfc_forest  up to date (last: skipped)" in s.stdout
    s = gf("status", "--catalog", cat, "--store", store, "--set", "robustness.profile=dexnet2017")
    rows = {line.split()[0]: int(line.split()[-1]) for line in stage_rows(s.stdout)}
    assert rows == {"objects": 0, "object_categories": 0, "grasps": 0, "robustness": 1, "patches": 0,
                    "patch_pairs": 1, "convex_parts": 0, "grasp_sim": 0}
    assert "dataset stage pfc_forest  rerun (its inputs change)" in s.stdout

    d = gf("catalog", "describe", cat, "patch_pairs", "--store", store)
    info = json.loads(d.stdout)
    assert info["rows"] == n and "pfc" in info["columns"]


def test_bad_parameter_is_a_clear_error(tmp_path):
    cat = write_catalog(tmp_path / "cat", {"061_foam_brick": ycb("061_foam_brick")})
    p = gf("run", "--catalog", cat, "--store", tmp_path / "s", "--set", "grasps.n_grasp=5",
           "--summary-json", tmp_path / "fail.json", check=False)
    assert p.returncode == 1 and "unknown parameter" in p.stderr and "n_grasps" in p.stderr
    summary = json.loads((tmp_path / "fail.json").read_text())
    assert summary["status"] == "failed" and summary["exit_code"] == 1 and not summary["committed"]
    assert "unknown parameter" in summary["error"] and summary["run_id"] is None
    p = gf("run", "--catalog", cat, "--store", tmp_path / "s", "--only", "nope", check=False)
    assert p.returncode == 1 and "unknown stage" in p.stderr


def test_gc_keeps_what_recent_runs_name_and_removes_the_rest(tmp_path):
    cat = write_catalog(tmp_path / "cat", {"061_foam_brick": ycb("061_foam_brick")},
                        params={"grasps": {"n_grasps": 10}})
    store = tmp_path / "store"
    gf("run", "--catalog", cat, "--store", store, "--workers", "1", "--no-report", "--quiet")
    first = json.loads((store / "current.json").read_text())["datasets"]["robustness"]["path"]
    gf("run", "--catalog", cat, "--store", store, "--workers", "1", "--no-report", "--quiet",
       "--set", "robustness.profile=dexnet2017")
    cur = json.loads((store / "current.json").read_text())["datasets"]
    assert cur["robustness"]["path"] != first and (store / first).exists()  # old version readable
    kept = gf("gc", "--store", store, "--keep", "2")
    assert "0 dataset version(s) removed" in kept.stdout and (store / first).exists()
    out = gf("gc", "--store", store, "--keep", "1")
    assert f"removed  {first}" in out.stdout and not (store / first).exists()
    for info in cur.values():  # everything current.json names survives
        assert (store / info["path"]).exists()
    q = gf("query", "--store", store, "--format", "json", "SELECT count(*) AS n FROM robustness")
    assert json.loads(q.stdout)[0]["n"] > 0
    # the run history is a view too: two runs, the second is current, each with its own timing
    h = json.loads(gf("query", "--store", store, "--format", "json",
                      "SELECT run_id, committed, current, entries, total_s FROM runs ORDER BY run_id").stdout)
    assert [r["current"] for r in h] == [False, True] and all(r["committed"] for r in h)
    assert all(r["entries"] == 1 and r["total_s"] > 0 for r in h)
    bad = gf("gc", "--store", store, "--keep", "0", check=False)
    assert bad.returncode == 1 and "keep must be at least 1" in bad.stderr


def test_a_locked_store_exits_4_and_says_so_in_the_summary(tmp_path):
    """A second run while one holds the store's lock does nothing and exits 4 (not 1), so a
    scheduler can tell "still running" from "failed"."""
    import fcntl

    cat = write_catalog(tmp_path / "cat", {"061_foam_brick": ycb("061_foam_brick")})
    store = tmp_path / "store"
    store.mkdir()
    with open(store / ".lock", "a+") as held:
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)  # what a running graspforge holds
        p = gf("run", "--catalog", cat, "--store", store, "--summary-json", tmp_path / "s.json", check=False)
    assert p.returncode == 4 and "another graspforge run is using" in p.stderr, p.stderr
    summary = json.loads((tmp_path / "s.json").read_text())
    assert summary["status"] == "locked" and summary["exit_code"] == 4
    assert not (store / "cache").exists() and not (store / "current.json").exists()


def test_frames_with_too_few_candidates_are_named_in_the_summary_and_its_json(tmp_path):
    """A real frame whose declared workspace holds no object: never a silent zero."""
    from tests.helpers import SHARED

    rs = SHARED / "captures" / "realsense_tabletop" / "npz"
    cat = tmp_path / "catalog.yaml"
    cat.write_text(yaml.safe_dump({"root": str(rs), "sources": {
        "ok": {"kind": "captures", "format": "npz", "glob": "mustard.npz", "depth_units": "m"},
        "corner": {"kind": "captures", "format": "npz", "glob": "sugar.npz", "depth_units": "m",
                   "workspace": {"box_px": [0, 0, 30, 30]}}}}))
    p = gf("run", "--catalog", cat, "--store", tmp_path / "store", "--workers", "1", "--only",
           "frame_diagnostics", "--no-report", "--summary-json", tmp_path / "s.json")
    assert "few cands    1 of 2 frame(s) below min_candidates:" in p.stdout
    assert "corner-sugar (0): no foreground inside the workspace" in p.stdout
    flagged = json.loads((tmp_path / "s.json").read_text())["frames_flagged"]
    assert [f["frame_id"] for f in flagged] == ["corner-sugar"]
    assert flagged[0]["candidates"] == 0 and flagged[0]["reason"].startswith("no foreground")
