"""Descriptors on RENDERED geometry (the renderer and the descriptor code are independent):
back-projection and the fitted normals of a rendered plane and sphere against closed form."""
from __future__ import annotations

import numpy as np
import trimesh

from graspforge.schemas.descriptors import names
from graspforge.stages.scene.candidates import make_candidates
from graspforge.stages.scene.descriptors import DescriptorParams, compute_descriptors
from graspforge.stages.scene.rgbd import Frame
from graspforge.stages.common.gripper import FRANKA_PANDA
from graspforge.stages.scene.render import backproject, render_depth
from tests._synthetic import intrinsics, top_down

SHAPE = (240, 320)
CENTER = np.array([0.5, 0.0, 0.06])
RADIUS = 0.06


def _frame(mesh, cam):
    K = intrinsics(SHAPE)
    depth, _ = render_depth(mesh, K, cam, SHAPE[1], SHAPE[0])
    color = np.full(SHAPE + (3,), 128, np.uint8)
    return Frame("f", color, depth.astype(np.float32), K, cam), K


def _normal_at(frame, u, v, r):
    cands = make_candidates(frame, [u], [v], [0.0], [0.08])
    vals = compute_descriptors(frame, cands, params=DescriptorParams(), gripper=FRANKA_PANDA).values[0]
    col = {n: i for i, n in enumerate(names())}
    n = np.array([vals[col[f"g_normal_{a}_r{r}"]] for a in "xyz"], dtype=np.float64)
    return n / np.linalg.norm(n), vals[col[f"g_residual_r{r}"]]


def test_rendered_sphere_backprojects_onto_the_sphere_and_normals_match_closed_form():
    cam = top_down(height=0.7, tilt_rad=np.deg2rad(15))
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=RADIUS)
    sphere.apply_translation(CENTER)
    table = trimesh.creation.box(extents=(2.0, 2.0, 0.02))
    table.apply_translation((0.5, 0.0, -0.01))
    frame, K = _frame(trimesh.util.concatenate([sphere, table]), cam)
    pts_cam = backproject(frame.depth.astype(np.float64), K)
    R, t = cam[:3, :3], cam[:3, 3]
    pts = pts_cam @ R.T + t
    on_sphere = np.abs(np.linalg.norm(pts - CENTER, axis=-1) - RADIUS) < 2e-3
    assert on_sphere.sum() > 500
    # every back-projected sphere pixel is on the sphere (faceting of the icosphere ~0.1 mm)
    d = np.linalg.norm(pts[on_sphere] - CENTER, axis=-1)
    assert np.abs(d - RADIUS).max() < 5e-4
    # fitted normals at a few sphere pixels equal (p - c)/r in the camera frame
    vv, uu = np.nonzero(on_sphere)
    pick = np.linspace(0, len(uu) - 1, 7).astype(int)
    for i in pick:
        u, v = int(uu[i]), int(vv[i])
        # stay away from the silhouette, where windows mix sphere and table
        if np.linalg.norm(pts[v, u, :2] - CENTER[:2]) > 0.5 * RADIUS:
            continue
        n_true = R.T @ ((pts[v, u] - CENTER) / RADIUS)
        n_fit, _ = _normal_at(frame, u, v, 4)
        assert np.degrees(np.arccos(np.clip(abs(n_fit @ n_true), -1, 1))) < 2.0


def test_rendered_plane_normal_is_the_table_normal():
    cam = top_down(height=0.6, tilt_rad=np.deg2rad(25))
    box = trimesh.creation.box(extents=(1.0, 1.0, 0.05))
    box.apply_translation((0.5, 0.0, 0.025))
    frame, K = _frame(box, cam)
    n_true = cam[:3, :3].T @ np.array([0.0, 0.0, 1.0])  # base z seen from the camera
    for r in (4, 16):
        n_fit, resid = _normal_at(frame, SHAPE[1] // 2, SHAPE[0] // 2, r)
        assert np.degrees(np.arccos(min(1.0, abs(n_fit @ n_true)))) < 0.05
        assert resid < 1e-5
