"""graspforge report: a self-contained HTML page per run, checked in a real headless Chromium.

The stores are built with the real Store (commit_table, write_manifest, write_current) from
synthetic but schema-exact tables, with a manifest shaped like the one pipeline/runner.py writes.
"""
from __future__ import annotations

import json
import re

import numpy as np
import pyarrow as pa
import pytest

from graspforge import schemas
from graspforge.report.html import ReportError, build_report
from graspforge.pipeline.store import Store
from tests.browser import render_in_chromium

SCENE_MODELS = ("forest", "forest_uncalibrated", "logistic", "svm_rbf", "xgboost", "sklearn_rf")
PFC_MODELS = ("forest", "median", "antipodality_line")
CONDITIONS = ("lighting", "depth_dropout", "calibration", "all")
FULL_FIGURES = {"roc", "pr", "reliability", "coverage", "latency_ecdf", "robustness", "pfc_residuals",
                "pool_contraction", "subset_frontier"}


# --- synthetic run ----------------------------------------------------------------------------

def _commit(store: Store, spec: schemas.DatasetSpec, columns: dict) -> dict:
    table = pa.table(columns, schema=spec.schema)
    return store.commit_table(spec.name, spec.major, "synthetic-0001", [table], spec.schema)


def _metric_row(path, model, condition, metric, value, n_rows, n_clusters, half=0.04):
    return {"path": path, "model": model, "condition": condition, "metric": metric, "value": value,
            "ci_low": value - half, "ci_high": value + half, "n_rows": n_rows, "n_clusters": n_clusters,
            "n_resamples": 1000}


def _pfc_tables(rng):
    n_obj, per = 8, 40
    obj = np.repeat([f"obj{i:02d}" for i in range(n_obj)], per)
    pfc = rng.beta(1.2, 1.2, obj.size)
    rows = {k: [] for k in schemas.PFC_PREDICTIONS.schema.names}
    for model in PFC_MODELS:
        pred = {"forest": np.clip(pfc + rng.normal(0, 0.2, pfc.size), 0, 1),
                "median": np.full(pfc.size, np.median(pfc)),
                "antipodality_line": np.clip(0.5 + 0.4 * (pfc - 0.5) + rng.normal(0, 0.25, pfc.size), 0, 1)}[model]
        rows["grasp_id"] += list(range(pfc.size))
        rows["object_id"] += list(obj)
        rows["fold"] += [int(o[-2:]) % 4 for o in obj]
        rows["model"] += [model] * pfc.size
        rows["pfc"] += list(pfc)
        rows["n_samples"] += [100] * pfc.size
        rows["prediction"] += list(pred)
    metrics = []
    for model, (mae, auc) in {"forest": (0.181, 0.771), "median": (0.255, 0.5),
                              "antipodality_line": (0.236, 0.688)}.items():
        metrics.append(_metric_row("pfc", model, "clean", "mae", mae, pfc.size, n_obj, 0.02))
        metrics.append(_metric_row("pfc", model, "clean", "weighted_auc", auc, pfc.size, n_obj))
    comps = [{"path": "pfc", "family": "pfc:abs_error", "model": m, "reference": "forest", "metric": "abs_error",
              "mean_difference": d, "p_value": p, "p_holm": min(1.0, 2 * p), "n_clusters": n_obj, "exact": True}
             for m, d, p in (("median", 0.074, 0.0078), ("antipodality_line", 0.055, 0.0234))]
    return rows, metrics, comps


