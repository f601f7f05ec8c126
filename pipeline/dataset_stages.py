"""Dataset stages: read whole committed datasets, fan their own work out, write small results.

Per-entry stages map one function over catalog entries; a dataset stage (``pfc_forest``,
``forest``, ``evaluation``) reads whole datasets of the run and splits its independent work
(folds × chunks of trees, baselines) into Dask tasks through a ``map`` it is handed, each task
returning a small result (fitted tree arrays, a score vector), never a pickled estimator.

Caching follows the per-entry rule one level up: a dataset stage's key is the sha256 of
``{stage, version, params, seed, schema versions, input dataset versions}`` (the input
versions are themselves named by their units' keys), its outputs are committed as versions
named by that key, and its marker (``cache/<stage>/<key>.json``, written last) records the
outputs and the run notes (timings). A rerun with the same inputs finds the marker and does no
work; a changed mesh changes the input versions and so the key.

A stage whose inputs are absent (a mesh-only catalog has no scenes) or that cannot work on
them (one scene, one class) is skipped with its reason in the manifest; it never fails the run.
"""
from __future__ import annotations

import dataclasses
import json
import logging
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
import pyarrow as pa

from graspforge import schemas
from graspforge.stages.common.errors import BadInput

from .hashing import canonical_json, digest
from .seeds import unit_seed_sequence
from .store import Store

log = logging.getLogger(__name__)

__all__ = ["DatasetStage", "DatasetContext", "DatasetOutput", "dataset_stages",
           "resolve_dataset_stages", "run_dataset_stages", "dask_map", "FOREST_MODEL"]

#: the run's fitted scene forest (npz + JSON, see stages.forest.save_forest)
FOREST_MODEL = "forest_model"


@dataclass
class DatasetOutput:
    """Tables to commit (dataset name → table), artifact writers (name → ``fn(folder)``) and
    notes for the manifest (not part of any dataset: timings live here)."""

    tables: dict[str, pa.Table] = field(default_factory=dict)
    artifacts: dict[str, Callable[[Any], None]] = field(default_factory=dict)
    info: dict[str, Any] = field(default_factory=dict)


@dataclass
class DatasetContext:
    """What a dataset stage's adapter gets: params, its seed, readers and a ``map``."""

    params: Any
    seed: int
    split_seed: int  # shared by every dataset stage: screening's folds are the forest's folds
    read: Callable[[str], Any]
    has: Callable[[str], bool]
    map: Callable
    store: Store
    unit_markers: Callable[[str], list[dict]]


@dataclass(frozen=True)
class DatasetStage:
    """A dataset stage of the DAG.

    Attributes
    ----------
    name : str
    run : callable
        Adapter ``(DatasetContext) -> DatasetOutput``.
    inputs : tuple of str
        Datasets it needs (all present and non-empty, else the stage is skipped).
    optional : tuple of str
        Datasets it uses when present (at least one of ``inputs + optional`` is needed).
    outputs : tuple of str
        Datasets (tables) and artifacts it commits.
    params : type
        Frozen dataclass of its parameters (catalog ``params.<name>``, ``--set <name>.k=v``).
    version : int
        Bumped by hand when its output changes for the same inputs.
    needs : tuple of str
        Per-entry stages ``--only <name>`` brings in.
    """

    name: str
    run: Callable[[DatasetContext], DatasetOutput]
    inputs: tuple[str, ...]
    optional: tuple[str, ...]
    outputs: tuple[str, ...]
    params: type
    version: int
    needs: tuple[str, ...] = ()


# --- adapters -------------------------------------------------------------------------------


def _pfc_forest(ctx: DatasetContext) -> DatasetOutput:
    from graspforge.stages.models.pfc_forest import pfc_forest

    res = pfc_forest(ctx.read("patch_pairs"), params=ctx.params, seed=ctx.seed, map=ctx.map)
    info = dict(res.info)
    rob = ctx.unit_markers("robustness")
    rows = sum(m.get("rows", 0) or 0 for m in rob)
    if rows:  # labelling time per grasp: the robustness units' own seconds
        info["label_ms_per_grasp"] = 1e3 * sum(m.get("seconds", 0.0) for m in rob) / rows
    return DatasetOutput(tables={"pfc_predictions": res.predictions}, info=info)


def _scene_inputs(ctx: DatasetContext):
    """Descriptors, labels and replica values (aligned by candidate id) of the scene stages."""
    descriptors = ctx.read("descriptors")
    labels = ctx.read("candidate_labels")
    replicas = None
    if ctx.has("replicas"):
        r = ctx.read("replicas")
        replicas = {"candidate_id": r["index"].column("candidate_id").to_numpy(),
                    "values": np.asarray(r["arrays"]["values"][:])}
    return descriptors, labels, replicas


