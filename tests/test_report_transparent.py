"""The report's transparent-object section (report/transparent.py, METHODS H) on a real store.

One small pipeline on rendered bin scenes with transparent objects (the catalog below): a first
run stops before the study (no transparent datasets: no section), a second runs
``transparent_study``. The section's tables are parsed and compared with the
``transparent_metrics`` / ``transparent_comparisons`` rows, its figures are decoded, and a run
whose manifest lacks a dataset shows the absent message in its place (never an error). A
synthetic run (no pipeline) checks degenerate inputs: NaN rows, one ratio, figures that fail.
"""
from __future__ import annotations

import base64
import copy
import io
import math
import re
from html.parser import HTMLParser

import numpy as np
import pandas as pd
import pytest

from graspforge.pipeline.store import Store
from graspforge.report.html import _Run, build_report
from graspforge.report.transparent import (PAPER_ECE, PAPER_SUCCESS, select_example_frames,
                                           transparent_section)

LABEL = {"rgb_only": "RGB only", "raw_depth": "raw depth", "completed": "completed depth (no c)",
         "concat": "concatenation (c as features)", "no_gate": "no gate (constant mix)",
         "gated": "gated fusion (the method)"}
METHODS = tuple(LABEL)
SPLIT_LABEL = {"seen": "seen shapes", "unseen": "unseen shapes", "reflective": "reflective background"}

# --- the small pipeline: tests/transparent_store.py (one store per session) -----------------

# --- parsing ----------------------------------------------------------------------------------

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
    return f"{100 * v:.1f} [{100 * lo:.1f}, {100 * hi:.1f}]" if math.isfinite(v) else "–"


def _frac(v, lo, hi) -> str:
    if not math.isfinite(v):
        return "–"
    return f"{v:.3f} [{lo:.3f}, {hi:.3f}]" if math.isfinite(lo) and math.isfinite(hi) else f"{v:.3f}"


def _r(x) -> str:
    return f"{100 * float(x):.0f} %"


def _section(page: str) -> str:
    i = page.find('<section id="transparent">')
    assert i >= 0, "no transparent section"
    return page[i:page.index("</section>", i)]


def _figures(html: str) -> dict[str, bytes]:
    return {name: base64.b64decode(data) for data, name in
            re.findall(r'src="data:image/png;base64,([^"]+)" alt="[^"]*" data-figure="([^"]+)"', html)}


def _get(met, metric, method, split="test", ratio=0.0, setting=""):
    m = met[(met["metric"] == metric) & (met["method"] == method) & (met["split"] == split)
            & np.isclose(met["missing_ratio"], ratio) & (met["setting"].fillna("") == setting)]
    assert len(m) == 1, (metric, method, split, ratio, setting)
    return m.iloc[0]


# --- the store ----------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def store(transparent_store, tmp_path_factory):
    root, first, second = transparent_store
    folder = tmp_path_factory.mktemp("report_transparent")
    pages = {}
    for key, res in (("without", first), ("with", second)):
        out = build_report(root, run_id=res.manifest["run_id"], out=folder / f"{key}.html")
        pages[key] = out.read_text()
    s = Store(root)
    rid = second.manifest["run_id"]
    manifest = s.read_json(f"runs/{rid}/manifest.json")
    return {"pages": pages, "run": _Run(s, rid, manifest), "store": s, "run_id": rid, "manifest": manifest}


def test_success_table_equals_the_metric_rows(store):
    sec = _section(store["pages"]["with"])
    assert 'class="section-error"' not in sec
    met = store["run"].table("transparent_metrics")
    table = _tables(sec, "Grasp success under missing depth")[0]
    header, body = table[0], {r[0]: r for r in table[1:]}
    succ = met[(met["metric"] == "success") & (met["split"] == "test")]
    assert set(succ["method"]) == set(METHODS)
    assert {LABEL[m] for m in METHODS} == set(body)
    ratios = sorted({round(float(x), 6) for x in succ["missing_ratio"]})
    shown = [r for r in (0.0, 0.3, 0.5, 0.7) if any(math.isclose(r, x) for x in ratios)]
    assert shown and header[1] == f"r = {_r(shown[0])}: success % [95 % CI]"
    for m in METHODS:
        for r in shown:
            row = _get(met, "success", m, ratio=r)
            cell = body[LABEL[m]][header.index(f"r = {_r(r)}: success % [95 % CI]")]
            assert cell == _pct(row.value, row.lo, row.hi), (m, r)
            if f"paper, r = {_r(r)}" in header:
                paper = PAPER_SUCCESS.get(m, {}).get(r)
                assert body[LABEL[m]][header.index(f"paper, r = {_r(r)}")] == (f"{paper:.1f}" if paper else "–")
    assert "paper, r = 50 %" in header and body[LABEL["gated"]][header.index("paper, r = 50 %")] == "86.1"
    # per split, nominal
    (split_table,) = [t for t in _tables(sec, "Grasp success under missing depth")[1:2]]
    sh, sb = split_table[0], {r[0]: r for r in split_table[1:]}
    for m in METHODS:
        for sp in ("seen", "unseen", "reflective"):
            col = f"{SPLIT_LABEL[sp]}, r = 0 %"
            if col in sh:
                row = _get(met, "success", m, sp, 0.0)
                assert sb[LABEL[m]][sh.index(col)] == _pct(row.value, row.lo, row.hi), (m, sp)
    assert "simulation" in sec and "ground-truth" in sec


