"""Real RGB-D captures (METHODS B1): file bytes → :class:`~graspforge.stages.scene.rgbd.Frame`.

Pure functions: the runner reads the files and hands over their bytes with a
:class:`CaptureSpec` built from the catalog (the catalog, or a camera JSON the caller parses with
:func:`parse_camera_json`, declares the depth convention and the intrinsics). Nothing is guessed:
a PNG frame without a declared depth scale is refused, and so is a frame whose metric scale is
implausible. :func:`load_frame` is the single entry point (files by role → Frame); the
per-format loaders below it stay usable on their own.

Formats
-------
- ``npz``: keys ``depth`` (float metres, or integers with a declared ``depth_units_per_meter``),
  the colour under ``image`` (or ``color`` / ``rgb``), RGB uint8 (H, W, 3), and ``K`` (3, 3)
  unless the spec gives K. Loaded with ``allow_pickle=False``. File role ``"npz"``.
- ``png``: a colour image (PNG or JPEG, 8-bit; grey, palette and RGBA are converted to RGB) and a
  16-bit PNG depth image read losslessly as uint16, metres = value / ``depth_units_per_meter``.
  File roles ``"color"``, ``"depth"``.
- ``npy`` (the bin-picking convention, e.g. ``depth_0.npy`` + ``color_0.png``): a single ``.npy``
  array of float depth in metres (H, W) or (H, W, 1), invalid = NaN or ≤ 0 (integer arrays need
  ``depth_units_per_meter``), loaded with ``allow_pickle=False``, and a colour image as for
  ``png``. The spec must give K. File roles ``"color"``, ``"depth"``.

Invalid depth: with ``invalid="zero"`` raw zeros are invalid, with ``invalid="nan"`` non-finite
values are; in every case a depth that is not finite or not > 0 after conversion is invalid (no
surface is at 0 m). Invalid pixels are NaN in ``Frame.depth``.

Colour and depth of different sizes: the depth image defines the frame's grid, and ``K`` are
the intrinsics *of the depth image*. A colour image of another size whose aspect ratio is
within 1 % of the depth's is taken to cover the same field of view (a registered pair saved at
another resolution) and is resampled onto the depth grid: box (area) averaging when shrinking,
bilinear when enlarging; ``info["color_resampled"]`` records it, e.g. ``"1280x960->640x480"``.
Other aspect ratios are refused (a crop or an unregistered pair cannot be aligned by scaling).

Workspace (``spec.workspace``, optional): the pixels candidates may be centred on, set as
``Frame.workspace`` bool (H, W) with ``info["workspace_source"]``:

- ``("mask",)``: a per-frame image (file role ``"workspace_mask"``, e.g. GraspNet's
  ``workspace_mask.png``), non-zero = inside, lossless, the depth's size;
- ``("polygon", ((u, v), ...))``: ≥ 3 vertices in pixels; pixel ``(u, v)`` has its centre at the
  integer coordinates ``(u, v)`` (column, row) and is inside by the even-odd rule
  (:func:`polygon_mask`);
- ``("box_px", (u0, v0, u1, v1))``: an inclusive pixel box, clipped to the image;
- ``("box", ((x0, x1), (y0, y1), (z0, z1)))``: metres in the robot base frame; needs
  ``cam_to_base``; a pixel is inside when its valid depth point, mapped to the base frame, lies
  in the closed box (invalid depth: outside).

A workspace that selects no pixel is refused. Without one ``Frame.workspace`` stays None (the
support stage computes the automatic one).

Object masks (file role ``"masks"``, ``spec.masks = "segmask"``): a per-frame lossless image,
non-zero = object, the depth's size. Several distinct non-zero values: one instance per value,
numbered 1..k in increasing value order; a single non-zero value (a binary mask): one instance
per 8-connected component, numbered in raster order of their first pixel. ``Frame.masks`` int16
(H, W), ``info["masks_source"] = "segmask"``; without the file ``masks`` is None.

Pose: ``cam_to_base`` from the spec (``info["pose_source"] = "declared"``), else
:func:`estimate_table_frame` (dominant plane; ``"support"``).
Real frames have ``objects=[]`` and ``layout=None``.
"""
from __future__ import annotations

import dataclasses
import io
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from graspforge.stages.common.errors import BadInput
from graspforge.stages.scene.rgbd import Frame

__all__ = [
    "CaptureSpec",
    "FILE_ROLES",
    "WORKSPACE_KINDS",
    "load_frame",
    "load_npz_frame",
    "load_png_frame",
    "load_npy_frame",
    "parse_camera_json",
    "polygon_mask",
    "box_px_mask",
    "metric_box_mask",
    "mask_image",
    "segmask_instances",
    "fit_plane",
    "estimate_table_frame",
    "intrinsics",
]

_FORMATS = ("npz", "png", "npy")
_INVALID = ("nan", "zero")
_COLOR_KEYS = ("image", "color", "rgb")
#: the workspace kinds a spec (and the catalog's ``workspace:`` key) may declare
WORKSPACE_KINDS = ("mask", "polygon", "box_px", "box")
#: file roles per format: (required, optional)
FILE_ROLES = {"npz": (("npz",), ("workspace_mask", "masks")),
              "png": (("color", "depth"), ("workspace_mask", "masks")),
              "npy": (("color", "depth"), ("workspace_mask", "masks"))}
#: aspect ratios of colour and depth may differ by this fraction for the colour to be resampled
ASPECT_TOLERANCE = 0.01