def _screening(ctx: DatasetContext) -> DatasetOutput:
    from graspforge.schemas.descriptors import REGISTRY
    from graspforge.stages.models.forest import feature_matrix, hard_negatives
    from graspforge.stages.models.screening import ranked_selection, select_features, variant_params
    from graspforge.stages.models.splits import group_folds

    descriptors, labels, replicas = _scene_inputs(ctx)
    data = feature_matrix(descriptors, labels)
    X, y, groups = data["X"], data["y"], data["frame_id"].astype(str)
    if len(set(groups)) < 2 or y.min() == y.max():
        raise BadInput("screening needs labelled candidates of both classes in at least 2 scenes")
    hard = hard_negatives(y, data["frame_id"], data["object_id"])
    rep = None
    if replicas is not None:
        where = {int(c): i for i, c in enumerate(replicas["candidate_id"])}
        idx = np.array([where.get(int(c), -1) for c in data["candidate_id"]])
        vals = replicas["values"][np.maximum(idx, 0)]
        vals[idx < 0] = np.nan
        rep = vals
    names = [d.name for d in REGISTRY]
    families = [d.group for d in REGISTRY]
    p = ctx.params
    folds = group_folds(groups, p.n_folds, seed=ctx.split_seed)
    n_folds = int(folds.max()) + 1
    prov, curves, info = [], [], {}

    def add(res, k, variant):
        t = res.provenance
        prov.append(t.add_column(0, "fold", pa.array(np.full(t.num_rows, k, np.int32)))
                     .add_column(1, "variant", pa.array([variant] * t.num_rows)))
        c = res.curve
        curves.append(pa.table({
            "fold": pa.array(np.full(len(c["k"]), k, np.int32)), "variant": [variant] * len(c["k"]),
            "k": pa.array(c["k"], pa.int32()), "e_val": c["e_val"], "e_val_std": c["e_val_std"],
            "t_inf_s": c["t_inf"], "j": c["j"], "chosen": pa.array(np.asarray(c["k"]) == res.k_star)}))

    sp = p.selection()

    def screen_fold(k):
        """Every selection of one outer training part (k = -1: all rows, the frozen set)."""
        rows = np.flatnonzero(folds != k) if k >= 0 else np.arange(len(y))
        args = (X[rows], y[rows], hard[rows], groups[rows], None if rep is None else rep[rows])
        kw = {"names": names, "families": families, "seed": ctx.seed + 1 + k, "map": ctx.map}
        main = select_features(*args, params=sp, **kw)
        found = [("main", main)]
        for v in (p.variants if k >= 0 else ()):  # the variants are compared out of fold only
            if v in ("impurity_ranked", "permutation_ranked"):  # same size k* as the main set
                found.append((v, ranked_selection(X[rows], y[rows], hard[rows], groups[rows],
                                                  main.k_star, method=v, params=sp,
                                                  seed=ctx.seed + 1 + k)))
            else:
                found.append((v, select_features(*args, params=variant_params(sp, v), **kw)))
        return found

    # outer folds are independent: screen them side by side (each thread feeds the cluster its
    # own small tasks, so the workers stay busy through every fold's driver-side steps);
    # results are gathered per fold in fold order, so they never depend on which ends first
    from concurrent.futures import ThreadPoolExecutor

    ks = (*range(n_folds), -1)
    with ThreadPoolExecutor(max_workers=min(len(ks), 3)) as pool:
        per_fold = list(pool.map(screen_fold, ks))
    for k, found in zip(ks, per_fold):
        main = found[0][1]
        info[str(k)] = {"k_star": int(main.k_star), **{kk: v for kk, v in main.info.items()
                                                        if isinstance(v, (int, float, str, dict))}}
        for v, res in found:
            if isinstance(res, np.ndarray):
                prov.append(_ranked_provenance(res, k, v, names, families, main.k_star))
            else:
                add(res, k, v)
    spec = schemas.FEATURE_SELECTION
    table = pa.concat_tables([t.select(spec.schema.names).cast(spec.schema) for t in prov])
    curve = pa.concat_tables([c.cast(schemas.SUBSET_CURVE.schema) for c in curves])
    return DatasetOutput(tables={"feature_selection": table, "subset_curve": curve},
                         info={"folds": n_folds, "per_fold": info})


