"""The report's grasp-rectangle section (METHODS G, papers/004): the cascaded rectangle forests.

:func:`rectangles_section` reads the run's ``rectangle_metrics``, ``rectangle_comparisons``,
``rectangle_predictions``, ``rectangles`` (ground truth), ``frames`` and ``object_categories``
and the ``rectangle_forest`` stage's info in the manifest, and shows:

1. a lead: frames, frames with a positive rectangle, objects, classes, the splits and what
   "correct" means (within 30° and Jaccard > 0.25 of a positive rectangle, G1);
2. rectangle accuracy per variant and split with 95 % cluster-bootstrap intervals beside the
   paper's Cornell figures (G5), the physical check of the top-1 rectangles
   (``feasible_share``), a check of the paper's ordering on each split and the Holm-adjusted
   paired tests;
3. recognition accuracy per map subset (RGB, depth, RGB-D) and level;
4. the sweeps present in the run (β on both splits; ω, trees, depth on the image split);
5. example frames: a deterministic choice of correct and wrong ``fused`` top-1 rectangles on
   the image split (single-object and bin frames when both exist), cropped around the
   rectangles, ground truth and the predictions of three variants drawn in fixed colours.

Numbers are percentages (accuracy and shares × 100, one decimal). The HTML helpers are imported
from :mod:`graspforge.report.html` inside the functions (that module imports this one lazily).
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np

__all__ = ["rectangles_section", "PAPER_RECTANGLES", "PAPER_BASELINES", "select_example_frames",
           "pct_ci", "variant_order"]

#: papers/004 on Cornell (METHODS G5): rectangle accuracy in %, (image-wise, object-wise)
PAPER_RECTANGLES = {"surfel_only": (75.3, 77.1), "object_only": (84.7, 84.8), "fused": (86.8, 86.2),
                    "selective": (88.2, 87.5)}
#: the paper's baselines, not run here
PAPER_BASELINES = {"Lenz et al.": (73.9, 75.6), "Redmon & Angelova": (88.0, 87.1)}

_VARIANTS = ("surfel_only", "object_only", "fused", "fused_mode", "selective", "rect_regressor", "scene_forest")
_LABEL = {"surfel_only": "surfel only", "object_only": "object only", "fused": "fused (β)",
          "fused_mode": "fused, mixture modes", "selective": "selective (free space)",
          "rect_regressor": "baseline: scikit-learn multi-output forest",
          "scene_forest": "baseline: scene forest's best candidate"}
_SPLITS = ("image", "object")
_MAPS = (("rgb", "RGB"), ("depth", "depth"), ("rgbd", "RGB-D"))
_LEVELS = ("object_only", "surfel_only", "fused")

# drawing colours: all in report.html._palette_png's fixed palette, so they survive quantisation
_TRUTH = "#2ca02c"        # green: ground-truth positive rectangles
_DRAWN = (("fused", "#fde725", "-"), ("selective", "#ff66db", "-"), ("object_only", "#ffffff", "--"))
_N_EXAMPLES = 6
_PANEL_IN = 2.5           # inches per example panel (250 px at 100 dpi)
_CROP_MARGIN_PX = 30
_CROP_MIN_PX = 150


def variant_order(variants) -> list[str]:
    known = [v for v in _VARIANTS if v in set(variants)]
    return known + sorted(set(variants) - set(_VARIANTS))


def pct_ci(value: Any, lo: Any, hi: Any) -> str:
    """A share as ``"50.0 [40.7, 59.3]"`` (percent, one decimal)."""
    from graspforge.report.html import _ci, _isnum

    if not _isnum(value):
        return "–"
    return _ci(100 * float(value), 100 * float(lo) if _isnum(lo) else lo, 100 * float(hi) if _isnum(hi) else hi, 1)


def _metric(met, split: str, variant: str, setting: str, metric: str):
    """The one ``rectangle_metrics`` row as a dict, or None."""
    m = met[(met["split"] == split) & (met["variant"] == variant) & (met["setting"] == setting)
            & (met["metric"] == metric)]
    return None if m.empty else m.iloc[0].to_dict()


def _cell(row) -> str:
    return "–" if row is None else pct_ci(row["value"], row["lo"], row["hi"])


def _cap(text: str) -> str:
    return text[:1].upper() + text[1:]


def _info(run) -> dict:
    ds = (run.manifest.get("dataset_stages") or {}).get("rectangle_forest") or {}
    return ds.get("info") or {}


def rectangles_section(run) -> str:
    from graspforge.report.html import _absent

    met = run.table("rectangle_metrics")
    if met is None or met.empty:
        return _absent("Rectangle metrics (rectangle_metrics)")
    met = met.copy()
    met["setting"] = met["setting"].fillna("")
    out = [_lead(run, met), "<h3>Rectangle accuracy</h3>", _accuracy(run, met),
           "<h3>Recognition accuracy by map subset</h3>", _recognition(run, met),
           "<h3>Sweeps</h3>", _sweeps(run, met), "<h3>Example frames</h3>"]
    try:
        out.append(_examples(run))
    except Exception as exc:  # the figures never hide the tables
        out.append(f'<p class="section-error">The example frames could not be drawn: '
                   f"{type(exc).__name__}: {exc}</p>")
    return "".join(out)


# --- 1. lead -----------------------------------------------------------------------------------

def _frame_kinds(run, frame_ids) -> tuple[int, int]:
    """(single-object frames, frames of several objects) among ``frame_ids``."""
    fr = run.table("frames")
    if fr is None or "object_ids" not in fr:
        return 0, 0
    fr = fr[fr["frame_id"].isin(set(frame_ids))]
    n = fr["object_ids"].map(lambda x: 0 if x is None else len(x))
    return int((n == 1).sum()), int((n > 1).sum())


def _lead(run, met) -> str:
    from graspforge.report.html import _e, _kv_table

    info = _info(run)
    pred = run.table("rectangle_predictions")
    tested = set() if pred is None else set(pred["frame_id"])
    n_single, n_multi = _frame_kinds(run, tested)
    n_folds = run.param(5, ("rectangle_forest", "n_folds"))
    beta = run.param(0.6, ("rectangle_forest", "beta"))
    forest = run.param({}, ("rectangle_forest", "forest")) or {}
    classes = info.get("classes") or []
    source = info.get("class_source")
    cls_txt = (f"{len(classes)} categories (object-wise split: unseen instances of seen categories)"
               if source == "category" else
               f"{len(classes)} classes = object ids (no category for every object: instance recognition)"
               if source == "object_id" else "–")
    items = [("frames evaluated", info.get("n_frames", len(tested) or "–")),
             ("… single-object / several objects", f"{n_single} / {n_multi}"),
             ("frames with a positive rectangle (count for accuracy)", info.get("frames_with_truth", "–")),
             ("objects", info.get("n_objects", "–")),
             ("classes", cls_txt),
             ("object hypotheses / surfels",
              f"{info.get('n_object_rows', '–')} / {info.get('n_surfel_rows', '–')}"),
             ("forests", f"{forest.get('n_trees', '–')} trees, depth {forest.get('max_depth', '–')}, "
                         f"ω = {forest.get('omega', '–')}, β = {beta}"),
             ("object-split frames left out (objects of several folds)", info.get("object_split_mixed_frames", "–")),
             ("scene-forest fold agreement", _pct(info.get("scene_forest_fold_agreement")))]
    text = (
        "<p>The cascaded surfel + object forests of papers/004 (METHODS G3–G5), evaluated out of fold on "
        f"rendered frames. Each frame's prediction is the rectangle of its most confident object hypothesis "
        "(top-1); it is <b>correct</b> when its closing angle is within 30° (mod 180°) of a ground-truth "
        "positive rectangle and their Jaccard index exceeds 0.25. Positives are the frame's <i>feasible</i> "
        "candidates (robust, collision-free, reachable), so the ground truth is physical, not hand-drawn; "
        "only frames with at least one positive count for rectangle accuracy. Splits: "
        f"<b>image-wise</b> ({_e(n_folds)} folds of frames, intervals resample frames) and <b>object-wise</b> "
        f"({_e(n_folds)} folds of objects stratified by category, intervals resample objects). "
        "<b>These are simulation proxies</b> of the paper's Cornell results (real photographs with hand-labelled "
        "rectangles): the numbers say how the method behaves on this rendered data, not whether the paper's "
        "figures reproduce.</p>")
    return text + _kv_table(items)


def _pct(x: Any) -> str:
    from graspforge.report.html import _isnum

    return f"{100 * float(x):.1f} %" if _isnum(x) else "–"


# --- 2. accuracy table, ordering, tests ----------------------------------------------------------

def _accuracy(run, met) -> str:
    from graspforge.report.html import _absent, _e, _f, _p, _table

    acc = met[(met["setting"] == "") & (met["metric"] == "rectangle_accuracy")]
    variants = variant_order(acc["variant"].unique())
    splits = [s for s in _SPLITS if (acc["split"] == s).any()]
    header = ["variant"]
    for s in splits:
        header += [f"{s}-wise accuracy % [95 % CI]", f"paper {s}-wise %"]
    header += [f"feasible top-1 %, {s}-wise" for s in splits]
    rows = []
    for v in variants:
        r = [_LABEL.get(v, v)]
        for k, s in enumerate(splits):
            r.append(_cell(_metric(met, s, v, "", "rectangle_accuracy")))
            paper = PAPER_RECTANGLES.get(v)
            r.append(f"{paper[_SPLITS.index(s)]:.1f}" if paper else "–")
        for s in splits:
            r.append(_cell(_metric(met, s, v, "", "feasible_share")))
        rows.append(r)
    for name, (pi, po) in PAPER_BASELINES.items():
        r = [f"{name} (paper only, not run here)"]
        for s in splits:
            r += ["–", f"{(pi, po)[_SPLITS.index(s)]:.1f}"]
        r += ["–"] * len(splits)
        rows.append(r)
    num = set(range(1, len(header)))
    out = [_table(header, rows, num_cols=num)]
    n_txt = []
    for s in splits:
        r = _metric(met, s, "fused", "", "rectangle_accuracy") or _metric(met, s, variants[0], "", "rectangle_accuracy")
        f = _metric(met, s, "fused", "", "feasible_share")
        if r is not None:
            n_txt.append(f"{s}-wise, accuracy over {int(r['n_rows'])} frames with a positive"
                         + (f" ({int(r['n_clusters'])} objects as clusters)" if s == "object" else "")
                         + (f", feasible share over all {int(f['n_rows'])} tested frames" if f is not None else ""))
    matched = met[(met["setting"] == "") & (met["metric"] == "matched_share")]
    m_txt = (f" Between {100 * matched['value'].min():.1f} % and {100 * matched['value'].max():.1f} % of the "
             "top-1 rectangles match some candidate at all (<code>matched_share</code>)." if len(matched) else "")
    out.append(
        '<p class="note">Accuracy: share of frames with a positive rectangle whose top-1 rectangle is correct '
        "(30° / Jaccard 0.25). Feasible top-1: share of tested frames whose top-1 rectangle's best-matching "
        "candidate (within 30°, largest Jaccard above 0.25) is feasible in simulation, the physical check no "
        "rectangle dataset offers." + m_txt + " " + _cap(_e("; ".join(n_txt))) + ". The paper's own baselines "
        "(Lenz et al., Redmon &amp; Angelova) are quoted, not run; the two baselines run here share the "
        "split and the top-1 hypothesis rule.</p>")
    out.append(_ordering(met, splits) + _physical_and_baselines(met, splits))
    comp = run.table("rectangle_comparisons")
    if comp is None or comp.empty:
        out.append(_absent("Paired tests (rectangle_comparisons)"))
    else:
        comp = comp.sort_values(["split", "variant", "reference"])
        rows = [[r.split, f"{_LABEL.get(r.variant, r.variant)} − {_LABEL.get(r.reference, r.reference)}",
                 f"{100 * r.difference:+.1f}" if math.isfinite(r.difference) else "–", _p(r.p_value), _p(r.p_holm),
                 int(r.n_clusters), r.method] for r in comp.itertuples()]
        sig = ["sig" if _f(r.p_holm) != "–" and r.p_holm < 0.05 else "" for r in comp.itertuples()]
        out.append(_table(["split", "difference of", "accuracy difference (points)", "p", "p (Holm)", "clusters",
                           "test"], rows, num_cols={2, 3, 4, 5}, row_class=sig))
        n_sig = sum(bool(s) for s in sig)
        out.append(
            "<p>Paired sign-flip tests of per-cluster accuracy (frames image-wise, objects object-wise), "
            "Holm-adjusted within each split: "
            + (f"{n_sig} of {len(sig)} differences are significant at 5 % (highlighted)." if n_sig else
               f"none of the {len(sig)} differences is significant at 5 %: on this data the fusion and the "
               "selective grasp cannot be told apart from either single level.") + "</p>")
    return "".join(out)


def _physical_and_baselines(met, splits) -> str:
    """Sentences: the feasible share against the accuracy, the cascade against the baselines run."""
    main = met[met["setting"] == ""]
    acc = main[main["metric"] == "rectangle_accuracy"]
    feas = main[main["metric"] == "feasible_share"]
    bits = []
    if len(acc) and len(feas):
        a_lo, a_hi = 100 * acc["value"].min(), 100 * acc["value"].max()
        f_lo, f_hi = 100 * feas["value"].min(), 100 * feas["value"].max()
        bits.append(f"The physical check is far stricter than the rectangle metric: {f_lo:.1f}–{f_hi:.1f} % of "
                    f"the top-1 rectangles are feasible grasps against {a_lo:.1f}–{a_hi:.1f} % correct rectangles"
                    if f_hi < a_lo else
                    f"Feasible top-1 shares range over {f_lo:.1f}–{f_hi:.1f} %, rectangle accuracy over "
                    f"{a_lo:.1f}–{a_hi:.1f} %")
    cascade = [v for v in ("surfel_only", "object_only", "fused", "fused_mode", "selective")]
    for s in splits:
        a = acc[acc["split"] == s].set_index("variant")
        mine = a.loc[[v for v in cascade if v in a.index]]
        mine = mine[mine["value"].notna()]  # a split without a frame holding a positive: NaN
        if mine.empty:
            continue
        best = mine["value"].idxmax()
        for b in ("rect_regressor", "scene_forest"):
            if b not in a.index:
                continue
            rb, rm = a.loc[b], mine.loc[best]
            sep = rb["lo"] > rm["hi"] or rm["lo"] > rb["hi"]
            word = "above" if rb["value"] > rm["value"] else "below" if rb["value"] < rm["value"] else "level with"
            bits.append(f"{_cap(s)}-wise the {_LABEL[b].split(': ')[1]} ({100 * rb['value']:.1f} %) is {word} the "
                        f"best cascade variant ({_LABEL.get(best, best)}, {100 * rm['value']:.1f} %)"
                        + (", with disjoint intervals" if sep else ", within the intervals"))
    from graspforge.report.html import _e

    return "<p>" + _e(". ".join(bits)) + ".</p>" if bits else ""


def _ordering(met, splits) -> str:
    """Check selective ≥ fused > object-only > surfel-only (point estimates) on each split."""
    from graspforge.report.html import _e

    pairs = (("selective", "fused", "≥"), ("fused", "object_only", ">"), ("object_only", "surfel_only", ">"))
    parts = []
    for s in splits:
        val = {v: _metric(met, s, v, "", "rectangle_accuracy") for v in ("selective", "fused", "object_only",
                                                                         "surfel_only")}
        held, failed, overlap = [], [], True
        for a, b, op in pairs:
            ra, rb = val[a], val[b]
            if ra is None or rb is None:
                continue
            x, y = 100 * ra["value"], 100 * rb["value"]
            ok = x >= y if op == "≥" else x > y
            (held if ok else failed).append(f"{_LABEL.get(a, a)} {op} {_LABEL.get(b, b)} ({x:.1f} vs {y:.1f})")
            overlap &= not (ra["lo"] > rb["hi"] or rb["lo"] > ra["hi"])
        if not held and not failed:
            continue
        txt = f"<b>{_e(_cap(s))}-wise</b>: "
        if not failed:
            txt += "the paper's ordering holds: " + _e("; ".join(held)) + "."
        else:
            txt += ("the paper's ordering does <b>not</b> hold; it fails for " + _e("; ".join(failed))
                    + (f", and holds for {_e('; '.join(held))}" if held else "") + ".")
        if overlap:
            txt += " All these intervals overlap, so the data do not separate the four variants either way."
        parts.append(txt)
    if not parts:
        return ""
    return ("<p>The paper finds selective ≥ fused &gt; object-only &gt; surfel-only on both splits; in this run: "
            + " ".join(parts) + "</p>")


# --- 3. recognition ----------------------------------------------------------------------------

def _recognition(run, met) -> str:
    from graspforge.report.html import _absent, _e, _table

    rec = met[met["metric"] == "recognition_accuracy"]
    if rec.empty:
        return _absent("Recognition accuracy (rectangle_metrics, metric recognition_accuracy)")
    splits = [s for s in _SPLITS if (rec["split"] == s).any()]
    maps = [(k, lab) for k, lab in _MAPS if (rec["setting"] == f"maps={k}").any()]
    header = ["level"] + [f"{s}-wise, {lab}" for s in splits for _, lab in maps]
    levels = [v for v in _LEVELS if (rec["variant"] == v).any()]
    levels += sorted(set(rec["variant"]) - set(levels))
    rows = [[_LABEL.get(v, v)] + [_cell(_metric(met, s, v, f"maps={k}", "recognition_accuracy"))
                                  for s in splits for k, _ in maps] for v in levels]
    out = [_table(header, rows, num_cols=set(range(1, len(header))))]
    info = _info(run)
    n_cls = len(info.get("classes") or [])
    bits = []
    for s in splits:
        best = None
        for v in levels:
            for k, lab in maps:
                r = _metric(met, s, v, f"maps={k}", "recognition_accuracy")
                if r is not None and (best is None or r["value"] > best[0]):
                    best = (r["value"], v, lab)
        if best:
            bits.append(f"{s}-wise the best is {_LABEL.get(best[1], best[1])} on {best[2]} "
                        f"({100 * best[0]:.1f} %)")
    chance = f" (chance with {n_cls} classes: {100 / n_cls:.1f} %)" if n_cls else ""
    if info.get("class_source") == "object_id":
        split_txt = ("Classes are object ids here, so object-wise the test objects' classes never occur in "
                     "training: object-wise recognition measures nothing and only the image-wise columns are "
                     "informative.")
    else:
        split_txt = ("Object-wise, unseen objects must be recognised from other instances of their category, "
                     "so the drop from image-wise to object-wise shows how far the forests recognise instances "
                     "rather than categories.")
    out.append("<p>Share of object hypotheses whose most probable class is right, per map subset the forests "
               f"were fitted on{_e(chance)}. " + _cap(_e("; ".join(bits))) + ". " + split_txt + "</p>")
    return "".join(out)


# --- 4. sweeps ---------------------------------------------------------------------------------

def _sweep(met, split: str, prefix: str, main_x: Any, metric: str = "rectangle_accuracy"):
    """(x, value, lo, hi) of the ``prefix=x`` settings of ``fused`` plus the main setting at ``main_x``."""
    from graspforge.report.html import _isnum

    m = met[(met["split"] == split) & (met["variant"] == "fused") & (met["metric"] == metric)]
    pts = {}
    for r in m.itertuples():
        if r.setting.startswith(prefix + "="):
            try:
                pts[float(r.setting.split("=", 1)[1])] = (r.value, r.lo, r.hi, False)
            except ValueError:
                continue
    if not pts:
        return None
    main = m[m["setting"] == ""]
    if len(main) and _isnum(main_x) and float(main_x) not in pts:
        r = main.iloc[0]
        pts[float(main_x)] = (r["value"], r["lo"], r["hi"], True)
    xs = sorted(pts)
    return (np.asarray(xs), np.asarray([pts[x][0] for x in xs], float), np.asarray([pts[x][1] for x in xs], float),
            np.asarray([pts[x][2] for x in xs], float), np.asarray([pts[x][3] for x in xs], bool))


def _sweeps(run, met) -> str:
    from graspforge.report.html import _img, _new_figure

    forest = run.param({}, ("rectangle_forest", "forest")) or {}
    beta = run.param(0.6, ("rectangle_forest", "beta"))
    specs = [("beta", "β (object-level weight)", beta, _SPLITS),
             ("omega", "ω (rectangle weight, refit)", forest.get("omega", 0.6), ("image",)),
             ("trees", "number of trees", forest.get("n_trees"), _SPLITS),
             ("depth", "maximum depth (refit)", forest.get("max_depth"), ("image",))]
    found = []
    for key, label, main_x, splits in specs:
        curves = {s: c for s in splits if (c := _sweep(met, s, key, main_x)) is not None}
        if curves:
            found.append((key, label, curves))
    if not found:
        return '<p class="absent">No sweep (β, ω, trees, depth) in this run.</p>'
    colours = {"image": "#1f77b4", "object": "#ff7f0e"}
    fig = _new_figure(2.6 * len(found), 2.5)
    axes = fig.subplots(1, len(found), sharey=True, squeeze=False)[0]
    notes = []
    for ax, (key, label, curves) in zip(axes, found):
        for k, (s, (x, v, lo, hi, is_main)) in enumerate(curves.items()):
            dx = (k - 0.5 * (len(curves) - 1)) * 0.012 * (x.max() - x.min() if x.size > 1 else 1)
            ax.errorbar(x + dx, 100 * v, yerr=[100 * (v - lo), 100 * (hi - v)], fmt="o-", ms=3.5, lw=1.2,
                        capsize=2, color=colours.get(s, "#555555"), label=f"{s}-wise")
            if is_main.any():
                ax.plot(x[is_main] + dx, 100 * v[is_main], "s", ms=7, mfc="none", mec="black", mew=1.0)
            if not np.isfinite(v).any():
                continue
            best = int(np.nanargmax(v))
            overl = bool(np.all(lo <= hi[best]) and np.all(hi >= lo[best]))
            notes.append(f"{label.split(' (')[0]}, {s}-wise: {100 * v.min():.1f}–{100 * v.max():.1f} %, best at "
                         f"{x[best]:g}" + ("; every interval overlaps the best one" if overl else
                                           "; some intervals exclude the best one"))
        ax.set_xlabel(label, fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("fused rectangle accuracy (%)", fontsize=8)
    axes[0].legend(fontsize=7, frameon=False)
    names = ", ".join(key if key != "beta" else "β" for key, _, _ in found).replace("omega", "ω")
    missing = [k for k, *_ in specs if k not in {f[0] for f in found}]
    cap = (f"Fused rectangle accuracy over the {names} sweep{'s' if len(found) > 1 else ''} with 95 % "
           "cluster-bootstrap intervals; the open square is the main setting. β needs no refit; ω and depth are "
           "refits on the image split; trees are prefixes of the main forests. "
           + "; ".join(notes) + "."
           + (f" Not in this run: {', '.join(missing)}." if missing else ""))
    return _img(fig, "rectangle_sweeps", "Fused rectangle accuracy over the parameter sweeps", cap)


# --- 5. example frames ---------------------------------------------------------------------------

def select_example_frames(pred, frames=None, n: int = _N_EXAMPLES) -> list[str]:
    """Frame ids of the examples: image split, ``fused`` top-1 on frames with a positive rectangle;
    in frame-id order, alternately a correct and a wrong one, single-object frames first and up to
    a third bin frames (several objects) when the frames table says which are which."""
    p = pred[(pred["split"] == "image") & (pred["variant"] == "fused") & (pred["n_truth"] > 0)]
    p = p.sort_values("frame_id")
    multi: set[str] = set()
    if frames is not None and "object_ids" in frames:
        k = frames["object_ids"].map(lambda x: 0 if x is None else len(x)) > 1
        multi = set(frames.loc[k, "frame_id"])
    groups = {}
    for is_multi in (False, True):
        q = p[p["frame_id"].isin(multi) == is_multi]
        groups[is_multi] = ([str(f) for f in q.loc[q["correct"] == True, "frame_id"]],  # noqa: E712
                            [str(f) for f in q.loc[q["correct"] != True, "frame_id"]])  # noqa: E712
    n_multi = min(n // 3, sum(map(len, groups[True])))
    out: list[str] = []

    def take(is_multi: bool, k: int) -> None:
        good, bad = (list(x) for x in groups[is_multi])
        while k > 0 and (good or bad):
            for pool in (good, bad):
                if k > 0 and pool:
                    f = pool.pop(0)
                    if f not in out:
                        out.append(f)
                        k -= 1

    take(True, n_multi)
    take(False, n - len(out))
    take(True, n - len(out))
    return out


def _corners(x) -> np.ndarray:
    return np.asarray(list(x), dtype=np.float64).reshape(4, 2)


def _draw_rect(ax, c: np.ndarray, colour: str, ls: str, lw: float, halo) -> None:
    """The rectangle's outline; the jaw plates (edges 1→2 and 3→0) thicker."""
    loop = np.vstack([c, c[:1]])
    ax.plot(loop[:, 0], loop[:, 1], ls, color=colour, lw=lw, path_effects=halo, zorder=3)
    for a, b in ((1, 2), (3, 0)):
        ax.plot(c[[a, b], 0], c[[a, b], 1], "-", color=colour, lw=lw + 1.4, path_effects=halo, zorder=3,
                solid_capstyle="butt")


