"""Real RGB-D frames with default parameters: candidates on the objects, or a reason.

Checked against what the files themselves say, computed here independently: the GraspNet
frame's workspace mask and a table plane fitted in this test; the RealSense frames' segmented
object points (``smoothed_object_pc``) projected into the image."""
from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image
from scipy import ndimage

from graspforge.stages.scene.candidates import CandidateParams, generate_candidates
from graspforge.stages.scene.captures import CaptureSpec, load_frame, parse_camera_json
from graspforge.stages.scene.frame_diagnostics import DiagnosticsParams, diagnose_frame
from graspforge.stages.scene.support import SupportParams, frame_with_support

from .helpers import SHARED

CAPS = SHARED / "captures"
GN = CAPS / "graspnet_example"
RS = CAPS / "realsense_tabletop" / "npz"


def _png_frame(folder, color, depth, fid):
    K, units = parse_camera_json(json.loads((folder / "CAMERA.json").read_text()))
    spec = CaptureSpec(format="png", depth_units_per_meter=units, invalid="zero", K=tuple(K.ravel()))
    f = load_frame({"color": (folder / color).read_bytes(), "depth": (folder / depth).read_bytes()},
                   frame_id=fid, spec=spec, rng=np.random.default_rng(0))
    return frame_with_support(f, SupportParams(), np.random.default_rng(1), kind="real")


def _candidates(f):
    tab = generate_candidates(f, params=CandidateParams(), rng=np.random.default_rng(0))
    u, v = (np.rint(tab.column(c).to_numpy()).astype(int) for c in ("u", "v"))
    return tab, u, v


def _points(f, u, v):
    z = f.depth[v, u].astype(np.float64)
    K = f.K
    return np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], axis=1)


def test_graspnet_frame_candidates_inside_the_workspace_mask_and_on_objects():
    f = _png_frame(GN, "color.png", "depth.png", "graspnet")
    assert f.info["pose_source"] == "support" and f.info["workspace_source"] == "auto"
    tab, u, v = _candidates(f)
    assert tab.num_rows >= 20
    mask = np.asarray(Image.open(GN / "workspace_mask.png")) > 0
    assert mask[v, u].mean() >= 0.9
    # the table, fitted here: trimmed least squares on the mask's pixels (objects rejected)
    vv, uu = np.nonzero(mask & np.isfinite(f.depth))
    P = _points(f, uu, vv)
    keep = np.ones(len(P), bool)
    for _ in range(5):
        c = P[keep].mean(0)
        n = np.linalg.svd(P[keep] - c, full_matrices=False)[2][2]
        r = (P - c) @ n
        keep = np.abs(r) < max(0.01, 2.5 * np.median(np.abs(r[keep])))
    n = n if n @ -c > 0 else -n  # toward the camera
    height = (_points(f, u, v) - c) @ n
    assert (height > 0.01).mean() >= 0.9  # on an object, above the table
    # the turntable and robot at the right edge get none (image columns past the table)
    assert (u > 0.75 * f.depth.shape[1]).mean() <= 0.05


@pytest.mark.parametrize("path", sorted(RS.glob("*.npz")), ids=lambda p: p.stem)
def test_realsense_frames_candidates_on_the_object(path):
    spec = CaptureSpec(format="npz", depth_units_per_meter=1.0)
    f = load_frame({"npz": path.read_bytes()}, frame_id=path.stem, spec=spec,
                   rng=np.random.default_rng(0))
    f = frame_with_support(f, SupportParams(), np.random.default_rng(1), kind="real")
    tab, u, v = _candidates(f)
    assert tab.num_rows >= 10
    with np.load(path) as z:
        pc = z["smoothed_object_pc"]
    K = f.K
    pu = np.rint(K[0, 0] * pc[:, 0] / pc[:, 2] + K[0, 2]).astype(int)
    pv = np.rint(K[1, 1] * pc[:, 1] / pc[:, 2] + K[1, 2]).astype(int)
    ok = (pu >= 0) & (pu < f.depth.shape[1]) & (pv >= 0) & (pv < f.depth.shape[0])
    obj = np.zeros(f.depth.shape, bool)
    obj[pv[ok], pu[ok]] = True
    obj = ndimage.binary_closing(obj, iterations=2)  # the point cloud is sparser than the pixels
    assert obj[v, u].mean() >= 0.9


@pytest.mark.parametrize("frame", ["tum", "icl0", "icl4"])
def test_room_scale_frames_get_candidates_or_a_reason(frame):
    if frame == "tum":
        f = _png_frame(CAPS / "tum_fr1", "TUM_color.png", "TUM_depth.png", "tum")
    else:
        i = int(frame[-1])
        f = _png_frame(CAPS / "icl_nuim", f"color/{i:05d}.jpg", f"depth/{i:05d}.png", frame)
    p = CandidateParams()
    tab = generate_candidates(f, params=p, rng=np.random.default_rng(0))
    row = diagnose_frame(f, tab, params=DiagnosticsParams(), candidate_params=p, source="s",
                         kind="real").to_pylist()[0]
    assert row["candidates"] == tab.num_rows
    assert row["candidates"] >= row["min_candidates"] or row["reason"]
    assert 0 < row["valid_depth_share"] <= 1 and row["workspace_share"] > 0
    # every candidate lies on something above the support, inside the workspace
    u, v = (np.rint(tab.column(c).to_numpy()).astype(int) for c in ("u", "v"))
    assert f.workspace[v, u].all()
