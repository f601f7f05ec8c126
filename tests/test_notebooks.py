"""The analyst notebooks in ``notebooks/`` executed from a clean kernel against a store the real
pipeline builds (a small rendered-scene catalog with the models), and ``Catalog.load`` of array
datasets as xarray checked against the Zarr arrays read directly."""
from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import yaml
import zarr

from graspforge.pipeline.catalog import Catalog
from graspforge.pipeline.runner import RunOptions, run_pipeline
from graspforge.pipeline.store import Store
from graspforge.schemas import DATASETS
from graspforge.schemas.descriptors import names as descriptor_names
from tests.helpers import REPO
from tests.test_dataset_stages import _catalog

NOTEBOOKS = sorted((REPO / "notebooks").glob("*.ipynb"))
# the model-stage catalog of test_dataset_stages, trimmed: no screening variants or forest
# ablations, fewer baselines and trees (the notebooks need every dataset, not every model)
TRIM = {"forest": {"model": {"n_trees": 12}, "trees_per_task": 12, "n_folds": 4, "ablations": [],
                   "baselines": ["logistic", "sklearn_rf"]},
        "screening": {"variants": [], "model": {"n_trees": 8}, "trees_per_task": 8, "k_grid": [4, 8, 16]},
        "evaluation": {"n_resamples": 100}}


@pytest.fixture(scope="module")
def nbstore(tmp_path_factory, cluster2):
    folder = tmp_path_factory.mktemp("notebooks")
    cat = _catalog(folder / "cat")
    raw = yaml.safe_load(cat.read_text())
    for stage, over in TRIM.items():
        raw["params"].setdefault(stage, {}).update(over)
    cat.write_text(yaml.safe_dump(raw, sort_keys=False))
    t0 = time.perf_counter()
    result = run_pipeline(cat, folder / "store", RunOptions(scheduler=cluster2, progress=False))
    print(f"notebook store built in {time.perf_counter() - t0:.1f} s")
    for name in ("screening", "forest", "evaluation"):
        assert result.manifest["dataset_stages"][name]["status"] == "ok", name
    return folder / "store"


def test_there_are_the_four_notebooks_saved_without_outputs():
    import nbformat

    assert {p.stem for p in NOTEBOOKS} >= {"feature_distributions", "robustness_by_object",
                                           "descriptor_stability", "model_report"}
    for path in NOTEBOOKS:
        nb = nbformat.read(path, as_version=4)
        nbformat.validate(nb)
        for cell in nb.cells:
            if cell.cell_type == "code":
                assert not cell.outputs and cell.execution_count is None, f"{path.name} has saved outputs"
        assert any("GRASPFORGE_STORE" in c.source for c in nb.cells), path.name


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_executes_from_a_clean_kernel(nbstore, path, tmp_path):
    import nbformat
    from nbclient import NotebookClient

    nb = nbformat.read(path, as_version=4)
    env = {**os.environ, "GRASPFORGE_STORE": str(nbstore), "MPLBACKEND": "Agg"}
    # the kernel is this interpreter (the venv's ipykernel), started in a scratch folder so
    # the notebook cannot lean on a `store/` beside it
    client = NotebookClient(nb, kernel_name="python3", timeout=300, allow_errors=False,
                            resources={"metadata": {"path": str(tmp_path)}})
    t0 = time.perf_counter()
    client.execute(env=env)
    print(f"{path.name} executed in {time.perf_counter() - t0:.1f} s")
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs]
    assert any(o.get("output_type") == "display_data" and "image/png" in o.get("data", {}) for o in outputs), \
        f"{path.name} drew no figure"
    assert str(nbstore.resolve()) in "".join(o.get("text", "") for o in outputs if o.get("output_type") == "stream")


def test_notebooks_fail_loudly_on_an_empty_store(tmp_path):
    import nbformat
    from nbclient import NotebookClient
    from nbclient.exceptions import CellExecutionError

    nb = nbformat.read(REPO / "notebooks" / "model_report.ipynb", as_version=4)
    env = {**os.environ, "GRASPFORGE_STORE": str(tmp_path / "nothing")}
    with pytest.raises(CellExecutionError, match="nothing is committed"):
        NotebookClient(nb, kernel_name="python3", timeout=120,
                       resources={"metadata": {"path": str(tmp_path)}}).execute(env=env)


