"""Real captures: every frame of ../shared/data/captures loads at the right metric scale; the
table frame; broken inputs are refused with a reason."""
from __future__ import annotations

import io
import json

import numpy as np
import pytest
from PIL import Image

from graspforge.stages import BadInput
from graspforge.stages.scene.captures import (
    CaptureSpec,
    estimate_table_frame,
    fit_plane,
    load_npz_frame,
    load_png_frame,
    parse_camera_json,
)
from graspforge.stages.scene.render import backproject

from tests.helpers import SHARED

CAPS = SHARED / "captures"
RS = CAPS / "realsense_tabletop"
TUM = CAPS / "tum_fr1"
ICL = CAPS / "icl_nuim"
TUM_XYZ = TUM / "data" / "rgbd_dataset_freiburg1_xyz"



def _camera(folder, name="CAMERA.json"):
    return parse_camera_json(json.loads((folder / name).read_text()))


def _png_spec(folder):
    K, units = _camera(folder)
    return CaptureSpec(format="png", depth_units_per_meter=units, invalid="zero", K=tuple(K.ravel()))


def _plane_rms(frame, threshold=0.01):
    """Camera height and inlier rms of the table plane, checked here by an SVD plane fit."""
    pts = backproject(frame.depth, frame.K).reshape(-1, 3)
    pts = pts[np.isfinite(pts).all(axis=1)]
    T = frame.cam_to_base
    zb = pts @ T[2, :3] + T[2, 3]  # base z of every point: the plane is z = 0
    inl = pts[np.abs(zb) < threshold]
    c = inl.mean(axis=0)
    _, _, vt = np.linalg.svd(inl - c, full_matrices=False)
    n = vt[2]
    res = (inl - c) @ n
    # the fitted normal is the base z axis expressed in camera coordinates (= T[2, :3])
    assert abs(abs(n @ T[2, :3]) - 1.0) < 1e-3
    return T[2, 3], float(np.sqrt(np.mean(res ** 2))), len(inl) / len(pts)


# --------------------------------------------------------------------------- real frames


@pytest.mark.parametrize("path", sorted((RS / "npz").glob("*.npz")) if RS.is_dir() else [],
                         ids=lambda p: p.stem)
def test_realsense_frames_load_in_metres_with_a_plausible_table(path):
    f = load_npz_frame(path.read_bytes(), frame_id=path.stem, spec=CaptureSpec(format="npz"),
                       rng=np.random.default_rng(0))
    assert f.depth.dtype == np.float32 and f.depth.shape == (480, 640)
    assert f.color.dtype == np.uint8 and f.color.shape == (480, 640, 3)
    assert f.masks is None and f.objects == [] and f.layout is None
    with np.load(path) as z:
        np.testing.assert_array_equal(f.K, z["K"])
        np.testing.assert_array_equal(f.color, z["image"])
        raw = z["depth"]
    np.testing.assert_array_equal(np.isnan(f.depth), ~(np.isfinite(raw) & (raw > 0)))
    v = f.depth[np.isfinite(f.depth)]
    # CAMERA.json: float32 metres, clipped to about 0.36-0.90 m
    assert 0.36 <= np.median(v) <= 0.90
    assert v.min() >= 0.35 and v.max() <= 0.91
    height, rms, frac = _plane_rms(f)
    assert 0.15 < height < 0.9  # the table is below the camera, closer than the farthest depth
    assert rms < 0.01 and frac > 0.2
    T = f.cam_to_base
    np.testing.assert_allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-9)
    assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0)
    # the origin is below the camera: camera centre at (0, 0, height) in the base frame
    np.testing.assert_allclose(T[:3, 3][:2], 0.0, atol=1e-9)


