"""The report's "Frames" section: per-frame diagnostics and a gallery of the frames with their
support surface, workspace and candidates, on a store the real pipeline built.

The pipeline runs on a small catalog: two real RealSense captures (automatic workspace), one
more with a declared 24 px workspace box in an empty corner (no foreground there: it is flagged),
and one rendered scene of two YCB meshes (its candidates have ground-truth feasibility), restricted
with ``RunOptions(only=["frame_diagnostics", "candidate_labels"])``.
"""
from __future__ import annotations

import base64
import html
import io
import re
import shutil

import numpy as np
import pandas as pd
import pyarrow as pa
import pytest
import yaml

from graspforge import schemas
from graspforge.pipeline.catalog import Catalog
from graspforge.report.html import build_report, candidate_segments, select_gallery_frames
from graspforge.pipeline.runner import RunOptions, run_pipeline
from graspforge.pipeline.store import Store
from tests.browser import render_in_chromium
from tests.helpers import SHARED, ycb
from tests.test_report import _assert_offline, _figures, _make_run, _rendered

NPZ = SHARED / "captures" / "realsense_tabletop" / "npz"
FEASIBLE, INFEASIBLE = (44, 160, 44), (214, 39, 40)


def _catalog(folder):
    folder.mkdir(parents=True, exist_ok=True)
    for oid in ("061_foam_brick", "055_baseball"):
        (folder / "meshes" / oid).mkdir(parents=True, exist_ok=True)
        shutil.copyfile(ycb(oid), folder / "meshes" / oid / "model.obj")
    for sub, names in (("realsense", ("cheezit", "cylinder")), ("corner", ("pepper",))):
        (folder / "captures" / sub).mkdir(parents=True, exist_ok=True)
        for name in names:
            shutil.copyfile(NPZ / f"{name}.npz", folder / "captures" / sub / f"{name}.npz")
    cat = {
        "sources": {
            "ycb": {"kind": "meshes", "glob": "meshes/*/model.obj", "units": "m", "id": "{parent}"},
            "bin": {"kind": "rendered_scenes", "meshes": "ycb", "scenes": 1,
                    "render": {"objects_per_scene": [2, 2], "width": 320, "height": 240,
                               "fx": 300.0, "fy": 300.0}},
            "realsense": {"kind": "captures", "format": "npz", "glob": "captures/realsense/*.npz",
                          "depth_units": "m"},
            # a declared workspace in an empty corner: no foreground, no candidates, flagged
            "corner": {"kind": "captures", "format": "npz", "glob": "captures/corner/*.npz", "depth_units": "m",
                       "workspace": {"box_px": [0, 0, 24, 24]}},
        },
        "params": {"grasps": {"n_grasps": 10}, "candidates": {"n_candidates": 12}},
    }
    path = folder / "catalog.yaml"
    path.write_text(yaml.safe_dump(cat, sort_keys=False))
    return path


@pytest.fixture(scope="module")
def built(tmp_path_factory, cluster2):
    folder = tmp_path_factory.mktemp("gallery")
    cat = _catalog(folder / "cat")
    root = folder / "store"
    result = run_pipeline(cat, root, RunOptions(scheduler=cluster2, progress=False,
                                                only=["frame_diagnostics", "candidate_labels"]))
    assert result.committed and not result.quarantined, result.quarantined
    path = build_report(root)
    return root, path, path.read_text()


@pytest.fixture(scope="module")
def data(built):
    cat = Catalog(store=built[0])
    frames = cat.load("frames")
    return {"index": frames["index"].to_pandas(), "arrays": frames["arrays"],
            "diag": cat.load("frame_diagnostics", as_pandas=True),
            "cands": cat.load("candidates", as_pandas=True),
            "labels": cat.load("candidate_labels", as_pandas=True)}


def _section(text: str, anchor: str) -> str:
    m = re.search(rf'<section id="{anchor}">(.*?)</section>', text, flags=re.S)
    assert m, f"no section {anchor}"
    return m.group(1)