def test_line_and_ordering_sentences_follow_the_data(store):
    sec = _section(store["pages"]["with"])
    met = store["run"].table("transparent_metrics")
    line = met[(met["metric"] == "holds_line") & (met["method"] == "gated")]
    assert len(line) == 1 and line["setting"].iloc[0] == "line=0.8"
    held = line["value"].iloc[0] >= 0.5
    m = re.search(r"Does the gated fusion hold 80 % at r = 50 %\?</b> <b>(Yes|No)</b>", sec)
    assert m is not None and (m.group(1) == "Yes") == held
    s = _get(met, "success", "gated", ratio=0.5)
    assert _pct(s.value, s.lo, s.hi) in sec
    assert (s.value >= 0.8) == held
    present = set(np.round(met.loc[met["metric"] == "success", "missing_ratio"], 6))
    for r in [x for x in (0.0, 0.3, 0.5, 0.7) if x in present]:
        v = {k: _get(met, "success", k, ratio=r).value for k in METHODS}
        checks = [("gated", "concat"), ("concat", "rgb_only"), ("concat", "raw_depth"), ("concat", "completed"),
                  ("gated", "no_gate")]
        checks = [(a, b) for a, b in checks if math.isfinite(v[a]) and math.isfinite(v[b])]
        if not checks:
            continue
        holds = all(v[a] > v[b] for a, b in checks)
        mm = re.search(rf"<b>r = {re.escape(_r(r))}</b>: (the ordering holds|it does <b>not</b> hold)", sec)
        assert mm is not None and (mm.group(1) == "the ordering holds") == holds, r


def test_paired_tests_table_equals_the_comparisons(store):
    sec = _section(store["pages"]["with"])
    comp = store["run"].table("transparent_comparisons")
    (table,) = _tables(sec, "Paired tests of success")
    header, body = table[0], {r[0]: r for r in table[1:]}
    assert len(body) == comp["reference"].nunique() == 5
    for c in comp.itertuples():
        cell = body[f"{LABEL[c.method]} − {LABEL[c.reference]}"][header.index(f"r = {_r(c.missing_ratio)}")]
        m = re.fullmatch(r"([+-]\d+\.\d|–) \(p ([0-9.e+-]+)\)( \*)?", cell)
        assert m is not None, cell
        if math.isfinite(c.difference):
            assert m.group(1) == f"{100 * c.difference:+.1f}"
        assert float(m.group(2)) == pytest.approx(c.p_holm, abs=5e-4, rel=1e-2)
        assert bool(m.group(3)) == bool(c.p_holm < 0.05)
    n_sig = int((comp["p_holm"] < 0.05).sum())
    assert ("none of the" in sec) == (n_sig == 0)


def test_confidence_table_equals_the_metric_rows(store):
    sec = _section(store["pages"]["with"])
    met = store["run"].table("transparent_metrics")
    (table,) = _tables(sec, "Depth confidence")
    header, body = table[0], {r[0]: r for r in table[1:]}
    conf = met[met["metric"].isin(["confidence_auc", "confidence_auc_transparent"])]
    assert len(conf) and set(conf["method"]) == {""} and set(conf["split"]) == {"all"}
    for c in conf.itertuples():
        col = "ROC-AUC, all pixels" if c.metric == "confidence_auc" else "ROC-AUC, transparent pixels"
        wrong = "wrong depth %, all" if c.metric == "confidence_auc" else "wrong depth %, transparent"
        row = body[_r(c.missing_ratio)]
        assert row[header.index(col)] == (f"{c.value:.3f}" if math.isfinite(c.value) else "–")
        assert row[header.index(wrong)] == f"{100 * c.extra:.1f} %"
    a0 = _get(met, "confidence_auc", "", "all", 0.0)
    assert f"{a0.value:.3f} over all workspace pixels" in sec