@dataclass(frozen=True)
class CaptureSpec:
    """How to read the frames of one capture source.

    Attributes
    ----------
    format : str
        ``"npz"``, ``"png"`` or ``"npy"``.
    depth_units_per_meter : float or None
        Raw depth units per metre (TUM 5000, ICL-NUIM/Redwood 1000). Required for ``png``; for
        ``npz`` and ``npy`` None means the file's depth is float metres (catalog
        ``depth_units: "m"``).
    invalid : str
        ``"nan"`` or ``"zero"``: the raw value that marks invalid depth.
    K : tuple or None
        Intrinsics of the *depth* image: 9 numbers row-major, a 3×3 nested tuple, or
        ``(fx, fy, cx, cy)``. Required for ``png`` and ``npy``; for ``npz`` None → the file's
        ``K``.
    cam_to_base : tuple or None
        16 numbers row-major (or 4×4 nested), camera → base; None → :func:`estimate_table_frame`.
    plausible_median_m : (float, float)
        Accepted range of the median valid depth, m; outside it the declared scale is wrong.
    workspace : tuple or None
        ``("mask",)``, ``("polygon", ((u, v), ...))``, ``("box_px", (u0, v0, u1, v1))`` or
        ``("box", ((x0, x1), (y0, y1), (z0, z1)))`` (see the module docstring); None: no
        declared workspace.
    masks : str or None
        ``"segmask"`` when each frame comes with an object mask file (role ``"masks"``).
    """

    format: str
    depth_units_per_meter: float | None = None
    invalid: str = "nan"
    K: tuple | None = None
    cam_to_base: tuple | None = None
    plausible_median_m: tuple[float, float] = (0.1, 20.0)
    workspace: tuple | None = None
    masks: str | None = None

    def __post_init__(self) -> None:
        if self.format not in _FORMATS:
            raise ValueError(f"format must be one of {_FORMATS}, got {self.format!r}")
        if self.invalid not in _INVALID:
            raise ValueError(f"invalid must be one of {_INVALID}, got {self.invalid!r}")
        # YAML lists → tuples (hashable, frozen)
        for k in ("K", "cam_to_base", "plausible_median_m", "workspace"):
            v = getattr(self, k)
            if v is not None:
                object.__setattr__(self, k, _to_tuple(v))
        ws = self.workspace
        if ws is not None and (len(ws) == 0 or ws[0] not in WORKSPACE_KINDS
                               or len(ws) != (1 if ws[0] == "mask" else 2)):
            raise ValueError(f"workspace must be ('mask',) or (kind, geometry) with kind one of "
                             f"{WORKSPACE_KINDS}, got {ws!r}")
        if self.masks not in (None, "segmask"):
            raise ValueError(f"masks must be None or 'segmask', got {self.masks!r}")


def _to_tuple(v):
    if isinstance(v, np.ndarray):
        v = v.tolist()
    if isinstance(v, (list, tuple)):
        return tuple(_to_tuple(x) for x in v)
    return v


# --------------------------------------------------------------------------- intrinsics


def intrinsics(value, shape: tuple[int, int] | None = None) -> np.ndarray:
    """A validated pinhole K, float64 (3, 3).

    Parameters
    ----------
    value : array_like
        3×3, 9 numbers row-major, or ``(fx, fy, cx, cy)``.
    shape : (H, W) or None
        If given, the principal point must lie inside the image.

    Raises
    ------
    BadInput
        Wrong size, non-finite, non-positive focal lengths, last row not ``(0, 0, 1)``, a
        non-zero ``K[1, 0]``, or a principal point outside the image.
    """
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise BadInput(f"K malformed: not numbers ({value!r})") from None
    if a.size == 4:
        fx, fy, cx, cy = a.reshape(-1)
        a = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    elif a.size == 9:
        a = a.reshape(3, 3)
    else:
        raise BadInput(f"K malformed: expected 3x3, 9 or 4 numbers (fx, fy, cx, cy), got shape "
                       f"{a.shape}")
    if not np.isfinite(a).all():
        raise BadInput("K malformed: NaN or infinite entries")
    if not (a[0, 0] > 0 and a[1, 1] > 0):
        raise BadInput(f"K malformed: focal lengths must be > 0, got fx={a[0, 0]}, fy={a[1, 1]}")
    if not np.allclose(a[2], [0.0, 0.0, 1.0]) or a[1, 0] != 0:
        raise BadInput(f"K malformed: not a pinhole matrix (last row {a[2].tolist()}, "
                       f"K[1,0]={a[1, 0]})")
    if shape is not None:
        h, w = shape
        if not (0 <= a[0, 2] <= w and 0 <= a[1, 2] <= h):
            raise BadInput(f"K malformed: principal point ({a[0, 2]:.1f}, {a[1, 2]:.1f}) outside "
                           f"the {w}x{h} image (intrinsics of another resolution?)")
    return a