def _cells(block: str) -> list[list[str]]:
    body = re.search(r"<tbody>(.*?)</tbody>", block, flags=re.S).group(1)
    return [[html.unescape(c) for c in re.findall(r"<td[^>]*>(.*?)</td>", row, flags=re.S)]
            for row in re.findall(r"<tr[^>]*>(.*?)</tr>", body, flags=re.S)]


def _gallery_images(sec: str) -> dict[str, tuple[bytes, str]]:
    """frame_id -> (PNG bytes, caption) of every gallery figure."""
    out = {}
    for fig in re.findall(r"<figure\b.*?</figure>", sec, flags=re.S):
        name = re.search(r'data-figure="frame:([^"]+)"', fig).group(1)
        png = base64.b64decode(re.search(r'src="data:image/png;base64,([^"]+)"', fig).group(1))
        out[html.unescape(name)] = (png, re.search(r"<figcaption>(.*?)</figcaption>", fig, flags=re.S).group(1))
    return out


# --- the section on a real store ----------------------------------------------------------------

def test_the_catalog_gives_flagged_and_unflagged_real_and_rendered_frames(data):
    """What the other tests rely on (which capture passes is the candidate stage's business:
    the tests read frame_diagnostics rather than assume it)."""
    d = data["diag"].set_index("frame_id")
    assert set(d.index) == set(data["index"]["frame_id"]) == {
        "bin-0000", "corner-pepper", "realsense-cheezit", "realsense-cylinder"}
    assert bool(d.loc["corner-pepper", "flagged"]) and d.loc["corner-pepper", "candidates"] == 0
    assert (~d["flagged"]).any() and len(data["cands"]) > 0
    assert len(data["labels"]) == (data["cands"]["frame_id"] == "bin-0000").sum()


def test_frames_section_comes_before_the_scene_section_and_is_numbered(built):
    text = built[2]
    assert 0 < text.index('<section id="gallery">') < text.index('<section id="scene">')
    # the run wrote objects, so "2. Objects and their grasps" (report/mesh_figures.py) comes first
    assert '<a href="#gallery">3. Frames</a>' in text and '<a href="#scene">4. Scene classifier</a>' in text
    assert "<h2>3. Frames</h2>" in text
    assert 'class="section-error"' not in text
    _assert_offline(text)


def test_one_small_image_per_frame(built, data):
    sec = _section(built[2], "gallery")
    imgs = _gallery_images(sec)
    # four frames: at most eight, so every frame is drawn, in frame_id order
    assert list(imgs) == sorted(data["index"]["frame_id"])
    # the frames are the run's only frame figures (the objects section draws "mesh_objects")
    assert [f for f in _figures(built[2]) if f.startswith("frame:")] == [f"frame:{f}" for f in imgs]
    from PIL import Image

    for fid, (png, caption) in imgs.items():
        assert png[:8] == b"\x89PNG\r\n\x1a\n"
        assert len(png) < 150_000, (fid, len(png))
        im = Image.open(io.BytesIO(png))
        assert im.mode == "P" and im.size[0] == 500, (fid, im.mode, im.size)
        assert caption.startswith("<b>all</b>"), caption
    kinds = data["index"].set_index("frame_id")["kind"]
    counts = data["cands"]["frame_id"].value_counts()
    for fid, (_, caption) in imgs.items():
        if not counts.get(fid, 0):
            assert "no candidates." in caption
        elif kinds[fid] == "rendered":
            assert "green feasible, red infeasible" in caption
        else:
            assert "coloured by score" in caption


def test_rendered_scene_candidates_are_drawn_in_their_feasibility_colours(built, data):
    png, _ = _gallery_images(_section(built[2], "gallery"))["bin-0000"]
    from PIL import Image

    rgb = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))
    rgb = rgb[:-40].reshape(-1, 3)  # above the legend row (its swatches have both colours)
    count = {c: int((rgb == c).all(axis=1).sum()) for c in (FEASIBLE, INFEASIBLE)}
    feasible = data["labels"]["feasible"].astype(bool)
    # the scene has nothing green (a red foam brick, a baseball, a grey bin on a checkerboard)
    assert (count[FEASIBLE] >= 10) == bool(feasible.any()), count
    if (~feasible).any():
        assert count[INFEASIBLE] >= 10, count