def _ranked_provenance(top, fold, variant, names, families, k_star) -> pa.Table:
    """Provenance rows of a ranked baseline: its top-k set, no screening quantities."""
    spec = schemas.FEATURE_SELECTION
    n = len(names)
    rank = np.full(n, -1, np.int32)
    rank[top] = np.arange(len(top), dtype=np.int32)
    sel = rank >= 0
    cols = {f: pa.nulls(n, spec.schema.field(f).type) for f in spec.schema.names}
    cols.update({"fold": pa.array(np.full(n, fold, np.int32)), "variant": pa.array([variant] * n),
                 "feature_index": pa.array(np.arange(n, dtype=np.int32)), "name": pa.array(names),
                 "family": pa.array(families), "rank": pa.array(np.where(sel, rank, None), pa.int32()),
                 "k_star": pa.array(np.full(n, k_star, np.int32)), "selected": pa.array(sel),
                 "reason": pa.array(np.where(sel, "selected", "beyond_k").tolist())})
    return pa.table(cols, schema=spec.schema)


def _forest(ctx: DatasetContext) -> DatasetOutput:
    from graspforge.stages.models.balanced_forest import predict_proba_fast, save_forest
    from graspforge.stages.models.forest import _filled, feature_matrix, scene_forest

    descriptors, labels, replicas = _scene_inputs(ctx)
    selection = sets = None
    if ctx.has("feature_selection"):
        fs = ctx.read("feature_selection").to_pandas()
        fs = fs[fs.selected].sort_values(["variant", "fold", "rank"])
        sets = {v: {int(k): g["feature_index"].to_numpy(np.int64) for k, g in gv.groupby("fold")}
                for v, gv in fs.groupby("variant")}
        selection = sets.pop("main")
    res = scene_forest(descriptors, labels, replicas, params=ctx.params, seed=ctx.seed, map=ctx.map,
                       split_seed=ctx.split_seed, selection=selection,
                       variant_selections=sets if selection is not None else None)
    info = dict(res.info)
    # classifier time per scene: the final forest scoring that scene's candidates (median of 3)
    data = feature_matrix(descriptors, labels)
    frames = data["frame_id"].astype(str)
    per_scene = {}
    for f in np.unique(frames):
        x = _filled(data["X"][frames == f][:, res.columns], res.medians)
        ts = []
        for _ in range(3):
            t0 = time.perf_counter()
            predict_proba_fast(res.forest.arrays, x)
            ts.append(time.perf_counter() - t0)
        per_scene[str(f)] = float(np.median(ts))
    info["forest_seconds_per_scene"] = per_scene
    from graspforge.schemas.descriptors import REGISTRY

    info["groups_needed"] = sorted({REGISTRY[int(i)].group for i in res.columns})

    def write_model(folder):
        save_forest(folder, res.forest, feature_names=res.feature_names,
                    selected_indices=res.columns, seed=ctx.seed)
        np.save(folder / "medians.npy", np.asarray(res.medians, dtype=np.float32), allow_pickle=False)

    return DatasetOutput(tables={"scene_predictions": res.predictions,
                                 "replica_predictions": res.replica_predictions},
                         artifacts={FOREST_MODEL: write_model}, info=info)


def _evaluation(ctx: DatasetContext) -> DatasetOutput:
    from graspforge.stages.models.evaluation import evaluate_pfc, evaluate_scene

    metrics, comparisons, acceptance = [], [], []
    if ctx.has("scene_predictions"):
        rep = ctx.read("replica_predictions") if ctx.has("replica_predictions") else None
        out = evaluate_scene(ctx.read("scene_predictions"), rep, params=ctx.params, seed=ctx.seed)
        metrics.append(out["metrics"])
        comparisons.append(out["comparisons"])
        acceptance.append(out["acceptance"])
    if ctx.has("pfc_predictions"):
        out = evaluate_pfc(ctx.read("pfc_predictions"), params=ctx.params, seed=ctx.seed)
        metrics.append(out["metrics"])
        comparisons.append(out["comparisons"])

    def cat(parts, spec):
        return pa.concat_tables([p.cast(spec.schema) for p in parts]) if parts else spec.empty()

    return DatasetOutput(tables={"metrics": cat(metrics, schemas.METRICS),
                                 "comparisons": cat(comparisons, schemas.COMPARISONS),
                                 "acceptance": cat(acceptance, schemas.ACCEPTANCE)})