def parse_camera_json(mapping: Mapping) -> tuple[np.ndarray, float | None]:
    """Intrinsics and depth scale from a parsed camera JSON.

    Accepted forms (first match wins): ``fx, fy, cx, cy`` keys (the data folders'
    ``CAMERA.json``); ``K`` (3×3 or 9 numbers row-major); Open3D's ``intrinsic_matrix`` (9
    numbers, **column-major**). Depth scale keys: ``depth_png_units_per_meter``,
    ``depth_units_per_meter``, or ``depth_scale`` (Open3D's units per metre).

    Returns
    -------
    K : float64 (3, 3)
    depth_units_per_meter : float or None
        None when the JSON does not say (e.g. float-metre npz sources).

    Raises
    ------
    BadInput
        No recognised intrinsics, malformed K, or a non-positive depth scale.
    """
    if not isinstance(mapping, Mapping):
        raise BadInput(f"camera JSON must be an object, got {type(mapping).__name__}")
    if all(k in mapping for k in ("fx", "fy", "cx", "cy")):
        K = intrinsics([mapping["fx"], mapping["fy"], mapping["cx"], mapping["cy"]])
    elif "K" in mapping:
        K = intrinsics(mapping["K"])
    elif "intrinsic_matrix" in mapping:
        try:
            m = np.asarray(mapping["intrinsic_matrix"], dtype=np.float64).reshape(3, 3).T
        except (TypeError, ValueError):
            raise BadInput("K malformed: intrinsic_matrix must hold 9 numbers") from None
        K = intrinsics(m)
    else:
        raise BadInput("camera JSON has no intrinsics: expected fx, fy, cx, cy, or K, or "
                       f"intrinsic_matrix (keys found: {sorted(mapping)})")
    units = None
    for key in ("depth_png_units_per_meter", "depth_units_per_meter", "depth_scale"):
        if key in mapping:
            try:
                units = float(mapping[key])
            except (TypeError, ValueError):
                raise BadInput(f"{key} must be a number, got {mapping[key]!r}") from None
            if not (np.isfinite(units) and units > 0):
                raise BadInput(f"{key} must be > 0, got {units}")
            break
    if "width" in mapping and "height" in mapping:
        intrinsics(K, (float(mapping["height"]), float(mapping["width"])))
    return K, units


# --------------------------------------------------------------------------- loaders


def _metric_depth(raw: np.ndarray, spec: CaptureSpec, units: float | None) -> np.ndarray:
    """Raw depth → float32 metres with NaN invalid; checks validity and metric scale."""
    if raw.ndim != 2:
        raise BadInput(f"depth must be a 2-D image, got shape {raw.shape}")
    if raw.dtype.kind == "f":
        z = raw.astype(np.float64)
    elif raw.dtype.kind in "ui":
        if units is None:
            raise BadInput(f"integer depth ({raw.dtype}) without a declared scale: set "
                           "depth_units_per_meter (e.g. 1000 for mm, 5000 for TUM)")
        z = raw.astype(np.float64)
    else:
        raise BadInput(f"depth has dtype {raw.dtype}: expected float metres or integer units")
    if spec.invalid == "zero":
        z[raw == 0] = np.nan
    if units is not None:
        z /= float(units)
    with np.errstate(invalid="ignore"):
        z[~(np.isfinite(z) & (z > 0))] = np.nan
    valid = np.isfinite(z)
    if not valid.any():
        raise BadInput("no valid depth: every pixel is invalid (wrong invalid convention, or an "
                       "empty depth image)")
    med = float(np.median(z[valid]))
    lo, hi = spec.plausible_median_m
    if not lo <= med <= hi:
        declared = "metres" if units is None else f"{units:g} units per metre"
        raise BadInput(f"implausible metric scale: median valid depth {med:.4g} m outside "
                       f"[{lo:g}, {hi:g}] m with depth read as {declared}: check "
                       "depth_units_per_meter")
    return z.astype(np.float32)


def _color_array(c: np.ndarray, shape: tuple[int, int]) -> tuple[np.ndarray, str | None]:
    """Checked colour on the depth grid, and the resampling record (None when not resampled).

    Parameters
    ----------
    c : uint8 (Hc, Wc, 3)
        RGB.
    shape : (H, W)
        The depth image's size.

    Returns
    -------
    color : uint8 (H, W, 3)
        ``c`` itself when the sizes agree; else ``c`` resampled (box averaging when shrinking,
        bilinear when enlarging) after checking the aspect ratios agree within 1 %.
    record : str or None
        ``"WcxHc->WxH"``, e.g. ``"1280x960->640x480"``.

    Raises
    ------
    BadInput
        Not uint8, not H x W x 3, or sizes that differ with aspect ratios that differ.
    """
    if c.dtype != np.uint8:
        raise BadInput(f"colour must be uint8 RGB, got dtype {c.dtype}")
    if c.ndim != 3 or c.shape[2] != 3:
        raise BadInput(f"colour must be H x W x 3 (RGB), got shape {c.shape}")
    (hc, wc), (hd, wd) = c.shape[:2], tuple(shape)
    if (hc, wc) == (hd, wd):
        return np.ascontiguousarray(c), None
    if min(hc, wc) == 0:
        raise BadInput(f"colour image is empty ({wc}x{hc})")
    ac, ad = wc / hc, wd / hd
    if abs(ac / ad - 1.0) > ASPECT_TOLERANCE:
        raise BadInput(f"colour is {wc}x{hc} but depth is {wd}x{hd}: sizes differ and the aspect "
                       f"ratios differ ({ac:.4g} vs {ad:.4g}, more than 1 %), so the colour cannot "
                       "be resampled onto the depth grid (unregistered or mismatched pair? crop "
                       "or register the colour to the depth's field of view)")
    from PIL import Image

    method = Image.Resampling.BOX if (wc >= wd and hc >= hd) else Image.Resampling.BILINEAR
    out = np.asarray(Image.fromarray(np.ascontiguousarray(c), "RGB").resize((wd, hd), method))
    return np.ascontiguousarray(out, dtype=np.uint8), f"{wc}x{hc}->{wd}x{hd}"


def _info(spec: CaptureSpec, resampled: str | None) -> dict:
    info = {"pose_source": "support" if spec.cam_to_base is None else "declared"}
    if resampled is not None:
        info["color_resampled"] = resampled
    return info