def test_flagged_table_lists_exactly_the_flagged_rows(built, data):
    sec = _section(built[2], "gallery")
    d = data["diag"]
    want = sorted([r.frame_id, str(int(r.candidates)), r.reason] for r in d[d["flagged"]].itertuples())
    got = _cells(re.search(r'<div id="flagged-frames">(.*?)</div>', sec, flags=re.S).group(1))
    assert got == want and ["corner-pepper", "0", d.set_index("frame_id").loc["corner-pepper", "reason"]] in got
    assert f"Flagged frames: {len(want)} of {len(d)}" in sec and "fewer than 10 candidates" in sec
    by_source = {r[0]: r for r in _cells(re.search(r'<div id="frames-by-source">(.*?)</div>', sec,
                                                   flags=re.S).group(1))}
    for src, g in d.groupby("source"):
        assert by_source[src][2:] == [str(len(g)), str(int(g["flagged"].sum())),
                                      f"{float(g['candidates'].median()):g}"]
    assert by_source["all sources"][1] == "real, rendered"


def test_gallery_renders_in_chromium_without_console_messages(built):
    dom, console = render_in_chromium(built[1])
    assert console == [], console
    assert _rendered(dom) == (5, 5)  # 4 frames and the objects' picture


def test_segments_have_the_opening_in_pixels_along_the_closing_axis(data):
    idx = data["index"].set_index("frame_id")
    fid = data["cands"]["frame_id"].value_counts().index[0]  # the frame with the most candidates
    c = data["cands"][data["cands"]["frame_id"] == fid]
    fx = float(idx.loc[fid, "K"][0])
    z = np.array([p[2] for p in c["center"]])
    segs = candidate_segments(c["u"], c["v"], c["angle"], c["opening"], z, fx)
    assert segs.shape == (len(c), 2, 2)
    d = segs[:, 1] - segs[:, 0]
    np.testing.assert_allclose(np.hypot(d[:, 0], d[:, 1]), c["opening"] * fx / z)
    np.testing.assert_allclose(np.arctan2(d[:, 1], d[:, 0]) % np.pi, c["angle"].to_numpy() % np.pi, atol=1e-9)
    np.testing.assert_allclose(segs.mean(axis=1), np.stack([c["u"], c["v"]], axis=1))
    # no depth: a zero-length segment (the centre dot alone)
    s = candidate_segments([10.0], [20.0], [0.3], [0.04], [np.nan], fx)
    assert np.array_equal(s, [[[10.0, 20.0], [10.0, 20.0]]])


# --- the selection ---------------------------------------------------------------------------------

def _frames(ids):
    return pd.DataFrame({"frame_id": ids, "source": [f.split("-")[0] for f in ids]})


def _diag(rows):
    return pd.DataFrame(rows, columns=["frame_id", "flagged", "candidates", "passing_lines"])


def test_selection_takes_every_frame_up_to_eight():
    ids = [f"s-{i}" for i in (3, 1, 2, 0, 7, 6, 5, 4)]
    assert select_gallery_frames(_frames(ids)) == [(f"s-{i}", "all") for i in range(8)]
    assert select_gallery_frames(_frames(ids), _diag([("s-5", True, 0, 0)])) == [(f"s-{i}", "all")
                                                                                for i in range(8)]


