"""The report's first-target section (METHODS I, papers/002): material-aware preselection in
stacked rigid–deformable clutter against its baselines.

:func:`targets_section` reads ``target_metrics``, ``target_comparisons``, ``target_outcomes``,
``targets`` and ``frames`` and shows: a lead (layouts, trials, types, what the outcomes mean and
that they are **simulation proxies**); example frames, one per layout type, with every object
outlined, the support graph drawn (an arrow from each object to what it rests on) and the
target each method chose; TSA / FSR / SDR per method with 95 % layout-cluster intervals beside
the paper's; TSA per layout type; the Holm-adjusted paired tests; whether the paper's ordering
holds; the ablation and ±20 % sensitivity tables. The HTML helpers are imported from
:mod:`graspforge.report.html` inside the functions (that module imports this one lazily).
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np

__all__ = ["targets_section", "ordering_holds"]

_METHODS = ("ours", "highest", "best_grasp")
_LABEL = {"ours": "ours (material-aware preselection)", "highest": "highest object (min depth)",
          "best_grasp": "best-scored grasp anywhere"}
_MARK = {"ours": ("*", "#d62728"), "highest": ("^", "#1f77b4"), "best_grasp": ("o", "#ff7f0e")}
_TYPES = ("rigid_on_deformable", "deformable_on_rigid", "adjacent", "multi_layer")
_METRIC_LABEL = {"tsa": "TSA ↑", "fsr": "FSR ↑", "sdr": "SDR ↓"}


def _pct(x: Any) -> str:
    try:
        x = float(x)
    except (TypeError, ValueError):
        return "–"
    return "–" if not math.isfinite(x) else f"{100 * x:.1f} %"


def _ci(row) -> str:
    return f"{_pct(row['value'])} [{_pct(row['lo'])}, {_pct(row['hi'])}]"


def _one(met, method, metric, layout_type="all", section="main"):
    m = met[(met.method == method) & (met.metric == metric) & (met.layout_type == layout_type)
            & (met.section == section)]
    return None if m.empty else m.iloc[0]


def ordering_holds(met) -> dict[str, bool | None]:
    """Whether the paper's ordering holds in the run: ours has the highest TSA and FSR and
    the lowest SDR of the three methods (None where a method is missing)."""
    out = {}
    for metric, better in (("tsa", max), ("fsr", max), ("sdr", min)):
        vals = {m: _one(met, m, metric) for m in _METHODS}
        if any(v is None for v in vals.values()):
            out[metric] = None
            continue
        best = better(float(v["value"]) for v in vals.values())
        others = [float(v["value"]) for k, v in vals.items() if k != "ours"]
        ours = float(vals["ours"]["value"])
        out[metric] = bool(ours == best and all(ours != o for o in others))
    return out


def targets_section(run) -> str:
    from graspforge.report.html import _absent

    met = run.table("target_metrics")
    if met is None or met.empty:
        return _absent("First-target metrics (target_metrics)")
    out = [_lead(run), "<h3>Example layouts</h3>", _guard("The example layouts", lambda: _examples(run)),
           "<h3>Outcomes per method</h3>", _main(met), "<h3>Target selection accuracy per layout type</h3>",
           _by_type(met), "<h3>Paired tests</h3>", _tests(run), "<h3>Ablations</h3>",
           _variants(met, "ablation"), "<h3>Sensitivity (±20 %)</h3>", _variants(met, "sensitivity")]
    return "".join(out)


def _guard(what: str, draw) -> str:
    from graspforge.report.html import _e

    try:
        return draw()
    except Exception as exc:  # a figure never hides the tables
        return (f'<p class="section-error">{_e(what)} could not be drawn: '
                f"{_e(type(exc).__name__)}: {_e(exc)}</p>")


def _lead(run) -> str:
    from graspforge.report.html import _kv_table

    info = ((run.manifest.get("dataset_stages") or {}).get("target_study") or {}).get("info") or {}
    out = run.table("target_outcomes")
    trials = "–"
    per_type = "–"
    if out is not None and not out.empty:
        o = out[out.method == "ours"]
        trials = str(int(o.groupby("layout_id").size().max()))
        per_type = ", ".join(f"{t} {int(n)}" for t, n in
                             o.drop_duplicates("layout_id").layout_type.value_counts().sort_index().items())
    items = [("layouts / frames", f"{info.get('n_layouts', '–')} / {info.get('n_frames', '–')}"),
             ("trials per layout (independent sensor noise)", trials),
             ("layouts per type", per_type)]
    return ("<p>Which object to grasp first in stacked rigid–deformable clutter (METHODS I): a simulated "
            "detector, the mask refinement, the six-term score with the pressed-risk block, against the "
            "highest object and the best-scored grasp anywhere. <strong>Every outcome is a simulation "
            "proxy</strong> decided from the scene's support graph and the candidates' ground-truth "
            "feasibility, not a robot trial: a target is <em>acceptable</em> when nothing rests on it, the "
            "first grasp <em>succeeds</em> when the best-scored candidate on a rigid target is feasible and "
            "no rigid object lies on it (a deformable target: when it is free), and a <em>severe "
            "disturbance</em> is any object resting on the target (it moves). Gripper contacts with "
            "neighbours are not counted as disturbance.</p>" + _kv_table(items))


def _examples(run) -> str:
    from matplotlib.patches import FancyArrowPatch
    from scipy import ndimage

    from graspforge.report.html import _absent, _img, _new_figure

    frames = run.table("frames")
    out = run.table("target_outcomes")
    if frames is None or out is None or out.empty or "scene_layout" not in frames:
        return _absent("Stacked frames (frames.scene_layout)")
    fr = frames.set_index(frames["frame_id"].astype(str))
    chosen = []
    for t in _TYPES:
        f = sorted(out[(out.layout_type == t) & (out.trial == 0)].frame_id.unique())
        if f:
            chosen.append(f[0])
    if not chosen:
        return '<p class="absent">No stacked layout to show.</p>'
    arrays = run.arrays("frames")
    fig = _new_figure(2.4 * len(chosen) + 0.4, 2.6)
    axes = fig.subplots(1, len(chosen), squeeze=False)[0]
    for ax, fid in zip(axes, chosen):
        color = np.asarray(arrays[fid]["color"][...])
        masks = np.asarray(arrays[fid]["masks"][...])
        row = fr.loc[fid]
        ids = list(row["object_ids"])
        ax.imshow(color, interpolation="nearest")
        cent = {}
        for k in range(1, len(ids) + 1):
            m = masks == k
            if not m.any():
                continue
            edge = m & ~ndimage.binary_erosion(m)
            vv, uu = np.nonzero(edge)
            ax.plot(uu, vv, ",", color="white", alpha=0.8)
            cy, cx = ndimage.center_of_mass(m)
            cent[k] = (cx, cy)
            ax.text(cx, cy, str(k), color="black", fontsize=6, ha="center", va="center",
                    bbox={"boxstyle": "round,pad=0.1", "fc": "white", "alpha": 0.7, "lw": 0})
        rests = row["rests_on"]
        for j, sup in enumerate([] if rests is None else list(rests), start=1):
            for s in [] if sup is None else list(sup):
                if j in cent and int(s) in cent:
                    ax.add_patch(FancyArrowPatch(cent[j], cent[int(s)], arrowstyle="->", color="yellow",
                                                 mutation_scale=8, lw=1.0))
        o = out[out.frame_id == fid].set_index("method")
        for dx, m in zip((-9, 0, 9), _METHODS):  # side by side: two methods may pick one target
            if m in o.index and int(o.loc[m, "target_label"]) in cent:
                mk, c = _MARK[m]
                x, y = cent[int(o.loc[m, "target_label"])]
                ax.plot([x + dx], [y - 10], mk, color=c, ms=7, mec="black", mew=0.5)
        vv, uu = np.nonzero(masks > 0)
        if len(vv):  # crop to the objects (a margin of 20 px)
            ax.set_xlim(max(uu.min() - 20, 0) - 0.5, min(uu.max() + 20, masks.shape[1] - 1) + 0.5)
            ax.set_ylim(min(vv.max() + 20, masks.shape[0] - 1) + 0.5, max(vv.min() - 20, 0) - 0.5)
        ax.set_title(str(row.get("scene_layout")).replace("_", " "), fontsize=8)
        ax.set_axis_off()
    legend = "; ".join(f"{_MARK[m][0]} {_LABEL[m]}" for m in _METHODS)
    return _img(fig, "target_examples", "stacked layouts with the chosen targets",
                "The first trial of one layout per type: objects outlined and numbered (mask labels), an "
                "arrow from each object to what it rests on (the support graph), the target each method "
                f"chose ({legend}).", palette=True)


def _main(met) -> str:
    from graspforge.report.html import _table

    rows = []
    for m in _METHODS:
        r = [_LABEL[m]]
        for metric in ("tsa", "fsr", "sdr"):
            x = _one(met, m, metric)
            r += [_ci(x) if x is not None else "–", _pct(x["paper"]) if x is not None else "–"]
        rows.append(r)
    hdr = ["method"] + [h for k in ("tsa", "fsr", "sdr") for h in (_METRIC_LABEL[k], "paper")]
    order = ordering_holds(met)
    txt = ", ".join(f"{_METRIC_LABEL[k].split()[0]} {'yes' if v else 'no' if v is not None else '–'}"
                    for k, v in order.items())
    return (_table(hdr, rows, num_cols=set(range(1, 7)))
            + f"<p>Does the paper's ordering hold here (ours best of the three)? {txt}.</p>")


def _by_type(met) -> str:
    from graspforge.report.html import _table

    rows = []
    for t in _TYPES:
        r = [t.replace("_", " ")]
        for m in _METHODS:
            x = _one(met, m, "tsa", t)
            r += [_ci(x) if x is not None else "–", _pct(x["paper"]) if x is not None else "–"]
        rows.append(r)
    hdr = ["layout type"] + [h for m in _METHODS for h in (m, "paper")]
    return _table(hdr, rows, num_cols=set(range(1, 7)))


def _tests(run) -> str:
    from graspforge.report.html import _absent, _table

    c = run.table("target_comparisons")
    if c is None or c.empty:
        return _absent("Paired tests (target_comparisons)")
    rows = [[f"ours − {r.reference}", r.metric.upper(), f"{100 * r.difference:+.1f} pp",
             f"{r.p_value:.4f}", f"{r.p_holm:.4f}", int(r.n_nonzero), r.test]
            for r in c.itertuples()]
    return (_table(["comparison", "outcome", "difference", "p (sign flip)", "p (Holm, 6)", "layouts ≠ 0",
                    "test"], rows, num_cols={2, 3, 4, 5})
            + "<p>Exact paired sign-flip tests on the per-layout count differences (over the trials).</p>")


def _variants(met, section: str) -> str:
    from graspforge.report.html import _absent, _table

    m = met[(met.section == section) & (met.layout_type == "all")]
    if m.empty:
        return _absent(f"The {section} variants")
    rows = []
    for v in dict.fromkeys(m.method):
        r = [v]
        for metric in ("tsa", "fsr", "sdr"):
            x = _one(met, v, metric, section=section)
            diff = "–" if x is None or x["difference"] is None or not np.isfinite(x["difference"]) \
                else f"{100 * float(x['difference']):+.1f} pp"
            r += [_ci(x) if x is not None else "–", diff]
        rows.append(r)
    hdr = ["variant"] + [h for k in ("tsa", "fsr", "sdr") for h in (_METRIC_LABEL[k], "vs ours")]
    return _table(hdr, rows, num_cols=set(range(1, 7)))
