"""Grasp rectangles (stage ``rectangles``) and their Cornell export (stage ``cornell_export``):
the corner geometry against closed forms, the Cornell text format round trip (NaN rectangles
skipped and counted), and a real run on rendered scenes checked against the candidates and
labels it was made from, recomputed independently."""
from __future__ import annotations

import math

import numpy as np
import pytest

from graspforge.pipeline.catalog import Catalog
from graspforge.pipeline.runner import RunOptions, run_pipeline
from graspforge.stages.models.cornell_export import cornell_text, read_cornell
from graspforge.stages.scene.rectangles import rectangle_corners
from tests.helpers import write_catalog, ycb


@pytest.mark.parametrize("theta", [0.0, math.pi / 6, math.pi / 2, -2.0])
def test_corners_form_the_rectangle_of_the_grasp(theta):
    c = rectangle_corners([10.0], [20.0], [theta], [8.0], [2.0])[0]
    np.testing.assert_allclose(c.mean(axis=0), [10.0, 20.0])
    e01, e12 = c[1] - c[0], c[2] - c[1]
    assert np.linalg.norm(e01) == pytest.approx(8.0) and np.linalg.norm(e12) == pytest.approx(2.0)
    np.testing.assert_allclose(e01 / 8.0, [math.cos(theta), math.sin(theta)], atol=1e-12)  # closing direction
    assert abs(float(e01 @ e12)) < 1e-12                                                  # right angles
    np.testing.assert_allclose(c[3] - c[0], e12)


def test_cornell_text_round_trip_skips_and_counts_nan_rectangles():
    rects = rectangle_corners([5.0, 50.0, 70.0], [6.0, 60.0, 9.0], [0.3, 1.2, -0.4], [20.0, 30.0, 9.0], [5.0, 7.0, 3.0])
    text = cornell_text(rects, decimals=6)
    assert len(text.splitlines()) == 12 and text.splitlines()[0] == f"{rects[0, 0, 0]:.6f} {rects[0, 0, 1]:.6f}"
    back, skipped = read_cornell(text)
    np.testing.assert_allclose(back, rects, atol=1e-6)
    assert skipped == 0
    lines = text.splitlines()
    lines[5] = "NaN 3.0"  # the second rectangle's second corner, as in a few Cornell files
    back, skipped = read_cornell("\n".join(lines) + "\n")
    assert skipped == 1 and back.shape == (2, 4, 2)
    np.testing.assert_allclose(back, rects[[0, 2]], atol=1e-6)
    with pytest.raises(ValueError, match="exactly 4"):
        read_cornell("\n".join(lines[:7]))
    with pytest.raises(ValueError, match="expected 'x y'"):
        read_cornell("1 2 3\n")


@pytest.fixture(scope="module")
def run(tmp_path_factory, cluster1):
    import yaml

    folder = tmp_path_factory.mktemp("rectangles")
    names = ("005_tomato_soup_can", "011_banana", "055_baseball", "061_foam_brick")
    path = write_catalog(folder, {n: ycb(n) for n in names}, params={"candidates": {"n_candidates": 20}})
    cat = yaml.safe_load(path.read_text())
    # the sample catalog's tray scenes (graspable objects, spread out): some candidates are feasible
    cat["sources"]["bin"] = {"kind": "rendered_scenes", "meshes": "test", "scenes": 3,
                             "render": {"objects_per_scene": [3, 4], "bin_height": 0.05, "pack": False}}
    path.write_text(yaml.safe_dump(cat))
    res = run_pipeline(path, folder / "store", RunOptions(scheduler=cluster1, progress=False,
                                                          only=["cornell_export"]))
    return Catalog(path, store=folder / "store"), res


def test_rectangles_follow_the_candidates_and_their_labels(run):
    cat, res = run
    rect = cat.load("rectangles", as_pandas=True)
    cands = cat.load("candidates", as_pandas=True).set_index("candidate_id")
    labels = cat.load("candidate_labels", as_pandas=True).set_index("candidate_id")
    frames = cat.load("frames")["index"].to_pandas().set_index("frame_id")
    assert len(rect) == len(cands) > 0 and set(rect.candidate_id) == set(cands.index)
    assert rect.positive.any() and not rect.positive.all()
    for r in rect.itertuples():
        c, fr = cands.loc[r.candidate_id], frames.loc[r.frame_id]
        assert r.positive == bool(labels.loc[r.candidate_id, "feasible"])
        k = np.asarray(fr["K"], dtype=float).reshape(3, 3)
        f, z = 0.5 * (k[0, 0] + k[1, 1]), c["center"][2]
        pts = np.asarray(r.corners).reshape(4, 2)
        np.testing.assert_allclose(pts.mean(axis=0), [c["u"], c["v"]], atol=1e-9)
        assert np.linalg.norm(pts[1] - pts[0]) == pytest.approx(c["opening"] * f / z)   # the opening
        assert np.linalg.norm(pts[2] - pts[1]) == pytest.approx(0.02 * f / z)           # a Franka finger
        a = pts[1] - pts[0]
        assert math.isclose(math.atan2(a[1], a[0]) % math.pi, c["angle"] % math.pi, abs_tol=1e-9)


def test_cornell_export_writes_one_file_pair_per_frame(run):
    cat, res = run
    rect = cat.load("rectangles", as_pandas=True)
    exported = cat.load("cornell")
    assert set(exported) == set(rect.frame_id)
    info = res.manifest["outputs"]["cornell"]
    assert info["format"] == "cornell_text" and "frames.json" in info["files"]
    assert sum(f.endswith("cpos.txt") for f in info["files"]) == len(exported)
    for frame_id, got in exported.items():
        mine = rect[rect.frame_id == frame_id].sort_values("candidate_id")
        for key, want in (("pos", True), ("neg", False)):
            corners = np.stack(mine[mine.positive == want].corners.to_numpy()).reshape(-1, 4, 2) \
                if (mine.positive == want).any() else np.zeros((0, 4, 2))
            np.testing.assert_allclose(got[key], corners, atol=1e-3)  # 3 decimals by default