def _pose(spec: CaptureSpec, depth: np.ndarray, K: np.ndarray, rng, estimate: bool = True
          ) -> np.ndarray:
    if spec.cam_to_base is None:
        if not estimate:  # the caller finds the support surface (frame_with_support) itself
            return np.eye(4)
        return estimate_table_frame(depth, K, np.random.default_rng(0) if rng is None else rng)
    try:
        T = np.asarray(spec.cam_to_base, dtype=np.float64).reshape(4, 4)
    except (TypeError, ValueError):
        raise BadInput("cam_to_base malformed: expected 16 numbers (4x4 row-major)") from None
    R = T[:3, :3]
    if (not np.isfinite(T).all() or not np.allclose(T[3], [0, 0, 0, 1])
            or not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0):
        raise BadInput("cam_to_base malformed: not a rigid transform (rotation must be "
                       "orthonormal with det +1, last row 0 0 0 1)")
    return T


def load_npz_frame(data: bytes, *, frame_id: str, spec: CaptureSpec,
                   rng: np.random.Generator | None = None, estimate_pose: bool = True):
    """One frame from an ``.npz`` file's bytes.

    Parameters
    ----------
    data : bytes
        The file content.
    frame_id : str
    spec : CaptureSpec
        ``format="npz"``.
    rng : numpy.random.Generator or None
        For :func:`estimate_table_frame` when ``spec.cam_to_base`` is None (None → a fixed
        seed-0 generator, so the result is still deterministic).
    estimate_pose : bool
        False: leave an undeclared pose as the identity (``info["pose_source"] = "support"``)
        for :func:`graspforge.stages.scene.support.frame_with_support` to set from the support
        surface (what the pipeline does: one plane search per frame, not two).

    Returns
    -------
    Frame
        ``color`` uint8 (H, W, 3) (resampled to the depth's size if needed, see the module
        docstring), ``depth`` float32 (H, W) m NaN invalid, ``K`` float64 (3, 3) of the depth
        image, ``cam_to_base`` float64 (4, 4), ``masks`` None, ``workspace`` None, ``info``
        with ``pose_source`` (and ``color_resampled``).

    Raises
    ------
    BadInput
        Unreadable or truncated file, a key needing pickle, missing ``depth`` / colour / ``K``,
        wrong dtype or shape, colour and depth aspect ratios that differ, no valid depth,
        implausible scale, malformed K.
    """
    if not data:
        raise BadInput("empty npz file (0 bytes)")
    if not data.startswith(b"PK"):
        kind = "a single .npy array" if data.startswith(b"\x93NUMPY") else "not a zip archive"
        raise BadInput(f"unreadable npz: {kind} (an .npz is a zip of .npy arrays; wrong file or "
                       "corrupted bytes?)")
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            files = list(z.files)
            if "depth" not in files:
                raise BadInput(f"npz has no 'depth' array (keys: {files})")
            ckey = next((k for k in _COLOR_KEYS if k in files), None)
            if ckey is None:
                raise BadInput(f"npz has no colour array: expected one of {_COLOR_KEYS} "
                               f"(keys: {files})")
            raw = z["depth"]
            color = z[ckey]
            Kf = z["K"] if "K" in files else None
    except BadInput:
        raise
    except ValueError as exc:  # object arrays need pickle
        raise BadInput(f"cannot read the npz without pickle: {exc}") from None
    except (OSError, EOFError, zipfile.BadZipFile, KeyError) as exc:
        raise BadInput(f"unreadable or truncated npz: {type(exc).__name__}: {exc}") from None
    if spec.format != "npz":
        raise BadInput(f"load_npz_frame needs a spec with format 'npz', got {spec.format!r}")
    depth = _metric_depth(np.asarray(raw), spec, spec.depth_units_per_meter)
    color, resampled = _color_array(np.asarray(color), depth.shape)
    if spec.K is not None:
        K = intrinsics(spec.K, depth.shape)
    elif Kf is not None:
        K = intrinsics(Kf, depth.shape)
    else:
        raise BadInput("no intrinsics: the npz has no 'K' and the spec gives none")
    return Frame(frame_id=frame_id, color=color, depth=depth, K=K,
                 cam_to_base=_pose(spec, depth, K, rng, estimate_pose), info=_info(spec, resampled))


def _open_image(data: bytes, what: str):
    from PIL import Image, UnidentifiedImageError

    if not data:
        raise BadInput(f"{what} is empty (0 bytes)")
    try:
        im = Image.open(io.BytesIO(data))
        im.load()  # decode now: truncated files fail here
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as exc:
        raise BadInput(f"cannot decode the {what} (unreadable or truncated file): "
                       f"{type(exc).__name__}: {exc}") from None
    return im


def load_png_frame(color: bytes, depth: bytes, *, frame_id: str, spec: CaptureSpec,
                   rng: np.random.Generator | None = None, estimate_pose: bool = True):
    """One frame from a colour image and a 16-bit PNG depth image.

    Parameters
    ----------
    color : bytes
        PNG or JPEG, 8 bits per channel (RGB; grey, palette and RGBA are converted to RGB).
    depth : bytes
        16-bit (or 32-bit integer) single-channel PNG, read losslessly.
    frame_id : str
    spec : CaptureSpec
        ``format="png"`` with ``depth_units_per_meter`` and ``K``.
    rng : numpy.random.Generator or None
        As in :func:`load_npz_frame`.

    Returns
    -------
    Frame
        As :func:`load_npz_frame`.

    Raises
    ------
    BadInput
        Undeclared depth scale or intrinsics, undecodable or truncated images, an 8-bit or
        colour depth image, a 16-bit colour image, aspect ratios that differ, no valid depth,
        implausible scale, malformed K.
    """
    if spec.depth_units_per_meter is None:
        raise BadInput("depth convention not declared: a PNG depth source needs "
                       "depth_units_per_meter (e.g. 5000 for TUM, 1000 for ICL-NUIM/Redwood)")
    units = float(spec.depth_units_per_meter)
    if not (np.isfinite(units) and units > 0):
        raise BadInput(f"depth_units_per_meter must be > 0, got {spec.depth_units_per_meter!r}")
    if spec.K is None:
        raise BadInput("no intrinsics: a PNG source needs K (from the catalog or its camera "
                       "JSON via parse_camera_json)")
    dim = _open_image(depth, "depth image")
    if dim.mode in ("I;16", "I;16B", "I;16L", "I;16N", "I"):
        raw = np.array(dim)
        if raw.dtype.kind == "i":
            if raw.min() < 0 or raw.max() > 65535:
                raise BadInput("depth PNG holds values outside 0..65535")
            raw = raw.astype(np.uint16)
        raw = raw.astype(np.uint16, copy=False)
    else:
        raise BadInput(f"depth PNG has mode {dim.mode!r}: expected a 16-bit single-channel "
                       "image (8-bit or colour depth is a visualisation, not metric depth)")
    rgb = _decode_color(color)
    spec_eff = spec if spec.invalid == "zero" else dataclasses.replace(
        spec, depth_units_per_meter=units, invalid="zero")
    z = _metric_depth(raw, spec_eff, units)
    c, resampled = _color_array(rgb, z.shape)
    K = intrinsics(spec.K, z.shape)
    return Frame(frame_id=frame_id, color=c, depth=z, K=K, cam_to_base=_pose(spec, z, K, rng, estimate_pose),
                 info=_info(spec, resampled))


