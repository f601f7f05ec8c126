"""The report's grasp-rectangle section (report/rectangles.py, METHODS G) on a real store.

One small pipeline on rendered scenes of four YCB objects (single-object frames and bins at
320x240, 3 trees, 2 folds, a β sweep only): a first run stops at the ground-truth rectangles
(no rectangle datasets: no section), a second runs ``rectangle_forest``. The section's tables
are parsed and compared with the ``rectangle_metrics`` / ``rectangle_comparisons`` rows, the
example figure is decoded, and absent sweeps are checked to be skipped.
"""
from __future__ import annotations

import base64
import io
import re
from html.parser import HTMLParser

import pytest
import yaml

from graspforge.pipeline.catalog import Catalog
from graspforge.pipeline.runner import RunOptions, run_pipeline
from graspforge.pipeline.store import Store
from graspforge.report.html import _Run, build_report
from graspforge.report.rectangles import PAPER_RECTANGLES, rectangles_section, select_example_frames
from tests.helpers import write_catalog, ycb

OBJECTS = ("005_tomato_soup_can", "011_banana", "055_baseball", "061_foam_brick")
SMALL = {"width": 320, "height": 240, "fx": 300.0, "fy": 300.0}
PARAMS = {
    "grasps": {"n_grasps": 20}, "candidates": {"n_candidates": 30}, "replicas": {"n_replicas": 2},
    # the scene forest (an optional input of rectangle_forest) as small as it runs
    "screening": {"variants": [], "n_folds": 2, "n_inner": 2, "model": {"n_trees": 6}, "trees_per_task": 6,
                  "n_repeats": 1, "k_grid": [4, 8]},
    "forest": {"model": {"n_trees": 6}, "trees_per_task": 6, "n_folds": 2, "ablations": [], "baselines": []},
    "rectangle_forest": {"forest": {"n_trees": 3}, "n_folds": 2, "beta_sweep": [0.0, 1.0], "omega_sweep": [],
                         "trees_sweep": [], "depth_sweep": [], "subsets": [], "regressor": False,
                         "n_resamples": 200},
}
LABEL = {"surfel_only": "surfel only", "object_only": "object only", "fused": "fused (β)",
         "fused_mode": "fused, mixture modes", "selective": "selective (free space)",
         "rect_regressor": "baseline: scikit-learn multi-output forest",
         "scene_forest": "baseline: scene forest's best candidate"}


class _Tables(HTMLParser):
    """Every <table> of a page as rows of cell texts, with the <h3> heading before it."""

    def __init__(self):
        super().__init__()
        self.tables: list[tuple[str, list[list[str]]]] = []
        self._h3, self._in_h3, self._cell = "", False, None

    def handle_starttag(self, tag, attrs):
        if tag == "h3":
            self._in_h3, self._h3 = True, ""
        elif tag == "table":
            self.tables.append((self._h3, []))
        elif tag == "tr" and self.tables:
            self.tables[-1][1].append([])
        elif tag in ("td", "th"):
            self._cell = ""

    def handle_endtag(self, tag):
        if tag == "h3":
            self._in_h3 = False
        elif tag in ("td", "th") and self._cell is not None:
            self.tables[-1][1][-1].append(self._cell)
            self._cell = None

    def handle_data(self, data):
        if self._in_h3:
            self._h3 += data
        if self._cell is not None:
            self._cell += data


def _tables(html: str, heading: str) -> list[list[list[str]]]:
    p = _Tables()
    p.feed(html)
    return [rows for h, rows in p.tables if h == heading]


def _pct(v, lo, hi) -> str:
    return f"{100 * v:.1f} [{100 * lo:.1f}, {100 * hi:.1f}]"


def _section(page: str) -> str:
    i = page.find('<section id="rectangles">')
    assert i >= 0, "no rectangle section"
    return page[i:page.index("</section>", i)]