def test_selection_of_many_frames_is_a_sample_per_source_plus_the_worst():
    ids = [f"a-{i:02d}" for i in range(10)] + ["b-00", "b-01", "b-02", "c-00"]
    rows = [(f, False, 60, 40) for f in ids]
    rows[5] = ("a-05", True, 3, 1)  # flagged
    rows[11] = ("b-01", True, 0, 0)  # flagged, fewer candidates: the worst
    rows[7] = ("a-07", False, 20, 5)
    rows[13] = ("c-00", False, 20, 2)  # as few candidates as a-07, fewer passing lines
    want = [("a-00", "sample"), ("a-01", "sample"), ("b-00", "sample"), ("b-02", "sample"),
            ("b-01", "worst"), ("a-05", "worst"), ("c-00", "worst"), ("a-07", "worst")]
    assert select_gallery_frames(_frames(ids), _diag(rows)) == want
    # deterministic: the order of the rows does not matter
    rng = np.random.default_rng(0)
    for _ in range(3):
        p, q = rng.permutation(len(ids)), rng.permutation(len(rows))
        assert select_gallery_frames(_frames([ids[i] for i in p]), _diag([rows[i] for i in q])) == want
    # a diagnostics row of a frame the frames dataset does not have is not a candidate
    assert select_gallery_frames(_frames(ids), _diag(rows + [("zz-0", True, 0, 0)])) == want


def test_selection_sample_goes_round_the_sources_and_stops_at_six():
    ids = [f"s{k}-{i}" for k in range(5) for i in range(3)]
    got = select_gallery_frames(_frames(ids))  # no diagnostics: no worst frames
    assert got == [("s0-0", "sample"), ("s0-1", "sample"), ("s1-0", "sample"), ("s2-0", "sample"),
                   ("s3-0", "sample"), ("s4-0", "sample")]
    # the worst frames leave the sample and are never listed twice
    rows = [(f, f in ("s0-0", "s1-0"), 1 if f == "s0-0" else 2 if f == "s1-0" else 9, 9) for f in ids]
    got = select_gallery_frames(_frames(ids), _diag(rows))
    names = [f for f, _ in got]
    assert len(names) == len(set(names)) == 10
    # the two flagged frames, then ties broken by frame_id: s0 loses all three to the worst
    assert [f for f, lab in got if lab == "worst"] == ["s0-0", "s1-0", "s0-1", "s0-2"]
    assert [f for f, lab in got if lab == "sample"] == ["s1-1", "s1-2", "s2-0", "s2-1", "s3-0", "s4-0"]


# --- runs without frames, or with diagnostics only -----------------------------------------------------

def test_a_mesh_only_run_has_no_frames_section(tmp_path):
    _make_run(tmp_path / "store", "r1", scenes=False)
    text = build_report(tmp_path / "store").read_text()
    assert '<section id="gallery">' not in text and "2. Scene classifier" in text


def test_many_flagged_frames_show_fifty_and_the_query_for_the_rest(tmp_path):
    store = Store(tmp_path / "store")
    n = 60
    rows = {"frame_id": [f"cap-{i:03d}" for i in range(n)], "source": ["cap"] * n, "kind": ["real"] * n,
            "candidates": [i % 7 for i in range(n)], "min_candidates": [10] * n,
            "support_inlier_share": [None] * n, "foreground_share": [0.0] * n, "valid_depth_share": [0.1] * n,
            "workspace_share": [0.5] * n, "instances": [0] * n, "passing_lines": [0] * n,
            "antipodal_lines": [0] * n, "lines": [0] * n, "flagged": [True] * n,
            "reason": ["too little valid depth: 10% of the pixels"] * n}
    spec = schemas.FRAME_DIAGNOSTICS
    info = store.commit_table(spec.name, spec.major, "synthetic-0001", [pa.table(rows, schema=spec.schema)],
                              spec.schema)
    outputs = {"frame_diagnostics": info}
    store.write_manifest("r", {"run_id": "r", "outputs": outputs, "committed": True, "stages": {},
                               "store": str(store.root)})
    store.write_current({"format": 1, "committed_by": "r", "datasets": outputs})
    text = build_report(store.root).read_text()
    sec = _section(text, "gallery")
    got = _cells(re.search(r'<div id="flagged-frames">(.*?)</div>', sec, flags=re.S).group(1))
    assert [r[0] for r in got] == rows["frame_id"][:50]
    assert "… 10 more: <code>graspforge query --store " in sec
    assert "SELECT frame_id, candidates, reason FROM frame_diagnostics WHERE flagged" in html.unescape(sec)
    assert "Frame images (frames): not in this run." in sec and "<img" not in sec
    assert 'class="section-error"' not in text