def _decode_color(data: bytes) -> np.ndarray:
    """A colour image's bytes → uint8 (H, W, 3) RGB (grey, palette, RGBA converted)."""
    cim = _open_image(data, "colour image")
    if cim.mode in ("I;16", "I;16B", "I;16L", "I;16N", "I", "F"):
        raise BadInput(f"colour image has mode {cim.mode!r} (16/32-bit single channel): is it "
                       "the depth image? colour and depth swapped?")
    if cim.mode != "RGB":
        cim = cim.convert("RGB")
    return np.asarray(cim)


def load_npy_frame(color: bytes, depth: bytes, *, frame_id: str, spec: CaptureSpec,
                   rng: np.random.Generator | None = None, estimate_pose: bool = True):
    """One frame from a colour image and a ``.npy`` depth array (the bin-picking convention).

    Parameters
    ----------
    color : bytes
        PNG or JPEG, 8 bits per channel (as in :func:`load_png_frame`).
    depth : bytes
        A single ``.npy`` array, float32/float64 (H, W) or (H, W, 1), camera z in metres,
        invalid = NaN or ≤ 0; an integer array needs ``spec.depth_units_per_meter``. Read with
        ``allow_pickle=False``.
    frame_id : str
    spec : CaptureSpec
        ``format="npy"`` with ``K`` (the depth image's intrinsics).
    rng : numpy.random.Generator or None
        As in :func:`load_npz_frame`.

    Returns
    -------
    Frame
        As :func:`load_npz_frame`.

    Raises
    ------
    BadInput
        No intrinsics, an empty, truncated or pickled ``.npy`` (or an ``.npz`` given as one),
        depth that is not 2-D numbers, an undecodable colour image, aspect ratios that differ,
        no valid depth, implausible scale, malformed K.
    """
    if spec.format != "npy":
        raise BadInput(f"load_npy_frame needs a spec with format 'npy', got {spec.format!r}")
    if spec.K is None:
        raise BadInput("no intrinsics: an npy depth source needs K (catalog camera: or "
                       "intrinsics: {fx, fy, cx, cy})")
    if not depth:
        raise BadInput("empty npy depth file (0 bytes)")
    if depth.startswith(b"PK"):
        raise BadInput("the depth file is an .npz archive, not a single .npy array: use "
                       "format: npz for it")
    if not depth.startswith(b"\x93NUMPY"):
        raise BadInput("unreadable npy depth: not an .npy file (no \\x93NUMPY header; wrong file "
                       "or corrupted bytes?)")
    try:
        raw = np.load(io.BytesIO(depth), allow_pickle=False)
    except ValueError as exc:  # object arrays need pickle; truncated data
        msg = str(exc)
        if "pickle" in msg.lower():
            raise BadInput(f"cannot read the npy depth without pickle: {msg}") from None
        raise BadInput(f"unreadable or truncated npy depth: {msg}") from None
    except (OSError, EOFError) as exc:
        raise BadInput(f"unreadable or truncated npy depth: {type(exc).__name__}: {exc}") from None
    raw = np.asarray(raw)
    if raw.ndim == 3 and raw.shape[2] == 1:
        raw = raw[:, :, 0]
    z = _metric_depth(raw, spec, spec.depth_units_per_meter)
    c, resampled = _color_array(_decode_color(color), z.shape)
    K = intrinsics(spec.K, z.shape)
    return Frame(frame_id=frame_id, color=c, depth=z, K=K, cam_to_base=_pose(spec, z, K, rng, estimate_pose),
                 info=_info(spec, resampled))


# --------------------------------------------------------------------------- workspace and masks


def _lossless_image(data: bytes, what: str):
    im = _open_image(data, what)
    if im.format == "JPEG":
        raise BadInput(f"{what} is a JPEG: its compression noise changes the mask's values; save "
                       "it losslessly (PNG)")
    return im


def _check_size(a: np.ndarray, shape: tuple[int, int], what: str) -> None:
    if a.shape[:2] != tuple(shape):
        raise BadInput(f"{what} is {a.shape[1]}x{a.shape[0]} but depth is {shape[1]}x{shape[0]}: "
                       "it must have the depth image's size (save it on the depth grid)")


