"""The report's physics section (METHODS A6): simulated grasp outcomes against PFC.

:func:`physics_section` reads the run's ``grasp_sim`` and ``robustness`` datasets and shows the
sim success rate and failure modes, the ROC-AUC of PFC as a score for sim success with a
cluster-bootstrap interval over objects, the sim success rate per PFC decile (a reliability
view) and the failure modes by object. The HTML helpers are imported from
:mod:`graspforge.report.html` inside the function (that module imports this one lazily).
"""
from __future__ import annotations

import numpy as np

__all__ = ["physics_section", "decile_table"]

#: resamples of the cluster bootstrap of the AUC (fixed seed: the report is deterministic)
_N_RESAMPLES = 1000
_MODES = ("none", "collision", "missed", "slipped", "dropped")


def decile_table(pfc: np.ndarray, success: np.ndarray) -> list[tuple[int, float, float, int, float]]:
    """(decile, PFC low, PFC high, grasps, sim success rate) for equal-frequency PFC deciles."""
    pfc = np.asarray(pfc, dtype=float)
    success = np.asarray(success, dtype=float)
    if not len(pfc):
        return []
    edges = np.quantile(pfc, np.linspace(0, 1, 11))
    dec = np.clip(np.searchsorted(edges, pfc, side="right") - 1, 0, 9)
    out = []
    for d in range(10):
        k = dec == d
        if k.any():
            out.append((d + 1, float(pfc[k].min()), float(pfc[k].max()), int(k.sum()), float(success[k].mean())))
    return out


def physics_section(run) -> str:
    from graspforge.report.html import _absent, _ci, _e, _f, _img, _kv_table, _new_figure, _table
    from graspforge.stages.models.statistics import cluster_bootstrap

    sim = run.table("grasp_sim")
    if sim is None or sim.empty:
        return _absent("Simulated grasps (the physics check is off: convex_parts.enabled)")
    modes = sim["failure_mode"].value_counts()
    items = [("simulated grasps", len(sim)), ("objects", sim["object_id"].nunique()),
             ("success rate", _f(sim["success"].mean())),
             ("user grasps", int((sim["origin"] != "antipodal").sum()))]
    items += [(f"failure: {m}", int(modes.get(m, 0))) for m in _MODES[1:]]
    closed = sim["displacement_m"].notna() & sim["success"]
    if closed.any():
        items.append(("median displacement in hand (successes)", f"{1e3 * sim.loc[closed, 'displacement_m'].median():.2f} mm"))
    out = [_kv_table(items)]
    rob = run.table("robustness")
    if rob is None or rob.empty:
        out.append(_absent("PFC of the simulated grasps (no robustness labels)"))
    else:
        j = sim.merge(rob[["grasp_id", "pfc"]], on="grasp_id", how="inner")
        rows = []
        for label, keep in (("all simulated grasps", np.ones(len(j), bool)),
                            ("placed without collision", (j["failure_mode"] != "collision").to_numpy())):
            y = j["success"].to_numpy()[keep].astype(int)
            if len(set(y)) < 2:
                rows.append([label, int(keep.sum()), "– (one class)"])
                continue
            b = cluster_bootstrap("roc_auc", y, j["pfc"].to_numpy()[keep], j["object_id"].to_numpy()[keep],
                                  n_resamples=_N_RESAMPLES, rng=np.random.default_rng(0))
            rows.append([label, int(keep.sum()), _ci(b.estimate, b.low, b.high)])
        out.append(_table(["grasps", "n", "ROC-AUC of PFC for sim success [95 % CI, objects resampled]"],
                          rows, num_cols={1}))
        dec = decile_table(j["pfc"].to_numpy(), j["success"].to_numpy())
        out.append(_table(["PFC decile", "PFC range", "grasps", "sim success rate"],
                          [[d, f"{lo:.2f}–{hi:.2f}", n, _f(r)] for d, lo, hi, n, r in dec], num_cols={0, 2, 3}))
        if dec:
            fig = _new_figure(5.0, 3.6)
            ax = fig.add_subplot()
            mids = [0.5 * (lo + hi) for _, lo, hi, _, _ in dec]
            ax.plot([0, 1], [0, 1], color="#bbbbbb", lw=1, ls="--")
            ax.plot(mids, [r for *_, r in dec], "o-", color="#1f77b4")
            ax.set(xlim=(0, 1), ylim=(0, 1.02), xlabel="PFC (decile midpoint)", ylabel="sim success rate",
                   title="Sim success by PFC decile")
            ax.grid(alpha=0.3)
            out.append(_img(fig, "physics_deciles", "Sim success rate per PFC decile",
                            "Share of simulated grasps that held through lift and shake, per equal-frequency "
                            "decile of their PFC (METHODS A3); the dashed line is PFC = success rate."))
    by = sim.groupby("object_id")["failure_mode"].value_counts().unstack(fill_value=0)
    by = by.reindex(columns=[m for m in _MODES if m in by.columns])
    rows = [[_e(o)] + [int(v) for v in r] for o, r in by.iterrows()]
    out.append(_table(["object"] + list(by.columns), rows, num_cols=set(range(1, len(by.columns) + 1))))
    return "".join(out)