def _scene_tables(rng, replica_path="scene_replicas"):
    n_frames, per = 12, 25
    frame = np.repeat([f"scene{i:03d}" for i in range(n_frames)], per)
    label = rng.random(frame.size) < 0.4
    clearance = rng.uniform(0.0, 0.03, frame.size)
    reach = rng.uniform(-0.05, 0.2, frame.size)
    rows = {k: [] for k in schemas.SCENE_PREDICTIONS.schema.names}
    for j, model in enumerate(SCENE_MODELS):
        sharp = 1.5 + 0.3 * j
        raw = 1 / (1 + np.exp(-(sharp * (label - 0.5) * 2 + rng.normal(0, 1.0, frame.size))))
        score = raw ** 0.6 if model == "forest_uncalibrated" else raw
        rows["candidate_id"] += list(range(frame.size))
        rows["frame_id"] += list(frame)
        rows["fold"] += [int(f[-3:]) % 3 for f in frame]
        rows["model"] += [model] * frame.size
        rows["label"] += list(label)
        rows["score"] += list(score)
        rows["clearance_m"] += list(clearance)
        rows["reach_margin_m"] += list(reach)
    metrics = []
    for j, model in enumerate(SCENE_MODELS):
        for k, metric in enumerate(("accuracy", "precision", "recall", "f1", "roc_auc", "ece_width",
                                    "ece_freq", "brier")):
            v = round(0.70 + 0.02 * j - 0.01 * k if k < 5 else 0.05 + 0.01 * j, 3)
            metrics.append(_metric_row("scene", model, "clean", metric, v, frame.size, n_frames))
    # robustness metrics as stages/models/evaluation.py writes them: path "scene_replicas", with its own clean row
    conds = (("clean",) if replica_path == "scene_replicas" else ()) + CONDITIONS
    for cond in conds:
        for metric in ("accuracy", "f1", "roc_auc"):
            v = 0.71 if cond == "clean" else 0.68 - 0.03 * CONDITIONS.index(cond)
            metrics.append(_metric_row(replica_path, "forest", cond, metric, v, frame.size * 4, n_frames))
    # robustness replicas: 4 replicas of every test candidate per condition, plus the clean copy
    rep = {k: [] for k in schemas.REPLICA_PREDICTIONS.schema.names}
    for cond, replicas in (("clean", [-1]),) + tuple((c, [0, 1, 2, 3]) for c in CONDITIONS):
        for r in replicas:
            rep["candidate_id"] += list(range(frame.size))
            rep["frame_id"] += list(frame)
            rep["fold"] += [int(f[-3:]) % 3 for f in frame]
            rep["model"] += ["forest"] * frame.size
            rep["replica"] += [r] * frame.size
            rep["condition"] += [cond] * frame.size
            rep["label"] += list(label)
            rep["score"] += list(np.clip(rng.random(frame.size) * 0.3 + 0.6 * label, 0, 1))
    comps = [{"path": "scene", "family": "scene:brier", "model": m, "reference": "forest", "metric": "brier",
              "mean_difference": 0.01 * (i + 1), "p_value": 0.004 * (i + 1), "p_holm": min(1.0, 0.02 * (i + 1)),
              "n_clusters": n_frames, "exact": True} for i, m in enumerate(SCENE_MODELS[1:])]
    # acceptance table of the calibrated forest, gated as METHODS D (clearance >= 8 mm, reach >= 0)
    from graspforge.stages.models.statistics import acceptance_table

    fs = np.array(rows["score"][:frame.size])
    acc = {k: [] for k in schemas.ACCEPTANCE.schema.names}
    for r in acceptance_table(label.astype(int), fs, gate=(clearance >= 0.008) & (reach >= 0.0)):
        for k, v in (("model", "forest"), ("threshold", r.threshold), ("n", r.n), ("n_accepted", r.n_accepted),
                     ("n_true_accepted", r.n_correct), ("coverage", r.coverage), ("coverage_low", r.coverage_low),
                     ("coverage_high", r.coverage_high), ("accepted_precision", r.precision),
                     ("precision_low", r.precision_low), ("precision_high", r.precision_high)):
            acc[k].append(v)
    latency = {f: {"features_s": float(rng.uniform(0.02, 0.08)), "forest_s": float(rng.uniform(0.001, 0.004))}
               for f in sorted(set(frame))}
    return rows, metrics, comps, rep, acc, latency


def _stage(units, cached=0, quarantined=0):
    return {"version": 1, "units": units, "cached": cached, "computed": units - cached - quarantined,
            "quarantined": quarantined, "skipped": 0, "unit_seconds_total": 0.5 * units,
            "unit_seconds_median": 0.0123}


