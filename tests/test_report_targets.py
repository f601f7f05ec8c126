"""The first-target study on a real small pipeline (METHODS I) and its report section
(report/targets.py): stacked layouts with trials through frames → candidates → labels →
targets → target_study on a LocalCluster, the datasets' invariants, and the section's tables
against the ``target_metrics`` / ``target_comparisons`` rows, its figure decoded."""
from __future__ import annotations

import base64
import copy
import io
import re

import numpy as np
import pytest
import yaml

OBJECTS = ("005_tomato_soup_can", "011_banana", "044_flat_screwdriver", "061_foam_brick",
           "048_hammer")
SOURCE = {"kind": "rendered_scenes", "meshes": "test", "scenes": 4, "trials": 2,
          "render": {"objects_per_scene": [2, 3], "bin_height": 0.05, "pack": False,
                     "width": 320, "height": 240, "fx": 300.0, "fy": 300.0, "material_looks": True,
                     "reflective_fraction": 0.0,
                     "layouts": ["rigid_on_deformable", "deformable_on_rigid", "adjacent", "multi_layer"]}}
PARAMS = {"candidates": {"n_candidates": 30}, "target_study": {"n_resamples": 300}}


@pytest.fixture(scope="module")
def targets_run(tmp_path_factory, cluster2):
    from pathlib import Path

    from graspforge.pipeline.runner import RunOptions, run_pipeline
    from tests.helpers import write_catalog, ycb

    folder = tmp_path_factory.mktemp("targets")
    path = write_catalog(folder, {n: ycb(n) for n in OBJECTS}, params=copy.deepcopy(PARAMS))
    cat = yaml.safe_load(path.read_text())
    table = (Path(__file__).resolve().parents[1] / "catalog" / "categories" / "ycb.csv").read_text().splitlines()
    (folder / "categories.csv").write_text("\n".join([table[0]] + [r for r in table[1:]
                                                                    if r.split(",")[0] in OBJECTS]) + "\n")
    cat["sources"]["test"]["categories"] = "categories.csv"
    cat["sources"]["stacks"] = copy.deepcopy(SOURCE)
    path.write_text(yaml.safe_dump(cat))
    res = run_pipeline(path, folder / "store", RunOptions(only=["target_study"], scheduler=cluster2,
                                                          progress=False))
    assert res.manifest["dataset_stages"]["target_study"]["status"] == "ok"
    return folder / "store", res


def test_the_study_datasets_hold_their_invariants(targets_run):
    from graspforge.pipeline.catalog import Catalog

    store, _ = targets_run
    cat = Catalog(store=store)
    frames = cat.load("frames")["index"].to_pandas()
    tg = cat.load("targets", as_pandas=True)
    out = cat.load("target_outcomes", as_pandas=True)
    # 4 layouts x 2 trials, the trials share objects and the support graph
    assert sorted(frames.frame_id) == [f"stacks-{i:04d}-t{t}" for i in range(4) for t in range(2)]
    for i in range(4):
        a, b = (frames[frames.frame_id == f"stacks-{i:04d}-t{t}"].iloc[0] for t in range(2))
        assert list(a.object_ids) == list(b.object_ids)
        assert [list(x) for x in a.rests_on] == [list(x) for x in b.rests_on]
    # every variant picks at most one detection per frame; a blocked detection is never picked
    assert (tg.groupby(["frame_id", "variant"]).selected.sum() <= 1).all()
    ours = tg[tg.variant == "ours"]
    assert not (ours.blocked & ours.selected).any()
    # every frame has an outcome per method; acceptable <=> nothing rests on the target
    assert set(out.method) >= {"ours", "highest", "best_grasp"}
    assert (out.groupby("method").frame_id.nunique() == 8).all()
    assert ((out.target_label < 1) | (out.acceptable == (out.n_moved == 0))).all()
    assert ((out.target_label < 1) | (out.disturbance == (out.n_moved > 0))).all()


def test_the_report_section_shows_the_metrics_and_the_layouts(targets_run):
    from graspforge.pipeline.catalog import Catalog
    from graspforge.report.html import build_report

    store, res = targets_run
    html = build_report(store, res.run_id, out=store.parent / "report.html").read_text()
    i = html.find('id="targets"')
    assert i >= 0
    sec = html[i:]
    sec = sec[:sec.find("</section>")]
    assert 'class="section-error"' not in sec and "not in this run" not in sec
    assert "simulation" in sec.lower()
    met = Catalog(store=store).load("target_metrics", as_pandas=True)
    main = met[(met.section == "main") & (met.layout_type == "all")]
    for r in main.itertuples():  # every main rate appears as "x.x % [lo, hi]"
        assert f"{100 * r.value:.1f} % [{100 * r.lo:.1f} %, {100 * r.hi:.1f} %]" in sec, (r.method, r.metric)
    comps = Catalog(store=store).load("target_comparisons", as_pandas=True)
    assert len(comps) == 6
    for r in comps.itertuples():
        assert f"{r.p_holm:.4f}" in sec
    m = re.search(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"[^>]*data-figure="target_examples"', sec)
    assert m is not None
    from PIL import Image

    img = np.asarray(Image.open(io.BytesIO(base64.b64decode(m.group(1)))).convert("RGB"))
    assert img.shape[1] > 400 and img.std() > 10  # a picture, not a blank