@pytest.fixture(scope="module")
def store(tmp_path_factory, cluster1):
    folder = tmp_path_factory.mktemp("report_rectangles")
    path = write_catalog(folder, {n: ycb(n) for n in OBJECTS}, params=PARAMS)
    cat = yaml.safe_load(path.read_text())
    cat["sources"]["single"] = {"kind": "rendered_scenes", "meshes": "test", "scenes": 8, "draw": "cycle",
                                "render": {"objects_per_scene": [1, 1], "bin_height": 0.0, "pack": False,
                                           "bin_inner": [0.30, 0.22], "camera_height_m": 0.55, **SMALL}}
    cat["sources"]["bin"] = {"kind": "rendered_scenes", "meshes": "test", "scenes": 2,
                             "render": {"objects_per_scene": [3, 4], "bin_height": 0.05, "pack": False, **SMALL}}
    path.write_text(yaml.safe_dump(cat))
    opts = dict(scheduler=cluster1, progress=False)
    first = run_pipeline(path, folder / "store", RunOptions(only=["rectangles"], **opts))
    second = run_pipeline(path, folder / "store", RunOptions(only=["rectangle_forest"], **opts))
    assert second.manifest["dataset_stages"]["rectangle_forest"]["status"] == "ok"
    root = folder / "store"
    pages = {}
    for key, res in (("without", first), ("with", second)):
        out = build_report(root, run_id=res.manifest["run_id"], out=folder / f"{key}.html")
        pages[key] = out.read_text()
    s = Store(root)
    rid = second.manifest["run_id"]
    run = _Run(s, rid, s.read_json(f"runs/{rid}/manifest.json"))
    return {"catalog": Catalog(path, store=root), "pages": pages, "run": run}


def test_accuracy_table_equals_the_metric_rows(store):
    sec = _section(store["pages"]["with"])
    assert 'class="section-error"' not in sec
    met = store["run"].table("rectangle_metrics")
    main = met[met["setting"] == ""]
    table = _tables(sec, "Rectangle accuracy")[0]
    header, body = table[0], {r[0]: r for r in table[1:]}
    variants = set(main["variant"])
    assert {"surfel_only", "object_only", "fused", "fused_mode", "selective", "scene_forest"} <= variants
    assert {LABEL[v] for v in variants} <= set(body)        # every variant present has its row
    for r in main.itertuples():
        if r.metric not in ("rectangle_accuracy", "feasible_share"):
            continue
        col = (header.index(f"{r.split}-wise accuracy % [95 % CI]") if r.metric == "rectangle_accuracy"
               else header.index(f"feasible top-1 %, {r.split}-wise"))
        assert body[LABEL[r.variant]][col] == _pct(r.value, r.lo, r.hi), (r.split, r.variant, r.metric)
    for v, (pi, po) in PAPER_RECTANGLES.items():
        assert body[LABEL[v]][header.index("paper image-wise %")] == f"{pi:.1f}"
        assert body[LABEL[v]][header.index("paper object-wise %")] == f"{po:.1f}"
    assert body[LABEL["scene_forest"]][header.index("object-wise accuracy % [95 % CI]")] == "–"  # image split only
    assert any(k.startswith("Lenz") and "not run here" in k for k in body)
    assert "simulation proxies" in sec and "Jaccard" in sec


def test_paired_tests_and_ordering_follow_the_data(store):
    sec = _section(store["pages"]["with"])
    comp = store["run"].table("rectangle_comparisons")
    tables = _tables(sec, "Rectangle accuracy")
    assert len(tables) == 2
    rows = tables[1][1:]
    assert len(rows) == len(comp) > 0
    got = {(r[0], r[1]): r for r in rows}
    for c in comp.itertuples():
        r = got[(c.split, f"{LABEL[c.variant]} − {LABEL[c.reference]}")]
        assert r[2] == f"{100 * c.difference:+.1f}"
        assert float(r[4]) == pytest.approx(c.p_holm, abs=5e-4)
    n_sig = int((comp["p_holm"] < 0.05).sum())
    assert ("none of the" in sec) == (n_sig == 0)
    acc = store["run"].table("rectangle_metrics")
    acc = acc[(acc["setting"] == "") & (acc["metric"] == "rectangle_accuracy")].set_index(["split", "variant"])
    for split in ("image", "object"):
        v = {k: acc.loc[(split, k), "value"] for k in ("selective", "fused", "object_only", "surfel_only")}
        holds = v["selective"] >= v["fused"] > v["object_only"] > v["surfel_only"]
        m = re.search(rf"<b>{split.capitalize()}-wise</b>: the paper's ordering (does <b>not</b> hold|holds)", sec)
        assert m is not None and (m.group(1) == "holds") == holds, split