def _screening_tables():
    """Provenance of 10 descriptors in two groups for fold 0 and the frozen set (fold -1), and
    a J(k) curve per fold, shaped like the screening stage's outputs."""
    reasons = ["selected", "selected", "redundant", "beyond_k", "gate", "unstable", "selected",
               "beyond_k", "gate", "unstable"]
    fs = {k: [] for k in schemas.FEATURE_SELECTION.schema.names}
    for fold in (0, -1):
        for j, r in enumerate(reasons):
            row = {"fold": fold, "variant": "main", "feature_index": j, "name": f"{'ad'[j % 2]}_feat{j}", "family": "ad"[j % 2],
                   "stability": 0.4 if r == "unstable" else 0.95, "stability_eps": 1e-3,
                   "stability_threshold": 0.6, "mutual_information": 0.01 * j, "gate": 0.2,
                   "gate_threshold": 0.1, "group_id": j // 2, "cpi_mean": 0.01 / (j + 1),
                   "cpi_std": 0.001, "cpi_rank": j, "redundancy": 0.01 / (j + 1), "max_rho_above": 0.1,
                   "redundant_with": -1, "rank": j, "k_star": 3, "selected": r == "selected", "reason": r}
            for k, v in row.items():
                fs[k].append(v)
    curve = {k: [] for k in schemas.SUBSET_CURVE.schema.names}
    for fold in (0, -1):
        for k in (1, 2, 3, 5):
            for name, v in (("fold", fold), ("variant", "main"), ("k", k), ("e_val", 0.3 / k), ("e_val_std", 0.01),
                            ("t_inf_s", 0.01 * k), ("j", 0.3 / k + 0.02 * k), ("chosen", k == 3)):
                curve[name].append(v)
    return fs, curve


def _make_run(root, run_id: str, *, scenes: bool, replica_path: str = "scene_replicas") -> Store:
    """A committed run as pipeline/runner.py leaves it: dataset versions, manifest, current.json."""
    store = Store(root)
    rng = np.random.default_rng(7)
    pfc_rows, metrics, comps = _pfc_tables(rng)
    outputs = {"pfc_predictions": _commit(store, schemas.PFC_PREDICTIONS, pfc_rows)}
    stages = {"objects": _stage(9, quarantined=1), "grasps": _stage(8, cached=2), "robustness": _stage(8),
              "patch_pairs": _stage(8), "pfc_forest": _stage(1)}
    manifest_extra = {"pfc_timing": {"predict_ms_per_grasp": 0.0042, "label_ms_per_grasp": 3.1}}
    if scenes:
        rows, smetrics, scomps, rep, acc, latency = _scene_tables(rng, replica_path)
        metrics += smetrics
        comps += scomps
        outputs["scene_predictions"] = _commit(store, schemas.SCENE_PREDICTIONS, rows)
        outputs["replica_predictions"] = _commit(store, schemas.REPLICA_PREDICTIONS, rep)
        outputs["acceptance"] = _commit(store, schemas.ACCEPTANCE, acc)
        stages.update({"frames": _stage(12), "candidates": _stage(12), "descriptors": _stage(12),
                       "evaluation": _stage(1)})
        manifest_extra["latency"] = {"scene_seconds": latency}
        fs, curve = _screening_tables()
        outputs["feature_selection"] = _commit(store, schemas.FEATURE_SELECTION, fs)
        outputs["subset_curve"] = _commit(store, schemas.SUBSET_CURVE, curve)
    outputs["metrics"] = _commit(store, schemas.METRICS, {k: [m[k] for m in metrics] for k in
                                                          schemas.METRICS.schema.names})
    outputs["comparisons"] = _commit(store, schemas.COMPARISONS, {k: [c[k] for c in comps] for k in
                                                                  schemas.COMPARISONS.schema.names})
    manifest = {
        "run_id": run_id, "started": "2024-05-01T10:00:00+00:00", "finished": "2024-05-01T10:02:00+00:00",
        "argv": ["graspforge", "run"], "catalog": "/data/catalog.yaml", "catalog_root": "/data",
        "store": str(store.root), "seed": 3, "only": None,
        "params": {"forest": {"tau_p": 0.72, "tau_c_m": 0.008, "tau_r": 0.0},
                   "evaluation": {"tau_c_m": 0.008, "tau_r_m": 0.0, "acceptance_thresholds": [0.6, 0.72, 0.82],
                                  "replica_model": "forest"}},
        "versions": {"python": "3.11.2", "graspforge": "0.1.0", "numpy": "1.26.4"},
        "stages": stages, "inputs": {}, "grasp_sources": {}, "outputs": outputs,
        "quarantine": [{"entry": "test/broken", "source": "test", "stage": "objects",
                        "reason": "mesh has no faces", "path": "meshes/broken/model.obj", "fingerprint": "00"}],
        "cluster": {"mode": "LocalCluster", "workers": 2}, "objects_without_grasps": [],
        "timings": {"plan_s": 0.1, "execute_s": 100.0, "compute_s": 99.0, "commit_s": 1.0, "total_s": 120.0},
        "committed": True, **manifest_extra,
    }
    store.write_manifest(run_id, manifest)
    store.write_current({"format": 1, "committed_by": run_id, "datasets": outputs})
    return store


