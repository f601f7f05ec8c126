"""Closed-form RGB-D frames for the scene-stage tests and benchmarks (no renderer).

Depth images are exact ray intersections: a plane ``n·X = d`` gives ``z = d / (n·ray)`` with
``ray = ((u − cx)/fx, (v − cy)/fy, 1)``; a sphere gives the nearer root of
``|z·ray − c|² = r²``; a box top is the plane ``z_base = h`` cut to its base-frame rectangle.
"""
from __future__ import annotations

import numpy as np
import trimesh

from graspforge.stages.scene.rgbd import Frame, Layout

__all__ = ["intrinsics", "top_down", "rays", "plane_depth", "sphere_depth", "scene_frame"]


def intrinsics(shape=(240, 320), f=None) -> np.ndarray:
    h, w = shape
    f = 0.9375 * w if f is None else f
    return np.array([[f, 0.0, (w - 1) / 2.0], [0.0, f, (h - 1) / 2.0], [0.0, 0.0, 1.0]])


def top_down(height=0.7, x=0.5, y=0.0, tilt_rad=0.0) -> np.ndarray:
    """Camera → base of a camera above (x, y) looking down (camera x = base x, y = −base y),
    optionally tilted about the camera x axis."""
    R = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])
    c, s = np.cos(tilt_rad), np.sin(tilt_rad)
    Rx = np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
    T = np.eye(4)
    T[:3, :3] = R @ Rx
    T[:3, 3] = (x, y, height)
    return T


def rays(K, shape) -> np.ndarray:
    h, w = shape
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
    return np.stack([(uu - K[0, 2]) / K[0, 0], (vv - K[1, 2]) / K[1, 1], np.ones_like(uu)], -1)


def plane_depth(K, shape, n, d) -> np.ndarray:
    """Depth of the plane ``n·X = d`` (camera frame); NaN where behind or parallel."""
    r = rays(K, shape)
    den = r @ np.asarray(n, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        z = d / den
    return np.where(z > 0, z, np.nan)


def sphere_depth(K, shape, c, radius) -> np.ndarray:
    """Depth of the sphere (camera frame centre ``c``); NaN where the ray misses."""
    r = rays(K, shape)
    c = np.asarray(c, dtype=np.float64)
    a = np.einsum("hwk,hwk->hw", r, r)
    b = r @ c
    disc = b * b - a * (c @ c - radius * radius)
    with np.errstate(invalid="ignore"):
        z = (b - np.sqrt(disc)) / a
    return np.where(disc >= 0, z, np.nan)


def scene_frame(shape=(240, 320), *, spheres=(), boxes=(), T=None, K=None, masks=True,
                layout=True, frame_id="synthetic", colors=None) -> Frame:
    """A table (base z = 0) with spheres ``(centre_base, radius)`` and boxes
    ``(x0, x1, y0, y1, height)`` (base frame, m), seen by a camera ``T`` (camera → base).

    Colour: table grey (128), object k a fixed colour (or ``colors[k]``), Lambert-shaded by the
    camera-frame normal's z so appearance varies with geometry.
    """
    K = intrinsics(shape) if K is None else K
    T = top_down() if T is None else T
    R, t = T[:3, :3], T[:3, 3]
    nb = np.array([0.0, 0.0, 1.0])
    layers = [plane_depth(K, shape, R.T @ nb, 0.0 - t[2])]
    for cb, rad in spheres:
        layers.append(sphere_depth(K, shape, R.T @ (np.asarray(cb, dtype=np.float64) - t), rad))
    r = rays(K, shape)
    for x0, x1, y0, y1, hgt in boxes:
        z = plane_depth(K, shape, R.T @ nb, hgt - t[2])
        pb = (r * z[..., None]) @ R.T + t
        inside = (pb[..., 0] >= x0) & (pb[..., 0] <= x1) & (pb[..., 1] >= y0) & (pb[..., 1] <= y1)
        layers.append(np.where(inside, z, np.nan))
    stack = np.stack([np.where(np.isfinite(L), L, np.inf) for L in layers])
    idx = np.argmin(stack, axis=0)
    depth = np.take_along_axis(stack, idx[None], 0)[0]
    depth = np.where(np.isfinite(depth), depth, np.nan).astype(np.float32)
    palette = np.array([[128, 128, 128], [200, 60, 40], [40, 160, 60], [50, 80, 200],
                        [220, 200, 40], [160, 60, 200], [40, 200, 200]], dtype=np.float64)
    if colors is not None:
        palette = np.asarray(colors, dtype=np.float64)
    gy, gx = np.gradient(depth.astype(np.float64))
    shade = 1.0 / np.sqrt(1.0 + (gx * K[0, 0] / np.maximum(depth, 1e-3)) ** 2
                          + (gy * K[1, 1] / np.maximum(depth, 1e-3)) ** 2)
    shade = np.where(np.isfinite(shade), shade, 1.0)
    color = np.clip(palette[idx % len(palette)] * (0.4 + 0.6 * shade[..., None]), 0, 255)
    color = np.rint(color).astype(np.uint8)
    lay = Layout(table_z=0.0, bin_center=np.array([t[0], t[1]]), bin_inner=np.array([0.4, 0.3]),
                 bin_height=0.1, bin_wall=0.01) if layout else None
    return Frame(frame_id=frame_id, color=color, depth=depth, K=K, cam_to_base=T,
                 masks=idx.astype(np.int16) if masks else None, layout=lay)


# -- big meshes (tests/test_bad_input.py, bench/bench_big_mesh.py) ---------------------------

def binary_stl(triangles: np.ndarray) -> bytes:
    """A binary STL of (F, 3, 3) triangles, written with numpy (no per-face loop)."""
    rec = np.zeros(len(triangles), dtype=[("n", "<f4", 3), ("v", "<f4", (3, 3)), ("a", "<u2")])
    rec["v"] = triangles
    return b"\0" * 80 + np.uint32(len(rec)).tobytes() + rec.tobytes()


def tiled_spheres(n_faces: int) -> np.ndarray:
    """A real mesh of ``n_faces`` triangles: a grid of closed 2 mm icospheres, 20 cm across."""
    tri = trimesh.creation.icosphere(5, radius=0.002).triangles.astype("<f4")
    k = -(-n_faces // len(tri))
    side = int(np.ceil(k ** (1 / 3)))
    grid = np.stack(np.meshgrid(*[np.arange(side)] * 3, indexing="ij"), -1).reshape(-1, 3)[:k] * 0.005
    return (tri[None] + grid[:, None, None, :].astype("<f4")).reshape(-1, 3, 3)[:n_faces]