def _make() -> dict[str, DatasetStage]:
    from graspforge.stages.models.evaluation import EvaluationParams
    from graspforge.stages.models.pfc_forest import PfcForestParams
    from graspforge.stages.models.forest import SceneForestParams
    from graspforge.stages.models.screening import ScreeningParams

    table = [
        DatasetStage("pfc_forest", _pfc_forest, ("patch_pairs",), (), ("pfc_predictions",),
                     PfcForestParams, version=1, needs=("patch_pairs",)),
        DatasetStage("screening", _screening, ("descriptors", "candidate_labels"), ("replicas",),
                     ("feature_selection", "subset_curve"), ScreeningParams, version=1,
                     needs=("descriptors", "candidate_labels", "replicas")),
        DatasetStage("forest", _forest, ("descriptors", "candidate_labels"),
                     ("replicas", "feature_selection"),
                     ("scene_predictions", "replica_predictions", FOREST_MODEL), SceneForestParams,
                     version=1, needs=("descriptors", "candidate_labels", "replicas")),
        DatasetStage("evaluation", _evaluation, (),
                     ("scene_predictions", "replica_predictions", "pfc_predictions"),
                     ("metrics", "comparisons", "acceptance"), EvaluationParams, version=1,
                     needs=("patch_pairs", "descriptors", "candidate_labels", "replicas")),
    ]
    return {s.name: s for s in table}


_TABLE: dict[str, DatasetStage] | None = None


def dataset_stages() -> dict[str, DatasetStage]:
    """The dataset stages in topological order."""
    global _TABLE
    if _TABLE is None:
        _TABLE = _make()
    return _TABLE


def resolve_dataset_stages(only: list[str] | None) -> list[DatasetStage]:
    """All dataset stages, or those named in ``only`` and the dataset stages they read."""
    table = dataset_stages()
    if not only:
        return list(table.values())
    producer = {o: s.name for s in table.values() for o in s.outputs}
    need, todo = set(), [s for s in only if s in table]
    while todo:
        s = todo.pop()
        if s not in need:
            need.add(s)
            todo += [producer[i] for i in (*table[s].inputs, *table[s].optional) if i in producer]
    return [s for s in table.values() if s.name in need]


def build_dataset_params(stage: DatasetStage, overrides: dict[str, Any]):
    names = {f.name for f in dataclasses.fields(stage.params)}
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise ValueError(f"params.{stage.name}: unknown parameter(s) {', '.join(unknown)}; "
                         f"known: {', '.join(sorted(names))}")
    try:
        return stage.params(**overrides)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"params.{stage.name}: {exc}") from None


# --- execution ------------------------------------------------------------------------------


#: how often a map resubmits the items whose shared data a dead worker took with it
_MAP_ATTEMPTS = 5


def dask_map(client, progress: Callable[[str, int, int], None] | None = None, label: str = ""):
    """A ``map(fn, items, shared)`` that runs each item as one Dask task.

    ``shared`` (large arrays every task reads) is scattered once, as one copy that Dask moves
    to the workers that need it; results come back in item order, so the caller's result never
    depends on scheduling. Several threads may call it at once (one per outer fold):
    ``progress(label, done, added)`` reports tasks added and finished as increments, so
    concurrent calls share one bar.

    A worker killed mid-map loses what it held. A task that dies with it is retried by Dask;
    scattered data cannot be recomputed, so the tasks that needed it come back cancelled, and
    those items are resubmitted with the shared data scattered again (as is a scatter that
    failed because its target worker had just died). (``broadcast=True``
    would replicate eagerly, but a replication towards a dead worker retries forever:
    dask/distributed#5704.) An exception raised by ``fn`` itself is never retried."""
    from distributed import as_completed

    def run(fn, items, shared):
        items = list(items)
        out: list[Any] = [None] * len(items)
        pending = list(range(len(items)))
        if progress and items:
            progress(label, 0, len(items))
        for attempt in range(_MAP_ATTEMPTS):
            if not pending:
                break
            try:
                sh = {k: client.scatter(v, hash=False) for k, v in shared.items()}
            except OSError as exc:  # the worker chosen to hold it died before the scheduler knew
                log.warning("%s: scattering the shared data failed (%s); retrying", label, exc)
                time.sleep(0.5 * (attempt + 1))
                continue
            token = digest([label, fn.__name__, time.time_ns(), id(items), attempt])[:10]
            futs = {client.submit(fn, sh, *items[i], key=f"{label}-{fn.__name__}-{i}-{token}",
                                  pure=False, retries=2): i for i in pending}
            lost = []
            for f in as_completed(list(futs)):
                if f.status == "cancelled":  # its shared data died with a worker
                    lost.append(futs[f])
                    continue
                out[futs[f]] = f.result()  # raises fn's own exception (or KilledWorker)
                if progress:
                    progress(label, 1, 0)
            if lost:
                log.warning("%s: %d of %d tasks lost their shared data with a worker; "
                            "resubmitting them (attempt %d)", label, len(lost), len(futs), attempt + 2)
            pending = sorted(lost)
        if pending:
            raise RuntimeError(f"{label}: {len(pending)} tasks lost their inputs with dead workers "
                               f"{_MAP_ATTEMPTS} times; check the workers' memory and logs, then rerun")
        return out

    return run