def test_recognition_table(store):
    sec = _section(store["pages"]["with"])
    met = store["run"].table("rectangle_metrics")
    rec = met[met["metric"] == "recognition_accuracy"]
    assert set(rec["setting"]) == {"maps=rgbd"}                      # subsets: [] -> RGB-D only
    (table,) = _tables(sec, "Recognition accuracy by map subset")
    header, body = table[0], {r[0]: r for r in table[1:]}
    assert header == ["level", "image-wise, RGB-D", "object-wise, RGB-D"]
    for r in rec.itertuples():
        assert body[LABEL[r.variant]][header.index(f"{r.split}-wise, RGB-D")] == _pct(r.value, r.lo, r.hi)
    assert "Classes are object ids here" in sec                         # no categories in this catalog


def test_example_frames_figure_is_embedded(store):
    from PIL import Image

    sec = _section(store["pages"]["with"])
    m = re.search(r'<figure style="width:(\d+)px"><img width="\d+" src="data:image/png;base64,([^"]+)" '
                  r'alt="(\d+) example frames[^"]*" data-figure="rectangle_examples">', sec)
    assert m is not None
    data = base64.b64decode(m.group(2))
    img = Image.open(io.BytesIO(data))
    assert img.format == "PNG" and img.mode == "P" and img.size[0] == int(m.group(1)) <= 750
    assert len(data) < 150_000
    run = store["run"]
    pred = run.table("rectangle_predictions")
    chosen = select_example_frames(pred, run.table("frames"))
    assert chosen == select_example_frames(pred, run.table("frames"))   # deterministic
    assert int(m.group(3)) == len(chosen) > 0
    fused = pred[(pred["split"] == "image") & (pred["variant"] == "fused")].set_index("frame_id")
    assert all(fused.loc[f, "n_truth"] > 0 for f in chosen)
    outcomes = {bool(fused.loc[f, "correct"]) for f in chosen}
    pool = fused[fused["n_truth"] > 0]["correct"].map(bool)
    assert outcomes == set(pool)             # correct and wrong ones whenever the data have both
    for f in chosen:                         # a caption per frame, with its fused verdict
        verdict = "✓" if fused.loc[f, "correct"] else "✗"
        assert re.search(rf"<b>{re.escape(f)}</b> \((single object|bin, \d objects)\): top-1 object "
                         rf"{re.escape(fused.loc[f, 'object_id'])}.*?fused {verdict}", sec)


def test_sweeps_present_are_drawn_and_absent_ones_skipped(store):
    sec = _section(store["pages"]["with"])
    assert 'data-figure="rectangle_sweeps"' in sec
    assert "Not in this run: omega, trees, depth." in sec
    # the same run without its sweep rows: no figure, no error
    run = store["run"]
    met = run.table("rectangle_metrics")
    run._cache["rectangle_metrics"] = met[~met["setting"].str.startswith("beta=")]
    try:
        html = rectangles_section(run)
    finally:
        run._cache["rectangle_metrics"] = met
    assert "No sweep (β, ω, trees, depth) in this run." in html
    assert 'data-figure="rectangle_sweeps"' not in html and 'class="section-error"' not in html
    assert 'data-figure="rectangle_examples"' in html


def test_no_section_without_rectangle_datasets(store):
    without = store["pages"]["without"]
    assert '<section id="rectangles">' not in without and "Grasp rectangles (cascaded forests)" not in without
    assert '<section id="summary">' in without
    assert "Grasp rectangles (cascaded forests)</a>" in store["pages"]["with"]   # in the navigation


def test_a_split_without_any_positive_frame_still_renders(store):
    """A split whose frames hold no positive rectangle has NaN accuracies: the section says so
    in its numbers and still renders (no section error)."""
    import numpy as np

    run = store["run"]
    met = run.table("rectangle_metrics")
    nan = met.copy()
    one = nan["split"] == nan["split"].iloc[0]
    nan.loc[one, ["value", "lo", "hi"]] = np.nan
    run._cache["rectangle_metrics"] = nan
    try:
        html = rectangles_section(run)
    finally:
        run._cache["rectangle_metrics"] = met
    assert "Rectangle accuracy" in html
