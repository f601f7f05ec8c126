"""The report's transparent-object section (METHODS H, papers/001): depth confidence and the
gated fusion under the missing-depth sweep.

:func:`transparent_section` reads the run's ``transparent_metrics``, ``transparent_comparisons``,
``transparent_selections`` and ``frames`` and the ``transparent_study`` stage's info in the
manifest, and shows:

1. a lead: frames (train / test), test frames per split (seen, unseen, reflective background),
   the held-out objects, what "success" means (the top-1 candidate on a transparent object is
   feasible) and that every outcome is simulated (rendered transparent sensor model,
   ground-truth feasibility);
2. example frames: the test frames with the most transparent pixels (the best of each split
   first), colour, raw depth (holes drawn red), completed depth (one depth colour scale per
   row) and the confidence c, the transparent objects outlined;
3. the confidence's ROC-AUC for wrong depth (|measured − true| > 1 cm), all and transparent
   pixels, per missing ratio;
4. grasp success per method at r = 0, 0.3, 0.5, 0.7 with Wilson intervals beside the paper's
   figures (H5), per test split, the sweep curves with the 80 % line, whether the gated fusion
   holds the line at r = 0.5 (``holds_line``), whether the paper's ordering holds, and the
   Holm-adjusted paired tests;
5. calibration: ECE (10 equal-frequency bins) and ROC-AUC per method beside the paper's ECE,
   the reliability diagram, AP on seen shapes, unseen shapes and the reflective background,
   the fitted gate weights;
6. the rejection trade-off: success of the accepted top-1 against the share rejected, per
   method, at r = 0 and r = 0.5.

Shares are percentages with one decimal; ECE, AUC and AP are given as fractions (three
decimals) like the paper's ECE. The HTML helpers are imported from
:mod:`graspforge.report.html` inside the functions (that module imports this one lazily).
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np

__all__ = ["transparent_section", "PAPER_SUCCESS", "PAPER_ECE", "select_example_frames",
           "method_order", "pct_ci"]

#: papers/001 (METHODS H5): grasp success in % per missing ratio, the full method and concatenation
PAPER_SUCCESS = {"gated": {0.0: 89.6, 0.5: 86.1, 0.7: 79.3}, "concat": {0.0: 82.8, 0.5: 76.4, 0.7: 66.7}}
#: papers/001: ECE of the full method and of the method without gating
PAPER_ECE = {"gated": 0.041, "no_gate": 0.069}

_METHODS = ("rgb_only", "raw_depth", "completed", "concat", "no_gate", "gated")
_LABEL = {"rgb_only": "RGB only", "raw_depth": "raw depth", "completed": "completed depth (no c)",
          "concat": "concatenation (c as features)", "no_gate": "no gate (constant mix)",
          "gated": "gated fusion (the method)"}
_COLOR = {"rgb_only": "#8c564b", "raw_depth": "#7f7f7f", "completed": "#9467bd", "concat": "#ff7f0e",
          "no_gate": "#17becf", "gated": "#1f77b4"}
_RATIOS = (0.0, 0.3, 0.5, 0.7)       # the table's missing ratios (those present in the run)
_SPLITS = ("seen", "unseen", "reflective")
_SPLIT_LABEL = {"seen": "seen shapes", "unseen": "unseen shapes", "reflective": "reflective background"}
_N_EXAMPLES = 4
_MAX_SCAN = 300                      # test frames whose masks are read to choose the examples
_PANEL_IN = 1.75                     # inches per example panel
_CROP_MARGIN_PX = 24
_CROP_MIN_PX = 160
_HOLE = "#d62728"                    # raw-depth holes (in report.html._palette_png's fixed palette)
_NOT_FILLED = "#bdbdbd"              # completed depth left NaN (outside the workspace)
_OUTLINE = "#ff66db"                 # transparent objects' outline (fixed palette too)


def method_order(methods) -> list[str]:
    known = [m for m in _METHODS if m in set(methods)]
    return known + sorted(set(methods) - set(_METHODS))


def pct_ci(value: Any, lo: Any, hi: Any) -> str:
    """A share as ``"50.0 [40.7, 59.3]"`` (percent, one decimal)."""
    from graspforge.report.html import _ci, _isnum

    if not _isnum(value):
        return "–"
    return _ci(100 * float(value), 100 * float(lo) if _isnum(lo) else lo, 100 * float(hi) if _isnum(hi) else hi, 1)


def _pct(x: Any) -> str:
    from graspforge.report.html import _isnum

    return f"{100 * float(x):.1f} %" if _isnum(x) else "–"


def _r(x: float) -> str:
    """A missing ratio as a percentage: ``"50 %"``."""
    return f"{100 * float(x):.0f} %"


def _cap(text: str) -> str:
    return text[:1].upper() + text[1:]


def _info(run) -> dict:
    ds = (run.manifest.get("dataset_stages") or {}).get("transparent_study") or {}
    return ds.get("info") or {}


def _rows(met, metric: str, method: str | None = None, split: str | None = None, ratio: float | None = None,
          setting: str | None = None):
    m = met[met["metric"] == metric]
    if method is not None:
        m = m[m["method"] == method]
    if split is not None:
        m = m[m["split"] == split]
    if ratio is not None:
        m = m[np.isclose(m["missing_ratio"].astype(float), float(ratio))]
    if setting is not None:
        m = m[m["setting"] == setting]
    return m


def _one(met, metric: str, method: str, split: str = "test", ratio: float = 0.0, setting: str = ""):
    """The one ``transparent_metrics`` row as a dict, or None."""
    m = _rows(met, metric, method, split, ratio, setting)
    return None if m.empty else m.iloc[0].to_dict()


def _cell(row) -> str:
    return "–" if row is None else pct_ci(row["value"], row["lo"], row["hi"])


def _frac_ci(row) -> str:
    from graspforge.report.html import _ci

    return "–" if row is None else _ci(row["value"], row["lo"], row["hi"], 3)


def _ratios(met) -> list[float]:
    s = _rows(met, "success", split="test")
    return sorted({round(float(x), 6) for x in s["missing_ratio"].dropna()})


def transparent_section(run) -> str:
    from graspforge.report.html import _absent

    met = run.table("transparent_metrics")
    if met is None or met.empty:
        return _absent("Transparent-object metrics (transparent_metrics)")
    met = met.copy()
    met["setting"] = met["setting"].fillna("")
    met["method"] = met["method"].fillna("")
    out = [_lead(run, met), "<h3>Example frames</h3>"]
    out.append(_guard("The example frames", lambda: _examples(run)))
    out += ["<h3>Depth confidence</h3>", _confidence(met),
            "<h3>Grasp success under missing depth</h3>", _success(run, met),
            "<h3>Paired tests of success</h3>", _tests(run),
            "<h3>Calibration and ranking</h3>", _calibration(run, met),
            "<h3>Rejection trade-off</h3>", _rejection(met)]
    return "".join(out)


def _guard(what: str, draw) -> str:
    """``draw()``, or the error in place: a figure never hides the tables."""
    from graspforge.report.html import _e

    try:
        return draw()
    except Exception as exc:
        return (f'<p class="section-error">{_e(what)} could not be drawn: '
                f"{_e(type(exc).__name__)}: {_e(exc)}</p>")


# --- 1. lead -----------------------------------------------------------------------------------

def _transparent_ids(frames) -> set[str]:
    if frames is None or "transparent" not in frames or "object_ids" not in frames:
        return set()
    out = set()
    for ids, tr in zip(frames["object_ids"], frames["transparent"]):
        if ids is None or tr is None:
            continue
        out.update(str(o) for o, t in zip(ids, tr) if t)
    return out


def _lead(run, met) -> str:
    from graspforge.report.html import _e, _kv_table

    info = _info(run)
    frames = run.table("frames")
    tr_ids = _transparent_ids(frames)
    by_split = info.get("test_frames_by_split") or {}
    split_txt = " / ".join(f"{by_split.get(s, '–')}" for s in _SPLITS)
    unseen = info.get("unseen_objects")
    unseen_txt = (", ".join(f"{o}{' (transparent)' if o in tr_ids else ''}" for o in unseen)
                  if unseen else "none" if unseen == [] else "–")
    backgrounds = "–"
    if frames is not None and "background" in frames:
        counts = frames["background"].fillna("unknown").value_counts()
        backgrounds = ", ".join(f"{k} {int(v)}" for k, v in sorted(counts.items()))
    ratios = _ratios(met)
    forest = run.param({}, ("transparent_study", "forest")) or {}
    target = run.param("transparent", ("transparent_study", "target"))
    items = [("frames: training / test", f"{info.get('n_train_frames', '–')} / {info.get('n_test_frames', '–')}"),
             ("test frames: seen / unseen shapes / reflective background", split_txt),
             ("test frames where success is possible (count for success)",
              info.get("frames_with_possible_success", "–")),
             ("candidates: training / test",
              f"{info.get('n_train_candidates', '–')} / {info.get('n_test_candidates', '–')}"),
             ("held-out (unseen) objects", unseen_txt),
             ("transparent objects", ", ".join(sorted(tr_ids)) or "–"),
             ("frames per background", backgrounds),
             ("missing-depth ratios r", ", ".join(_r(r) for r in ratios) or "–"),
             ("budget per method", f"{forest.get('n_trees', 60)} trees (a fusion: half per model)")]
    pick = ("among the candidates on transparent objects" if target == "transparent" else "among all candidates")
    text = (
        "<p>Depth completion with a per-pixel confidence c (METHODS H2), descriptors weighted by c (H3) and a "
        "gated fusion of an appearance and a geometry model (H4), against RGB only, raw depth, completed depth "
        "without c, c as plain extra features (concatenation) and the same two models mixed with a constant "
        "weight (no gate), all under one instance-wise split and one tree budget (H5). A test frame's "
        f"<b>success</b> at missing ratio r: the method's top-1 candidate ({_e(pick)}, highest calibrated "
        "probability) is feasible; only frames with at least one feasible such candidate count, and r of each "
        "transparent object's valid depth is removed as blobs at test time only. Splits: <b>seen</b> (training "
        "objects and backgrounds), <b>unseen</b> (shows a held-out object) and <b>reflective</b> (the held-out "
        "background). <b>Every outcome here is simulation</b>: transparent objects are rendered with a sensor "
        "model (lost, see-through or noisy depth, H1) and feasibility is the ground-truth label of the "
        "candidate (robust, collision-free, reachable), not a robot's grasp; the numbers say how the method "
        "behaves on this rendered data, not whether the paper's real-robot figures reproduce.</p>")
    return text + _kv_table(items)


# --- 2. example frames ---------------------------------------------------------------------------

def select_example_frames(counts: dict[str, int], split: dict[str, str] | None = None,
                          n: int = _N_EXAMPLES) -> list[str]:
    """Frame ids of the examples, most transparent pixels first: the best frame of each split
    (seen, unseen, reflective) present, then the next by count; ties by frame id; only frames
    with a transparent pixel."""
    split = split or {}
    ranked = sorted((f for f, c in counts.items() if c > 0), key=lambda f: (-int(counts[f]), str(f)))
    chosen: list[str] = []
    for s in _SPLITS:
        best = next((f for f in ranked if split.get(f) == s), None)
        if best is not None and len(chosen) < n:
            chosen.append(best)
    for f in ranked:
        if len(chosen) >= n:
            break
        if f not in chosen:
            chosen.append(f)
    return sorted(chosen, key=lambda f: (-int(counts[f]), str(f)))


def _transparent_mask(masks: np.ndarray, transparent) -> np.ndarray:
    labels = [k + 1 for k, t in enumerate([] if transparent is None else list(transparent)) if t]
    if not labels:
        return np.zeros(masks.shape, bool)
    return np.isin(masks, labels)


def _crop(mask: np.ndarray, aspect: float = 0.75) -> tuple[int, int, int, int]:
    """(i0, i1, j0, j1): a box around ``mask`` with a margin, aspect h:w, inside the image."""
    H, W = mask.shape
    ii, jj = np.nonzero(mask)
    if ii.size == 0:
        return 0, H, 0, W
    y0, y1 = ii.min() - _CROP_MARGIN_PX, ii.max() + _CROP_MARGIN_PX
    x0, x1 = jj.min() - _CROP_MARGIN_PX, jj.max() + _CROP_MARGIN_PX
    w = max(x1 - x0, (y1 - y0) / aspect, _CROP_MIN_PX)
    w = min(w, W, H / aspect)
    h = aspect * w
    cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
    j0 = int(np.clip(round(cx - w / 2), 0, W - round(w)))
    i0 = int(np.clip(round(cy - h / 2), 0, H - round(h)))
    return i0, i0 + int(round(h)), j0, j0 + int(round(w))


def _examples(run) -> str:
    from matplotlib import colormaps
    from matplotlib.patches import Patch

    from graspforge.report.html import _absent, _e, _img, _new_figure

    if not run.has("frames"):
        return _absent("Frame images (frames)")
    frames = run.table("frames")
    if frames is None or frames.empty or "transparent" not in frames:
        return _absent("Transparent flags of the frames (frames.transparent)")
    fr = frames.set_index(frames["frame_id"].astype(str))
    sel = run.table("transparent_selections")
    split: dict[str, str] = {}
    if sel is not None and not sel.empty:
        split = {str(f): str(s) for f, s in zip(sel["frame_id"], sel["split"])}
        pool = sorted(split)
    else:  # no selections: any frame with a transparent object
        pool = sorted(fr.index[fr["transparent"].map(lambda t: t is not None and any(t))])
    if "has_completion" in fr:
        pool = [f for f in pool if f in fr.index and bool(fr.loc[f, "has_completion"])]
    pool = [f for f in pool if f in fr.index and fr.loc[f, "transparent"] is not None
            and any(fr.loc[f, "transparent"])][:_MAX_SCAN]
    if not pool:
        return '<p class="absent">No test frame with a transparent object and completed depth to show.</p>'
    arrays = run.arrays("frames")
    counts = {}
    for f in pool:
        counts[f] = int(_transparent_mask(np.asarray(arrays[f]["masks"][...]), fr.loc[f, "transparent"]).sum())
    chosen = select_example_frames(counts, split)
    if not chosen:
        return '<p class="absent">No test frame shows a transparent pixel.</p>'
    gated = {}
    if sel is not None and not sel.empty:
        g = sel[(sel["method"] == "gated") & np.isclose(sel["missing_ratio"].astype(float), 0.0)]
        gated = {str(f): bool(v) for f, v in zip(g["frame_id"], g["feasible"])}
    nrow = len(chosen)
    fig = _new_figure(4 * _PANEL_IN + 1.2, nrow * _PANEL_IN * 0.75 + 0.55)
    axes = fig.subplots(nrow, 4, squeeze=False)
    depth_cmap = colormaps["viridis"].with_extremes(bad=_HOLE)
    completed_cmap = colormaps["viridis"].with_extremes(bad=_NOT_FILLED)
    conf_cmap = colormaps["gray"]
    caps = []
    for k, fid in enumerate(chosen):
        a = arrays[fid]
        names = set(a.keys())
        color = np.asarray(a["color"][...]) if "color" in names else None
        raw = np.asarray(a["depth"][...], dtype=np.float32)
        comp = np.asarray(a["depth_completed"][...], dtype=np.float32) if "depth_completed" in names else None
        conf = np.asarray(a["confidence"][...], dtype=np.float32) if "confidence" in names else None
        tmask = _transparent_mask(np.asarray(a["masks"][...]), fr.loc[fid, "transparent"])
        i0, i1, j0, j1 = _crop(tmask)
        crop = (slice(i0, i1), slice(j0, j1))
        ext = (j0 - 0.5, j1 - 0.5, i1 - 0.5, i0 - 0.5)
        vals = [raw[crop][np.isfinite(raw[crop])]]
        if comp is not None:
            vals.append(comp[crop][np.isfinite(comp[crop])])
        vals = np.concatenate(vals) if any(v.size for v in vals) else np.array([0.0, 1.0])
        vmin, vmax = (float(np.percentile(vals, 1)), float(np.percentile(vals, 99))) if vals.size else (0.0, 1.0)
        if not vmax > vmin:
            vmax = vmin + 1e-3
        ax = axes[k]
        if color is not None:
            ax[0].imshow(color[crop], extent=ext, interpolation="antialiased")
        else:
            ax[0].set_facecolor("#bdbdbd")
        im = ax[1].imshow(np.ma.masked_invalid(raw[crop]), extent=ext, cmap=depth_cmap, vmin=vmin, vmax=vmax,
                          interpolation="nearest")
        if comp is not None and np.isfinite(comp[crop]).any():
            ax[2].imshow(np.ma.masked_invalid(comp[crop]), extent=ext, cmap=completed_cmap, vmin=vmin, vmax=vmax,
                         interpolation="nearest")
        else:
            ax[2].text(0.5, 0.5, "no completion", ha="center", va="center", fontsize=7, transform=ax[2].transAxes)
        if conf is not None and np.isfinite(conf[crop]).any():
            ic = ax[3].imshow(np.nan_to_num(conf[crop], nan=0.0), extent=ext, cmap=conf_cmap, vmin=0.0, vmax=1.0,
                              interpolation="antialiased")
        else:
            ic = None
            ax[3].text(0.5, 0.5, "no confidence", ha="center", va="center", fontsize=7, transform=ax[3].transAxes)
        for a_ in ax:
            if tmask[crop].any():
                a_.contour(np.arange(j0, j1), np.arange(i0, i1), tmask[crop].astype(float), levels=[0.5],
                           colors=_OUTLINE, linewidths=0.6)
            a_.set_xlim(j0 - 0.5, j1 - 0.5)
            a_.set_ylim(i1 - 0.5, i0 - 0.5)
            a_.set_xticks([])
            a_.set_yticks([])
        cb = fig.colorbar(im, ax=list(ax[1:3]), fraction=0.04, pad=0.01, aspect=14)
        cb.ax.tick_params(labelsize=6)
        cb.set_label("depth (m)", fontsize=6)
        if ic is not None:
            cb2 = fig.colorbar(ic, ax=ax[3], fraction=0.08, pad=0.01, aspect=14)
            cb2.ax.tick_params(labelsize=6)
            cb2.set_label("c", fontsize=6)
        sp = split.get(fid, "–")
        ax[0].set_ylabel(f"{fid}\n{sp}", fontsize=6.5)
        # shares over the transparent pixels
        n_t = int(tmask.sum())
        holes = float(np.mean(~np.isfinite(raw[tmask]))) if n_t else float("nan")
        c_t = float(np.nanmean(conf[tmask])) if conf is not None and n_t and np.isfinite(conf[tmask]).any() \
            else float("nan")
        bg = fr.loc[fid, "background"] if "background" in fr else None
        outcome = gated.get(fid)
        caps.append(f"<b>{_e(fid)}</b> ({_e(sp)}, {_e(bg or 'background unknown')}): {n_t} transparent pixels, "
                    f"{_pct(holes)} of them without raw depth, mean c there "
                    + (f"{c_t:.2f}" if math.isfinite(c_t) else "–")
                    + ("" if outcome is None else
                       f"; gated top-1 at r = 0 {'feasible' if outcome else 'infeasible'}"))
    for j, title in enumerate(("colour", "raw depth (red: no depth)", "completed depth", "confidence c")):
        axes[0][j].set_title(title, fontsize=7.5)
    fig.legend(handles=[Patch(facecolor=_HOLE, label="no raw depth"),
                        Patch(facecolor=_NOT_FILLED, label="not completed (outside the workspace)"),
                        Patch(facecolor="none", edgecolor=_OUTLINE, label="transparent objects (outline)")],
               loc="outside lower center", ncols=3, fontsize=7, frameon=False)
    cap = (f"{len(chosen)} test frames with the most transparent pixels (the best of each split first), cropped "
           "around their transparent objects (outlined in pink). Raw and completed depth share one colour scale "
           "per row (1st–99th percentile of the crop); the confidence runs from 0 (black) to 1 (white). "
           + "; ".join(caps) + ".")
    return _img(fig, "transparent_examples", f"{len(chosen)} example frames: colour, raw depth, completed depth "
                "and confidence", cap, palette=True)


# --- 3. depth confidence ------------------------------------------------------------------------

def _confidence(met) -> str:
    from graspforge.report.html import _absent, _f, _table

    allp = _rows(met, "confidence_auc")
    trp = _rows(met, "confidence_auc_transparent")
    if allp.empty and trp.empty:
        return _absent("The confidence's ROC-AUC for wrong depth (transparent_metrics, metric confidence_auc)")
    ratios = sorted({round(float(x), 6) for x in _concat(allp, trp)["missing_ratio"]})
    rows = []
    for r in ratios:
        a = _first(_rows(allp, "confidence_auc", ratio=r))
        t = _first(_rows(trp, "confidence_auc_transparent", ratio=r))
        rows.append([_r(r), _f(a and a["value"]), _f(t and t["value"]), _pct(a and a["extra"]),
                     _pct(t and t["extra"]), int(a["n"]) if a else "–", int(t["n"]) if t else "–"])
    table = _table(["missing ratio r", "ROC-AUC, all pixels", "ROC-AUC, transparent pixels",
                    "wrong depth %, all", "wrong depth %, transparent", "pixels, all", "pixels, transparent"],
                   rows, num_cols=set(range(1, 7)))
    a0 = _first(_rows(allp, "confidence_auc", ratio=0.0))
    t0 = _first(_rows(trp, "confidence_auc_transparent", ratio=0.0))
    bits = []
    if a0:
        bits.append(f"{_f(a0['value'])} over all workspace pixels with depth ({_pct(a0['extra'])} of them wrong)")
    if t0:
        bits.append(f"{_f(t0['value'])} over the transparent objects' pixels ({_pct(t0['extra'])} wrong)")
    verdict = ""
    if t0 and math.isfinite(t0["value"]):
        v = float(t0["value"])
        verdict = (" On transparent pixels the confidence separates wrong from right depth well."
                   if v >= 0.8 else " On transparent pixels it separates them only moderately." if v >= 0.65
                   else " On transparent pixels it barely separates them: a weak cue for the gate.")
    text = ("<p>How well 1 − c flags wrong depth (|measured − true| &gt; 1 cm, against the noise-free rendered "
            "depth), as a ROC-AUC pooled over the frames' histograms (ties in a bin count half; 0.5 = chance). "
            + ("Nominal (r = 0): " + "; ".join(bits) + "." if bits else "No nominal row.") + verdict
            + " Later rows: after r of each transparent object's valid depth was removed (removed pixels are "
              "no longer measured, so they leave the counts).</p>")
    return text + table


def _concat(*frames):
    import pandas as pd

    return pd.concat([f for f in frames if f is not None and not f.empty] or [frames[0]], ignore_index=True)


def _first(m):
    return None if m is None or m.empty else m.iloc[0].to_dict()


# --- 4. success --------------------------------------------------------------------------------

def _success(run, met) -> str:
    from graspforge.report.html import _absent, _table

    succ = _rows(met, "success", split="test")
    if succ.empty:
        return _absent("Grasp success (transparent_metrics, metric success)")
    methods = method_order(succ["method"].unique())
    present = _ratios(met)
    shown = [r for r in _RATIOS if any(math.isclose(r, x) for x in present)] or present[:4]
    header = ["method"]
    for r in shown:
        header.append(f"r = {_r(r)}: success % [95 % CI]")
        if any(r in PAPER_SUCCESS[m] for m in PAPER_SUCCESS):
            header.append(f"paper, r = {_r(r)}")
    rows = []
    for m in methods:
        row = [_LABEL.get(m, m)]
        for r in shown:
            row.append(_cell(_one(met, "success", m, "test", r)))
            if any(r in PAPER_SUCCESS[x] for x in PAPER_SUCCESS):
                paper = PAPER_SUCCESS.get(m, {}).get(r)
                row.append(f"{paper:.1f}" if paper is not None else "–")
        rows.append(row)
    out = [_table(header, rows, num_cols=set(range(1, len(header))))]
    n0 = _one(met, "success", methods[-1] if "gated" not in methods else "gated", "test", shown[0])
    out.append('<p class="note">Wilson 95 % intervals over '
               + (f"{int(n0['n'])} test frames" if n0 else "the test frames")
               + ". The paper's figures (papers/001) are real-robot grasp success of the full method and of "
                 "concatenation; its other baselines are not quoted.</p>")
    out.append(_line_sentence(met))
    out.append(_ordering(met, methods, shown))
    out.append(_guard("The sweep figure", lambda: _sweep_figure(met, methods)))
    out.append("<p><b>Success by test split</b> (nominal and r = 50 %, Wilson intervals):</p>")
    out.append(_by_split(met, methods))
    return "".join(out)


def _line_sentence(met) -> str:
    from graspforge.report.html import _e, _isnum

    line = _rows(met, "holds_line", method="gated")
    if line.empty:
        return '<p class="absent">The 80 % check at r = 50 % (holds_line): not in this run.</p>'
    r = line.iloc[0].to_dict()
    thr = 0.8
    if str(r.get("setting", "")).startswith("line="):
        try:
            thr = float(r["setting"].split("=", 1)[1])
        except ValueError:
            pass
    s = _one(met, "success", "gated", "test", float(r["missing_ratio"]))
    val = pct_ci(s["value"], s["lo"], s["hi"]) if s else pct_ci(np.nan, r["lo"], r["hi"])
    held = bool(_isnum(r["value"]) and float(r["value"]) >= 0.5)
    lo, hi = r.get("lo"), r.get("hi")
    settled = ""
    if _isnum(lo) and _isnum(hi):
        if float(lo) >= thr:
            settled = " The whole interval lies above the line."
        elif float(hi) < thr:
            settled = " The whole interval lies below the line."
        else:
            settled = (f" The interval includes {100 * thr:.0f} %, so with {int(r['n'])} frames the data do not "
                       "settle it either way.")
    return (f"<p><b>Does the gated fusion hold {100 * thr:.0f} % at r = {_r(r['missing_ratio'])}?</b> "
            + ("<b>Yes</b>" if held else "<b>No</b>")
            + f": its success there is {_e(val)} % (Wilson 95 %)"
            + (f" over {int(r['n'])} frames" if _isnum(r.get("n")) else "") + "." + settled
            + " The paper reports 86.1 % at 50 % missing depth.</p>")


def _ordering(met, methods, shown) -> str:
    """gated > concat > every other baseline, and gated > no_gate, per ratio (point estimates)."""
    from graspforge.report.html import _e

    others = [m for m in ("rgb_only", "raw_depth", "completed") if m in methods]
    parts = []
    for r in shown:
        v = {m: (row["value"] if (row := _one(met, "success", m, "test", r)) else np.nan) for m in methods}
        checks = []
        if "gated" in v and "concat" in v:
            checks.append(("gated", "concat"))
        if "concat" in v:
            checks += [("concat", o) for o in others]
        if "gated" in v and "no_gate" in v:
            checks.append(("gated", "no_gate"))
        held, failed = [], []
        for a, b in checks:
            x, y = 100 * v[a], 100 * v[b]
            if not (math.isfinite(x) and math.isfinite(y)):
                continue
            (held if x > y else failed).append(f"{_LABEL.get(a, a)} &gt; {_LABEL.get(b, b)} ({x:.1f} vs {y:.1f})")
        if not held and not failed:
            continue
        txt = f"<b>r = {_e(_r(r))}</b>: "
        if not failed:
            txt += "the ordering holds."
        else:
            txt += "it does <b>not</b> hold (a tie counts as not holding); it fails for " + "; ".join(failed) + "."
        parts.append(txt)
    if not parts:
        return ""
    return ("<p>The paper's ordering is gated fusion &gt; concatenation &gt; the other baselines, and the gate "
            "beats a constant mix (gated &gt; no gate). In this run (point estimates; the paired tests below say "
            "which differences the data support): " + " ".join(parts) + "</p>")


def _sweep_figure(met, methods) -> str:
    from graspforge.report.html import _img, _new_figure

    succ = _rows(met, "success", split="test")
    fig = _new_figure(6.4, 4.4)
    ax = fig.add_subplot()
    notes = []
    drawn = [m for m in methods if not succ[(succ["method"] == m) & succ["value"].notna()].empty]
    span = 100 * float(np.nanmax(succ["missing_ratio"])) if len(succ) else 0.0
    for k, m in enumerate(drawn):
        s = succ[(succ["method"] == m) & succ["value"].notna()].sort_values("missing_ratio")
        x = 100 * s["missing_ratio"].to_numpy(float)
        # a small sideways dodge, so that methods with equal success stay visible
        dx = (k - 0.5 * (len(drawn) - 1)) * 0.008 * max(span, 10.0)
        v, lo, hi = (100 * s[c].to_numpy(float) for c in ("value", "lo", "hi"))
        col = _COLOR.get(m, "#555555")
        gated = m == "gated"
        # the method thick and underneath: a baseline on the same values shows inside it
        ax.plot(x + dx, v, "o-", color=col, lw=3.2 if gated else 1.3, ms=5 if gated else 3.5,
                label=_LABEL.get(m, m), zorder=2 if gated else 3, alpha=0.85 if gated else 1.0)
        ok = np.isfinite(lo) & np.isfinite(hi)
        ax.fill_between(x[ok] + dx, lo[ok], hi[ok], color=col, alpha=0.16 if gated else 0.06, lw=0, zorder=1)
        notes.append(f"{_LABEL.get(m, m)} {v[0]:.1f} → {v[-1]:.1f} %")
    for m, pts in PAPER_SUCCESS.items():
        if m not in methods:
            continue
        xs = sorted(pts)
        ax.plot([100 * x for x in xs], [pts[x] for x in xs], "s", ms=6, mfc="none", mec=_COLOR[m], mew=1.3,
                ls=":", color=_COLOR[m], lw=0.9, label=f"paper: {_LABEL[m].split(' (')[0]}")
    ax.axhline(80, color="#d62728", ls="--", lw=1.0)
    ax.text(0.99, 80, "80 % line", color="#d62728", fontsize=7, ha="right", va="bottom",
            transform=ax.get_yaxis_transform())
    ax.set(xlabel="missing depth on transparent objects, r (%)", ylabel="grasp success (%)",
           title="Success of the top-1 candidate under the missing-depth sweep")
    ax.set_ylim(max(0, ax.get_ylim()[0]), min(100, max(ax.get_ylim()[1], 92)))
    ax.title.set_fontsize(9)
    ax.tick_params(labelsize=7)
    ax.grid(alpha=0.3)
    fig.legend(*ax.get_legend_handles_labels(), fontsize=7, ncols=3, loc="outside lower center", frameon=False)
    cap = ("Success per method and missing ratio with Wilson 95 % bands; open squares are the paper's figures "
           "(full method, concatenation), the dashed red line the 80 % the gated fusion should hold at r = 50 %. "
           "From r = 0 to the largest r: " + "; ".join(notes) + ".")
    return _img(fig, "transparent_sweep", "Grasp success against the missing-depth ratio, one line per method", cap)


def _by_split(met, methods) -> str:
    from graspforge.report.html import _table

    ratios = [r for r in (0.0, 0.5) if not _rows(met, "success", ratio=r).empty]
    splits = [s for s in _SPLITS if not _rows(met, "success", split=s).empty]
    if not splits:
        return '<p class="absent">Success per test split: not in this run.</p>'
    header = ["method"] + [f"{_SPLIT_LABEL[s]}, r = {_r(r)}" for r in ratios for s in splits]
    rows = [[_LABEL.get(m, m)] + [_cell(_one(met, "success", m, s, r)) for r in ratios for s in splits]
            for m in methods]
    n = []
    for s in splits:
        row = _one(met, "success", "gated" if "gated" in methods else methods[0], s, 0.0)
        if row is not None:
            n.append(f"{_SPLIT_LABEL[s]} {int(row['n'])}")
    return (_table(header, rows, num_cols=set(range(1, len(header))))
            + ('<p class="note">Frames counted per split: ' + ", ".join(n) + ".</p>" if n else ""))


def _tests(run) -> str:
    """One row per reference method, one column per missing ratio: the success difference
    (gated − reference, points) and its Holm-adjusted p; ``*`` marks p (Holm) < 0.05."""
    from graspforge.report.html import _absent, _p, _table

    comp = run.table("transparent_comparisons")
    if comp is None or comp.empty:
        return _absent("Paired tests (transparent_comparisons)")
    refs = method_order(comp["reference"].unique())
    ratios = sorted({round(float(x), 6) for x in comp["missing_ratio"]})
    rows, n_sig, n_pos, n_neg = [], 0, 0, 0
    for ref in refs:
        c = comp[comp["reference"] == ref]
        meth = c["method"].iloc[0]
        row = [f"{_LABEL.get(meth, meth)} − {_LABEL.get(ref, ref)}"]
        for r in ratios:
            hit = c[np.isclose(c["missing_ratio"].astype(float), r)]
            if hit.empty:
                row.append("–")
                continue
            h = hit.iloc[0]
            sig = _finite(h["p_holm"]) and h["p_holm"] < 0.05
            if sig:
                n_sig += 1
                n_pos += bool(h["difference"] > 0)
                n_neg += bool(h["difference"] < 0)
            diff = f"{100 * h['difference']:+.1f}" if _finite(h["difference"]) else "–"
            row.append(f"{diff} (p {_p(h['p_holm'])}){' *' if sig else ''}")
        rows.append(row)
    out = _table(["difference of"] + [f"r = {_r(r)}" for r in ratios], rows, num_cols=set(range(1, len(ratios) + 1)))
    n = len(comp)
    frames = sorted({int(x) for x in comp["n_frames"]})
    kinds = ", ".join(f"{k} {int(v)}" for k, v in sorted(comp["test"].value_counts().items()))
    if n_sig:
        verdict = (f"{n_sig} of {n} differences are significant at 5 % after Holm (marked *): {n_pos} in favour of "
                   f"the gated fusion, {n_neg} against it.")
    else:
        verdict = (f"none of the {n} differences is significant at 5 % after Holm: on this data the gated fusion "
                   "cannot be told apart from its baselines.")
    return (out + "<p>Cells: success difference in points (gated − reference, over the frames both methods "
            "count) and the Holm-adjusted p of an exact (or Monte-Carlo) paired sign-flip test of per-frame "
            "success; Holm over the whole family of the gated fusion against every other method at every "
            f"missing ratio ({n} tests; frames per test: {', '.join(map(str, frames))}; tests: {kinds}). "
            + verdict + "</p>")


def _finite(x) -> bool:
    from graspforge.report.html import _isnum

    return _isnum(x)


# --- 5. calibration ------------------------------------------------------------------------------

def _calibration(run, met) -> str:
    from graspforge.report.html import _absent, _e, _f, _table

    ece = _rows(met, "ece")
    if ece.empty:
        out = [_absent("ECE and ROC-AUC (transparent_metrics, metrics ece and auc)")]
    else:
        methods = method_order(ece["method"].unique())
        rows = []
        for m in methods:
            e, a = _one(met, "ece", m), _one(met, "auc", m)
            rows.append([_LABEL.get(m, m), _frac_ci(e), f"{PAPER_ECE[m]:.3f}" if m in PAPER_ECE else "–",
                         _frac_ci(a), int(e["n"]) if e else "–"])
        out = [_table(["method", "ECE [95 % CI]", "paper ECE", "ROC-AUC [95 % CI]", "test candidates"], rows,
                      num_cols={1, 2, 3, 4})]
        eg, en = _one(met, "ece", "gated"), _one(met, "ece", "no_gate")
        txt = ("<p>Nominal test candidates (r = 0), ECE over 10 equal-frequency bins of the calibrated probability, "
               "95 % cluster-bootstrap intervals over frames. The paper reports 0.041 for the full method against "
               "0.069 without gating.")
        if eg and en and _finite(eg["value"]) and _finite(en["value"]):
            a, b = f"{eg['value']:.3f}", f"{en['value']:.3f}"
            word = ("level with it (to three decimals)" if a == b else "lower, as in the paper"
                    if eg["value"] < en["value"] else "<b>not</b> lower, unlike the paper")
            overlap = not (eg["lo"] > en["hi"] or en["lo"] > eg["hi"]) if _finite(eg["lo"]) and _finite(en["lo"]) \
                else True
            txt += (f" Here the gated fusion's ECE is {_f(eg['value'])} against {_f(en['value'])} without the gate: "
                    + word
                    + ("; the intervals overlap, so the data do not separate them." if overlap
                       else "; the intervals are disjoint."))
        out.append(txt + "</p>")
        out.append(_gates(run, met))
    out.append(_guard("The reliability diagram", lambda: _reliability(met)))
    ap = _rows(met, "ap")
    if ap.empty:
        out.append(_absent("AP per split (transparent_metrics, metric ap)"))
    else:
        methods = method_order(ap["method"].unique())
        splits = [s for s in _SPLITS if (ap["split"] == s).any()]
        rows = []
        for m in methods:
            row = [_LABEL.get(m, m)]
            for s in splits:
                r = _one(met, "ap", m, s)
                row.append(_frac_ci(r))
            rows.append(row)
        ns = []
        for s in splits:
            r = _one(met, "ap", methods[-1], s)
            if r is not None:
                ns.append(f"{_SPLIT_LABEL[s]} {int(r['n'])}")
        out.append("<p><b>Average precision per test split</b> (nominal test candidates; the unseen column holds "
                   "the held-out objects' candidates, the seen column the others of non-reflective frames):</p>")
        out.append(_table(["method"] + [f"AP, {_SPLIT_LABEL[s]} [95 % CI]" for s in splits], rows,
                          num_cols=set(range(1, len(splits) + 1))))
        out.append('<p class="note">Candidates per split: ' + _e(", ".join(ns))
                   + ". – : a split with one class only (AP undefined).</p>")
    return "".join(out)


def _gates(run, met) -> str:
    from graspforge.report.html import _e

    gw = _rows(met, "gate_weight", split="train")
    if gw.empty:
        return ""
    bits = []
    for m in ("gated", "no_gate"):
        w = gw[gw["method"] == m].sort_values("setting")
        if w.empty:
            continue
        vals = ", ".join(f"{s} = {v:+.2f}" for s, v in zip(w["setting"], w["value"]))
        if m == "no_gate" and len(w) == 1:
            g = 1 / (1 + math.exp(-float(w["value"].iloc[0])))
            vals += f" (constant weight g = {g:.2f} on the geometry model)"
        bits.append(f"{_LABEL[m]}: {vals}")
    w2 = gw[(gw["method"] == "gated") & (gw["setting"] == "w2")]["value"]
    sign = ""
    if len(w2) and _finite(w2.iloc[0]):
        sign = (" Here w2 &gt; 0: the gate leans on the geometry model where depth is confident, as designed."
                if w2.iloc[0] > 0 else " Here w2 ≤ 0: the fitted gate does <b>not</b> lean on the geometry model "
                "where depth is confident; on this data the confidence does not steer the fusion as designed.")
    return ('<p class="note">Gate weights fitted on the training frames\' out-of-fold predictions, '
            "g = logistic(w0 + w1·p_app + w2·c̄), c̄ the candidate's mean depth confidence: "
            + _e("; ".join(bits)) + "." + sign + "</p>")


def _reliability(met) -> str:
    from graspforge.report.html import _img, _new_figure

    rel = _rows(met, "reliability", split="test")
    if rel.empty:
        return '<p class="absent">Reliability bins (transparent_metrics, metric reliability): not in this run.</p>'
    methods = [m for m in ("gated", "no_gate", "concat") if (rel["method"] == m).any()]
    methods = methods or method_order(rel["method"].unique())[:3]
    fig = _new_figure(4.4, 4.2)
    ax = fig.add_subplot()
    ax.plot([0, 1], [0, 1], "k--", lw=0.8, label="perfectly calibrated")
    for m in methods:
        r = rel[rel["method"] == m].copy()
        r["_k"] = r["setting"].str.extract(r"bin=(\d+)", expand=False).astype(float)
        r = r.sort_values("_k")
        x, y, n = r["extra"].to_numpy(float), r["value"].to_numpy(float), r["n"].to_numpy(float)
        ok = np.isfinite(x) & np.isfinite(y)
        e = _one(met, "ece", m)
        lab = _LABEL.get(m, m) + (f" (ECE {e['value']:.3f})" if e and _finite(e["value"]) else "")
        ax.plot(x[ok], y[ok], "o-", color=_COLOR.get(m, "#555555"), lw=2.0 if m == "gated" else 1.2, ms=4,
                label=lab)
    top = float(np.nanmax(np.r_[rel["extra"].to_numpy(float), rel["value"].to_numpy(float), 0.0]))
    lim = 1.0 if top > 0.6 else max(0.1, math.ceil(11 * top) / 10)   # zoom where every bin lies low
    ax.set(xlim=(0, lim), ylim=(0, lim), xlabel="mean predicted probability (bin)", ylabel="observed feasible share",
           title="Reliability, nominal test candidates" + ("" if lim == 1.0 else f" (axes to {lim:g})"))
    ax.title.set_fontsize(9)
    ax.tick_params(labelsize=7)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper left")
    return _img(fig, "transparent_reliability", "Reliability diagram of the gated fusion and its ablations",
                "Ten equal-frequency bins of the calibrated probability (each point one bin, about the same number "
                "of candidates): observed feasible share against mean predicted probability. Points on the diagonal "
                "are calibrated; the gated fusion against the constant mix (no gate) and concatenation.")


# --- 6. rejection ------------------------------------------------------------------------------

def _thr(setting: str) -> float:
    try:
        return float(str(setting).split("=", 1)[1])
    except (IndexError, ValueError):
        return float("nan")


def _rejection_curve(met, m: str, r: float):
    sh = _rows(met, "rejection_share", m, "test", r)
    su = _rows(met, "rejection_success", m, "test", r)
    if sh.empty or su.empty:
        return None
    a = sh[["setting", "value"]].rename(columns={"value": "share"})
    b = su[["setting", "value", "lo", "hi", "n"]]
    j = a.merge(b, on="setting")
    j["t"] = j["setting"].map(_thr)
    return j.sort_values("t")


def _rejection(met) -> str:
    from graspforge.report.html import _absent, _img, _new_figure, _table

    if _rows(met, "rejection_success").empty:
        return _absent("The rejection sweep (transparent_metrics, metrics rejection_share / rejection_success)")
    ratios = [r for r in (0.0, 0.5) if not _rows(met, "rejection_success", ratio=r).empty]
    if not ratios:
        ratios = sorted({round(float(x), 6) for x in _rows(met, "rejection_success")["missing_ratio"]})[:2]
    methods = method_order(_rows(met, "rejection_success")["method"].unique())

    def figure() -> str:
        fig = _new_figure(3.4 * len(ratios) + 0.4, 3.9)
        axes = fig.subplots(1, len(ratios), sharey=True, squeeze=False)[0]
        for ax, r in zip(axes, ratios):
            for m in methods:
                c = _rejection_curve(met, m, r)
                if c is None:
                    continue
                c = c[c["value"].notna()]
                g = m == "gated"
                ax.plot(100 * c["share"], 100 * c["value"], "o-", ms=4.5 if g else 3, lw=3.2 if g else 1.1,
                        alpha=0.85 if g else 1.0, zorder=2 if g else 3, color=_COLOR.get(m, "#555555"),
                        label=_LABEL.get(m, m))
            ax.set_title(f"r = {_r(r)}", fontsize=9)
            ax.set_xlabel("top-1 rejected (%)", fontsize=8)
            ax.tick_params(labelsize=7)
            ax.grid(alpha=0.3)
        axes[0].set_ylabel("success of the accepted (%)", fontsize=8)
        fig.legend(*axes[0].get_legend_handles_labels(), fontsize=7, ncols=3, loc="outside lower center",
                   frameon=False)
        return _img(fig, "transparent_rejection", "Success of the accepted top-1 against the share rejected",
                    "Each point is a threshold t on the top-1 candidate's calibrated probability (the frame's grasp "
                    "is rejected when p &lt; t; t from 0 upward, left to right): the share of frames rejected and the "
                    "success over those accepted. A curve that rises as it moves right means the probability ranks "
                    "the frames' grasps; the gated fusion should rise most at r = 50 %.")

    out = [_guard("The rejection figure", figure)]
    m = "gated" if "gated" in methods else methods[-1]
    curves = {r: _rejection_curve(met, m, r) for r in ratios}
    ts = sorted({t for c in curves.values() if c is not None for t in c["t"]})
    header = ["threshold t"]
    for r in ratios:
        header += [f"r = {_r(r)}: rejected %", f"r = {_r(r)}: success of accepted % [95 % CI]"]
    rows = []
    for t in ts:
        row = [f"{t:g}"]
        for r in ratios:
            c = curves[r]
            hit = None if c is None else c[np.isclose(c["t"], t)]
            if hit is None or hit.empty:
                row += ["–", "–"]
            else:
                h = hit.iloc[0]
                row += [f"{100 * h['share']:.1f}" if _finite(h["share"]) else "–", pct_ci(h["value"], h["lo"], h["hi"])]
        rows.append(row)
    out.append(f"<p><b>{_cap(_LABEL.get(m, m))}</b>, the rejection sweep in numbers:</p>")
    out.append(_table(header, rows, num_cols=set(range(1, len(header)))))
    return "".join(out)