def test_calibration_and_ap_tables_equal_the_metric_rows(store):
    sec = _section(store["pages"]["with"])
    met = store["run"].table("transparent_metrics")
    tables = _tables(sec, "Calibration and ranking")
    assert len(tables) == 2
    header, body = tables[0][0], {r[0]: r for r in tables[0][1:]}
    for m in METHODS:
        e, a = _get(met, "ece", m), _get(met, "auc", m)
        assert body[LABEL[m]][header.index("ECE [95 % CI]")] == _frac(e.value, e.lo, e.hi)
        assert body[LABEL[m]][header.index("ROC-AUC [95 % CI]")] == _frac(a.value, a.lo, a.hi)
        assert body[LABEL[m]][header.index("paper ECE")] == (f"{PAPER_ECE[m]:.3f}" if m in PAPER_ECE else "–")
    header, body = tables[1][0], {r[0]: r for r in tables[1][1:]}
    for r in met[met["metric"] == "ap"].itertuples():
        assert body[LABEL[r.method]][header.index(f"AP, {SPLIT_LABEL[r.split]} [95 % CI]")] == \
            _frac(r.value, r.lo, r.hi), (r.method, r.split)
    assert 'data-figure="transparent_reliability"' in sec


def test_rejection_table_equals_the_metric_rows(store):
    sec = _section(store["pages"]["with"])
    met = store["run"].table("transparent_metrics")
    (table,) = _tables(sec, "Rejection trade-off")
    header, body = table[0], {r[0]: r for r in table[1:]}
    rej = met[(met["method"] == "gated") & (met["metric"] == "rejection_success")]
    assert set(np.round(rej["missing_ratio"], 6)) == {0.0, 0.5}
    for r in rej.itertuples():
        t = float(r.setting.split("=")[1])
        row = body[f"{t:g}"]
        share = _get(met, "rejection_share", "gated", ratio=r.missing_ratio, setting=r.setting)
        assert row[header.index(f"r = {_r(r.missing_ratio)}: rejected %")] == f"{100 * share.value:.1f}"
        assert row[header.index(f"r = {_r(r.missing_ratio)}: success of accepted % [95 % CI]")] == \
            _pct(r.value, r.lo, r.hi)


def test_figures_are_embedded_and_examples_deterministic(store):
    from PIL import Image

    sec = _section(store["pages"]["with"])
    figs = _figures(sec)
    assert set(figs) == {"transparent_examples", "transparent_sweep", "transparent_reliability",
                         "transparent_rejection"}
    for name, data in figs.items():
        img = Image.open(io.BytesIO(data))
        assert img.format == "PNG" and img.size[0] > 300, name
    ex = Image.open(io.BytesIO(figs["transparent_examples"]))
    assert ex.mode == "P" and len(figs["transparent_examples"]) <= 150_000
    m = re.search(r'alt="(\d) example frames: colour, raw depth, completed depth and confidence"', sec)
    assert m is not None and 3 <= int(m.group(1)) <= 4
    # the choice: test frames (those with selections) with the most transparent pixels
    run = store["run"]
    sel = run.table("transparent_selections")
    frames = run.table("frames").set_index("frame_id")
    arrays = run.arrays("frames")
    counts, split = {}, {}
    for f, sp in zip(sel["frame_id"], sel["split"]):
        split[f] = sp
    for f in sorted(split):
        labels = [k + 1 for k, t in enumerate(frames.loc[f, "transparent"]) if t]
        counts[f] = int(np.isin(np.asarray(arrays[f]["masks"][...]), labels).sum())
    chosen = select_example_frames(counts, split)
    assert chosen == select_example_frames(dict(reversed(list(counts.items()))), split)   # order-free
    assert int(m.group(1)) == len(chosen)
    for f in chosen:
        assert re.search(rf"<b>{re.escape(f)}</b> \({split[f]}, [a-z]+\): {counts[f]} transparent pixels", sec), f
    assert counts[chosen[0]] == max(counts.values())


def test_no_section_without_transparent_datasets(store):
    without = store["pages"]["without"]
    assert '<section id="transparent">' not in without and "Transparent objects (depth confidence)" not in without
    assert '<section id="summary">' in without
    assert "Transparent objects (depth confidence)</a>" in store["pages"]["with"]   # in the navigation


def test_absent_datasets_give_the_absent_message(store):
    """A run whose manifest lacks the comparisons, the selections or the frames: the section says
    "not in this run" in their place and still shows everything else."""
    m = copy.deepcopy(store["manifest"])
    for name in ("transparent_comparisons", "transparent_selections", "frames"):
        m["outputs"].pop(name)
    html = transparent_section(_Run(store["store"], store["run_id"], m))
    assert 'class="section-error"' not in html
    assert "Paired tests (transparent_comparisons): not in this run." in html
    assert "Frame images (frames): not in this run." in html
    assert 'data-figure="transparent_sweep"' in html and _tables(html, "Grasp success under missing depth")
    m["outputs"].pop("transparent_metrics")
    html = transparent_section(_Run(store["store"], store["run_id"], m))
    assert html == '<p class="absent">Transparent-object metrics (transparent_metrics): not in this run.</p>'