@pytest.mark.parametrize("pair", ["open3d_sample", "fr1_xyz"])
def test_tum_frames_load_at_5000_units_per_metre(pair):
    color, depth = {"open3d_sample": (TUM / "TUM_color.png", TUM / "TUM_depth.png"),
                    "fr1_xyz": (TUM_XYZ / "rgb" / "1305031102.211214.png",
                                TUM_XYZ / "depth" / "1305031102.226738.png")}[pair]
    spec = _png_spec(TUM)
    assert spec.depth_units_per_meter == 5000.0
    f = load_png_frame(color.read_bytes(), depth.read_bytes(), frame_id=pair, spec=spec,
                       rng=np.random.default_rng(0))
    raw = np.array(Image.open(depth))
    assert raw.dtype == np.uint16
    ok = raw > 0
    np.testing.assert_array_equal(np.isfinite(f.depth), ok)
    np.testing.assert_allclose(f.depth[ok], raw[ok] / 5000.0, rtol=1e-6)  # lossless 16-bit read
    med = float(np.median(f.depth[ok]))
    assert 0.5 <= med <= 4.0  # Kinect v1 indoor range
    assert f.K[0, 0] == pytest.approx(517.3) and f.K[1, 2] == pytest.approx(255.3)
    height, rms, _ = _plane_rms(f)
    assert 0.3 < height < 5.0 and rms < 0.01


@pytest.mark.parametrize("i", range(5))
def test_icl_nuim_frames_load_at_1000_units_per_metre(i):
    spec = _png_spec(ICL)
    assert spec.depth_units_per_meter == 1000.0 and spec.K[0] == 525.0  # CAMERA.json, not camera.json
    f = load_png_frame((ICL / "color" / f"{i:05d}.jpg").read_bytes(),
                       (ICL / "depth" / f"{i:05d}.png").read_bytes(), frame_id=str(i), spec=spec)
    v = f.depth[np.isfinite(f.depth)]
    assert 0.5 <= np.median(v) <= 5.0 and v.max() < 10.0  # a living room
    _, rms, _ = _plane_rms(f)
    assert rms < 0.01


def test_camera_json_forms():
    K, units = _camera(ICL, "camera.json")  # Open3D form: column-major intrinsic_matrix
    np.testing.assert_allclose(K, [[415.69219381653068, 0, 319.5], [0, 415.69219381653068, 239.5],
                                   [0, 0, 1]])
    assert units is None
    K, units = _camera(RS)
    assert units is None and K[0, 0] == pytest.approx(616.37)
    K, units = parse_camera_json({"K": [[500, 0, 320], [0, 500, 240], [0, 0, 1]], "depth_scale": 1000})
    assert units == 1000.0 and K[1, 1] == 500
    with pytest.raises(BadInput, match="no intrinsics"):
        parse_camera_json({"width": 640})
    with pytest.raises(BadInput, match="K malformed"):
        parse_camera_json({"fx": -1, "fy": 500, "cx": 320, "cy": 240})


# --------------------------------------------------------------------------- table frame


def test_table_frame_of_a_synthetic_plane_has_the_closed_form_height():
    # a plane tilted 30° about the camera x axis, 0.6 m from the camera centre, plus clutter
    K = np.array([[500.0, 0, 159.5], [0, 500.0, 119.5], [0, 0, 1]])
    h, w = 240, 320
    th = np.radians(30.0)
    n = np.array([0.0, -np.sin(th), -np.cos(th)])  # unit normal toward the camera (n·0 + d > 0)
    d = 0.6
    u, v = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    r = np.stack([(u - 159.5) / 500, (v - 119.5) / 500, np.ones_like(u)], axis=-1)
    depth = -d / (r @ n)  # n·(z r) + d = 0
    depth[50:90, 100:160] -= 0.05  # an object standing on the plane
    depth[::7, ::5] = np.nan
    T = estimate_table_frame(depth, K, np.random.default_rng(1))
    assert T[2, 3] == pytest.approx(d, abs=1e-6)  # camera height above the plane
    np.testing.assert_allclose(T[2, :3], n, atol=1e-6)  # base z in camera coordinates
    pb = backproject(depth, K) @ T[:3, :3].T + T[:3, 3]
    on_plane = np.isfinite(pb[..., 2])
    on_plane[50:90, 100:160] = False
    np.testing.assert_allclose(pb[on_plane][:, 2], 0.0, atol=1e-6)
    # deterministic given the generator
    T2 = estimate_table_frame(depth, K, np.random.default_rng(1))
    np.testing.assert_array_equal(T, T2)


def test_fit_plane_refuses_too_few_points():
    with pytest.raises(BadInput, match="at least 3"):
        fit_plane(np.zeros((2, 3)), np.random.default_rng(0))