def _label_image(data: bytes, shape: tuple[int, int], what: str) -> np.ndarray:
    """A lossless mask image → int64 (H, W) values; RGB(A) colours become 24-bit values."""
    im = _lossless_image(data, what)
    if im.mode == "1":
        a = np.asarray(im, dtype=bool).astype(np.int64)
    elif im.mode in ("L", "P", "I", "I;16", "I;16B", "I;16L", "I;16N"):
        a = np.asarray(im).astype(np.int64)  # palette images: the indices are the labels
    elif im.mode in ("LA", "PA"):
        a = np.asarray(im)[..., 0].astype(np.int64)
    elif im.mode in ("RGB", "RGBA", "RGBX"):
        c = np.asarray(im)[..., :3].astype(np.int64)
        a = (c[..., 0] << 16) | (c[..., 1] << 8) | c[..., 2]
    else:
        raise BadInput(f"{what} has mode {im.mode!r}: expected a grey, palette, 16-bit or RGB "
                       "integer image (non-zero = inside)")
    _check_size(a, shape, what)
    return a


def mask_image(data: bytes, shape: tuple[int, int], what: str = "workspace mask") -> np.ndarray:
    """A per-frame mask image's bytes → bool (H, W), non-zero = inside.

    Parameters
    ----------
    data : bytes
        A lossless image (PNG, 1-bit, 8-bit, 16-bit, palette or RGB; any channel non-zero
        counts), of the depth image's size.
    shape : (H, W)
    what : str
        Named in error messages.

    Raises
    ------
    BadInput
        Undecodable, a JPEG, an unsupported mode, or another size than ``shape``.
    """
    return _label_image(data, shape, what) != 0


def polygon_mask(vertices, shape: tuple[int, int]) -> np.ndarray:
    """The pixels inside a polygon, bool (H, W).

    Pixel ``(u, v)`` (column ``u``, row ``v``) has its centre at the coordinates ``(u, v)``; it
    is inside by the even-odd rule: a ray from its centre toward +u crosses the boundary an odd
    number of times. A centre exactly on an edge follows the half-open rule (inside on edges
    that face −u and −v, outside on those facing +u and +v), so a rectangle with integer corners
    ``[u0, u1] x [v0, v1]`` covers ``(u1 − u0)(v1 − v0)`` pixels and the pixel box
    ``u0..u1, v0..v1`` (inclusive) is the rectangle with corners ``u0 − ½ … u1 + ½``.

    Parameters
    ----------
    vertices : array_like (N, 2)
        ``(u, v)`` in pixels, N ≥ 3, any orientation, may leave the image (it is clipped).
    shape : (H, W)

    Raises
    ------
    BadInput
        Fewer than 3 vertices, or non-finite coordinates.
    """
    try:
        P = np.asarray(vertices, dtype=np.float64)
    except (TypeError, ValueError):
        raise BadInput(f"workspace polygon malformed: not numbers ({vertices!r})") from None
    if P.ndim != 2 or P.shape[1] != 2 or len(P) < 3:
        raise BadInput(f"workspace polygon needs at least 3 [u, v] vertices, got shape {P.shape}")
    if not np.isfinite(P).all():
        raise BadInput("workspace polygon has NaN or infinite vertices")
    h, w = shape
    rows = np.arange(h, dtype=np.float64)
    # scanline even-odd: counts[v, u] = crossings with x > u on row v, as a difference array
    counts = np.zeros((h, w + 1), dtype=np.int32)
    for (ui, vi), (uj, vj) in zip(P, np.roll(P, -1, axis=0)):
        hit = (vi > rows) != (vj > rows)
        if not hit.any():
            continue
        vv = rows[hit]
        xc = ui + (vv - vi) * (uj - ui) / (vj - vi)
        k = np.clip(np.ceil(xc), 0, w).astype(np.int64)  # u < xc  ⇔  u < ceil(xc)
        r = np.flatnonzero(hit)
        counts[r, 0] += 1
        counts[r, k] -= 1
    return (np.cumsum(counts[:, :w], axis=1) & 1).astype(bool)


def box_px_mask(box, shape: tuple[int, int]) -> np.ndarray:
    """The pixels of an inclusive pixel box, bool (H, W).

    Parameters
    ----------
    box : (u0, v0, u1, v1)
        Integer pixel indices, ``u0 < u1``, ``v0 < v1``, inclusive; clipped to the image.
    shape : (H, W)

    Raises
    ------
    BadInput
        Not 4 integers, or ``u0 >= u1`` / ``v0 >= v1``.
    """
    try:
        b = [float(x) for x in np.asarray(box, dtype=np.float64).reshape(-1)]
    except (TypeError, ValueError):
        b = []
    if len(b) != 4 or not all(np.isfinite(x) and x == int(x) for x in b):
        raise BadInput(f"workspace box_px must be 4 integers [u0, v0, u1, v1], got {box!r}")
    u0, v0, u1, v1 = (int(x) for x in b)
    if not (u0 < u1 and v0 < v1):
        raise BadInput(f"workspace box_px [u0, v0, u1, v1] needs u0 < u1 and v0 < v1, got {box!r}")
    h, w = shape
    out = np.zeros((h, w), dtype=bool)
    out[max(v0, 0):max(min(v1, h - 1) + 1, 0), max(u0, 0):max(min(u1, w - 1) + 1, 0)] = True
    return out


