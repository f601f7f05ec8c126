"""The run summary ``graspforge run`` prints: what the committed datasets hold, in a few lines.

It reads the committed datasets by name (objects, grasps, frames, candidates, models), the way an
analyst would, so it lives with the report rather than in the engine.
"""
from __future__ import annotations

def _descriptor_names() -> list[str]:
    from graspforge.schemas.descriptors import names

    return names()


def run_summary(store_root: str, result) -> str:
    """The lines ``graspforge run`` prints after a run (datasets, quality, timings)."""
    import pyarrow.compute as pc

    from graspforge.pipeline.store import Store

    store = Store(store_root)
    cur = store.current().get("datasets", {})
    lines = [f"run {result.run_id}: " + ("committed" if result.committed else "nothing new to commit")]

    def rows(name):
        return cur[name]["rows"] if name in cur else 0

    lines.append(f"  objects      {rows('objects')}")
    lines.append(f"  grasps       {rows('grasps')}")
    if "robustness" in cur and rows("robustness"):
        t = store.read_dataset("robustness", cur["robustness"], columns=["pfc"])
        lines.append(f"  mean pfc     {pc.mean(t['pfc']).as_py():.3f}  (profile "
                     f"{result.manifest['params'].get('robustness', {}).get('profile', '?')})")
    if "frames" in cur:
        lines.append(f"  frames       {rows('frames')}")
        lines.append(f"  candidates   {rows('candidates')}  ({len(_descriptor_names())} descriptors, "
                     f"{result.manifest['params'].get('replicas', {}).get('n_replicas', '?')} replicas each)")
    if "frame_diagnostics" in cur and rows("frame_diagnostics"):
        t = store.read_dataset("frame_diagnostics", cur["frame_diagnostics"],
                               columns=["frame_id", "candidates", "flagged", "reason"]).to_pylist()
        bad = [r for r in t if r["flagged"]]
        lines.append(f"  few cands    {len(bad)} of {len(t)} frame(s) below min_candidates"
                     + (":" if bad else ""))
        for r in bad[:10]:
            lines.append(f"    - {r['frame_id']} ({r['candidates']}): {r['reason']}")
        if len(bad) > 10:
            lines.append(f"    … {len(bad) - 10} more: graspforge query --store {store_root} "
                         "\"SELECT frame_id, candidates, reason FROM frame_diagnostics WHERE flagged\"")
    if "candidate_labels" in cur and rows("candidate_labels"):
        t = store.read_dataset("candidate_labels", cur["candidate_labels"], columns=["feasible"])
        share = pc.mean(pc.cast(t["feasible"], "int8")).as_py()
        lines.append(f"  feasible     {share:.1%} of {t.num_rows} labelled candidates (rendered scenes)")
    q = result.quarantined
    lines.append(f"  quarantined  {len(q)}")
    for r in q[:10]:
        lines.append(f"    - {r['entry']} [{r['stage']}]: {r['reason']}")
    if len(q) > 10:
        lines.append(f"    … {len(q) - 10} more: graspforge query --store {store_root} \"SELECT * FROM quarantine\"")
    from graspforge.pipeline.registry import stages as declared

    for s in declared().values():  # entries whose unit is usable but holds no rows
        empty = result.manifest.get(s.empty_note.key, []) if s.empty_note else []
        if empty:
            listed = ", ".join(empty[:6]) + (" …" if len(empty) > 6 else "")
            lines.append(f"  no rows      [{s.name}] " + s.empty_note.message.format(n=len(empty), entries=listed))
    if "grasp_coverage" in cur and rows("grasp_coverage"):  # each object short of grasps, and why
        t = store.read_dataset("grasp_coverage", cur["grasp_coverage"],
                               columns=["object_id", "n_sampled", "status", "reason"]).to_pylist()
        short = [r for r in t if r["status"] in ("none", "few")]
        if short:
            lines.append(f"  coverage     {len(t) - len(short)} of {len(t)} objects covered; short of grasps:")
            for r in short[:6]:
                lines.append(f"    - {r['object_id']} ({r['n_sampled']}): {r['reason']}")
            if len(short) > 6:
                lines.append(f"    … {len(short) - 6} more: graspforge query --store {store_root} "
                             "\"SELECT object_id, status, reason FROM grasp_coverage WHERE status <> 'covered'\"")
    lines += _model_lines(store, cur, result.manifest)
    computed = {k: v["computed"] for k, v in result.manifest["stages"].items()}
    lines.append("  computed     " + ", ".join(f"{k} {v}" for k, v in computed.items()))
    done = {k: v["status"] + (" (cached)" if v.get("cached") else "")
            for k, v in result.manifest.get("dataset_stages", {}).items()}
    if done:
        lines.append("  models       " + ", ".join(f"{k} {v}" for k, v in done.items()))
    lines.append(f"  wall time    {result.manifest['timings']['total_s']:.1f} s")
    lines.append(f"  store        {store.location}")
    lines.append(f"  manifest     {result.manifest_path}")
    lines.append(f"  query        graspforge query --store {store_root} "
                 "\"SELECT object_id, count(*) AS n, avg(pfc) AS pfc FROM robustness GROUP BY 1 ORDER BY 3 DESC\"")
    return "\n".join(lines)


def _model_lines(store, cur: dict, manifest: dict) -> list[str]:
    """Headline metrics with their 95 % intervals, and why a model stage was skipped."""
    lines = []
    if "metrics" in cur and cur["metrics"]["rows"]:
        m = store.read_dataset("metrics", cur["metrics"]).to_pylist()
        pick = {("scene", "forest", "clean", "f1"), ("scene", "forest", "clean", "roc_auc"),
                ("scene", "forest", "clean", "ece_width"), ("pfc", "forest", "clean", "mae"),
                ("pfc", "forest", "clean", "weighted_auc"), ("pfc", "median", "clean", "mae")}
        for r in m:
            if (r["path"], r["model"], r["condition"], r["metric"]) in pick:
                lines.append(f"  {r['path']:<5} {r['model']:<7} {r['metric']:<12} {r['value']:.3f} "
                             f"[{r['ci_low']:.3f}, {r['ci_high']:.3f}]  ({r['n_clusters']} "
                             f"{'scenes' if r['path'] == 'scene' else 'objects'})")
    for name, st in manifest.get("dataset_stages", {}).items():
        if st.get("status") == "skipped":
            lines.append(f"  {name:<12} skipped: {st.get('reason', '')}")
    return lines


def flagged_frames(result) -> list[dict] | None:
    """Frames of the run's committed frame_diagnostics with too few candidates (None: no such
    dataset in the run)."""
    info = result.manifest.get("outputs", {}).get("frame_diagnostics")
    if not info:
        return None
    from graspforge.pipeline.store import Store

    t = Store(result.manifest["store"]).read_dataset(
        "frame_diagnostics", info, columns=["frame_id", "candidates", "flagged", "reason"])
    return [{k: r[k] for k in ("frame_id", "candidates", "reason")} for r in t.to_pylist() if r["flagged"]]