# --- shared checks -------------------------------------------------------------------------------

def _figures(html_text: str) -> list[str]:
    imgs = re.findall(r"<img\b[^>]*>", html_text)
    for tag in imgs:
        assert re.search(r'\salt="[^"]+"', tag), tag[:120]
        assert re.search(r'\sdata-figure="[^"]+"', tag), tag[:120]
        assert re.search(r'\ssrc="data:image/png;base64,', tag), tag[:120]
    return [re.search(r'data-figure="([^"]+)"', t).group(1) for t in imgs]


def _assert_offline(html_text: str) -> None:
    refs = re.findall(r"""\b(?:src|href)\s*=\s*["']([^"']*)""", html_text, flags=re.I)
    assert refs, "no src/href at all?"
    assert not [r for r in refs if re.match(r"\s*(https?:)?//", r, flags=re.I)], refs
    assert "http://" not in html_text and "https://" not in html_text
    assert not re.search(r"<(link|iframe|object|embed)\b", html_text, flags=re.I)
    assert not re.search(r"<script\b[^>]*\bsrc=", html_text, flags=re.I)


def _rendered(dom: str) -> tuple[int, int]:
    body = re.search(r"<body\b[^>]*>", dom).group(0)
    loaded = re.search(r'data-figures-loaded="(\d+)"', body)
    total = re.search(r'data-figures-total="(\d+)"', body)
    assert loaded and total, f"the page's load script did not run: {body}"
    return int(loaded.group(1)), int(total.group(1))


@pytest.fixture(scope="module")
def full(tmp_path_factory):
    root = tmp_path_factory.mktemp("report") / "store"
    store = _make_run(root, "20240501T100000-1-abcd", scenes=True)
    path = build_report(root)
    return store, path, path.read_text()


@pytest.fixture(scope="module")
def full_dom(full):
    return render_in_chromium(full[1])


# --- the browser helper itself ---------------------------------------------------------------------

def test_browser_helper_detects_console_errors_and_exceptions(tmp_path):
    page = tmp_path / "err.html"
    page.write_text('<!DOCTYPE html><html><body><p>x</p><script>console.error("x");</script></body></html>')
    dom, console = render_in_chromium(page)
    assert "<p>x</p>" in dom
    assert [c.split(" (")[0] for c in console] == ["x"], console

    page = tmp_path / "throw.html"
    page.write_text('<!DOCTYPE html><html><body><script>throw new Error("kaboom");</script></body></html>')
    _, console = render_in_chromium(page)
    assert len(console) == 1 and "Uncaught Error: kaboom" in console[0], console