def metric_box_mask(box, depth: np.ndarray, K: np.ndarray, cam_to_base: np.ndarray) -> np.ndarray:
    """The pixels whose depth point lies in a box of the robot base frame, bool (H, W).

    Parameters
    ----------
    box : ((x0, x1), (y0, y1), (z0, z1))
        Closed intervals in metres, base frame, ``lo < hi``.
    depth : float (H, W)
        Camera z, m, NaN invalid (invalid pixels are outside).
    K : float64 (3, 3)
        The depth image's intrinsics.
    cam_to_base : float64 (4, 4)
        ``p_base = R p_cam + t``.

    Raises
    ------
    BadInput
        Not 3 pairs of finite numbers with ``lo < hi``.
    """
    try:
        b = np.asarray(box, dtype=np.float64)
    except (TypeError, ValueError):
        b = np.zeros(0)
    if b.shape != (3, 2) or not np.isfinite(b).all() or not (b[:, 0] < b[:, 1]).all():
        raise BadInput("workspace box must be {x: [lo, hi], y: [lo, hi], z: [lo, hi]} in metres "
                       f"with lo < hi, got {box!r}")
    from graspforge.stages.scene.render import backproject

    pts = backproject(depth, K)  # (H, W, 3), NaN where invalid
    T = np.asarray(cam_to_base, dtype=np.float64)
    pb = pts @ T[:3, :3].T + T[:3, 3]
    with np.errstate(invalid="ignore"):
        inside = ((pb >= b[:, 0]) & (pb <= b[:, 1])).all(axis=-1)
    return inside & np.isfinite(pb).all(axis=-1)


def segmask_instances(data: bytes, shape: tuple[int, int]) -> np.ndarray:
    """Object instances of a per-frame segmentation mask image, int16 (H, W).

    Parameters
    ----------
    data : bytes
        A lossless image of the depth's size; 0 = background. RGB colours count as one value
        each.
    shape : (H, W)

    Returns
    -------
    int16 (H, W)
        0 background, 1..k the instances: with several distinct non-zero values, one instance
        per value in increasing value order; with a single non-zero value (binary), one per
        8-connected component, numbered in raster order of their first pixel.

    Raises
    ------
    BadInput
        Undecodable, a JPEG, an unsupported mode, another size, or more than 32767 instances.
    """
    a = _label_image(data, shape, "object mask (masks)")
    fg = a != 0
    values = np.unique(a[fg])
    if len(values) <= 1:
        from scipy import ndimage

        lab, k = ndimage.label(fg, structure=np.ones((3, 3), dtype=bool))
    else:
        k = len(values)
        lab = np.where(fg, np.searchsorted(values, a) + 1, 0)
    if k > np.iinfo(np.int16).max:
        raise BadInput(f"object mask has {k} instances, more than {np.iinfo(np.int16).max}: is it "
                       "a label image? (a depth or colour image given as masks?)")
    return lab.astype(np.int16)


def _workspace(spec: CaptureSpec, frame: Frame, files: Mapping[str, bytes]) -> tuple[np.ndarray, str]:
    ws = spec.workspace
    kind = ws[0] if ws is not None else "mask"
    shape = frame.depth.shape
    if kind == "mask":
        out = mask_image(files["workspace_mask"], shape, "workspace mask")
    elif kind == "polygon":
        out = polygon_mask(ws[1], shape)
    elif kind == "box_px":
        out = box_px_mask(ws[1], shape)
    else:  # box
        if spec.cam_to_base is None:
            raise BadInput("workspace box needs cam_to_base: a metric box is in the robot base "
                           "frame, which an estimated pose does not define (declare cam_to_base, "
                           "or use workspace polygon / box_px / mask)")
        out = metric_box_mask(ws[1], frame.depth, frame.K, frame.cam_to_base)
    if not out.any():
        extra = (" (no valid depth point maps into the box: check cam_to_base and that the box "
                 "is in metres)") if kind == "box" else ""
        raise BadInput(f"workspace {kind} selects no pixel of the {shape[1]}x{shape[0]} frame"
                       f"{extra}: fix the catalog's workspace for this source")
    return out, kind


def load_frame(files: Mapping[str, bytes], *, frame_id: str, spec: CaptureSpec,
               rng: np.random.Generator | None = None, estimate_pose: bool = True) -> Frame:
    """One real frame from its files' bytes, by role: the single entry point of the runner.

    Parameters
    ----------
    files : mapping of str to bytes
        By role: ``"npz"`` (format npz) or ``"color"`` and ``"depth"`` (png, npy); optional
        ``"workspace_mask"`` (with ``spec.workspace = ("mask",)``, or no declared workspace)
        and ``"masks"`` (an object mask image).
    frame_id : str
    spec : CaptureSpec
    rng : numpy.random.Generator or None
        As in :func:`load_npz_frame`.

    Returns
    -------
    Frame
        As the format's loader, plus ``workspace`` bool (H, W) and
        ``info["workspace_source"]`` when a workspace is declared, ``masks`` int16 (H, W) and
        ``info["masks_source"] = "segmask"`` when a masks file is given, ``info["pose_source"]``
        and (if the colour was resampled) ``info["color_resampled"]``.

    Raises
    ------
    BadInput
        A missing or unknown role, a workspace declared twice (a mask file and a geometry),
        whatever the format's loader refuses, a mask of another size than the depth, a
        workspace that selects no pixel.
    """
    required, optional = FILE_ROLES[spec.format]
    missing = [r for r in required if r not in files]
    unknown = sorted(set(files) - set(required) - set(optional))
    if missing or unknown:
        raise BadInput(f"format {spec.format} needs the files {', '.join(required)} (optional "
                       f"{', '.join(optional)}); missing: {', '.join(missing) or 'none'}, "
                       f"unknown: {', '.join(unknown) or 'none'}")
    kind = spec.workspace[0] if spec.workspace is not None else None
    if kind == "mask" and "workspace_mask" not in files:
        raise BadInput("the spec declares workspace mask but no 'workspace_mask' file was given")
    if kind not in (None, "mask") and "workspace_mask" in files:
        raise BadInput(f"two workspaces: a 'workspace_mask' file and workspace {kind}; give one")
    if spec.masks == "segmask" and "masks" not in files:
        raise BadInput("the spec declares masks but no 'masks' file was given")
    if spec.format == "npz":
        frame = load_npz_frame(files["npz"], frame_id=frame_id, spec=spec, rng=rng,
                               estimate_pose=estimate_pose)
    elif spec.format == "png":
        frame = load_png_frame(files["color"], files["depth"], frame_id=frame_id, spec=spec, rng=rng,
                               estimate_pose=estimate_pose)
    else:
        frame = load_npy_frame(files["color"], files["depth"], frame_id=frame_id, spec=spec, rng=rng,
                               estimate_pose=estimate_pose)
    if kind is not None or "workspace_mask" in files:
        frame.workspace, frame.info["workspace_source"] = _workspace(spec, frame, files)
    if "masks" in files:
        frame.masks = segmask_instances(files["masks"], frame.depth.shape)
        frame.info["masks_source"] = "segmask"
    return frame