# --- a synthetic run: degenerate inputs -------------------------------------------------------

class _FakeRun:
    """The slice of report.html._Run the section uses, over in-memory tables."""

    def __init__(self, tables, arrays=None, info=None):
        self._tables, self._arrays = tables, arrays or {}
        self.manifest = {"dataset_stages": {"transparent_study": {"info": info or {}}}, "params": {}}

    def has(self, name):
        return name in self._tables

    def table(self, name):
        return self._tables.get(name)

    def arrays(self, name):
        return self._arrays

    def param(self, default, *where):
        return default


def _synthetic_metrics(ratios=(0.0, 0.5), nan_method=None):
    rows = []

    def add(method, split, r, metric, value, lo=np.nan, hi=np.nan, n=40, setting="", extra=np.nan):
        rows.append(dict(method=method, split=split, missing_ratio=r, metric=metric, setting=setting, value=value,
                         lo=lo, hi=hi, n=n, extra=extra))

    for k, m in enumerate(METHODS):
        for r in ratios:
            v = np.nan if m == nan_method else 0.5 + 0.06 * k - 0.1 * r
            add(m, "test", r, "success", v, v - 0.1, v + 0.1)
            for t in (0.0, 0.5):
                add(m, "test", r, "rejection_share", t / 2, setting=f"threshold={t:g}")
                add(m, "test", r, "rejection_success", v, v - 0.1, v + 0.1, setting=f"threshold={t:g}")
        add(m, "test", 0.0, "ece", 0.05, 0.03, 0.07)
        add(m, "test", 0.0, "auc", 0.7, 0.6, 0.8)
        for b in range(3):
            add(m, "test", 0.0, "reliability", 0.2 + 0.3 * b, setting=f"bin={b}", extra=0.25 + 0.3 * b)
        for sp in ("seen", "unseen", "reflective"):
            add(m, sp, 0.0, "ap", np.nan if sp == "reflective" else 0.6)
    add("", "all", 0.0, "confidence_auc", 0.9, extra=0.05, n=1000)
    return pd.DataFrame(rows)


def test_synthetic_run_without_frames_or_tests_renders_with_absent_messages():
    html = transparent_section(_FakeRun({"transparent_metrics": _synthetic_metrics(nan_method="rgb_only")}))
    assert 'class="section-error"' not in html
    for what in ("Frame images (frames)", "Paired tests (transparent_comparisons)",
                 "The 80 % check at r = 50 % (holds_line)"):
        assert f"{what}: not in this run." in html, what
    table = _tables(html, "Grasp success under missing depth")[0]
    assert table[0] == ["method", "r = 0 %: success % [95 % CI]", "paper, r = 0 %", "r = 50 %: success % [95 % CI]",
                        "paper, r = 50 %"]
    body = {r[0]: r for r in table[1:]}
    assert body["RGB only"][1] == "–" and body["gated fusion (the method)"][1] == "80.0 [70.0, 90.0]"
    assert _tables(html, "Depth confidence")[0][1][2] == "–"
    ap = {r[0]: r for r in _tables(html, "Calibration and ranking")[1][1:]}
    assert ap["gated fusion (the method)"][3] == "–"          # AP undefined on the reflective split


def test_a_failing_figure_does_not_hide_the_tables(monkeypatch):
    import graspforge.report.html as h

    def broken(*a, **k):
        raise RuntimeError("no canvas")

    monkeypatch.setattr(h, "_new_figure", broken)
    html = transparent_section(_FakeRun({"transparent_metrics": _synthetic_metrics()}))
    assert html.count('class="section-error"') == 3           # sweep, reliability, rejection
    assert "The sweep figure could not be drawn: RuntimeError: no canvas" in html
    for heading in ("Grasp success under missing depth", "Calibration and ranking", "Rejection trade-off"):
        assert _tables(html, heading), heading


def test_example_choice_takes_the_best_of_each_split_first():
    counts = {"a": 50, "b": 40, "c": 30, "d": 20, "e": 10, "f": 0}
    split = {"a": "seen", "b": "seen", "c": "seen", "d": "unseen", "e": "reflective", "f": "reflective"}
    assert select_example_frames(counts, split) == ["a", "b", "d", "e"]
    assert select_example_frames(counts, {}) == ["a", "b", "c", "d"]
    assert select_example_frames({"x": 5, "w": 5}, {}) == ["w", "x"]            # ties by frame id
    assert select_example_frames({"x": 0}, {"x": "seen"}) == []
