"""Rendered scenes through the real-frame logic: masks ignored, support surface, workspace and
object hypotheses from depth alone, candidate centres checked against the instance masks.

Scenes are the hard cases of real frames: bins with walls, a turntable and a robot base at the
image edge (taller than the table), oblique tabletop views, structured-light holes (30 %)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from graspforge.stages.scene.candidates import CandidateParams, generate_candidates
from graspforge.stages.mesh.objects import prepare_object
from graspforge.stages.scene.render import RenderParams, render_scene
from graspforge.stages.scene.support import SupportParams, frame_with_support

from .helpers import ycb

OBJECTS = ["005_tomato_soup_can", "006_mustard_bottle", "011_banana", "055_baseball", "061_foam_brick"]

SCENES = {
    "bin": {},
    "turntable": {"distractor": "turntable"},
    "robot_base": {"distractor": "robot_base"},
    "oblique_tabletop": {"bin_height": 0.0, "camera_tilt_deg": 40.0},
    "structured_light_bin": {"hole_fraction": 0.3},
    "structured_light_tabletop": {"hole_fraction": 0.3, "bin_height": 0.0},
}
SEEDS = (0, 1, 2)


@pytest.fixture(scope="module")
def meshes():
    out = {}
    for oid in OBJECTS:
        p = ycb(oid)
        out[oid] = prepare_object(p.read_bytes(), "obj", object_id=oid, source="ycb",
                                  path=str(p), units="m").mesh
    return out


def _scene(meshes, kind, seed):
    params = RenderParams(objects_per_scene=(3, 5), **SCENES[kind])
    rng = np.random.default_rng(seed)
    k = int(rng.integers(3, 6))
    ids = [OBJECTS[i] for i in np.sort(rng.choice(len(OBJECTS), size=k, replace=False))]
    f = render_scene({o: meshes[o] for o in ids}, scene_id=f"{kind}-{seed}", params=params, rng=rng)
    return frame_with_support(f, SupportParams(), np.random.default_rng(seed), kind="rendered")


@pytest.mark.parametrize("kind", sorted(SCENES))
def test_depth_only_candidates_land_on_objects(meshes, kind):
    p = CandidateParams(n_candidates=30, use_masks=False)
    on = total = objects = reached = 0
    for seed in SEEDS:
        f = _scene(meshes, kind, seed)
        # the support found from depth is the table (exact plane z = table_z in the base frame)
        T = f.cam_to_base
        n_true = T[:3, :3].T @ np.array([0.0, 0.0, 1.0])
        n = f.support_plane[:3]
        assert math.degrees(math.acos(min(1.0, abs(float(n @ n_true))))) < 1.0
        cam_h = T[2, 3] - f.layout.table_z
        assert abs(f.support_plane[3] - cam_h) < 0.005
        tab = generate_candidates(f, params=p, rng=np.random.default_rng(seed))
        u, v = (np.rint(tab.column(c).to_numpy()).astype(int) for c in ("u", "v"))
        assert tab.num_rows >= 10, f"{kind} seed {seed}: {tab.num_rows} candidates"
        on += int((f.masks[v, u] > 0).sum())
        total += len(u)
        objects += len(f.objects)
        reached += len(set(f.masks[v, u]) - {0})
        if kind.startswith("structured_light"):
            assert np.isnan(f.depth).mean() > 0.28
            assert np.all(np.isfinite(f.depth[v, u]))
    assert on / total >= 0.95, f"{kind}: {on}/{total} candidate centres on an object"
    # candidates spread over the objects: most placed objects get some
    assert reached >= 0.6 * objects, f"{kind}: {reached} of {objects} objects reached"


def test_masks_and_depth_agree_on_the_default_bin(meshes):
    """With masks (the pipeline default on rendered scenes) every centre is on an object; the
    depth-only run finds the same objects (each candidate's segment is one object)."""
    f = _scene(meshes, "bin", 3)
    with_masks = generate_candidates(f, params=CandidateParams(n_candidates=30),
                                     rng=np.random.default_rng(0))
    u, v = (np.rint(with_masks.column(c).to_numpy()).astype(int) for c in ("u", "v"))
    assert np.all(f.masks[v, u] > 0)
    np.testing.assert_array_equal(with_masks.column("instance").to_numpy(), f.masks[v, u])
    depth = generate_candidates(f, params=CandidateParams(n_candidates=30, use_masks=False),
                                rng=np.random.default_rng(0))
    u, v = (np.rint(depth.column(c).to_numpy()).astype(int) for c in ("u", "v"))
    inst = depth.column("instance").to_numpy()
    for k in set(inst):
        objs = set(f.masks[v[inst == k], u[inst == k]]) - {0}
        assert len(objs) == 1


def test_a_real_frame_with_a_declared_pose_uses_it_and_the_metric_box(meshes):
    """A rendered frame stripped to what a real capture has (no masks, no layout, the true pose
    declared): the pose is kept, the table height comes from the support surface, the metric
    workspace box applies and candidates land on the objects."""
    from graspforge.stages.scene.candidates import table_z
    from graspforge.stages.scene.rgbd import Frame

    f = _scene(meshes, "oblique_tabletop", 4)
    truth = f.masks
    real = Frame(frame_id="declared", color=f.color, depth=f.depth, K=f.K,
                 cam_to_base=f.cam_to_base.copy(), info={"pose_source": "declared"})
    frame_with_support(real, SupportParams(), np.random.default_rng(0), kind="real")
    np.testing.assert_array_equal(real.cam_to_base, f.cam_to_base)
    assert abs(table_z(real) - f.layout.table_z) < 0.003
    box = CandidateParams(n_candidates=30, workspace_x=(0.45, 0.8))  # the bin's +x half only
    tab = generate_candidates(real, params=box, rng=np.random.default_rng(0))
    u, v = (np.rint(tab.column(c).to_numpy()).astype(int) for c in ("u", "v"))
    assert tab.num_rows >= 10 and (truth[v, u] > 0).mean() >= 0.95
    cb = np.asarray(tab.column("center_base").to_pylist())
    assert cb[:, 0].min() >= 0.45