def test_browser_helper_clean_page_is_silent_and_broken_image_is_counted(tmp_path):
    from graspforge.report.html import _SCRIPT

    page = tmp_path / "img.html"
    page.write_text('<!DOCTYPE html><html><body><img alt="bad" src="data:image/png;base64,AAAA">'
                    f"<script>{_SCRIPT}</script></body></html>")
    dom, console = render_in_chromium(page)
    assert console == []  # no noise from the browser itself: an empty list means a silent page
    assert _rendered(dom) == (0, 1)  # the figure counter sees an image that did not decode


# --- the full report --------------------------------------------------------------------------------

def test_report_default_path_and_atomic_write(full):
    store, path, _ = full
    assert path == store.root / "runs" / "20240501T100000-1-abcd" / "report.html"
    assert not list(path.parent.glob(".tmp-*"))
    assert path.stat().st_size < 3_000_000  # modest: 100-dpi PNGs


def test_report_is_self_contained(full):
    _assert_offline(full[2])
    assert 'http-equiv="Content-Security-Policy"' in full[2]


def test_every_figure_renders_in_chromium_without_console_messages(full, full_dom):
    html_text = full[2]
    names = _figures(html_text)
    assert sorted(names) == sorted(FULL_FIGURES)
    dom, console = full_dom
    assert console == [], console
    assert _rendered(dom) == (len(FULL_FIGURES), len(FULL_FIGURES))
    assert 'class="section-error"' not in html_text


def test_report_tables_show_intervals_and_context(full):
    text = full[2]
    # summary
    for s in ("20240501T100000-1-abcd", "/data/catalog.yaml", "numpy", "1.26.4", "median unit time",
              "0.0123", "1 quarantined entry", "mesh has no faces"):
        assert s in text, s
    # scene metrics: forest accuracy 0.700 with its ±0.04 interval; a baseline's ROC-AUC
    assert "0.700 [0.660, 0.740]" in text
    assert "0.760 [0.720, 0.800]" in text  # sklearn_rf (j=5) roc_auc 0.70 + 0.10 - 0.04
    assert "ECE (equal width)" in text and "Brier" in text
    # acceptance (Wilson) and comparisons (Holm)
    assert "accepted precision [95 % Wilson]" in text and "Holm p" in text
    assert "clearance ≥ 8 mm" in text  # the curve's gate was matched to the acceptance table
    assert "The lines do not reproduce" not in text
    # robustness: per condition with intervals
    for cond in CONDITIONS:
        assert f"<td>{cond}</td>" in text
    assert "0.590 [0.550, 0.630]" in text  # "all" (i=3): 0.68 - 0.09
    assert "0.710 [0.670, 0.750]" in text and "clean frames of the same candidates" in text
    # pfc: model metrics with intervals, paper figures, timing
    assert "0.181 [0.161, 0.201]" in text and "0.771 [0.731, 0.811]" in text
    for paper in ("0.316", "0.501", "0.273", "0.704", "0.753", "≈ 0.220"):
        assert paper in text, paper
    assert "0.0042" in text and "738×" in text
    # latency percentiles
    assert re.search(r"<th>p50</th><th>p90</th><th>p99</th>", text)
    assert "not in this run" not in text


def test_robustness_from_scene_path_metrics(tmp_path):
    """Replica metrics kept under path "scene" (condition != clean) are read too."""
    _make_run(tmp_path / "store", "r2", scenes=True, replica_path="scene")
    text = build_report(tmp_path / "store").read_text()
    sec = re.search(r'<section id="robustness">(.*?)</section>', text, flags=re.S).group(1)
    assert 'data-figure="robustness"' in sec and "0.590 [0.550, 0.630]" in sec
    assert "all clean out-of-fold candidates" in sec


def test_report_of_an_explicit_run_to_an_explicit_path(full, tmp_path):
    store = full[0]
    out = build_report(store.root, "20240501T100000-1-abcd", out=tmp_path / "r" / "x.html")
    assert out == (tmp_path / "r" / "x.html").resolve() and out.read_text().startswith("<!DOCTYPE html>")


# --- a mesh-only run ----------------------------------------------------------------------------------