def _examples(run) -> str:
    from matplotlib import patheffects
    from matplotlib.lines import Line2D

    from graspforge.report.html import _absent, _e, _img, _new_figure

    pred = run.table("rectangle_predictions")
    if pred is None or pred.empty:
        return _absent("Predicted rectangles (rectangle_predictions)")
    if not run.has("frames"):
        return _absent("Frame images (frames)")
    frames = run.table("frames")
    chosen = select_example_frames(pred, frames)
    if not chosen:
        return '<p class="absent">No image-split frame with a positive rectangle to show.</p>'
    truth = run.rows("rectangles", [("frame_id", "in", chosen)], ["frame_id", "corners", "positive"])
    cat = run.table("object_categories")
    category = {} if cat is None else dict(zip(cat["object_id"], cat["category"]))
    multi = {str(f): (0 if o is None else len(o)) for f, o in zip(frames["frame_id"], frames["object_ids"])} \
        if "object_ids" in frames else {}
    p = pred[(pred["split"] == "image") & pred["frame_id"].isin(chosen)]
    arrays = run.arrays("frames")
    ncol = min(3, len(chosen))
    nrow = math.ceil(len(chosen) / ncol)
    fig = _new_figure(_PANEL_IN * ncol, _PANEL_IN * 0.86 * nrow + 0.35)
    axes = fig.subplots(nrow, ncol, squeeze=False).ravel()
    halo = [patheffects.withStroke(linewidth=2.6, foreground="black")]
    caps = []
    for ax, fid in zip(axes, chosen):
        names = set(arrays[fid].keys())
        img = np.asarray(arrays[fid]["color"][...]) if "color" in names else \
            np.asarray(arrays[fid]["depth"][...], dtype=np.float32)
        H, W = img.shape[:2]
        pos = truth[(truth["frame_id"] == fid) & truth["positive"].astype(bool)]
        rects = [_corners(c) for c in pos["corners"]]
        mine = {r.variant: r for r in p[p["frame_id"] == fid].itertuples()}
        drawn = [(v, col, ls, _corners(mine[v].corners)) for v, col, ls in _DRAWN if v in mine]
        pts = np.vstack(rects + [d[3] for d in drawn]) if rects or drawn else np.array([[W / 2, H / 2]])
        x0, y0 = pts.min(axis=0) - _CROP_MARGIN_PX
        x1, y1 = pts.max(axis=0) + _CROP_MARGIN_PX
        # at least _CROP_MIN_PX, aspect of the panel (w:h = 1:0.86), inside the image
        w = max(x1 - x0, (y1 - y0) / 0.86, _CROP_MIN_PX)
        h = 0.86 * w
        cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
        w, h = min(w, W), min(h, H)
        x0 = float(np.clip(cx - w / 2, 0, W - w))
        y0 = float(np.clip(cy - h / 2, 0, H - h))
        i0, i1 = int(math.floor(y0)), int(math.ceil(y0 + h))
        j0, j1 = int(math.floor(x0)), int(math.ceil(x0 + w))
        crop = img[i0:i1, j0:j1]
        ext = (j0 - 0.5, j1 - 0.5, i1 - 0.5, i0 - 0.5)
        if crop.ndim == 3:
            ax.imshow(crop, extent=ext, interpolation="antialiased")
        else:
            ax.imshow(np.where(np.isfinite(crop), crop, np.nan), extent=ext, cmap="gray_r")
        for c in rects:
            _draw_rect(ax, c, _TRUTH, "-", 0.9, halo)
        for v, col, ls, c in drawn:
            _draw_rect(ax, c, col, ls, 1.2, halo)
        ax.set_xlim(j0 - 0.5, j1 - 0.5)
        ax.set_ylim(i1 - 0.5, i0 - 0.5)
        ax.set_xticks([])
        ax.set_yticks([])
        fused = mine.get("fused")
        ok = None if fused is None else fused.correct
        mark = "correct" if ok is True else "wrong" if ok is False else "–"
        ax.set_title(f"{fid} · fused {mark}", fontsize=7.5, loc="left",
                     color="black" if ok is True else "#a00000")
        obj = None if fused is None else fused.object_id
        verdicts = ", ".join(f"{v} {'✓' if mine[v].correct is True else '✗'}" for v, _, _ in _DRAWN if v in mine)
        kind = f"bin, {multi[fid]} objects" if multi.get(fid, 1) > 1 else "single object"
        cat_txt = f" ({_e(category[obj])})" if category.get(obj) else ""
        caps.append(f"<b>{_e(fid)}</b> ({kind}): top-1 object {_e(obj or '–')}{cat_txt}, {len(rects)} positive "
                    f"rectangle{'s' if len(rects) != 1 else ''}; {_e(verdicts)}")
    for ax in axes[len(chosen):]:
        ax.set_axis_off()
    handles = [Line2D([], [], color=_TRUTH, lw=1.2, path_effects=halo, label="ground-truth positives")]
    handles += [Line2D([], [], color=col, ls=ls, lw=1.4, path_effects=halo, label=f"{v} top-1")
                for v, col, ls in _DRAWN]
    fig.legend(handles=handles, loc="outside lower center", ncols=4, fontsize=7, frameon=True,
               facecolor="#bdbdbd", edgecolor="none", framealpha=1.0, handlelength=2.4, columnspacing=1.2)
    cap = ("Image-split examples, chosen deterministically: frames with a positive rectangle in frame-id order, "
           "alternately a correct and a wrong fused prediction, single-object frames and up to a third bin "
           "frames. Each panel is cropped around the rectangles drawn; thick edges are the jaw plates, the thin "
           "edges run along the closing direction. ✓/✗: correct by the 30° / Jaccard 0.25 rule. "
           + "; ".join(caps) + ".")
    return _img(fig, "rectangle_examples", f"{len(chosen)} example frames with ground-truth and predicted "
                "grasp rectangles", cap, palette=True)