def stage_key(stage: DatasetStage, params: Any, seed: int, inputs: dict[str, dict]) -> str:
    return digest({
        "stage": stage.name, "version": stage.version,
        "params": json.loads(canonical_json(params)), "seed": seed,
        "schema": [schemas.DATASETS[o].version if o in schemas.DATASETS else "artifact/1"
                   for o in stage.outputs],
        "inputs": {n: inputs[n]["version"] for n in sorted(inputs)},
    })


def run_dataset_stages(stages: list[DatasetStage], params: dict[str, Any], seed: int, store: Store,
                       datasets: dict[str, dict], get_map: Callable[[str], Callable],
                       unit_markers: Callable[[str], list[dict]], echo=print
                       ) -> tuple[dict[str, dict], dict[str, dict]]:
    """Run (or find cached) every dataset stage on the run's datasets.

    Parameters
    ----------
    stages : list of DatasetStage
        In topological order.
    params : dict
        Validated params per stage name.
    datasets : dict
        The run's dataset versions (name → store info); outputs are added as they are made.
    get_map : callable
        ``get_map(stage_name)`` → a ``map`` (starts the cluster on first use).
    unit_markers : callable
        ``unit_markers(stage)`` → the run's unit markers of a per-entry stage.

    Returns
    -------
    outputs : dict
        Dataset name → store info of every committed output.
    stats : dict
        Stage name → status ("computed", "cached", "skipped"), reason, key, seconds, notes.
    """
    available = dict(datasets)
    outputs: dict[str, dict] = {}
    stats: dict[str, dict] = {}
    for st in stages:
        present = {n: available[n] for n in (*st.inputs, *st.optional)
                   if n in available and available[n].get("rows", 1) > 0}
        missing = [n for n in st.inputs if n not in present]
        if missing or not present:
            stats[st.name] = {"status": "skipped", "version": st.version,
                              "reason": f"no {', '.join(missing or st.optional)} in this run"}
            continue
        key = stage_key(st, params[st.name], seed, present)
        version = key[:20]
        marker = store.unit_marker(st.name, key)
        if marker is not None and all(store.has_version(info["path"])
                                      for info in marker.get("outputs", {}).values()):
            outputs.update(marker["outputs"])
            available.update(marker["outputs"])
            stats[st.name] = {"status": marker["status"], "version": st.version, "key": key,
                              "cached": True, "seconds": marker.get("seconds", 0.0),
                              "info": marker.get("info", {}), "reason": marker.get("reason", "")}
            continue
        seed_st = int(unit_seed_sequence(seed, st.name, "dataset").generate_state(1, np.uint32)[0])
        split = int(unit_seed_sequence(seed, "outer-splits", "dataset").generate_state(1, np.uint32)[0])
        ctx = DatasetContext(
            params=params[st.name], seed=seed_st, split_seed=split,
            read=lambda n, _p=present: store.read_dataset(n, _p[n]),
            has=lambda n, _p=present: n in _p, map=get_map(st.name), store=store,
            unit_markers=unit_markers)
        t0 = time.perf_counter()
        try:
            out = st.run(ctx)
        except BadInput as exc:  # cannot learn from this data: a reason, not a crash
            m = {"status": "skipped", "reason": str(exc), "outputs": {}, "seconds": 0.0}
            store.write_unit(st.name, key, m)
            stats[st.name] = {"status": "skipped", "version": st.version, "key": key,
                              "reason": str(exc)}
            echo(f"{st.name}: skipped ({exc})")
            continue
        made: dict[str, dict] = {}
        for name, table in out.tables.items():
            spec = schemas.DATASETS[name]
            made[name] = store.commit_table(name, spec.major, version, [table], spec.schema)
            made[name]["schema_version"] = spec.version
        for name, write in out.artifacts.items():
            art = store.commit_artifact(name, 1, version, write)
            made[name] = {"path": art["path"], "version": version,
                          "format": "forest", "files": art["files"],
                          "rows": 0, "schema_version": "artifact/1"}
        seconds = time.perf_counter() - t0
        store.write_unit(st.name, key, {"status": "ok", "outputs": made, "info": out.info,
                                        "seconds": seconds})
        outputs.update(made)
        available.update(made)
        stats[st.name] = {"status": "ok", "version": st.version, "key": key, "cached": False,
                          "seconds": seconds, "info": out.info}
    return outputs, stats