def test_mesh_only_run_reports_without_scene_section(tmp_path):
    root = tmp_path / "store"
    _make_run(root, "20240502T090000-2-beef", scenes=False)
    path = build_report(root)
    text = path.read_text()
    _assert_offline(text)
    assert _figures(text) == ["pfc_residuals"]
    scene = re.search(r'<section id="scene">(.*?)</section>', text, flags=re.S).group(1)
    assert "not in this run" in scene and "<img" not in scene
    for sec in ("latency", "robustness"):
        assert "not in this run" in re.search(rf'<section id="{sec}">(.*?)</section>', text, flags=re.S).group(1)
    assert "0.181 [0.161, 0.201]" in text
    assert 'class="section-error"' not in text
    dom, console = render_in_chromium(path)
    assert console == [], console
    assert _rendered(dom) == (1, 1)


# --- errors -------------------------------------------------------------------------------------------

def test_unknown_run_id_is_a_clear_error(full):
    store = full[0]
    with pytest.raises(ReportError, match=r"unknown run 'nope'.*available runs: 20240501T100000-1-abcd"):
        build_report(store.root, "nope")
    assert issubclass(ReportError, ValueError)


def test_no_committed_run_is_a_clear_error(tmp_path):
    store = Store(tmp_path / "empty")
    store.write_manifest("r1", {"run_id": "r1", "outputs": {}, "committed": False})
    with pytest.raises(ReportError, match=r"no run has committed .*current\.json.*available runs: r1"):
        build_report(store.root)
    # the uncommitted run can still be reported by id: every section says it has no data
    text = build_report(store.root, "r1").read_text()
    assert text.count("not in this run") >= 4 and "<img" not in text
    assert json.loads((store.root / "runs" / "r1" / "manifest.json").read_text())["run_id"] == "r1"


def test_degenerate_scene_run_still_renders(tmp_path):
    """One model, one class, nothing accepted, undefined metrics: no section fails."""
    store = Store(tmp_path / "store")
    n = 30
    preds = {"candidate_id": list(range(n)), "frame_id": [f"s{i // 10}" for i in range(n)], "fold": [0] * n,
             "model": ["forest"] * n, "label": [False] * n, "score": list(np.linspace(0, 0.5, n)),
             "clearance_m": [None] * n, "reach_margin_m": [0.1] * n}
    acc = {"model": ["forest"], "threshold": [0.72], "n": [n], "n_accepted": [0], "n_true_accepted": [0],
           "coverage": [0.0], "coverage_low": [0.0], "coverage_high": [0.11], "accepted_precision": [float("nan")],
           "precision_low": [float("nan")], "precision_high": [float("nan")]}
    met = {"path": ["scene"], "model": ["forest"], "condition": ["clean"], "metric": ["roc_auc"],
           "value": [float("nan")], "ci_low": [float("nan")], "ci_high": [float("nan")], "n_rows": [n],
           "n_clusters": [3], "n_resamples": [1000]}
    outputs = {"scene_predictions": _commit(store, schemas.SCENE_PREDICTIONS, preds),
               "acceptance": _commit(store, schemas.ACCEPTANCE, acc), "metrics": _commit(store, schemas.METRICS, met)}
    store.write_manifest("r", {"run_id": "r", "outputs": outputs, "committed": True, "stages": {},
                               "latency": {"scene_seconds": {"s0": {"features_s": 0.01, "forest_s": 0.001}}}})
    store.write_current({"format": 1, "committed_by": "r", "datasets": outputs})
    text = build_report(store.root).read_text()
    assert 'class="section-error"' not in text
    names = _figures(text)
    assert sorted(names) == ["coverage", "latency_ecdf", "pr", "reliability", "roc"]
    assert "one class only are left out: forest" in text
    dom, console = render_in_chromium(store.root / "runs" / "r" / "report.html")
    assert console == [] and _rendered(dom) == (5, 5)


def test_missing_chromium_fails_and_names_the_installer(monkeypatch):
    import tests.browser as browser

    monkeypatch.setattr(browser, "CHROMIUM", "/nonexistent/chromium")
    monkeypatch.setenv("PATH", "/nonexistent")
    with pytest.raises(AssertionError, match=r"\.ci/run installs it"):
        browser.render_in_chromium("x.html")
