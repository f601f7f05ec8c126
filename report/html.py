"""``graspforge report``: one self-contained HTML page per run, with figures.

:func:`build_report` reads a run's manifest (``runs/<run_id>/manifest.json``) and the dataset
versions that run wrote (its ``"outputs"``), and writes one HTML file that needs no network: the
figures are matplotlib PNGs (Agg renderer, 100 dpi) embedded as ``data:`` URIs, the CSS is inline,
there are no external scripts or fonts, and a Content-Security-Policy meta tag forbids any
fetch, so an external reference would fail visibly instead of leaking a request.

Sections (each only when the run has its data; otherwise the page says "not in this run"):

1. Run summary: id, catalog, seed, package versions, per-stage units/cached/computed/quarantined
   and median unit time, datasets written, quarantine.
   Then, when the run wrote ``objects``, "Objects and their grasps" (report/mesh_figures.py: each
   object ray-cast with a sample of its grasps coloured by PFC, and the objects short of grasps).
2. Frames (``frame_diagnostics``, ``frames``, ``candidates``, ``candidate_labels``; only when the run
   has frames or frame diagnostics, and the later sections are numbered on): "look before you
   read". The frames per source (count, flagged, median candidates) and every flagged frame with
   its reason (at most 50, then the ``graspforge query`` that lists them all); then a gallery: per
   chosen frame (:func:`select_gallery_frames`: all up to 8, else a sample per source and the 4
   worst) the colour image with the support-surface inliers tinted, the workspace outline and
   every candidate as a segment along its closing axis, as long as its jaw opening in pixels
   (``opening * fx / z``), coloured by score or, on rendered scenes with ``candidate_labels``,
   by feasibility. Images are strided to at most 640 columns and saved as 256-colour PNGs
   (about 50–120 kB each).
3. Scene classifier (``scene_predictions``, ``metrics`` path ``"scene"``, ``comparisons``,
   ``acceptance``): metric table with 95 % cluster-bootstrap intervals, ROC and PR curves of all
   models, reliability diagram (``forest_uncalibrated`` vs ``forest``, 10 equal-width bins as in
   :func:`graspforge.stages.models.statistics.ece`), coverage and accepted precision against the
   acceptance threshold with the acceptance table's Wilson intervals, paired comparisons.
4. Latency per scene: ECDF of ``features_s + forest_s`` from ``manifest["latency"]["scene_seconds"]``
   with p50/p90/p99.
5. Robustness per perturbation condition: ``metrics`` rows of the calibrated forest
   (``params.evaluation.replica_model``, default ``"forest"``) with ``condition != "clean"``, from
   path ``"scene_replicas"`` (what stages/models/evaluation.py writes) or else path ``"scene"``; the clean
   row is shown beside them as the reference.
6. Patch-pair regression (``pfc_predictions``, ``metrics`` path ``"pfc"``): MAE and weighted AUC
   per model next to the figures of papers/003, residuals of the forest, prediction timing.
7. Feature screening (``feature_selection``, ``subset_curve``): pool contraction, J(k), CPI.
8. Physical check of grasps (``grasp_sim``, report/physics.py; only when the physics check ran,
   METHODS A6): PFC against simulated success, its AUC with an interval, failure modes by object.

Documented choices
------------------
- The coverage curve is recomputed from the out-of-fold ``scene_predictions``. A row is accepted
  when ``score >= τ``; when the run's ``acceptance`` table counts agree better with the gated rule
  of METHODS D (also ``clearance_m >= τ_c`` and ``reach_margin_m >= τ_r``, with τ_c, τ_r from the
  run's params, defaults 8 mm and 0) the gate is applied too. The caption says which.
- Large runs: scatter plots show at most 20 000 deterministic random rows, and curves at most
  2 000 points; histograms, ECDFs and tables use every row.
- A section whose data cannot be read shows the error in place (class ``section-error``) rather
  than failing the whole report.
"""
from __future__ import annotations

import base64
import datetime as _dt
import html
import io
import json
import math
from pathlib import Path
from typing import Any, Callable

import numpy as np

from graspforge.pipeline.store import Store, atomic_write_bytes

__all__ = ["build_report", "ReportError", "PAPER_PFC", "select_gallery_frames", "candidate_segments"]

# papers/003 (Dex-Net 1.0) figures of the patch-pair regression, for context (METHODS A5)
PAPER_PFC = {
    "median": {"mae": 0.316, "weighted_auc": 0.501},
    "antipodality_line": {"mae": 0.273, "weighted_auc": 0.704},
    "forest": {"mae": 0.22, "weighted_auc": 0.753},
}
PAPER_PREDICT_MS = 0.21

_SCENE_METRICS = ("accuracy", "precision", "recall", "f1", "roc_auc", "ece_width", "ece_freq", "brier")
_ROBUST_METRICS = ("accuracy", "f1", "roc_auc")
_PFC_METRICS = ("mae", "weighted_auc")
_METRIC_LABEL = {"accuracy": "accuracy", "precision": "precision", "recall": "recall", "f1": "F1",
                 "roc_auc": "ROC-AUC", "ece_width": "ECE (equal width)", "ece_freq": "ECE (equal freq.)",
                 "brier": "Brier", "mae": "MAE", "weighted_auc": "weighted AUC"}
_MODEL_ORDER = ("forest", "forest_uncalibrated", "sklearn_rf", "xgboost", "logistic", "svm_rbf",
                "median", "antipodality_line")
_THRESHOLDS = (0.60, 0.72, 0.82)
_STAGE_ORDER = ("objects", "grasps", "robustness", "patches", "patch_pairs", "pfc_forest", "poses", "frames",
                "candidates", "descriptors", "replicas", "candidate_labels", "screening", "forest",
                "evaluation")
_MAX_SCATTER = 20_000
_MAX_CURVE = 2_000
_DPI = 100

_CSP = ("default-src 'none'; img-src data:; style-src 'unsafe-inline'; script-src 'unsafe-inline'; "
        "base-uri 'none'; form-action 'none'")

_CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",Roboto,Helvetica,Arial,sans-serif;margin:0 auto;
max-width:1100px;padding:1.2em 1.6em 3em;color:#1d1d1f;line-height:1.45;font-size:15px}
h1{font-size:1.55em;margin-bottom:.2em}h2{font-size:1.25em;margin-top:2em;border-bottom:1px solid #ccc;
padding-bottom:.2em}h3{font-size:1.05em;margin-top:1.4em}
table{border-collapse:collapse;margin:.6em 0 1em;font-size:.86em}.scroll{overflow-x:auto;max-width:100%}
table.kv th{font-weight:600;white-space:nowrap}
th,td{border:1px solid #d6d6d6;padding:.25em .55em;text-align:left;vertical-align:top}
th{background:#f2f2f4}td.num{text-align:right;font-variant-numeric:tabular-nums;white-space:nowrap}
tr.sig td{background:#fff7e0}figure{margin:1em 1.2em 1em 0;display:inline-block;vertical-align:top;max-width:100%}
figure img{max-width:100%;height:auto;border:1px solid #e4e4e4}figcaption{font-size:.85em;color:#555}
.absent{color:#777;font-style:italic}.section-error{color:#a00000;font-weight:600}
.note{font-size:.86em;color:#555}nav a{margin-right:1em}code{font-size:.92em}
details{margin:.4em 0 1em}
"""

# Counts the figures the browser actually decoded (complete and with a width), so a headless
# browser (tests/browser.py) can check that every embedded PNG rendered.
_SCRIPT = """
window.addEventListener("load", function () {
  var imgs = document.images, ok = 0;
  for (var i = 0; i < imgs.length; i++) {
    if (imgs[i].complete && imgs[i].naturalWidth > 0) { ok++; }
  }
  document.body.dataset.figuresLoaded = String(ok);
  document.body.dataset.figuresTotal = String(imgs.length);
});
"""


class ReportError(ValueError):
    """The report cannot be built (unknown run, no committed run, unreadable manifest)."""


# --- small formatting helpers ---------------------------------------------------------------

def _e(x: Any) -> str:
    return html.escape(str(x), quote=True)


def _isnum(x: Any) -> bool:
    try:
        return x is not None and math.isfinite(float(x))
    except (TypeError, ValueError):
        return False


def _f(x: Any, nd: int = 3) -> str:
    return f"{float(x):.{nd}f}" if _isnum(x) else "–"


def _ci(value: Any, lo: Any, hi: Any, nd: int = 3) -> str:
    """``"value [lo, hi]"``; the interval is left out when it is undefined."""
    if not _isnum(value):
        return "–"
    if _isnum(lo) and _isnum(hi):
        return f"{float(value):.{nd}f} [{float(lo):.{nd}f}, {float(hi):.{nd}f}]"
    return f"{float(value):.{nd}f}"


def _p(x: Any) -> str:
    if not _isnum(x):
        return "–"
    x = float(x)
    return f"{x:.2e}" if x < 1e-3 else f"{x:.3f}"


def _table(header: list[str], rows: list[list[Any]], num_cols: set[int] | None = None,
           row_class: list[str] | None = None) -> str:
    """An HTML table; cells are escaped; ``num_cols`` are right-aligned."""
    num_cols = num_cols or set()
    out = ['<div class="scroll"><table><thead><tr>' + "".join(f"<th>{_e(h)}</th>" for h in header)
           + "</tr></thead><tbody>"]
    for i, r in enumerate(rows):
        cls = f' class="{_e(row_class[i])}"' if row_class and row_class[i] else ""
        out.append(f"<tr{cls}>" + "".join(
            f'<td class="num">{_e(c)}</td>' if j in num_cols else f"<td>{_e(c)}</td>"
            for j, c in enumerate(r)) + "</tr>")
    out.append("</tbody></table></div>")
    return "".join(out)


def _kv_table(items: list[tuple[str, Any]]) -> str:
    return ('<table class="kv"><tbody>' + "".join(f"<tr><th>{_e(k)}</th><td>{_e(v)}</td></tr>" for k, v in items)
            + "</tbody></table>")


def _absent(what: str) -> str:
    return f'<p class="absent">{_e(what)}: not in this run.</p>'


def _model_key(m: str) -> tuple[int, str]:
    return (_MODEL_ORDER.index(m) if m in _MODEL_ORDER else len(_MODEL_ORDER), m)


def _color(model: str) -> str:
    palette = {"forest": "#1f77b4", "forest_uncalibrated": "#9ecae1", "sklearn_rf": "#2ca02c",
               "xgboost": "#d62728", "logistic": "#9467bd", "svm_rbf": "#8c564b",
               "median": "#7f7f7f", "antipodality_line": "#ff7f0e"}
    if model in palette:
        return palette[model]
    extra = ("#e377c2", "#bcbd22", "#17becf", "#393b79", "#637939", "#8c6d31")
    return extra[sum(map(ord, model)) % len(extra)]


# --- figures --------------------------------------------------------------------------------

def _new_figure(w: float, h: float):
    """A matplotlib Figure on the Agg canvas, outside pyplot (no global backend state)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w, h), dpi=_DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _img(fig, name: str, alt: str, caption: str, palette: bool = False) -> str:
    """The figure as an embedded PNG. ``palette``: 256 colours (photographs: a third of the bytes)."""
    buf = io.BytesIO()
    if palette:
        fig.canvas.draw()
        _palette_png(np.asarray(fig.canvas.buffer_rgba())[..., :3], buf)
    else:
        fig.savefig(buf, format="png", dpi=_DPI, metadata={"Software": None})
    data = base64.b64encode(buf.getvalue()).decode("ascii")
    width = int(round(fig.get_figwidth() * _DPI))
    return (f'<figure style="width:{width}px"><img width="{width}" src="data:image/png;base64,{data}" '
            f'alt="{_e(alt)}" data-figure="{_e(name)}">'
            f"<figcaption>{caption}</figcaption></figure>")


_PALETTE_MAX_BYTES = 150_000


def _palette_png(rgb: np.ndarray, buf, reserved: int = 72, max_bytes: int = _PALETTE_MAX_BYTES) -> None:
    """``rgb`` as a palette PNG of at most 256 colours: ``256 - reserved`` fitted to the image
    (median cut) and ``reserved`` fixed ones (viridis, black, white, the feasibility colours, grey
    levels), so that a colour bar or a thin line keeps its colours while a photograph takes the
    rest. Above ``max_bytes`` the fitted part is halved (184, 92, 46 colours) until it fits."""
    from matplotlib import colormaps
    from PIL import Image
    from scipy.spatial import cKDTree

    img = Image.fromarray(np.ascontiguousarray(rgb, dtype=np.uint8))
    fixed = [(0, 0, 0), (255, 255, 255), (44, 160, 44), (214, 39, 40), (189, 189, 189), (160, 0, 0),
             (255, 102, 219)]  # black, white, feasible, infeasible, unlabelled, flagged, support swatch
    fixed += [tuple(int(255 * g) for g in (t, t, t)) for t in np.linspace(0.1, 0.9, 9)]
    vir = colormaps["viridis"](np.linspace(0.0, 1.0, reserved - len(fixed)))[:, :3]
    fixed += [tuple(int(round(255 * c)) for c in col) for col in vir]
    # every distinct pixel colour once: its nearest palette colour is found exactly (PIL's own
    # mapping onto a given palette works at reduced precision and turns white off-white)
    flat = rgb.reshape(-1, 3).astype(np.int32)
    key = (flat[:, 0] << 16) | (flat[:, 1] << 8) | flat[:, 2]
    uniq, inverse = np.unique(key, return_inverse=True)
    ucol = np.stack([(uniq >> 16) & 255, (uniq >> 8) & 255, uniq & 255], axis=1).astype(np.float64)
    n_fit = 256 - reserved
    while True:
        fitted = img.quantize(n_fit, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE)
        pal = [tuple(fitted.getpalette()[3 * i:3 * i + 3]) for i in range(n_fit)] + fixed[:reserved]
        _, nearest = cKDTree(np.asarray(pal, dtype=np.float64)).query(ucol)
        out = Image.fromarray(nearest.astype(np.uint8)[inverse.reshape(-1)].reshape(rgb.shape[:2]), mode="P")
        out.putpalette([c for col in pal for c in col])
        data = io.BytesIO()
        out.save(data, format="PNG", optimize=True)
        if data.tell() <= max_bytes or n_fit <= 46:
            buf.write(data.getvalue())
            return
        n_fit //= 2


def _thin(x: np.ndarray, y: np.ndarray, n: int = _MAX_CURVE) -> tuple[np.ndarray, np.ndarray]:
    """At most ``n`` points of a curve, keeping both ends."""
    if x.size <= n:
        return x, y
    idx = np.unique(np.linspace(0, x.size - 1, n).round().astype(np.int64))
    return x[idx], y[idx]


def _subsample(n: int, k: int = _MAX_SCATTER) -> np.ndarray:
    if n <= k:
        return np.arange(n)
    return np.sort(np.random.default_rng(0).choice(n, size=k, replace=False))


# --- reading the run ------------------------------------------------------------------------

class _Run:
    """A run's manifest and lazily read output datasets (pandas frames)."""

    def __init__(self, store: Store, run_id: str, manifest: dict[str, Any]):
        self.store, self.run_id, self.manifest = store, run_id, manifest
        self.outputs: dict[str, Any] = manifest.get("outputs") or {}
        self._cache: dict[str, Any] = {}

    def has(self, name: str) -> bool:
        return name in self.outputs

    def table(self, name: str):
        """The dataset as a pandas DataFrame, or None when the run did not write it."""
        if name not in self.outputs:
            return None
        if name not in self._cache:
            info = self.outputs[name]
            data = self.store.read_dataset(name, info)
            if isinstance(data, dict):  # array datasets: the row index only
                data = data["index"]
            self._cache[name] = data.to_pandas()
        return self._cache[name]

    def rows(self, name: str, filters: Any = None, columns: list[str] | None = None):
        """Some rows of a table dataset (pyarrow filters), not cached; None when not written."""
        if name not in self.outputs:
            return None
        return self.store.read_dataset(name, self.outputs[name], filters=filters, columns=columns).to_pandas()

    def arrays(self, name: str):
        """The Zarr group of an array dataset (opened once, read lazily)."""
        key = f"{name}:arrays"
        if key not in self._cache:
            self._cache[key] = self.store.read_dataset(name, self.outputs[name])["arrays"]
        return self._cache[key]

    def metrics(self, path: str):
        m = self.table("metrics")
        if m is None or m.empty:
            return None
        m = m[m["path"] == path]
        return None if m.empty else m

    def param(self, default: Any, *where: tuple[str, str]) -> Any:
        """The first ``params[stage][key]`` of ``where`` in the manifest, else ``default``."""
        params = self.manifest.get("params") or {}
        for stage, key in where:
            if isinstance(params.get(stage), dict) and key in params[stage]:
                return params[stage][key]
        return default


def _resolve_run(store: Store, run_id: str | None) -> str:
    runs = store.runs()
    listing = ", ".join(runs) if runs else "none"
    if run_id is None:
        run_id = store.current().get("committed_by")
        if not run_id:
            raise ReportError(f"no run has committed {store.url('current.json')}; pass a run id "
                              f"(available runs: {listing})")
    if run_id not in runs:
        raise ReportError(f"unknown run {run_id!r} in the store {store.root}; available runs: {listing}")
    return run_id


def _section(anchor: str, title: str, body: Callable[[], str]) -> str:
    try:
        content = body()
    except Exception as exc:  # one broken section never hides the rest of the report
        content = (f'<p class="section-error">This section could not be rendered: '
                   f"{_e(type(exc).__name__)}: {_e(exc)}</p>")
    return f'<section id="{_e(anchor)}"><h2>{_e(title)}</h2>{content}</section>'


# --- 1. run summary ---------------------------------------------------------------------------

def _summary(run: _Run) -> str:
    m = run.manifest
    cur = run.store.current()
    is_current = cur.get("committed_by") == run.run_id
    committed = m.get("committed")
    state = ("committed; current.json points to this run" if is_current else
             "committed; a later run has committed since" if committed else
             "not committed (nothing new, or --strict with quarantined entries)")
    timings = m.get("timings") or {}
    cluster = m.get("cluster") or {}
    info = [
        ("run id", run.run_id),
        ("state", state),
        ("started", m.get("started", "–")), ("finished", m.get("finished", "–")),
        ("catalog", m.get("catalog", "–")), ("store", m.get("store", str(run.store.root))),
        ("seed", m.get("seed", "–")),
        ("only", " ".join(m["only"]) if m.get("only") else "all stages"),
        ("wall time", f"{float(timings['total_s']):.1f} s" if _isnum(timings.get("total_s")) else "–"),
        ("cluster", ", ".join(f"{k} {v}" for k, v in cluster.items() if k in ("mode", "workers")) or "–"),
    ]
    out = [_kv_table(info)]
    versions = m.get("versions") or {}
    if versions:
        out.append("<h3>Package versions</h3>")
        out.append(_table(["package", "version"], [[k, v] for k, v in versions.items()]))
    stages = m.get("stages") or {}
    out.append("<h3>Stages</h3>")
    if stages:
        order = {n: i for i, n in enumerate(_STAGE_ORDER)}
        stages = dict(sorted(stages.items(), key=lambda kv: (order.get(kv[0], len(order)), kv[0])))
        rows = [[name, s.get("version", "–"), s.get("units", "–"), s.get("cached", "–"),
                 s.get("computed", "–"), s.get("quarantined", "–"),
                 _f(s.get("unit_seconds_median"), 4)] for name, s in stages.items()]
        out.append(_table(["stage", "version", "units", "cached", "computed", "quarantined",
                           "median unit time (s)"], rows, num_cols={2, 3, 4, 5, 6}))
    else:
        out.append(_absent("stage statistics"))
    ds = m.get("dataset_stages") or {}
    if ds:
        out.append("<h3>Dataset stages</h3>")
        rows = [[name, s.get("version", "–"),
                 s.get("status", "–") + (" (cached)" if s.get("cached") else ""),
                 _f(s.get("seconds"), 2), s.get("reason", "") or ""] for name, s in ds.items()]
        out.append(_table(["stage", "version", "status", "seconds", "reason"], rows, num_cols={3}))
    if run.outputs:
        out.append("<h3>Datasets written</h3>")
        rows = [[name, i.get("version", "–"), i.get("format", "–"), i.get("rows", "–"), i.get("path", "–")]
                for name, i in sorted(run.outputs.items())]
        out.append(_table(["dataset", "version", "format", "rows", "path"], rows, num_cols={3}))
    q = m.get("quarantine") or []
    out.append(f"<h3>Quarantine</h3><p>{len(q)} quarantined entr{'y' if len(q) == 1 else 'ies'}.</p>")
    if q:
        rows = [[r.get("entry", "–"), r.get("stage", "–"), r.get("reason", "–")] for r in q[:25]]
        out.append(_table(["entry", "stage", "reason"], rows))
        if len(q) > 25:
            out.append(f'<p class="note">… {len(q) - 25} more in the run\'s <code>quarantine</code> dataset.</p>')
    return "".join(out)


# --- frames: diagnostics and a gallery ("look before you read") ---------------------------------

_GALLERY_ALL = 8  # every frame is shown up to this many
_GALLERY_PER_SOURCE = 2
_GALLERY_SAMPLE = 6
_GALLERY_WORST = 4
_FLAGGED_SHOWN = 50
_GALLERY_WIDTH_IN = 5.0  # 500 px at 100 dpi
_GALLERY_MAX_COLS = 640  # images are strided down to at most this many columns before plotting
_SUPPORT_RGBA = (1.0, 0.0, 0.85, 0.30)  # magenta: rare in tabletop scenes
_WORKSPACE_COLOR = "white"
_FEASIBLE, _INFEASIBLE, _UNLABELLED = "#2ca02c", "#d62728", "#bdbdbd"
_FLAGGED_QUERY = "SELECT frame_id, candidates, reason FROM frame_diagnostics WHERE flagged"


def _missing(x: Any) -> bool:
    import pandas as pd

    try:
        return x is None or bool(pd.isna(x))
    except (TypeError, ValueError):  # arrays and lists are values, not missing
        return False


def _truthy(x: Any) -> bool:
    return not _missing(x) and bool(x)


def select_gallery_frames(frames, diagnostics=None, *, all_up_to: int = _GALLERY_ALL,
                          per_source: int = _GALLERY_PER_SOURCE, sample: int = _GALLERY_SAMPLE,
                          worst: int = _GALLERY_WORST) -> list[tuple[str, str]]:
    """The frames the report's gallery draws, each with why: ``[(frame_id, label), ...]``.

    Parameters
    ----------
    frames : pandas.DataFrame
        The ``frames`` index: columns ``frame_id`` and ``source``.
    diagnostics : pandas.DataFrame, optional
        ``frame_diagnostics`` rows (``frame_id``, ``flagged``, ``candidates``,
        ``passing_lines``); without them there are no "worst" frames.
    all_up_to, per_source, sample, worst : int
        Every frame (label ``"all"``, in frame_id order) when there are at most ``all_up_to``.
        Otherwise the ``worst`` worst frames by the diagnostics (label ``"worst"``: flagged
        first, then fewest candidates, then fewest passing lines, then frame_id), and a
        deterministic sample of the others (label ``"sample"``): the first ``per_source``
        frames of every source in frame_id order, taken in turn across the sources (every
        source's first frame before any second one) until there are ``sample``; the sample
        comes first, in (source, frame_id) order, then the worst frames, worst first.

    Returns
    -------
    list of (str, str)
        No frame twice; the same inputs always give the same list.
    """
    source: dict[str, str] = {}
    srcs = frames["source"] if "source" in frames else [""] * len(frames)
    for f, s in zip(frames["frame_id"], srcs):
        source.setdefault(str(f), "" if _missing(s) else str(s))
    if len(source) <= all_up_to:
        return [(f, "all") for f in sorted(source)]
    picked_worst: list[str] = []
    if diagnostics is not None and len(diagnostics) and worst > 0:
        keys: dict[str, tuple] = {}
        for r in diagnostics.to_dict("records"):
            f = str(r.get("frame_id"))
            if f in source and f not in keys:
                keys[f] = (0 if _truthy(r.get("flagged")) else 1,
                           float(r["candidates"]) if _isnum(r.get("candidates")) else math.inf,
                           float(r["passing_lines"]) if _isnum(r.get("passing_lines")) else math.inf, f)
        picked_worst = [k[-1] for k in sorted(keys.values())[:worst]]
    by_source: dict[str, list[str]] = {}
    for f in sorted(set(source) - set(picked_worst)):
        by_source.setdefault(source[f], []).append(f)
    picked: list[str] = []
    for rank in range(per_source):
        for s in sorted(by_source):
            if rank < len(by_source[s]) and len(picked) < sample:
                picked.append(by_source[s][rank])
    picked.sort(key=lambda f: (source[f], f))
    return [(f, "sample") for f in picked] + [(f, "worst") for f in picked_worst]


def candidate_segments(u, v, angle, opening, depth, fx) -> np.ndarray:
    """Image segments of grasp candidates, ``(n, 2, 2)``: ``[[x0, y0], [x1, y1]]`` per candidate.

    Centred on the pixel ``(u, v)``, along the closing axis ``(cos angle, sin angle)`` (pixel
    coordinates: x right, y down), as long as the jaw opening projected at the centre's depth:
    ``opening * fx / depth`` pixels. Where that length is undefined (no depth, no ``fx``) the
    segment has length 0 (the centre dot alone).
    """
    u, v, angle = (np.asarray(a, dtype=np.float64) for a in (u, v, angle))
    with np.errstate(invalid="ignore", divide="ignore"):
        half = 0.5 * np.asarray(opening, dtype=np.float64) * float(fx) / np.asarray(depth, dtype=np.float64)
    half = np.where(np.isfinite(half) & (half > 0), half, 0.0)
    dx, dy = half * np.cos(angle), half * np.sin(angle)
    return np.stack([np.stack([u - dx, v - dy], axis=-1), np.stack([u + dx, v + dy], axis=-1)], axis=-2)


def _median_text(values: list[float]) -> str:
    return f"{float(np.median(values)):g}" if values else "–"


def _diagnostics_tables(run: _Run, diag) -> str:
    recs = diag.to_dict("records")
    if not recs:
        return '<p class="absent">frame_diagnostics has no rows.</p>'
    by: dict[str, list[dict]] = {}
    for r in recs:
        by.setdefault("–" if _missing(r.get("source")) else str(r["source"]), []).append(r)

    def row(name: str, rs: list[dict]) -> list[Any]:
        kinds = sorted({str(r["kind"]) for r in rs if not _missing(r.get("kind"))})
        cands = [float(r["candidates"]) for r in rs if _isnum(r.get("candidates"))]
        return [name, ", ".join(kinds) or "–", len(rs), sum(_truthy(r.get("flagged")) for r in rs),
                _median_text(cands)]

    rows = [row(s, by[s]) for s in sorted(by)]
    if len(by) > 1:
        rows.append(row("all sources", recs))
    flagged = sorted((r for r in recs if _truthy(r.get("flagged"))), key=lambda r: str(r.get("frame_id")))
    mins = sorted({int(r["min_candidates"]) for r in recs if _isnum(r.get("min_candidates"))})
    rule = f"fewer than {' / '.join(map(str, mins))} candidates" if mins else "fewer than min_candidates"
    out = ['<div id="frames-by-source">',
           _table(["source", "kind", "frames", "flagged", "median candidates"], rows, num_cols={2, 3, 4}),
           "</div>", f"<h4>Flagged frames: {len(flagged)} of {len(recs)} ({_e(rule)})</h4>"]
    if not flagged:
        out.append("<p>No frame is flagged.</p>")
        return "".join(out)
    shown = [[r.get("frame_id"), int(r["candidates"]) if _isnum(r.get("candidates")) else "–",
              "–" if _missing(r.get("reason")) else r["reason"]] for r in flagged[:_FLAGGED_SHOWN]]
    out += ['<div id="flagged-frames">', _table(["frame", "candidates", "reason"], shown, num_cols={1}),
            "</div>"]
    if len(flagged) > _FLAGGED_SHOWN:
        store = run.manifest.get("store", str(run.store.root))
        out.append(f'<p class="note">… {len(flagged) - _FLAGGED_SHOWN} more: <code>graspforge query '
                   f'--store {_e(store)} "{_e(_FLAGGED_QUERY)}"</code></p>')
    return "".join(out)


def _frames(run: _Run) -> str:
    diag = run.table("frame_diagnostics")
    out = ["<h3>Diagnostics</h3>",
           _absent("Frame diagnostics (frame_diagnostics)") if diag is None else _diagnostics_tables(run, diag),
           "<h3>Gallery</h3>"]
    index = run.table("frames")
    if index is None:
        out.append(_absent("Frame images (frames)"))
        return "".join(out)
    if index.empty:
        out.append('<p class="absent">The frames dataset has no rows.</p>')
        return "".join(out)
    chosen = select_gallery_frames(index, diag)
    n = int(index["frame_id"].nunique())
    if chosen and chosen[0][1] == "all":
        out.append(f"<p>All {n} frame{'s' if n != 1 else ''}.</p>")
    else:
        ns = sum(lab == "sample" for _, lab in chosen)
        nw = len(chosen) - ns
        out.append(f"<p>{len(chosen)} of {n} frames: a sample of {ns} (the first {_GALLERY_PER_SOURCE} of "
                   f"each source in frame_id order, taken in turn across sources, at most {_GALLERY_SAMPLE})"
                   + (f" and the {nw} worst by the diagnostics (flagged first, then fewest candidates, then "
                      "fewest passing lines)" if nw else " (no frame_diagnostics: no worst frames)") + ".</p>")
    out.append(_gallery(run, index, diag, chosen))
    return "".join(out)


def _gallery(run: _Run, index, diag, chosen: list[tuple[str, str]]) -> str:
    ids = [f for f, _ in chosen]
    meta = {str(r["frame_id"]): r for r in index[index["frame_id"].isin(ids)].to_dict("records")}
    dmeta = ({} if diag is None else
             {str(r["frame_id"]): r for r in diag[diag["frame_id"].isin(ids)].to_dict("records")})
    cands = run.rows("candidates", [("frame_id", "in", ids)])
    rendered = sorted(f for f, r in meta.items() if r.get("kind") == "rendered")
    feasible: dict[int, bool] | None = None
    if rendered and run.has("candidate_labels"):
        lab = run.rows("candidate_labels", [("frame_id", "in", rendered)], ["candidate_id", "feasible"])
        feasible = {int(c): _truthy(v) for c, v in zip(lab["candidate_id"], lab["feasible"]) if not _missing(v)}
    score_range = None
    if cands is not None and "score" in cands and len(cands):
        s = cands["score"].to_numpy(dtype=np.float64, na_value=np.nan)
        s = s[np.isfinite(s)]
        if s.size:
            lo, hi = float(s.min()), float(s.max())
            score_range = (lo, hi) if hi > lo else (lo - 0.5e-3, hi + 0.5e-3)
    arrays = run.arrays("frames")
    figs = []
    for fid, label in chosen:
        fc = None if cands is None else cands[cands["frame_id"] == fid]
        try:
            figs.append(_frame_figure(fid, label, meta.get(fid, {}), arrays[fid], fc, feasible,
                                      dmeta.get(fid), score_range))
        except Exception as exc:  # one unreadable frame never hides the others
            figs.append(f'<p class="section-error">Frame {_e(fid)} could not be drawn: '
                        f"{_e(type(exc).__name__)}: {_e(exc)}</p>")
    note = ("" if cands is not None else
            '<p class="absent">Candidates (candidates): not in this run; the frames are drawn without them.</p>')
    return note + '<div class="gallery">' + "".join(figs) + "</div>"


def _frame_figure(fid: str, label: str, meta: dict, arrays, cands, feasible: dict[int, bool] | None,
                  diag: dict | None, score_range: tuple[float, float] | None) -> str:
    import textwrap

    from matplotlib import colormaps, patheffects
    from matplotlib.collections import LineCollection
    from matplotlib.colors import Normalize
    from matplotlib.cm import ScalarMappable
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    names = set(arrays.keys())
    if "color" in names:
        full = np.asarray(arrays["color"][...])
    elif "depth" in names:
        full = np.asarray(arrays["depth"][...], dtype=np.float32)
    else:
        raise ValueError("the frame has neither a colour nor a depth image")
    H, W = full.shape[:2]
    step = max(1, math.ceil(W / _GALLERY_MAX_COLS))
    img = full[::step, ::step]
    h, w = img.shape[:2]
    extent = (-0.5, w * step - 0.5, h * step - 0.5, -0.5)

    n = 0 if cands is None else len(cands)
    flagged = diag is not None and _truthy(diag.get("flagged"))
    title = f"{fid} · {n} candidate{'s' if n != 1 else ''}"
    if flagged:
        reason = "" if _missing(diag.get("reason")) else str(diag["reason"])
        title += "\n" + textwrap.fill(f"flagged: {reason}" if reason else "flagged", 80)
    scored = n > 0 and not (meta.get("kind") == "rendered" and feasible is not None)
    # image, title lines, the colour bar (score only) and the legend row
    fig = _new_figure(_GALLERY_WIDTH_IN, _GALLERY_WIDTH_IN * h / w + 0.2 + 0.17 * (title.count("\n") + 1)
                      + (0.55 if scored else 0.0) + 0.3)
    ax = fig.add_subplot()
    if img.ndim == 3:
        ax.imshow(img, extent=extent, interpolation="antialiased")
    else:  # depth only: grey levels, near = light
        ax.imshow(np.where(np.isfinite(img), img, np.nan), extent=extent, cmap="gray_r",
                  interpolation="antialiased")
    halo = [patheffects.withStroke(linewidth=3.2, foreground="black")]
    handles: list[Any] = []
    if "support" in names:
        sup = np.asarray(arrays["support"][...])[::step, ::step] > 0
        if sup.any():
            tint = np.zeros(sup.shape + (4,), dtype=np.float32)
            tint[sup] = _SUPPORT_RGBA
            ax.imshow(tint, extent=extent, interpolation="nearest")
            handles.append(Patch(facecolor=_SUPPORT_RGBA[:3], alpha=0.6, edgecolor="none",
                                 label="support inliers"))
    if "workspace" in names:
        ws = (np.asarray(arrays["workspace"][...])[::step, ::step] > 0).astype(np.float32)
        if ws.min() < 0.5 < ws.max():
            xs = np.arange(ws.shape[1]) * step + (step - 1) / 2
            ys = np.arange(ws.shape[0]) * step + (step - 1) / 2
            cs = ax.contour(xs, ys, ws, levels=[0.5], colors=_WORKSPACE_COLOR, linewidths=1.3)
            cs.set_path_effects(halo)
            handles.append(Line2D([], [], color=_WORKSPACE_COLOR, lw=1.3, path_effects=halo,
                                  label="workspace outline"))
        elif ws.max() > 0.5:
            handles.append(Line2D([], [], color="none", label="workspace: whole image"))
        else:
            handles.append(Line2D([], [], color="none", label="workspace: empty"))

    colour_by = None
    if n:
        u = cands["u"].to_numpy(dtype=np.float64)
        v = cands["v"].to_numpy(dtype=np.float64)
        ang = cands["angle"].to_numpy(dtype=np.float64) if "angle" in cands else np.zeros(n)
        opening = cands["opening"].to_numpy(dtype=np.float64) if "opening" in cands else np.full(n, np.nan)
        z = np.array([c[2] if c is not None and len(c) == 3 else np.nan for c in cands["center"]],
                     dtype=np.float64) if "center" in cands else np.full(n, np.nan)
        K = meta.get("K")
        fx = float(K[0]) if K is not None and not _missing(K) and len(K) == 9 and _isnum(K[0]) else np.nan
        segs = candidate_segments(u, v, ang, opening, z, fx)
        ids = cands["candidate_id"].to_numpy() if "candidate_id" in cands else np.zeros(n, np.int64)
        if not scored:
            colour_by = "feasibility"
            state = [feasible.get(int(i)) for i in ids]
            colors = [_FEASIBLE if s is True else _INFEASIBLE if s is False else _UNLABELLED for s in state]
            for col, lab, key in ((_FEASIBLE, "feasible", True), (_INFEASIBLE, "infeasible", False),
                                  (_UNLABELLED, "unlabelled", None)):
                k = sum(s is key for s in state)
                if k or key is not None:
                    handles.append(Line2D([], [], color=col, lw=2, marker="o", ms=4, mec="black",
                                          path_effects=halo, label=f"{lab} ({k})"))
        else:
            colour_by = "score"
            score = (cands["score"].to_numpy(dtype=np.float64, na_value=np.nan) if "score" in cands
                     else np.full(n, np.nan))
            lo, hi = score_range or (0.0, 1.0)
            norm, cmap = Normalize(lo, hi), colormaps["viridis"]
            colors = [cmap(norm(s)) if np.isfinite(s) else _UNLABELLED for s in score]
        lc = LineCollection(segs, colors=colors, linewidths=1.8, zorder=3)
        lc.set_path_effects(halo)
        ax.add_collection(lc)
        ax.scatter(u, v, s=16, c=colors, edgecolors="black", linewidths=0.6, zorder=4)
        if colour_by == "score":
            fig.colorbar(ScalarMappable(norm=norm, cmap=cmap), ax=ax, orientation="horizontal",
                         fraction=0.05, pad=0.015, aspect=40, label="candidate score")
    ax.set_xlim(-0.5, W - 0.5)
    ax.set_ylim(H - 0.5, -0.5)
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title(title, fontsize=9, loc="left", color="#a00000" if flagged else "black")
    if handles:
        fig.legend(handles=handles, loc="outside lower center", ncols=min(len(handles), 4), fontsize=7.5,
                   frameon=False, handlelength=1.6, columnspacing=1.2)

    kind = meta.get("kind") or "–"
    bits = [f"<b>{_e(label)}</b>", f"{_e(meta.get('source') or '–')} ({_e(kind)})", f"{W}×{H} px"]
    if step > 1:
        bits.append(f"drawn at 1/{step}")
    for key, name in (("support_inlier_share", "support"), ("workspace_share", "workspace")):
        val = (diag or {}).get(key, meta.get(key))
        if _isnum(val):
            bits.append(f"{name} {float(val):.0%}")
    if diag is not None and _isnum(diag.get("valid_depth_share")):
        bits.append(f"valid depth {float(diag['valid_depth_share']):.0%}")
    what = {"score": "coloured by score (one scale for the whole gallery)",
            "feasibility": "green feasible, red infeasible (ground truth)"}.get(colour_by)
    cap = (" · ".join(bits) + ". Magenta tint: support-surface inliers; white line: workspace outline "
           f"({_e(meta.get('workspace_source') or '–')}); "
           + (f"candidates: closing axis at the jaw opening, dot at the centre, {_e(what)}." if what
              else "no candidates."))
    return _img(fig, f"frame:{fid}", f"Frame {fid}: colour image, support inliers, workspace outline and "
                f"{n} grasp candidates", cap, palette=True)


# --- 2. scene classifier ---------------------------------------------------------------------

def _metric_table(met, models: list[str], metrics: tuple[str, ...], condition: str = "clean") -> str:
    met = met[met["condition"] == condition]
    present = [k for k in metrics if (met["metric"] == k).any()]
    present += sorted(set(met["metric"]) - set(present))
    rows = []
    for model in models:
        mm = met[met["model"] == model]
        if mm.empty:
            continue
        row = [model]
        for k in present:
            r = mm[mm["metric"] == k]
            row.append(_ci(*r.iloc[0][["value", "ci_low", "ci_high"]]) if len(r) else "–")
        first = mm.iloc[0]
        row.append(f"{int(first['n_rows'])} / {int(first['n_clusters'])} / {int(first['n_resamples'])}")
        rows.append(row)
    header = ["model"] + [_METRIC_LABEL.get(k, k) for k in present] + ["rows / clusters / resamples"]
    return _table(header, rows, num_cols=set(range(1, len(header))))


def _roc_pr(preds, models: list[str]) -> str:
    from sklearn.metrics import auc, precision_recall_curve, roc_curve

    fig_roc, fig_pr = _new_figure(5.2, 4.6), _new_figure(5.2, 4.6)
    ax_r, ax_p = fig_roc.add_subplot(), fig_pr.add_subplot()
    skipped = []
    prevalence = None
    for model in models:
        d = _rows(preds, model)
        y = d["label"].to_numpy(dtype=bool)
        s = d["score"].to_numpy(dtype=np.float64)
        if y.size == 0 or y.all() or not y.any():
            skipped.append(model)
            continue
        fpr, tpr, _ = roc_curve(y, s)
        prec, rec, _ = precision_recall_curve(y, s)
        prevalence = float(y.mean())
        fx, fy = _thin(fpr, tpr)
        ax_r.plot(fx, fy, color=_color(model), lw=1.6, label=f"{model} (AUC {auc(fpr, tpr):.3f})")
        rx, ry = _thin(rec[::-1], prec[::-1])
        ax_p.step(rx, ry, where="post", color=_color(model), lw=1.6, label=model)
    ax_r.plot([0, 1], [0, 1], ls="--", color="#999", lw=1, label="chance")
    ax_r.set(xlabel="false positive rate", ylabel="true positive rate", xlim=(0, 1), ylim=(0, 1.01),
             title="ROC, out-of-fold candidates")
    if prevalence is not None:
        ax_p.axhline(prevalence, ls="--", color="#999", lw=1, label=f"prevalence {prevalence:.2f}")
    ax_p.set(xlabel="recall", ylabel="precision", xlim=(0, 1), ylim=(0, 1.01),
             title="Precision–recall, out-of-fold candidates")
    for ax in (ax_r, ax_p):
        ax.grid(alpha=0.3)
        if len(skipped) == len(models):
            ax.text(0.5, 0.5, "no model has both classes", ha="center", va="center", color="#a00000")
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8, loc="lower right" if ax is ax_r else "lower left")
    note = f" Models with one class only are left out: {', '.join(skipped)}." if skipped else ""
    return (_img(fig_roc, "roc", "ROC curves of the scene classifiers",
                 "ROC curves of every model on its out-of-fold rows (sklearn.metrics.roc_curve)." + _e(note))
            + _img(fig_pr, "pr", "Precision-recall curves of the scene classifiers",
                   "Precision–recall curves (sklearn.metrics.precision_recall_curve); the dashed line "
                   "is the share of feasible candidates." + _e(note)))


def _reliability(preds, met, n_bins: int = 10) -> str:
    models = [m for m in ("forest_uncalibrated", "forest") if (preds["model"] == m).any()]
    if not models:
        return _absent("reliability diagram (no forest or forest_uncalibrated predictions)")
    fig = _new_figure(5.6, 5.4)
    gs = fig.add_gridspec(2, 1, height_ratios=(3, 1))
    ax, axh = fig.add_subplot(gs[0]), fig.add_subplot(gs[1])
    edges = np.linspace(0.0, 1.0, n_bins + 1)
    ax.plot([0, 1], [0, 1], ls="--", color="#999", lw=1, label="perfect calibration")
    for model in models:
        d = _rows(preds, model)
        s = np.clip(d["score"].to_numpy(dtype=np.float64), 0.0, 1.0)
        y = d["label"].to_numpy(dtype=np.float64)
        b = np.minimum((s * n_bins).astype(np.int64), n_bins - 1)  # [k/B, (k+1)/B), last bin closed
        cnt = np.bincount(b, minlength=n_bins)
        conf = np.bincount(b, weights=s, minlength=n_bins)
        acc = np.bincount(b, weights=y, minlength=n_bins)
        keep = cnt > 0
        label = "before calibration" if model == "forest_uncalibrated" else "after calibration"
        if met is not None:
            r = met[(met["model"] == model) & (met["metric"] == "ece_width") & (met["condition"] == "clean")]
            if len(r):
                label += f", ECE {_ci(*r.iloc[0][['value', 'ci_low', 'ci_high']])}"
        ax.plot(conf[keep] / cnt[keep], acc[keep] / cnt[keep], marker="o", color=_color(model), lw=1.6,
                label=f"{model} ({label})")
        axh.hist(s, bins=edges, histtype="step", color=_color(model), lw=1.4, label=model)
    ax.set(xlim=(0, 1), ylim=(0, 1), xlabel="mean predicted probability (bin)",
           ylabel="fraction feasible (bin)", title=f"Reliability, {n_bins} equal-width bins")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7.5, loc="upper left")
    axh.set(xlim=(0, 1), xlabel="score", ylabel="candidates")
    axh.grid(alpha=0.3)
    return _img(fig, "reliability", "Reliability diagram of the forest before and after calibration",
                "Reliability diagram: per equal-width score bin, the mean score against the observed "
                "fraction of feasible candidates, before (<code>forest_uncalibrated</code>) and after "
                "(<code>forest</code>) isotonic calibration; below, the score histograms.")


def _rows(preds, model: str):
    """Out-of-fold rows of one model with a score and a label."""
    return preds[(preds["model"] == model) & preds["score"].notna() & preds["label"].notna()]


def _accept_counts(s, gate, thresholds) -> np.ndarray:
    return np.array([int(((s >= t) & gate).sum()) for t in thresholds])


def _coverage(run: _Run, preds, acc_table, models: list[str]) -> str:
    tau_c = float(run.param(0.008, ("evaluation", "tau_c_m"), ("forest", "tau_c_m")))
    tau_r = float(run.param(0.0, ("evaluation", "tau_r_m"), ("forest", "tau_r")))
    levels = tuple(run.param(_THRESHOLDS, ("evaluation", "acceptance_thresholds")))
    per_model = {}
    for model in models:
        d = _rows(preds, model)
        if d.empty:
            continue
        s = d["score"].to_numpy(dtype=np.float64)
        y = d["label"].to_numpy(dtype=bool)
        c = d["clearance_m"].to_numpy(dtype=np.float64, na_value=np.nan)
        r = d["reach_margin_m"].to_numpy(dtype=np.float64, na_value=np.nan)
        with np.errstate(invalid="ignore"):
            gate = (c >= tau_c) & (r >= tau_r)
        per_model[model] = (s, y, gate)
    # which acceptance rule did the run's table use? compare its counts with both rules
    use_gate, miss_plain, miss_gated = False, 0, 0
    if acc_table is not None and not acc_table.empty:
        for model, g in acc_table.groupby("model"):
            if model not in per_model:
                continue
            s, y, gate = per_model[model]
            th = g["threshold"].to_numpy(dtype=np.float64)
            want = g["n_accepted"].to_numpy(dtype=np.int64)
            miss_plain += int(np.abs(_accept_counts(s, np.ones_like(gate), th) - want).sum())
            miss_gated += int(np.abs(_accept_counts(s, gate, th) - want).sum())
        use_gate = miss_gated < miss_plain
    taus = np.linspace(0.0, 1.0, 101)
    cov_top = 0.0
    fig = _new_figure(10.0, 4.4)
    ax_c, ax_p = fig.subplots(1, 2)
    for model, (s, y, gate) in per_model.items():
        g = gate if use_gate else np.ones_like(gate)
        # accepted counts at every τ at once: sort the scores of the rows the gate lets through
        sg = np.sort(s[g])
        sp = np.sort(s[g & y])
        k = sg.size - np.searchsorted(sg, taus, side="left")
        kt = sp.size - np.searchsorted(sp, taus, side="left")
        cov = k / max(s.size, 1)
        with np.errstate(invalid="ignore", divide="ignore"):
            prec = np.where(k > 0, kt / np.maximum(k, 1), np.nan)
        cov_top = max(cov_top, float(np.nanmax(cov)))
        ax_c.plot(taus, cov, color=_color(model), lw=1.5, label=model)
        ax_p.plot(taus, prec, color=_color(model), lw=1.5, label=model)
    if acc_table is not None and not acc_table.empty:
        groups = sorted(acc_table.groupby("model"), key=lambda kv: _model_key(kv[0]))
        for i, (model, g) in enumerate(groups):
            col = _color(model)
            # dodge the models' points a little so that their intervals do not hide each other
            t = g["threshold"].to_numpy(dtype=np.float64) + 0.008 * (i - (len(groups) - 1) / 2)
            for ax, v, lo, hi in ((ax_c, "coverage", "coverage_low", "coverage_high"),
                                  (ax_p, "accepted_precision", "precision_low", "precision_high")):
                val = g[v].to_numpy(dtype=np.float64)
                err = np.vstack([val - g[lo].to_numpy(dtype=np.float64), g[hi].to_numpy(dtype=np.float64) - val])
                ok = np.isfinite(val)
                if ax is ax_c and ok.any():
                    cov_top = max(cov_top, float(np.nanmax(g[hi].to_numpy(dtype=np.float64)[ok])))
                ax.errorbar(t[ok], val[ok], yerr=np.nan_to_num(err[:, ok]), fmt="o", ms=5, color=col,
                            mec="black", mew=0.6, capsize=3, lw=1)
    for ax, title, ylab in ((ax_c, "Coverage", "accepted / all candidates"),
                            (ax_p, "Accepted precision", "feasible among accepted")):
        for t in levels:
            ax.axvline(float(t), color="#bbb", lw=0.8, ls=":")
        ax.set(xlim=(0, 1), ylim=(0, 1.02), xlabel="acceptance threshold τ on the score", ylabel=ylab,
               title=title)
        ax.grid(alpha=0.3)
    ax_c.set_ylim(0, min(1.02, max(0.05, 1.15 * cov_top)))  # coverage is often small: use the space
    ax_c.legend(fontsize=8, loc="upper right")
    rule = (f"score ≥ τ and clearance ≥ {tau_c * 1000:g} mm and reach margin ≥ {tau_r:g} m (METHODS D)"
            if use_gate else "score ≥ τ")
    cap = (f"Coverage and accepted precision against τ (lines: recomputed from the out-of-fold "
           f"predictions, accepted = {_e(rule)}); points with Wilson 95 % intervals: the run's "
           f"<code>acceptance</code> table at τ = {', '.join(f'{float(t):.2f}' for t in levels)}.")
    if acc_table is not None and not acc_table.empty and min(miss_plain, miss_gated) > 0:
        cap += (" The lines do not reproduce the table's counts exactly (it may use another subset or "
                "gate); the table is authoritative.")
    return _img(fig, "coverage", "Coverage and accepted precision against the acceptance threshold", cap)


def _acceptance_table(acc) -> str:
    acc = acc.sort_values(["model", "threshold"], key=lambda c: c.map(_model_key) if c.name == "model" else c)
    rows = [[r.model, _f(r.threshold, 2), f"{int(r.n_accepted)} / {int(r.n)}",
             _ci(r.coverage, r.coverage_low, r.coverage_high),
             _ci(r.accepted_precision, r.precision_low, r.precision_high)] for r in acc.itertuples()]
    return _table(["model", "τ", "accepted / all", "coverage [95 % Wilson]", "accepted precision [95 % Wilson]"],
                  rows, num_cols={1, 2, 3, 4})


def _comparisons_table(comp) -> str:
    comp = comp.sort_values(["family", "p_holm"])
    rows, cls = [], []
    for r in comp.itertuples():
        rows.append([r.family, r.model, r.reference, r.metric, _f(r.mean_difference, 4), _p(r.p_value),
                     _p(r.p_holm), int(r.n_clusters), "exact" if r.exact else "Monte Carlo"])
        cls.append("sig" if _isnum(r.p_holm) and r.p_holm < 0.05 else "")
    return (_table(["family", "model", "reference", "metric", "mean difference (model − reference)",
                    "p", "Holm p", "clusters", "test"], rows, num_cols={4, 5, 6, 7}, row_class=cls)
            + '<p class="note">Paired two-sided sign-flip tests on per-cluster differences, Holm-corrected '
              "within each family; highlighted rows have Holm p &lt; 0.05.</p>")


_LOWER_IS_BETTER = {"brier", "mae", "ece_width", "ece_freq"}
_COMPARE_LABEL = {"brier": "Brier", "accuracy": "accuracy", "roc_auc": "per-scene ROC-AUC", "mae": "MAE"}


def _better_than_reference(comp) -> list[tuple[str, str, float, float]]:
    """(model, metric, mean difference, Holm p) of the comparisons where the model is better than
    the reference with Holm p < 0.05 (lower Brier/MAE, higher accuracy/AUC)."""
    out = []
    for r in comp.itertuples():
        if not (_isnum(r.p_holm) and r.p_holm < 0.05 and _isnum(r.mean_difference)):
            continue
        d = float(r.mean_difference)
        if (d < 0) if r.metric in _LOWER_IS_BETTER else (d > 0):
            out.append((str(r.model), str(r.metric), d, float(r.p_holm)))
    return out


def _headline(met, comp) -> str:
    """The headline model's AUC and Brier beside every other model's, and the plain verdict of
    the Holm-adjusted paired tests against it."""
    ref = str(comp["reference"].iloc[0]) if comp is not None and not comp.empty else "forest"
    clean = met[met["condition"] == "clean"] if met is not None else None
    if clean is None or clean.empty or ref not in set(clean["model"]):
        return ""
    rows = []
    for model in sorted(set(clean["model"]), key=_model_key):
        mm = clean[clean["model"] == model]
        row = [model]
        for k in ("roc_auc", "brier"):
            r = mm[mm["metric"] == k]
            row.append(_ci(*r.iloc[0][["value", "ci_low", "ci_high"]]) if len(r) else "–")
        for k in ("roc_auc", "brier"):
            c = comp[(comp["model"] == model) & (comp["metric"] == k)] if comp is not None else []
            row.append(f"{float(c.iloc[0].mean_difference):+.3f} (Holm p {_p(c.iloc[0].p_holm)})"
                       if len(c) else ("reference" if model == ref else "–"))
        rows.append(row)
    table = _table(["model", "ROC-AUC [95 %]", "Brier [95 %]", "Δ per-scene AUC vs " + ref,
                    "Δ Brier vs " + ref], rows, num_cols={1, 2, 3, 4})
    better = _better_than_reference(comp) if comp is not None and not comp.empty else []
    if comp is None or comp.empty:
        verdict = f"No paired comparisons against {ref} were computed."
    elif better:
        by_model: dict[str, list[str]] = {}
        for m, k, d, p in better:
            by_model.setdefault(m, []).append(f"{_COMPARE_LABEL.get(k, k)} ({d:+.3f}, Holm p = {_p(p)})")
        verdict = (f"Significantly better than the headline model {ref} (Holm-adjusted p < 0.05): "
                   + "; ".join(f"{m} on " + ", ".join(v) for m, v in sorted(by_model.items(), key=lambda kv: _model_key(kv[0])))
                   + ".")
    else:
        verdict = (f"No model is significantly better than the headline model {ref} on any compared "
                   "metric (Holm-adjusted p ≥ 0.05 for every paired test).")
    return ("<h3>Headline model against the baselines</h3>" + f'<p class="verdict"><b>{_e(verdict)}</b></p>'
            + table + '<p class="note">Intervals: 95 % cluster-bootstrap (scenes). Δ: mean over scenes of '
            "(model − " + _e(ref) + ") of the per-scene metric, paired two-sided sign-flip test, Holm within "
            "each metric; per-scene AUC uses the scenes that hold both classes. Lower Brier and higher AUC "
            "are better.</p>")


def _scene(run: _Run) -> str:
    preds = run.table("scene_predictions")
    met = run.metrics("scene")
    if preds is None and met is None:
        return _absent("Scene classifier (no scene_predictions or scene metrics; a mesh-only run has none)")
    out = []
    models = sorted(set(preds["model"]) if preds is not None else set(met["model"]), key=_model_key)
    comp_all = run.table("comparisons")
    out.append(_headline(met, None if comp_all is None else comp_all[comp_all["path"] == "scene"]))
    out.append("<h3>Metrics (clean frames), 95 % cluster-bootstrap intervals</h3>")
    if met is not None and (met["condition"] == "clean").any():
        mmodels = sorted(set(met.loc[met["condition"] == "clean", "model"]), key=_model_key)
        clean = met[met["condition"] == "clean"]
        calib = ("ece_width", "ece_freq", "brier")
        other = met[~met["metric"].isin(calib)]
        out.append(_metric_table(other, mmodels, tuple(k for k in _SCENE_METRICS if k not in calib)))
        if clean["metric"].isin(calib).any():
            out.append(_metric_table(met[met["metric"].isin(calib)], mmodels, calib))
        out.append('<p class="note">Each cell: value [2.5 %, 97.5 %] over cluster-bootstrap resamples '
                   "(scenes as clusters). Label metrics binarise the score at 0.5.</p>")
    else:
        out.append(_absent("scene metrics"))
    if preds is not None and not preds.empty:
        out.append("<h3>ROC and precision–recall</h3>" + _roc_pr(preds, models))
        out.append("<h3>Calibration</h3>" + _reliability(preds, met))
    else:
        out.append(_absent("scene predictions (ROC, PR, reliability)"))
    acc = run.table("acceptance")
    out.append("<h3>Acceptance: coverage and accepted precision</h3>")
    if preds is not None and not preds.empty:
        out.append(_coverage(run, preds, acc, models))
    if acc is not None and not acc.empty:
        out.append(_acceptance_table(acc))
    elif preds is None:
        out.append(_absent("acceptance table"))
    comp = run.table("comparisons")
    comp = None if comp is None else comp[comp["path"] == "scene"]
    out.append("<h3>Paired comparisons</h3>")
    out.append(_comparisons_table(comp) if comp is not None and not comp.empty else _absent("scene comparisons"))
    return "".join(out)


# --- 3. latency --------------------------------------------------------------------------------

def _latency(run: _Run) -> str:
    lat = (run.manifest.get("latency") or {}).get("scene_seconds") or {}
    if not lat:
        return _absent("Latency per scene (manifest latency.scene_seconds)")
    feat = np.array([float(v.get("features_s", np.nan)) for v in lat.values()])
    forest = np.array([float(v.get("forest_s", np.nan)) for v in lat.values()])
    total = feat + forest
    ok = np.isfinite(total)
    total, feat, forest = total[ok] * 1e3, feat[ok] * 1e3, forest[ok] * 1e3
    if total.size == 0:
        return _absent("Latency per scene (no finite timings)")
    qs = (50, 90, 99)
    pct = {q: float(np.percentile(total, q)) for q in qs}
    fig = _new_figure(6.4, 4.0)
    ax = fig.add_subplot()
    x = np.sort(total)
    ax.step(x, np.arange(1, x.size + 1) / x.size, where="post", color="#1f77b4", lw=1.8,
            label=f"{x.size} scenes")
    for q, ls in zip(qs, ("-", "--", ":"), strict=True):
        ax.axvline(pct[q], color="#d62728", ls=ls, lw=1.1, label=f"p{q} = {pct[q]:.1f} ms")
    ax.set(xlabel="feature + forest time per scene (ms)", ylabel="fraction of scenes ≤ x",
           ylim=(0, 1.02), title="Latency per scene (ECDF)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    parts = [("features (all 126)", feat), ("forest", forest), ("total", total)]
    sel = np.array([float(v.get("features_selected_s", np.nan)) for v in lat.values()])[ok] * 1e3
    groups = (run.manifest.get("latency") or {}).get("groups_needed")
    if np.isfinite(sel).all() and sel.size:
        tsel = np.sort(sel + forest)
        ax.step(tsel, np.arange(1, tsel.size + 1) / tsel.size, where="post", color="#2ca02c", lw=1.8,
                label=f"selected set (groups {', '.join(groups or [])})")
        ax.legend(fontsize=8, loc="lower right")
        parts += [("features (selected groups)", sel), ("total (selected)", sel + forest)]
    rows = [[name] + [_f(np.percentile(v, q), 2) for q in qs] + [_f(v.mean(), 2)] for name, v in parts]
    return (_img(fig, "latency_ecdf", "Empirical CDF of the per-scene latency",
                 "ECDF of the per-scene latency (descriptor computation + forest scoring) with p50, p90, "
                 "p99 of all descriptors; in green, only the descriptor groups the frozen feature set needs "
                 "(their own time plus the shared preparations they use, measured in the same units).")
            + _table(["part (ms)", "p50", "p90", "p99", "mean"], rows, num_cols={1, 2, 3, 4}))


# --- 4. robustness -------------------------------------------------------------------------------

def _robustness(run: _Run) -> str:
    model = str(run.param("forest", ("evaluation", "replica_model")))
    # the evaluation stage writes replica metrics under path "scene_replicas" (its "clean" row is
    # the clean frames of the replicated candidates); older runs kept them under "scene"
    met = run.metrics("scene_replicas")
    reference = "clean frames of the same candidates"
    if met is None or not ((met["model"] == model) & (met["condition"] != "clean")).any():
        met = run.metrics("scene")
        reference = "all clean out-of-fold candidates"
    met = None if met is None else met[met["model"] == model]
    if met is None or not (met["condition"] != "clean").any():
        return _absent(f"Robustness by perturbation condition (no {model} metrics with condition ≠ clean)")
    conds = [c for c in ("clean", "lighting", "depth_dropout", "calibration", "all") if (met["condition"] == c).any()]
    conds += sorted(set(met["condition"]) - set(conds))
    metrics = [k for k in _ROBUST_METRICS if (met["metric"] == k).any()]
    rep = run.table("replica_predictions")
    rows = []
    for c in conds:
        mc = met[met["condition"] == c]
        row = [c + (" (reference)" if c == "clean" else "")]
        for k in metrics:
            r = mc[mc["metric"] == k]
            row.append(_ci(*r.iloc[0][["value", "ci_low", "ci_high"]]) if len(r) else "–")
        row.append(int(mc["n_rows"].iloc[0]) if len(mc) else "–")
        if rep is not None:
            rc = rep[rep["condition"] == c]
            n_rep = int(rc.loc[rc["replica"] >= 0, "replica"].nunique()) if len(rc) else 0
            row.append(n_rep if n_rep else ("clean frame" if len(rc) else "–"))
        rows.append(row)
    header = ["condition"] + [_METRIC_LABEL[k] for k in metrics] + ["rows"]
    if rep is not None:
        header.append("replicas")
    fig = _new_figure(max(5.5, 1.3 * len(conds) + 2.5), 4.0)
    ax = fig.add_subplot()
    width = 0.8 / max(len(metrics), 1)
    xs = np.arange(len(conds))
    colors = ("#1f77b4", "#ff7f0e", "#2ca02c")
    for i, k in enumerate(metrics):
        vals, lo, hi = [], [], []
        for c in conds:
            r = met[(met["condition"] == c) & (met["metric"] == k)]
            v = float(r["value"].iloc[0]) if len(r) else np.nan
            vals.append(v)
            lo.append(v - float(r["ci_low"].iloc[0]) if len(r) and _isnum(r["ci_low"].iloc[0]) else 0.0)
            hi.append(float(r["ci_high"].iloc[0]) - v if len(r) and _isnum(r["ci_high"].iloc[0]) else 0.0)
        ax.bar(xs + (i - (len(metrics) - 1) / 2) * width, vals, width, yerr=[lo, hi], capsize=3,
               color=colors[i % 3], label=_METRIC_LABEL[k], edgecolor="white")
    ax.set_xticks(xs, conds)
    ax.set(ylim=(0, 1.05), ylabel="value", title=f"{model} under perturbation (95 % intervals)")
    ax.grid(alpha=0.3, axis="y")
    ax.legend(fontsize=8, loc="lower right", ncols=len(metrics))
    return (_table(header, rows, num_cols=set(range(1, len(header))))
            + _img(fig, "robustness", "Forest metrics per perturbation condition with error bars",
                   f"Accuracy, F1 and ROC-AUC of <code>{_e(model)}</code> (calibrated) on the perturbation "
                   "replicas of the test candidates, per condition; error bars are the 95 % cluster-bootstrap "
                   f"intervals; <code>clean</code> is the unperturbed reference ({_e(reference)})."))


# --- 5. patch-pair regression --------------------------------------------------------------------

def _pfc(run: _Run) -> str:
    preds = run.table("pfc_predictions")
    met = run.metrics("pfc")
    timing = run.manifest.get("pfc_timing")
    if preds is None and met is None and not timing:
        return _absent("Patch-pair regression (no pfc_predictions or pfc metrics)")
    out = ["<h3>MAE and weighted AUC, 95 % cluster-bootstrap intervals (objects as clusters)</h3>"]
    if met is not None:
        met = met[met["condition"] == "clean"] if (met["condition"] == "clean").any() else met
        rows = []
        for model in sorted(set(met["model"]), key=_model_key):
            mm = met[met["model"] == model]
            row = [model]
            for k in _PFC_METRICS:
                r = mm[mm["metric"] == k]
                row.append(_ci(*r.iloc[0][["value", "ci_low", "ci_high"]]) if len(r) else "–")
            paper = PAPER_PFC.get(model, {})
            row += [("≈ " if model == "forest" else "") + _f(paper["mae"], 3) if "mae" in paper else "–",
                    _f(paper.get("weighted_auc"), 3)]
            first = mm.iloc[0]
            row.append(f"{int(first['n_rows'])} / {int(first['n_clusters'])} / {int(first['n_resamples'])}")
            rows.append(row)
        out.append(_table(["model", "MAE", "weighted AUC", "paper MAE", "paper AUC",
                           "rows / clusters / resamples"], rows, num_cols={1, 2, 3, 4, 5}))
        out.append('<p class="note">Paper figures: papers/003 (Dex-Net 1.0), for context only — its data, '
                   "split and labels differ. Weighted AUC treats a grasp as PFC positives and 1 − PFC "
                   "negatives (METHODS A5).</p>")
    else:
        out.append(_absent("pfc metrics"))
    fp = None if preds is None else preds[(preds["model"] == "forest") & preds["prediction"].notna()
                                          & preds["pfc"].notna()]
    out.append("<h3>Residuals of the forest</h3>")
    if fp is not None and not fp.empty:
        pfc = fp["pfc"].to_numpy(dtype=np.float64)
        res = fp["prediction"].to_numpy(dtype=np.float64) - pfc
        fig = _new_figure(10.0, 4.0)
        ax_s, ax_h = fig.subplots(1, 2)
        idx = _subsample(res.size)
        ax_s.scatter(pfc[idx], res[idx], s=6, alpha=0.35, color="#1f77b4", edgecolors="none")
        ax_s.axhline(0, color="black", lw=0.8)
        # mean residual per PFC decile bin: the systematic part of the error
        bins = np.linspace(0, 1, 11)
        b = np.clip(np.digitize(pfc, bins) - 1, 0, 9)
        cnt = np.bincount(b, minlength=10)
        mean = np.bincount(b, weights=res, minlength=10) / np.maximum(cnt, 1)
        ax_s.plot(((bins[:-1] + bins[1:]) / 2)[cnt > 0], mean[cnt > 0], color="#d62728", marker="o",
                  lw=1.5, ms=4, label="mean per PFC bin")
        ax_s.set(xlim=(0, 1), xlabel="PFC label (S/N)", ylabel="prediction − PFC",
                 title=f"Residual against label ({res.size} grasps" + (
                     f", {idx.size} shown)" if idx.size < res.size else ")"))
        ax_s.grid(alpha=0.3)
        ax_s.legend(fontsize=8)
        ax_h.hist(res, bins=40, color="#1f77b4", alpha=0.85)
        ax_h.axvline(0, color="black", lw=0.8)
        ax_h.set(xlabel="prediction − PFC", ylabel="grasps",
                 title=f"Residuals: mean {res.mean():+.3f}, MAE {np.abs(res).mean():.3f}")
        ax_h.grid(alpha=0.3)
        out.append(_img(fig, "pfc_residuals", "Residuals of the PFC forest against the label, and their histogram",
                        "Out-of-fold residuals (prediction − PFC) of the patch-pair forest against the "
                        "Monte-Carlo label, with the mean residual per label bin, and their histogram."))
    else:
        out.append(_absent("forest PFC predictions"))
    out.append("<h3>Timing</h3>")
    if timing:
        pred_ms, label_ms = timing.get("predict_ms_per_grasp"), timing.get("label_ms_per_grasp")
        ratio = (f"{float(label_ms) / float(pred_ms):.0f}×" if _isnum(pred_ms) and _isnum(label_ms)
                 and float(pred_ms) > 0 else "–")
        out.append(_table(["", "ms per grasp"], [["forest prediction", _f(pred_ms, 4)],
                                                 ["Monte-Carlo label (robustness stage)", _f(label_ms, 3)],
                                                 ["labelling / prediction", ratio],
                                                 ["paper: single-grasp prediction", _f(PAPER_PREDICT_MS, 2)]],
                          num_cols={1}))
    else:
        out.append(_absent("prediction timing (manifest pfc_timing)"))
    comp = run.table("comparisons")
    comp = None if comp is None else comp[comp["path"] == "pfc"]
    if comp is not None and not comp.empty:
        out.append("<h3>Paired comparisons</h3>" + _comparisons_table(comp))
    return "".join(out)


# --- the page -------------------------------------------------------------------------------------

# --- 6. feature screening -------------------------------------------------------------------

_REASON_ORDER = ("selected", "redundant", "beyond_k", "gate", "unstable")


def _screening(run: _Run) -> str:
    fs, curve = run.table("feature_selection"), run.table("subset_curve")
    if fs is None or fs.empty:
        return _absent("Feature screening (no feature_selection dataset)")
    marginal = fs[fs["variant"] == "marginal"] if "variant" in fs else fs.iloc[:0]
    if "variant" in fs:
        fs = fs[fs["variant"] == "main"]
    if curve is not None and "variant" in curve:
        curve = curve[curve["variant"] == "main"]
    final = fs[fs["fold"] == -1]
    fams = sorted(set(final["family"]))
    # pool contraction by family: initial -> stable -> past the gate -> selected
    steps = [("initial", np.ones(len(final), bool)),
             ("stable", (final["reason"] != "unstable").to_numpy()),
             ("past the gate", (~final["reason"].isin(["unstable", "gate"])).to_numpy()),
             ("selected", final["selected"].to_numpy())]
    rows = [[name] + [int(m[(final["family"] == f).to_numpy()].sum()) for f in fams] + [int(m.sum())]
            for name, m in steps]
    out = ["<h3>Feature pool (frozen set, screened on all rows)</h3>",
           _table(["step"] + [f"group {f}" for f in fams] + ["all"], rows,
                  num_cols=set(range(1, len(fams) + 2)))]
    fig = _new_figure(6.0, 3.2)
    ax = fig.add_subplot()
    xs = np.arange(len(steps))
    bottom = np.zeros(len(steps))
    for i, f in enumerate(fams):
        vals = np.array([r[1 + i] for r in rows], dtype=float)
        ax.bar(xs, vals, 0.6, bottom=bottom, label=f"group {f}")
        bottom += vals
    ax.set_xticks(xs, [n for n, _ in steps])
    ax.set(ylabel="descriptors", title="Feature-pool contraction by group")
    ax.legend(fontsize=8, ncols=len(fams))
    out.append(_img(fig, "pool_contraction", "Stacked bars of descriptors per group at each screening step",
                    "Descriptors left after each screening step, by physical origin group "
                    "(a colour, d depth, g geometry, q quality, r reach/clearance)."))
    per_fold = fs[fs["fold"] >= 0].groupby("fold")["selected"].sum()
    if len(per_fold):
        out.append(f'<p class="note">Selected per outer fold (screened on its training part only): '
                   f'{", ".join(f"fold {int(k)}: {int(v)}" for k, v in per_fold.items())}; '
                   f"frozen set: {int(final['selected'].sum())}.</p>")
    if curve is not None and not curve.empty:
        fig = _new_figure(7.5, 3.6)
        ax1, ax2 = fig.subplots(1, 2)
        for k, c in curve.groupby("fold"):
            c = c.sort_values("k")
            lab = "all rows (frozen)" if k == -1 else f"fold {int(k)}"
            lw, alpha = (2.2, 1.0) if k == -1 else (1.0, 0.5)
            ax1.plot(1e3 * c["t_inf_s"], c["e_val"], "o-", lw=lw, alpha=alpha, ms=3, label=lab)
            ax2.plot(c["k"], c["j"], "o-", lw=lw, alpha=alpha, ms=3, label=lab)
            ch = c[c["chosen"]]
            ax1.plot(1e3 * ch["t_inf_s"], ch["e_val"], "k*", ms=11 if k == -1 else 6)
            ax2.plot(ch["k"], ch["j"], "k*", ms=11 if k == -1 else 6)
        ax1.set(xlabel="T_inf(k): feature + forest time per scene (ms, measured profile)",
                ylabel="E_val(k) = 1 − balanced accuracy", title="Error against latency")
        ax2.set(xlabel="k (features, in R order)", ylabel="J(k)", title="J(k); ★ = k*")
        for a in (ax1, ax2):
            a.grid(alpha=0.3)
        ax2.legend(fontsize=7)
        out.append(_img(fig, "subset_frontier", "Validation error against latency and J over k",
                        "Inner-fold validation error of forests on the first k features against their "
                        "measured-profile latency, and the objective J(k) = E_val + β·T_inf(k)/T_inf(p) + "
                        "γ·k/p; the star marks k* of each outer fold and of the frozen set."))
    if len(marginal):
        out.append(_cpi_vs_marginal(fs, marginal))
    met = run.metrics("scene")
    if met is not None and (met["model"] == "forest_all").any():
        out.append("<h3>Selected against unselected forest (out of fold)</h3>")
        out.append(_metric_table(met, ["forest", "forest_all"],
                                 ("f1", "roc_auc", "accuracy", "brier", "ece_width")))
        comp = run.table("comparisons")
        if comp is not None:
            c = comp[comp["model"] == "forest_all"]
            if len(c):
                out.append(_comparisons_table(c))
        rep = run.metrics("scene_replicas")
        if rep is not None and (rep["model"] == "forest_all").any():
            rows = []
            for cond in ("clean", "lighting", "depth_dropout", "calibration", "all"):
                row = [cond]
                for m in ("forest", "forest_all"):
                    r = rep[(rep["model"] == m) & (rep["condition"] == cond) & (rep["metric"] == "accuracy")]
                    row.append(_ci(*r.iloc[0][["value", "ci_low", "ci_high"]]) if len(r) else "–")
                rows.append(row)
            out.append("<h4>Accuracy under perturbation</h4>")
            out.append(_table(["condition", "selected forest", "unselected forest"], rows, num_cols={1, 2}))
    if met is not None:
        ab = [m for m in sorted(set(met["model"])) if m.startswith("forest[")]
        if ab:
            out.append("<h3>Ablations and ranked baselines (same folds, same tree seeds)</h3>")
            out.append(_metric_table(met, ["forest", *ab, "forest_all", "forest_uncalibrated"],
                                     ("f1", "roc_auc", "brier", "ece_width")))
            comp = run.table("comparisons")
            if comp is not None:
                c = comp[comp["model"].isin([*ab, "forest_all", "forest_uncalibrated"])]
                if len(c):
                    out.append(_comparisons_table(c))
            out.append('<p class="note"><code>forest[no_stability]</code>, <code>[marginal]</code>, '
                       "<code>[no_latency]</code>: screening without the stability filter, with ordinary "
                       "permutation, without the latency term; <code>[no_balancing]</code>: an ordinary "
                       "bootstrap; <code>forest_uncalibrated</code>: no calibration; "
                       "<code>[impurity_ranked]</code>, <code>[permutation_ranked]</code>: the top k* "
                       "descriptors by impurity or permutation importance alone. Paired sign-flip tests "
                       "against <code>forest</code>, Holm-corrected within each family (all models).</p>")
    sel = final[final["selected"]].sort_values("rank")
    rows = [[r["name"], r["family"], _f(r["stability"]), _f(r["gate"]),
             f"{_f(r['cpi_mean'], 4)} ± {_f(r['cpi_std'], 4)}", _f(r["redundancy"], 4)]
            for _, r in sel.iterrows()]
    counts = final["reason"].value_counts()
    out.append("<h3>Frozen features and why the others left</h3>")
    out.append("<p>" + ", ".join(f"{r}: {int(counts.get(r, 0))}" for r in _REASON_ORDER) + ".</p>")
    out.append(_table(["feature", "group", "S", "G", "CPI ± sd", "R"], rows, num_cols={2, 3, 4, 5}))
    out.append('<p class="note">Every descriptor\'s row (stability, gate, group, CPI, R, reason) per fold: '
               "<code>graspforge query \"SELECT * FROM feature_selection\"</code>.</p>")
    return "".join(out)


def _cpi_vs_marginal(main, marginal) -> str:
    """Conditional against marginal permutation importance, per outer fold and feature."""
    keys = ["fold", "feature_index"]
    j = main[keys + ["cpi_mean", "group_id"]].merge(
        marginal[keys + ["cpi_mean"]], on=keys, suffixes=("_cond", "_marg")).dropna(
        subset=["cpi_mean_cond", "cpi_mean_marg"])
    if j.empty:
        return ""
    size = j.groupby(["fold", "group_id"])["feature_index"].transform("count")
    grouped = (size > 1).to_numpy()
    fig = _new_figure(5.2, 4.2)
    ax = fig.add_subplot()
    ax.scatter(j["cpi_mean_marg"][~grouped], j["cpi_mean_cond"][~grouped], s=10, alpha=0.5,
               color="#7f7f7f", label="alone in its group")
    ax.scatter(j["cpi_mean_marg"][grouped], j["cpi_mean_cond"][grouped], s=14, alpha=0.8,
               color="#d62728", label="in a correlated group")
    lim = [min(j["cpi_mean_marg"].min(), j["cpi_mean_cond"].min(), 0),
           max(j["cpi_mean_marg"].max(), j["cpi_mean_cond"].max())]
    ax.plot(lim, lim, "k--", lw=0.8, label="equal")
    ax.set(xlabel="marginal permutation importance (Brier increase)",
           ylabel="conditional permutation importance", title="CPI against marginal importance")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _img(fig, "cpi_vs_marginal", "Scatter of conditional against marginal permutation importance",
                "Each point is a descriptor of the gated pool in one outer fold: permuting it within strata "
                "of its correlated partners (y) against permuting it freely (x). Correlated members (red) "
                "fall below the diagonal where a partner carries the same information.")


def _page(run: _Run) -> str:
    sections = [("summary", "Run summary", lambda: _summary(run))]
    if run.has("objects"):  # report/mesh_figures.py (imported here: it imports this module's helpers)
        from graspforge.report.mesh_figures import objects_section

        sections.append(("objects", "Objects and their grasps", lambda: objects_section(run)))
    if run.has("frames") or run.has("frame_diagnostics"):  # a mesh-only run has no frames section
        sections.append(("gallery", "Frames", lambda: _frames(run)))
    sections += [("scene", "Scene classifier", lambda: _scene(run)),
                 ("latency", "Latency per scene", lambda: _latency(run)),
                 ("robustness", "Robustness by perturbation condition", lambda: _robustness(run)),
                 ("pfc", "Patch-pair regression", lambda: _pfc(run)),
                 ("screening", "Feature screening", lambda: _screening(run))]
    if run.has("grasp_sim") and len(run.table("grasp_sim")):  # report/physics.py (METHODS A6), imported here like mesh_figures
        from graspforge.report.physics import physics_section

        sections.append(("physics", "Physical check of grasps", lambda: physics_section(run)))
    if run.has("rectangle_metrics"):  # report/rectangles.py (METHODS G, papers/004), imported here likewise
        from graspforge.report.rectangles import rectangles_section

        sections.append(("rectangles", "Grasp rectangles (cascaded forests)", lambda: rectangles_section(run)))
    if run.has("transparent_metrics"):  # report/transparent.py (METHODS H, papers/001), imported here likewise
        from graspforge.report.transparent import transparent_section

        sections.append(("transparent", "Transparent objects (depth confidence)", lambda: transparent_section(run)))
    if run.has("target_metrics") and len(run.table("target_metrics")):  # report/targets.py (METHODS I, papers/002), imported here likewise
        from graspforge.report.targets import targets_section

        sections.append(("targets", "First targets in stacked clutter", lambda: targets_section(run)))
    sections = [(a, f"{i}. {t}", f) for i, (a, t, f) in enumerate(sections, 1)]
    body = "".join(_section(a, t, f) for a, t, f in sections)
    nav = "".join(f'<a href="#{a}">{_e(t)}</a>' for a, t, _ in sections)
    made = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    return (
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
        f'<meta http-equiv="Content-Security-Policy" content="{_CSP}">'
        '<meta name="viewport" content="width=device-width, initial-scale=1">'
        f"<title>graspforge report — {_e(run.run_id)}</title><style>{_CSS}</style></head>"
        f'<body data-run-id="{_e(run.run_id)}">'
        f"<h1>graspforge run report</h1><p class=\"note\">Run <code>{_e(run.run_id)}</code> · store "
        f"<code>{_e(run.store.root)}</code> · generated {_e(made)}</p><nav>{nav}</nav>"
        f"{body}<script>{_SCRIPT}</script></body></html>\n")


def build_report(store_root: str | Path, run_id: str | None = None, out: str | Path | None = None) -> Path:
    """Write the self-contained HTML report of one run and return its path.

    Parameters
    ----------
    store_root : str or Path
        The store folder.
    run_id : str, optional
        The run to report; default the run that committed ``current.json``.
    out : str or Path, optional
        Output file; default ``<store>/runs/<run_id>/report.html``. Written atomically.

    Raises
    ------
    ReportError
        Unknown run id (the message lists the available runs), no committed run when ``run_id``
        is not given, or an unreadable manifest.
    """
    store = Store(store_root)
    run_id = _resolve_run(store, run_id)
    mpath = store.url(f"runs/{run_id}/manifest.json")
    try:
        manifest = store.read_json(f"runs/{run_id}/manifest.json")
    except (OSError, ValueError) as exc:
        raise ReportError(f"cannot read the manifest {mpath}: {exc}") from None
    page = _page(_Run(store, run_id, manifest))
    if out is None and not store.is_local:  # one PUT beside the manifest; its URL is returned
        return store.write_bytes(f"runs/{run_id}/report.html", page.encode("utf-8"))
    path = Path(out).expanduser().resolve() if out is not None else store.root / "runs" / run_id / "report.html"
    atomic_write_bytes(path, page.encode("utf-8"))
    return path