def _direct(store_root: Path, name: str):
    """The index table and the Zarr group read straight from the committed files."""
    info = Store(store_root).current()["datasets"][name]
    path = store_root / info["path"]
    return pq.read_table(path / "index.parquet"), zarr.open_group(str(path / f"{name}.zarr"), mode="r")


def test_replicas_and_patches_load_as_xarray_aligned_with_their_index(nbstore):
    cat = Catalog(store=nbstore)
    for name, dim in (("replicas", "candidate"), ("patches", "grasp")):
        ds = cat.load(name, as_xarray=True)
        index, group = _direct(nbstore, name)
        spec = DATASETS[name]
        assert set(ds.data_vars) == {a.name for a in spec.arrays}
        assert ds.sizes[dim] == index.num_rows > 0
        for col in index.column_names:  # every index column is a coordinate along the rows
            assert ds[col].dims == (dim,)
            assert ds[col].values.tolist() == index.column(col).to_pylist()
        for a in spec.arrays:
            direct = group[a.name][...]
            assert ds[a.name].dims[0] == dim and ds[a.name].dtype == np.dtype(a.dtype)
            assert ds[a.name].shape == direct.shape
            np.testing.assert_array_equal(ds[a.name].values, direct)
    reps = cat.load_xarray("replicas")
    assert reps["values"].dims == ("candidate", "B", "D")
    assert list(reps["D"].values) == descriptor_names()
    # the id column is an index: select one candidate and get its row of the Zarr array
    index, group = _direct(nbstore, "replicas")
    row = 5
    cid = index.column("candidate_id")[row].as_py()
    np.testing.assert_array_equal(reps.sel(candidate_id=cid)["values"].values, group["values"][row])
    # the default return is unchanged
    raw = cat.load("replicas")
    assert set(raw) == {"index", "arrays"} and raw["index"].num_rows == index.num_rows


def test_xarray_filters_cut_the_arrays_to_the_selected_rows(nbstore):
    cat = Catalog(store=nbstore)
    index, group = _direct(nbstore, "replicas")
    frame = index.column("frame_id")[0].as_py()
    ds = cat.load("replicas", filters=[("frame_id", "=", frame)], as_xarray=True, columns=["frame_id"])
    rows = np.flatnonzero(np.asarray(index.column("frame_id").to_pylist()) == frame)
    assert 0 < ds.sizes["candidate"] == rows.size < index.num_rows
    assert set(ds.coords) >= {"candidate_id", "frame_id"}
    assert ds["candidate_id"].values.tolist() == index.column("candidate_id").to_numpy()[rows].tolist()
    np.testing.assert_array_equal(ds["values"].values, group["values"][...][rows])


def test_frames_load_as_xarray_stacked_per_frame(nbstore):
    cat = Catalog(store=nbstore)
    index, group = _direct(nbstore, "frames")
    some = index.column("frame_id").to_pylist()[:3]
    ds = cat.load("frames", filters=[("frame_id", "in", some)], as_xarray=True)
    assert ds["depth"].dims == ("frame", "H", "W") and ds["color"].dims == ("frame", "H", "W", "axis3")
    assert ds["frame_id"].values.tolist() == some
    assert ds["K"].shape == (3, 9)
    for i, fid in enumerate(some):
        for a in ("color", "depth", "masks"):
            np.testing.assert_array_equal(ds[a].values[i], group[fid][a][...])


def test_as_xarray_refuses_tables_and_conflicting_flags(nbstore):
    cat = Catalog(store=nbstore)
    with pytest.raises(ValueError, match="not an array"):
        cat.load("metrics", as_xarray=True)
    with pytest.raises(ValueError, match="exclusive"):
        cat.load("replicas", as_xarray=True, as_pandas=True)
    with pytest.raises(KeyError):
        cat.load_xarray("no_such_dataset")