def test_declared_pose_is_used_and_checked():
    depth = np.full((20, 30), 0.5, np.float32)
    img = np.zeros((20, 30, 3), np.uint8)
    K = np.array([[50.0, 0, 14.5], [0, 50.0, 9.5], [0, 0, 1]])
    T = np.eye(4)
    T[:3, 3] = (0.1, 0.2, 0.3)
    data = _npz(depth=depth, image=img, K=K)
    f = load_npz_frame(data, frame_id="p", spec=CaptureSpec(format="npz", cam_to_base=tuple(T.ravel())))
    np.testing.assert_array_equal(f.cam_to_base, T)
    bad = T.copy()
    bad[0, 0] = 2.0
    with pytest.raises(BadInput, match="rigid"):
        load_npz_frame(data, frame_id="p", spec=CaptureSpec(format="npz", cam_to_base=tuple(bad.ravel())))


# --------------------------------------------------------------------------- broken inputs


def _npz(**arrays) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def _png(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(a).save(buf, format="PNG")
    return buf.getvalue()


_K9 = (500.0, 0.0, 15.0, 0.0, 500.0, 10.0, 0.0, 0.0, 1.0)
_GOOD_DEPTH = np.full((20, 30), 2500, np.uint16)
_GOOD_COLOR = np.zeros((20, 30, 3), np.uint8)
_PNG_SPEC = CaptureSpec(format="png", depth_units_per_meter=5000.0, invalid="zero", K=_K9)


def test_small_good_png_pair_loads():
    f = load_png_frame(_png(_GOOD_COLOR), _png(_GOOD_DEPTH), frame_id="g", spec=_PNG_SPEC)
    np.testing.assert_allclose(f.depth, 0.5)


def test_truncated_png_is_refused():
    data = _png(_GOOD_DEPTH)
    with pytest.raises(BadInput, match="truncated|cannot decode"):
        load_png_frame(_png(_GOOD_COLOR), data[: len(data) // 2], frame_id="t", spec=_PNG_SPEC)
    noisy = np.random.default_rng(0).integers(0, 256, (20, 30, 3), dtype=np.uint8)
    c = _png(noisy)  # incompressible: the cut removes image data, not just the end marker
    with pytest.raises(BadInput, match="colour image"):
        load_png_frame(c[: len(c) // 2], _png(_GOOD_DEPTH), frame_id="t", spec=_PNG_SPEC)


def test_garbage_bytes_are_refused():
    junk = bytes(range(256)) * 8
    with pytest.raises(BadInput, match="cannot decode"):
        load_png_frame(junk, junk, frame_id="j", spec=_PNG_SPEC)
    with pytest.raises(BadInput, match="unreadable|truncated"):
        load_npz_frame(junk, frame_id="j", spec=CaptureSpec(format="npz"))
    with pytest.raises(BadInput, match="empty"):
        load_png_frame(b"", b"", frame_id="j", spec=_PNG_SPEC)


def test_truncated_npz_is_refused():
    data = _npz(depth=np.full((20, 30), 0.5, np.float32), image=_GOOD_COLOR, K=np.array(_K9).reshape(3, 3))
    with pytest.raises(BadInput, match="unreadable|truncated"):
        load_npz_frame(data[: len(data) - 40], frame_id="t", spec=CaptureSpec(format="npz"))


def test_npz_missing_keys_are_named():
    K = np.array(_K9).reshape(3, 3)
    with pytest.raises(BadInput, match="no 'depth'"):
        load_npz_frame(_npz(image=_GOOD_COLOR, K=K), frame_id="m", spec=CaptureSpec(format="npz"))
    with pytest.raises(BadInput, match="no colour"):
        load_npz_frame(_npz(depth=np.ones((20, 30), np.float32), K=K), frame_id="m",
                       spec=CaptureSpec(format="npz"))
    with pytest.raises(BadInput, match="no intrinsics"):
        load_npz_frame(_npz(depth=np.ones((20, 30), np.float32), image=_GOOD_COLOR), frame_id="m",
                       spec=CaptureSpec(format="npz"))


def test_npz_pickled_object_arrays_are_refused():
    buf = io.BytesIO()
    np.savez(buf, depth=np.array([{"a": 1}], dtype=object), image=_GOOD_COLOR)
    with pytest.raises(BadInput, match="pickle"):
        load_npz_frame(buf.getvalue(), frame_id="o", spec=CaptureSpec(format="npz"))


@pytest.mark.parametrize("depth,match", [
    (np.ones((20, 30, 2), np.float32), "2-D"),
    (np.ones((20, 30), np.complex64), "dtype"),
    (np.full((20, 30), 500, np.uint16), "without a declared scale"),
    (np.full((20, 30), np.nan, np.float32), "no valid depth"),
    (np.full((20, 30), 500.0, np.float32), "check depth_units_per_meter"),  # mm stored as "metres"
])
def test_npz_bad_depth_is_refused(depth, match):
    data = _npz(depth=depth, image=_GOOD_COLOR, K=np.array(_K9).reshape(3, 3))
    with pytest.raises(BadInput, match=match):
        load_npz_frame(data, frame_id="d", spec=CaptureSpec(format="npz"))


@pytest.mark.parametrize("color,match", [
    (np.zeros((20, 30), np.uint8), "H x W x 3"),
    (np.zeros((20, 30, 3), np.float32), "uint8"),
    (np.zeros((21, 30, 3), np.uint8), "sizes differ"),
])
def test_npz_bad_colour_is_refused(color, match):
    data = _npz(depth=np.full((20, 30), 0.5, np.float32), image=color, K=np.array(_K9).reshape(3, 3))
    with pytest.raises(BadInput, match=match):
        load_npz_frame(data, frame_id="c", spec=CaptureSpec(format="npz"))


def test_npz_malformed_K_is_refused():
    d, c = np.full((20, 30), 0.5, np.float32), _GOOD_COLOR
    for K, match in [(np.eye(2), "K malformed"), (np.diag([500.0, 500.0, 0.0]), "K malformed"),
                     (np.array([[500.0, 0, 900], [0, 500, 10], [0, 0, 1]]), "principal point")]:
        with pytest.raises(BadInput, match=match):
            load_npz_frame(_npz(depth=d, image=c, K=K), frame_id="k", spec=CaptureSpec(format="npz"))


def test_png_without_declared_depth_scale_is_refused():
    spec = CaptureSpec(format="png", invalid="zero", K=_K9)
    with pytest.raises(BadInput, match="depth_units_per_meter"):
        load_png_frame(_png(_GOOD_COLOR), _png(_GOOD_DEPTH), frame_id="u", spec=spec)
    with pytest.raises(BadInput, match="no intrinsics"):
        load_png_frame(_png(_GOOD_COLOR), _png(_GOOD_DEPTH), frame_id="u",
                       spec=CaptureSpec(format="png", depth_units_per_meter=5000.0))


def test_png_wrong_scale_wrong_kind_and_size_are_refused():
    with pytest.raises(BadInput, match="check depth_units_per_meter"):  # TUM read as mm
        load_png_frame(_png(_GOOD_COLOR), _png(np.full((20, 30), 60000, np.uint16)), frame_id="s",
                       spec=CaptureSpec(format="png", depth_units_per_meter=1.0, invalid="zero", K=_K9))
    with pytest.raises(BadInput, match="16-bit"):  # an 8-bit visualisation as depth
        load_png_frame(_png(_GOOD_COLOR), _png(np.full((20, 30), 100, np.uint8)), frame_id="s",
                       spec=_PNG_SPEC)
    with pytest.raises(BadInput, match="swapped"):
        load_png_frame(_png(_GOOD_DEPTH), _png(_GOOD_DEPTH), frame_id="s", spec=_PNG_SPEC)
    with pytest.raises(BadInput, match="sizes differ"):
        load_png_frame(_png(np.zeros((10, 30, 3), np.uint8)), _png(_GOOD_DEPTH), frame_id="s",
                       spec=_PNG_SPEC)
    with pytest.raises(BadInput, match="no valid depth"):
        load_png_frame(_png(_GOOD_COLOR), _png(np.zeros((20, 30), np.uint16)), frame_id="s",
                       spec=_PNG_SPEC)


def test_spec_rejects_unknown_format_or_convention():
    with pytest.raises(ValueError):
        CaptureSpec(format="exr")
    with pytest.raises(ValueError):
        CaptureSpec(format="png", invalid="minus_one")
    assert CaptureSpec(format="png", K=[1, 2, 3, 4]).K == (1, 2, 3, 4)  # YAML lists → tuples


# --------------------------------------------------------------------------- load_frame: npy,
# resampled colour, workspaces, object masks (GraspNet and RealSense frames, files in tmp_path)

from graspforge.stages.scene.captures import (  # noqa: E402
    box_px_mask,
    load_frame,
    load_npy_frame,
    polygon_mask,
    segmask_instances,
)

GN = CAPS / "graspnet_example"
# a camera 0.7 m above the base origin, tilted 20° about its x axis: generic, so no base-frame
# coordinate of a millimetre depth lies exactly on a box face
_TH = np.radians(20.0)
_T_GN = np.array([[1.0, 0.0, 0.0, 0.02],
                  [0.0, -np.cos(_TH), np.sin(_TH), 0.05],
                  [0.0, -np.sin(_TH), -np.cos(_TH), 0.7],
                  [0.0, 0.0, 0.0, 1.0]])


def _gn_spec(**kw):
    K, units = _camera(GN)
    return CaptureSpec(format="png", depth_units_per_meter=units, invalid="zero",
                       K=tuple(K.ravel()), **kw)


@pytest.fixture(scope="module")
def gn_files():
    return {"color": (GN / "color.png").read_bytes(), "depth": (GN / "depth.png").read_bytes()}


def test_graspnet_workspace_mask_is_the_mask_files_nonzero_pixels(gn_files):
    files = {**gn_files, "workspace_mask": (GN / "workspace_mask.png").read_bytes()}
    f = load_frame(files, frame_id="gn", spec=_gn_spec(workspace=("mask",)),
                   rng=np.random.default_rng(0))
    expect = np.array(Image.open(GN / "workspace_mask.png")) != 0
    assert f.workspace.dtype == bool and f.workspace.shape == (720, 1280)
    np.testing.assert_array_equal(f.workspace, expect)
    assert 0 < expect.sum() < expect.size
    assert f.info == {"workspace_source": "mask", "pose_source": "support"}
    assert f.masks is None and "color_resampled" not in f.info
    # without a declared workspace the loader leaves it to the support stage
    g = load_frame(gn_files, frame_id="gn", spec=_gn_spec(cam_to_base=tuple(_T_GN.ravel())))
    assert g.workspace is None and g.info == {"pose_source": "declared"}
    np.testing.assert_array_equal(g.cam_to_base, _T_GN)
    # a mask of another size than the depth is refused, naming both sizes
    small = io.BytesIO()
    Image.fromarray(expect[::2, ::2]).save(small, format="PNG")
    with pytest.raises(BadInput, match="640x360 but depth is 1280x720"):
        load_frame({**gn_files, "workspace_mask": small.getvalue()}, frame_id="gn",
                   spec=_gn_spec(workspace=("mask",), cam_to_base=tuple(_T_GN.ravel())))


def test_graspnet_polygon_and_box_px_select_the_expected_pixels(gn_files):
    T = tuple(_T_GN.ravel())
    u0, v0, u1, v1 = 100, 50, 300, 250
    box = load_frame(gn_files, frame_id="b", spec=_gn_spec(workspace=("box_px", (u0, v0, u1, v1)),
                                                           cam_to_base=T))
    assert box.info["workspace_source"] == "box_px"
    assert box.workspace.sum() == (u1 - u0 + 1) * (v1 - v0 + 1)  # inclusive
    assert box.workspace[v0, u0] and box.workspace[v1, u1]
    assert not box.workspace[v0 - 1, u0] and not box.workspace[v1, u1 + 1]
    # the same rectangle as a polygon through the pixel edges is the same set of pixels
    rect = ((u0 - 0.5, v0 - 0.5), (u1 + 0.5, v0 - 0.5), (u1 + 0.5, v1 + 0.5), (u0 - 0.5, v1 + 0.5))
    poly = load_frame(gn_files, frame_id="p", spec=_gn_spec(workspace=("polygon", rect), cam_to_base=T))
    assert poly.info["workspace_source"] == "polygon"
    np.testing.assert_array_equal(poly.workspace, box.workspace)
    # integer corners: the half-open rule gives exactly the area in pixels, taking the centres
    # on the left and top edges and leaving those on the right and bottom ones
    half_open = polygon_mask([[u0, v0], [u1, v0], [u1, v1], [u0, v1]], (720, 1280))
    assert half_open.sum() == (u1 - u0) * (v1 - v0)
    assert half_open[v0, u0] and not half_open[v0, u1] and not half_open[v1, u0]
    np.testing.assert_array_equal(half_open, box_px_mask((u0, v0, u1 - 1, v1 - 1), (720, 1280)))
    # a box partly outside the image is clipped
    edge = load_frame(gn_files, frame_id="e", spec=_gn_spec(workspace=("box_px", (1200, 700, 1500, 900)),
                                                            cam_to_base=T))
    assert edge.workspace.sum() == 80 * 20
    # one wholly outside selects nothing: refused with a reason
    with pytest.raises(BadInput, match="selects no pixel"):
        load_frame(gn_files, frame_id="o", spec=_gn_spec(workspace=("box_px", (2000, 0, 2100, 10)),
                                                         cam_to_base=T))


def test_polygon_mask_agrees_with_matplotlib_and_is_even_odd():
    from matplotlib.path import Path as MplPath

    h, w = 240, 320
    uu, vv = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    pts = np.stack([uu.ravel(), vv.ravel()], axis=1)
    # simple polygons (vertices off the pixel grid, so no centre is on an edge): as matplotlib
    tri = np.array([[20.3, 30.7], [290.1, 40.2], [60.6, 210.9]])
    quad = np.array([[30.2, 20.6], [280.7, 35.1], [250.3, 220.8], [45.9, 200.2]])  # clockwise
    for poly in (tri, quad, quad[::-1]):
        expect = MplPath(poly).contains_points(pts).reshape(h, w)
        np.testing.assert_array_equal(polygon_mask(poly, (h, w)), expect)
        assert 1000 < expect.sum() < expect.size
    # a pentagram: by the even-odd rule its central pentagon is outside, its five tips inside
    ang = np.radians(90 + 144 * np.arange(5))
    star = np.stack([160.3 + 100 * np.cos(ang), 120.2 - 100 * np.sin(ang)], axis=1)
    m = polygon_mask(star, (h, w))
    assert not m[120, 160]
    tips = np.stack([160.3 + 80 * np.cos(np.radians(90 + 72 * np.arange(5))),
                     120.2 - 80 * np.sin(np.radians(90 + 72 * np.arange(5)))], axis=1)
    assert all(m[int(round(v)), int(round(u))] for u, v in tips)
    with pytest.raises(BadInput, match="at least 3"):
        polygon_mask([[0, 0], [5, 5]], (h, w))


def test_graspnet_metric_box_selects_the_pixels_whose_base_points_are_inside(gn_files):
    box = ((-0.15, 0.12), (-0.25, 0.1), (-0.02, 0.08))
    f = load_frame(gn_files, frame_id="m", spec=_gn_spec(workspace=("box", box),
                                                         cam_to_base=tuple(_T_GN.ravel())))
    assert f.info["workspace_source"] == "box" and f.info["pose_source"] == "declared"
    # independent back-projection: p = z ((u - cx) / fx, (v - cy) / fy, 1)
    K = f.K
    z = f.depth.astype(np.float64)
    v, u = np.mgrid[0:z.shape[0], 0:z.shape[1]].astype(np.float64)
    p = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], axis=-1)
    pb = np.einsum("ij,hwj->hwi", _T_GN[:3, :3], p) + _T_GN[:3, 3]
    b = np.array(box)
    with np.errstate(invalid="ignore"):
        expect = np.all((pb >= b[:, 0]) & (pb <= b[:, 1]), axis=-1) & np.isfinite(z)
    np.testing.assert_array_equal(f.workspace, expect)
    valid = np.isfinite(z)
    assert 1000 < expect.sum() < 0.9 * valid.sum()  # a real subset
    assert not f.workspace[~valid].any()  # invalid depth is outside
    # no declared pose: refused (the estimated base frame is not the robot's)
    with pytest.raises(BadInput, match="needs cam_to_base"):
        load_frame(gn_files, frame_id="m", spec=_gn_spec(workspace=("box", box)))


def test_colour_at_twice_the_depth_size_is_box_resampled(gn_files):
    raw = np.array(Image.open(GN / "depth.png"))
    half = raw[::2, ::2]  # a 640x360 depth of the same field of view (16:9)
    K, units = _camera(GN)
    Kh = K.copy()
    Kh[:2] *= 0.5  # the depth image's intrinsics
    spec = CaptureSpec(format="png", depth_units_per_meter=units, invalid="zero",
                       K=tuple(Kh.ravel()), cam_to_base=tuple(_T_GN.ravel()))
    f = load_frame({"color": gn_files["color"], "depth": _png(half)}, frame_id="r", spec=spec)
    assert f.info["color_resampled"] == "1280x720->640x360"
    assert f.color.shape == (360, 640, 3) and f.color.dtype == np.uint8
    c = np.array(Image.open(GN / "color.png")).astype(np.float64)
    block = c.reshape(360, 2, 640, 2, 3).mean(axis=(1, 3))
    assert np.abs(f.color - block).max() <= 1.0  # 2x2 block mean, rounded
    np.testing.assert_array_equal(np.isfinite(f.depth), half > 0)
    np.testing.assert_array_equal(f.K, Kh)
    # enlarging (bilinear) is recorded too
    small = Image.open(GN / "color.png").resize((640, 360), Image.Resampling.BOX)
    buf = io.BytesIO()
    small.save(buf, format="PNG")
    g = load_frame({"color": buf.getvalue(), "depth": gn_files["depth"]}, frame_id="e",
                   spec=_gn_spec(cam_to_base=tuple(_T_GN.ravel())))
    assert g.info["color_resampled"] == "640x360->1280x720" and g.color.shape == (720, 1280, 3)
    # a 4:3 colour with the 16:9 depth is refused, naming both sizes
    four3 = io.BytesIO()
    Image.open(GN / "color.png").resize((640, 480)).save(four3, format="PNG")
    with pytest.raises(BadInput, match=r"colour is 640x480 but depth is 1280x720.*aspect ratios differ"):
        load_frame({"color": four3.getvalue(), "depth": gn_files["depth"]}, frame_id="x",
                   spec=_gn_spec(cam_to_base=tuple(_T_GN.ravel())))


def test_npz_colour_of_another_resolution_is_resampled():
    depth = np.full((20, 30), 0.5, np.float32)
    color = np.random.default_rng(3).integers(0, 256, (40, 60, 3), dtype=np.uint8)
    data = _npz(depth=depth, image=color, K=np.array(_K9).reshape(3, 3))
    f = load_frame({"npz": data}, frame_id="n", spec=CaptureSpec(format="npz"))
    assert f.info["color_resampled"] == "60x40->30x20" and f.color.shape == (20, 30, 3)
    block = color.astype(float).reshape(20, 2, 30, 2, 3).mean(axis=(1, 3))
    assert np.abs(f.color - block).max() <= 1.0


RS_NPZ = RS / "npz" / "cheezit.npz"


def _rs_to_npy(folder, n=0):
    """A RealSense npz frame as the bin-picking files depth_N.npy (float32 m) + color_N.png."""
    folder.mkdir(parents=True, exist_ok=True)
    with np.load(RS_NPZ) as z:
        depth, image, K = z["depth"], z["image"], z["K"]
    np.save(folder / f"depth_{n}.npy", depth)
    Image.fromarray(image).save(folder / f"color_{n}.png")
    return depth, image, K


def test_npy_depth_loads_identical_to_its_source(tmp_path):
    depth, image, K = _rs_to_npy(tmp_path)
    spec = CaptureSpec(format="npy", K=tuple(K.ravel()))
    files = {"color": (tmp_path / "color_0.png").read_bytes(),
             "depth": (tmp_path / "depth_0.npy").read_bytes()}
    f = load_frame(files, frame_id="npy", spec=spec, rng=np.random.default_rng(0))
    assert depth.dtype == np.float32 and np.isnan(depth).any()
    np.testing.assert_array_equal(f.depth, depth)  # NaN where the source is NaN
    np.testing.assert_array_equal(f.color, image)
    np.testing.assert_array_equal(f.K, K)
    assert f.info == {"pose_source": "support"}
    g = load_npy_frame(files["color"], files["depth"], frame_id="npy", spec=spec,
                       rng=np.random.default_rng(0))
    np.testing.assert_array_equal(g.depth, f.depth)
    np.testing.assert_array_equal(g.cam_to_base, f.cam_to_base)
    # invalid = NaN or <= 0; an (H, W, 1) array is accepted
    d2 = depth.copy()
    d2[:5] = 0.0
    d2[5:10] = -1.0
    buf = io.BytesIO()
    np.save(buf, d2[..., None])
    h = load_frame({**files, "depth": buf.getvalue()}, frame_id="z", spec=spec)
    assert np.isnan(h.depth[:10]).all()
    np.testing.assert_array_equal(h.depth[10:], depth[10:])


def test_npy_broken_inputs_are_refused():
    spec = CaptureSpec(format="npy", K=_K9)
    d = io.BytesIO()
    np.save(d, np.full((20, 30), 0.5, np.float32))
    color = _png(_GOOD_COLOR)
    with pytest.raises(BadInput, match="no intrinsics"):
        load_npy_frame(color, d.getvalue(), frame_id="k", spec=CaptureSpec(format="npy"))
    with pytest.raises(BadInput, match="format: npz"):
        load_npy_frame(color, _npz(depth=np.ones((20, 30))), frame_id="z", spec=spec)
    with pytest.raises(BadInput, match="truncated"):
        load_npy_frame(color, d.getvalue()[:200], frame_id="t", spec=spec)
    o = io.BytesIO()
    np.save(o, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(BadInput, match="pickle"):
        load_npy_frame(color, o.getvalue(), frame_id="o", spec=spec)
    with pytest.raises(BadInput, match="not an .npy"):
        load_npy_frame(color, b"garbage" * 10, frame_id="g", spec=spec)
    with pytest.raises(BadInput, match="missing: depth"):
        load_frame({"color": color}, frame_id="m", spec=spec)


def _blob_png(a) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(a).save(buf, format="PNG")
    return buf.getvalue()


def test_segmask_instances_binary_components_and_values():
    a = np.zeros((40, 50), np.uint8)
    a[2:10, 30:45] = 255  # first in raster order → instance 1
    a[20:35, 5:15] = 255
    m = segmask_instances(_blob_png(a), (40, 50))
    assert m.dtype == np.int16 and sorted(np.unique(m)) == [0, 1, 2]
    assert (m[2:10, 30:45] == 1).all() and (m[20:35, 5:15] == 2).all() and (m[a == 0] == 0).all()
    # 8-connected: touching at a corner is one instance
    b = np.zeros((10, 10), np.uint8)
    b[1:4, 1:4] = 1
    b[4:7, 4:7] = 1
    assert segmask_instances(_blob_png(b), (10, 10)).max() == 1
    # distinct values are instances, numbered by value even where a value is in two pieces
    c = np.zeros((40, 50), np.uint8)
    c[0:5, 0:5] = 7
    c[30:35, 40:45] = 7
    c[10:20, 10:20] = 3
    mc = segmask_instances(_blob_png(c), (40, 50))
    assert sorted(np.unique(mc)) == [0, 1, 2]
    assert (mc[10:20, 10:20] == 1).all() and (mc[0:5, 0:5] == 2).all() and (mc[30:35, 40:45] == 2).all()
    # 16-bit label images work; other sizes and JPEGs are refused
    assert segmask_instances(_blob_png(c.astype(np.uint16) * 1000), (40, 50)).max() == 2
    with pytest.raises(BadInput, match="50x40 but depth is 60x40"):
        segmask_instances(_blob_png(c), (40, 60))
    jpg = io.BytesIO()
    Image.fromarray(c).save(jpg, format="JPEG")
    with pytest.raises(BadInput, match="JPEG"):
        segmask_instances(jpg.getvalue(), (40, 50))


def test_segmask_of_a_real_frame_through_load_frame(tmp_path):
    depth, image, K = _rs_to_npy(tmp_path)
    seg = np.zeros(depth.shape, np.uint8)
    seg[100:180, 200:300] = 255
    seg[300:400, 400:500] = 255
    files = {"color": (tmp_path / "color_0.png").read_bytes(),
             "depth": (tmp_path / "depth_0.npy").read_bytes(), "masks": _blob_png(seg)}
    spec = CaptureSpec(format="npy", K=tuple(K.ravel()), masks="segmask",
                       cam_to_base=tuple(np.eye(4).ravel()))
    f = load_frame(files, frame_id="s", spec=spec)
    assert f.masks.dtype == np.int16 and f.masks.max() == 2
    assert f.info == {"masks_source": "segmask", "pose_source": "declared"}
    np.testing.assert_array_equal(f.masks > 0, seg > 0)
    vals = seg.copy()
    vals[100:180, 200:300] = 7
    vals[300:400, 400:500] = 3
    g = load_frame({**files, "masks": _blob_png(vals)}, frame_id="s", spec=spec)
    assert (g.masks[300:400, 400:500] == 1).all() and (g.masks[100:180, 200:300] == 2).all()
    del files["masks"]
    with pytest.raises(BadInput, match="declares masks"):
        load_frame(files, frame_id="s", spec=spec)