# --------------------------------------------------------------------------- table frame


def fit_plane(points: np.ndarray, rng: np.random.Generator, *, iterations: int = 256,
              threshold_m: float = 0.01, max_points: int = 10000, refine_rounds: int = 2
              ) -> tuple[np.ndarray, float, np.ndarray]:
    """Dominant plane of a point set: RANSAC, then least-squares refinement.

    RANSAC on at most ``max_points`` points (a subsample drawn with ``rng``): ``iterations``
    random triples (drawn at once with ``rng``), each scored by its inlier count
    (``|n·p + d| < threshold_m``) on the subsample, the best (first on ties) kept. Refinement on
    *all* points: ``refine_rounds`` times, the inliers of the current plane are fitted by total
    least squares (smallest-eigenvalue eigenvector of the inliers' scatter matrix).

    Parameters
    ----------
    points : float (N, 3)
        Finite points, m.
    rng : numpy.random.Generator
    iterations, threshold_m, max_points, refine_rounds
        See above.

    Returns
    -------
    normal : float64 (3,)
        Unit normal (sign: ``d ≥ 0``, i.e. pointing toward the origin's side).
    d : float
        Offset, plane ``n·p + d = 0``; ``d`` is the origin's distance to the plane.
    inliers : bool (N,)
        Points within ``threshold_m`` of the final plane.

    Raises
    ------
    BadInput
        Fewer than 3 points, or all hypotheses degenerate (collinear points).
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(p) < 3:
        raise BadInput(f"plane fit needs at least 3 valid depth points, got {len(p)}")
    sub = p if len(p) <= max_points else p[rng.choice(len(p), size=max_points, replace=False)]
    tri = rng.integers(0, len(sub), size=(int(iterations), 3))
    a, b, c = sub[tri[:, 0]], sub[tri[:, 1]], sub[tri[:, 2]]
    n = np.cross(b - a, c - a)
    ln = np.linalg.norm(n, axis=1)
    ok = ln > 1e-12
    if not ok.any():
        raise BadInput("plane fit failed: the valid depth points are collinear")
    n[ok] /= ln[ok, None]
    d = -np.einsum("ij,ij->i", n, a)
    # inlier counts of all hypotheses, in blocks to bound memory
    counts = np.full(len(n), -1, dtype=np.int64)
    idx = np.flatnonzero(ok)
    for s in range(0, len(idx), 32):
        blk = idx[s:s + 32]
        r = np.abs(sub @ n[blk].T + d[blk])
        counts[blk] = (r < threshold_m).sum(axis=0)
    best = int(np.argmax(counts))
    nb, db = n[best], float(d[best])
    inl = np.abs(p @ nb + db) < threshold_m
    for _ in range(int(refine_rounds)):
        if inl.sum() < 3:
            break
        q = p[inl]
        cen = q.mean(axis=0)
        qc = q - cen
        _, vec = np.linalg.eigh(qc.T @ qc)  # total least squares: smallest-eigenvalue axis
        nb = vec[:, 0]
        db = -float(nb @ cen)
        inl = np.abs(p @ nb + db) < threshold_m
    if db < 0:
        nb, db = -nb, -db
    return nb, db, inl


def estimate_table_frame(depth: np.ndarray, K: np.ndarray, rng: np.random.Generator, **fit
                         ) -> np.ndarray:
    """Camera → base transform from the dominant plane of a depth image (no declared pose).

    The pipeline uses the support surface instead
    (:func:`graspforge.stages.scene.support.frame_with_support`: not the largest plane, the one the
    objects rest on); this is its fallback when no support surface is found.

    The valid pixels are back-projected (camera frame) and :func:`fit_plane` finds the dominant
    plane ``n·p + d = 0`` (``fit`` is passed on: ``iterations``, ``threshold_m``, …). The base
    frame is defined by (choice):

    - z: the plane normal pointing toward the camera (``d > 0``: the camera is at height ``d``);
    - origin: the camera centre's orthogonal projection on the plane, ``−d n``;
    - x: the camera's x axis projected on the plane (if nearly parallel to ``n``, the camera's
      y axis), normalised; y = z × x.

    So the camera is at ``(0, 0, d)`` in the base frame, and the plane is ``z = 0``. The plane is
    whichever dominates the view (the table in tabletop frames; possibly the floor or a wall in
    room-scale frames).

    Parameters
    ----------
    depth : float (H, W)
        Camera z, m, NaN invalid.
    K : float64 (3, 3)
    rng : numpy.random.Generator

    Returns
    -------
    float64 (4, 4)
        ``cam_to_base``.
    """
    from graspforge.stages.scene.render import backproject
    from graspforge.stages.scene.support import base_from_plane

    pts = backproject(depth, K).reshape(-1, 3)
    pts = pts[np.isfinite(pts).all(axis=1)]
    n, d, _ = fit_plane(pts, rng, **fit)
    return base_from_plane(np.array([*n, d]))
