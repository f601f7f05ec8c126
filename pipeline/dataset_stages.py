"""Dataset stages: read whole committed datasets, fan their own work out, write small results.

Per-entry stages map one function over catalog entries; a dataset stage (``per="dataset"``)
reads whole datasets of the run and splits its independent work (folds × chunks of trees,
baselines) into Dask tasks through a ``map`` it is handed, each task returning a small result
(fitted tree arrays, a score vector), never a pickled estimator. Its inputs are wired from its
declaration (:mod:`graspforge.stage`): datasets, unit notes of per-entry stages, seeds, ``map``.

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

import json
import logging
import time
from typing import Any, Callable


from graspforge import schemas
from graspforge import stage as decl
from graspforge.hashing import canonical_json, digest
from graspforge.seeds import derive_seed
from graspforge.stages.common.errors import BadInput

from .store import Store, atomic_write_bytes

log = logging.getLogger(__name__)

__all__ = ["run_dataset_stages", "dask_map", "stage_key", "dataset_kwargs"]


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


def stage_key(stage: decl.Stage, params: Any, seed: int, inputs: dict[str, dict]) -> str:
    return digest({
        "stage": stage.name, "version": stage.version,
        "params": json.loads(canonical_json(params)), "seed": seed,
        "schema": [schemas.DATASETS[o].version if o in schemas.DATASETS else "artifact/1"
                   for o in stage.outputs],
        "inputs": {n: inputs[n]["version"] for n in sorted(inputs)},
    })


def dataset_kwargs(s: decl.Stage, *, read: Callable[[str], Any], has: Callable[[str], bool],
                   seed: int, map: Callable, unit_notes: Callable[[str], list[dict]]) -> dict[str, Any]:
    """The keyword arguments of a dataset stage function, from its declaration. Seeds come
    from the run seed and the stage's name (or the shared name a ``Seed`` input gives)."""
    kw: dict[str, Any] = {}
    for arg, inp in s.inputs.items():
        if isinstance(inp, decl.Dataset):
            kw[arg] = read(inp.name) if has(inp.name) else None
        elif isinstance(inp, decl.UnitNotes):
            kw[arg] = unit_notes(inp.stage)
        elif isinstance(inp, decl.Seed):
            kw[arg] = derive_seed(seed, inp.name or s.name, "dataset")
        elif isinstance(inp, decl.Map):
            kw[arg] = map
        else:
            raise TypeError(f"stage {s.name}: no wiring for input {arg!r} ({type(inp).__name__})")
    return kw


def _artifact_writer(files: dict[str, bytes]):
    """Fill a model folder: every file atomically, in the artifact's order (its JSON last)."""
    def fill(folder) -> None:
        for name, data in files.items():
            atomic_write_bytes(folder / name, data)
    return fill


def run_dataset_stages(stages: list[decl.Stage], params: dict[str, Any], seed: int, store: Store,
                       datasets: dict[str, dict], get_map: Callable[[str], Callable],
                       unit_markers: Callable[[str], list[dict]], echo=print
                       ) -> tuple[dict[str, dict], dict[str, dict], dict[str, Any]]:
    """Run (or find cached) every dataset stage on the run's datasets.

    Parameters
    ----------
    stages : list of Stage
        Dataset stages in DAG order.
    params : dict
        Validated params per stage name.
    datasets : dict
        The run's dataset versions (name → store info); outputs are added as they are made.
    get_map : callable
        ``get_map(stage_name)`` → a ``map`` (starts the cluster on first use).
    unit_markers : callable
        ``unit_markers(stage)`` → the run's ok unit markers of a per-entry stage.

    Returns
    -------
    outputs : dict
        Dataset name → store info of every committed output.
    stats : dict
        Stage name → status ("ok", "skipped"), reason, key, seconds, info.
    notes : dict
        Manifest entries the stages asked for (``DatasetOutput.notes``).
    """
    available = dict(datasets)
    outputs: dict[str, dict] = {}
    stats: dict[str, dict] = {}
    notes: dict[str, Any] = {}
    for st in stages:
        present = {n: available[n] for n in (*st.datasets_in, *st.datasets_optional)
                   if n in available and available[n].get("rows", 1) > 0}
        missing = [n for n in st.datasets_in if n not in present]
        if missing or not present:
            stats[st.name] = {"status": "skipped", "version": st.version,
                              "reason": f"no {', '.join(missing or st.datasets_optional)} in this run"}
            continue
        key = stage_key(st, params[st.name], seed, present)
        version = key[:20]
        marker = store.unit_marker(st.name, key)
        if marker is not None and all(store.has_version(info["path"])
                                      for info in marker.get("outputs", {}).values()):
            outputs.update(marker["outputs"])
            available.update(marker["outputs"])
            notes.update(marker.get("notes", {}))
            stats[st.name] = {"status": marker["status"], "version": st.version, "key": key,
                              "cached": True, "seconds": marker.get("seconds", 0.0),
                              "info": marker.get("info", {}), "reason": marker.get("reason", "")}
            continue
        kw = dataset_kwargs(st, read=lambda n, _p=present: store.read_dataset(n, _p[n]),
                            has=lambda n, _p=present: n in _p, seed=seed,
                            map=get_map(st.name), unit_notes=unit_markers)
        t0 = time.perf_counter()
        try:
            out = st.func(**kw, params=params[st.name])
        except BadInput as exc:  # cannot learn from this data: a reason, not a crash
            m = {"status": "skipped", "reason": str(exc), "outputs": {}, "seconds": 0.0}
            store.write_unit(st.name, key, m)
            stats[st.name] = {"status": "skipped", "version": st.version, "key": key,
                              "reason": str(exc)}
            echo(f"{st.name}: skipped ({exc})")
            continue
        unknown = sorted((set(out.tables) | set(out.artifacts)) - set(st.outputs))
        if unknown:
            raise TypeError(f"stage {st.name} returned undeclared output(s) {unknown}")
        made: dict[str, dict] = {}
        for name, table in out.tables.items():
            spec = schemas.DATASETS[name]
            made[name] = store.commit_table(name, spec.major, version, [table], spec.table_schema(params[st.name]))
            made[name]["schema_version"] = spec.version
        for name, art in out.artifacts.items():
            info = store.commit_artifact(name, 1, version, _artifact_writer(art.files))
            made[name] = {"path": info["path"], "version": version,
                          "format": art.format, "files": info["files"],
                          "rows": 0, "schema_version": "artifact/1"}
        seconds = time.perf_counter() - t0
        store.write_unit(st.name, key, {"status": "ok", "outputs": made, "info": out.info,
                                        "notes": out.notes, "seconds": seconds})
        outputs.update(made)
        available.update(made)
        notes.update(out.notes)
        stats[st.name] = {"status": "ok", "version": st.version, "key": key, "cached": False,
                          "seconds": seconds, "info": out.info}
    return outputs, stats, notes
