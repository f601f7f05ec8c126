"""The in-memory RGB-D frame every scene stage works on (METHODS B1).

Frames come from two places, with one representation: real captures (``captures``) and scenes
rendered from the mesh catalog (``render``). Conventions:

- camera frame: x right, y down, z forward along the optical axis (OpenCV); pixel (u, v) with u
  the column and v the row; a pixel's centre is at integer coordinates;
- ``depth`` is the z coordinate of the surface in the camera frame, metres, NaN where invalid;
- ``cam_to_base`` maps camera-frame points to the robot base frame: ``p_base = R p_cam + t``;
  the base frame has z up (away from the table);
- ``masks``: 0 for background (table, bin, anything not an object), ``k ≥ 1`` for the object
  ``objects[k - 1]`` (rendered scenes) or for an instance of a capture's own segmentation mask
  (``segmask_*.png``, ``info["masks_source"] == "segmask"``); None when unknown;
- ``support_plane``: the surface the objects rest on, camera frame, ``n·p + d = 0`` with the
  unit normal ``n`` pointing to the camera's side (``d > 0``), found by
  :func:`graspforge.stages.scene.support.find_support`; ``support_inliers`` its pixels;
- ``workspace``: the pixels candidates may be centred on (the catalog's mask, polygon, pixel or
  metric box, else the support surface's region shrunk by a margin).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["Frame", "SceneObject", "Layout", "frame_record", "frame_from_record", "layout_to_list",
           "layout_from_list"]


@dataclass(frozen=True)
class SceneObject:
    """An object placed in a rendered scene.

    Attributes
    ----------
    object_id : str
        The catalog object (its mesh is the ``objects`` unit of that id).
    pose : float64 (4, 4)
        Object frame → base frame.
    reflective : bool
        Rendered with specular holes in depth.
    transparent : bool
        Rendered transparent (METHODS H1: depth holes, see-through depth, blended colour).
    object_class : str
        The object's class (METHODS I1: ``hammer``, ``screwdriver``, ``box``, ``cloth`` …;
        ``""`` unknown).
    material : str
        Its material (``metal``, ``plastic``, ``wood``, ``paper``, ``fabric`` …; ``""`` unknown).
    deformable : bool
        A deformable item (cloth, glove, mask: METHODS I1).
    rests_on : tuple of int
        The support graph: 1-based indices into the frame's ``objects`` (= mask labels) of the
        objects this one rests on; empty when it rests on the table or bin floor only.
    """

    object_id: str
    pose: np.ndarray
    reflective: bool = False
    transparent: bool = False
    object_class: str = ""
    material: str = ""
    deformable: bool = False
    rests_on: tuple[int, ...] = ()


@dataclass(frozen=True)
class Layout:
    """Known workspace geometry in the base frame (rendered scenes; None for real frames
    unless the catalog declares it).

    Attributes
    ----------
    table_z : float
        Height of the table top, m.
    bin_center : float64 (2,)
        Bin centre (x, y) on the table, m.
    bin_inner : float64 (2,)
        Inner size of the bin (x, y), m. With ``bin_height == 0`` (a tabletop scene, no bin)
        the rectangle the objects were placed in.
    bin_height : float
        Height of the bin walls above the table, m; 0 means no bin (no walls anywhere).
    bin_wall : float
        Wall thickness, m.
    distractor : tuple of 6 floats or None
        A tall non-object thing standing on the table beside the bin (rendered scenes):
        ``(kind code, x, y, size_x, size_y, height)`` with the kind code ``1`` (a turntable:
        vertical cylinder of diameter ``size_x == size_y``) or ``2`` (a robot base: vertical
        box), ``x, y`` the centre of its footprint on the table, ``size_x, size_y`` its full
        extents along base x and y and ``height`` its top above the table, m. None: none.
    """

    #: Distractor kinds; the kind code is the position here plus 1.
    DISTRACTOR_KINDS = ("turntable", "robot_base")

    table_z: float
    bin_center: np.ndarray
    bin_inner: np.ndarray
    bin_height: float
    bin_wall: float
    distractor: tuple | None = None

    def __post_init__(self) -> None:
        if self.distractor is not None:
            d = tuple(float(x) for x in self.distractor)
            if len(d) != 6 or d[0] not in (1.0, 2.0):
                raise ValueError("Layout.distractor must be (kind code 1 or 2, x, y, size_x, "
                                 f"size_y, height), got {self.distractor!r}")
            object.__setattr__(self, "distractor", d)

    @property
    def distractor_kind(self) -> str | None:
        """``"turntable"``, ``"robot_base"`` or None."""
        if self.distractor is None:
            return None
        return self.DISTRACTOR_KINDS[int(self.distractor[0]) - 1]


@dataclass
class Frame:
    """One RGB-D frame.

    Attributes
    ----------
    frame_id : str
    color : uint8 (H, W, 3)
        RGB.
    depth : float32 (H, W)
        Camera-frame z, m; NaN = invalid.
    K : float64 (3, 3)
        Intrinsics.
    cam_to_base : float64 (4, 4)
        Camera → base transform.
    masks : int16 (H, W) or None
        Instance ids (see the module docstring).
    objects : list of SceneObject
        Rendered scenes only (empty for real frames).
    layout : Layout or None
        Table and bin (rendered scenes).
    workspace : bool (H, W) or None
        Pixels inside the workspace; None until :func:`graspforge.stages.scene.support.attach_support`
        (or a catalog input) sets it.
    support_plane : float64 (4,) or None
        ``(nx, ny, nz, d)`` of the support surface in the camera frame (see the module
        docstring); None when no support surface was found.
    support_inliers : bool (H, W) or None
        Pixels within the plane's inlier distance.
    info : dict
        Provenance (JSON values): ``workspace_source`` ("auto", "mask", "polygon", "box_px",
        "box", "none"), ``workspace_margin_px`` (the automatic workspace's erosion), ``masks_source`` ("render", "segmask"), ``color_resampled``
        ("WxH->WxH"), ``pose_source`` ("declared", "support", "render"), ``background``
        (rendered scenes: the table look, "patterned", "matte", "reflective").
    depth_true : float32 (H, W) or None
        Rendered scenes: the noise-free camera z of the first surface hit (transparent
        surfaces included), m; NaN on a miss. None for real frames.
    depth_completed, depth_sigma, confidence : float32 (H, W) or None
        Depth completion (filled by a later stage; carried and recorded here): the completed
        depth (m), its σ (m) and a confidence per pixel. None until set.
    sheets : dict object_id → trimesh.Trimesh
        The procedural deformable sheets of a stacked layout (METHODS I1), base frame (their
        ``SceneObject.pose`` is the identity): the geometry a collision check needs for
        objects that are not catalog meshes. Empty otherwise.
    """

    frame_id: str
    color: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    cam_to_base: np.ndarray
    masks: np.ndarray | None = None
    objects: list[SceneObject] = field(default_factory=list)
    layout: Layout | None = None
    workspace: np.ndarray | None = None
    support_plane: np.ndarray | None = None
    support_inliers: np.ndarray | None = None
    info: dict = field(default_factory=dict)
    depth_true: np.ndarray | None = None
    depth_completed: np.ndarray | None = None
    depth_sigma: np.ndarray | None = None
    confidence: np.ndarray | None = None
    sheets: dict = field(default_factory=dict)

    @property
    def shape(self) -> tuple[int, int]:
        return self.depth.shape

    def copy(self) -> "Frame":
        def cp(a):
            return None if a is None else a.copy()

        return Frame(self.frame_id, self.color.copy(), self.depth.copy(), self.K.copy(),
                     self.cam_to_base.copy(), cp(self.masks), list(self.objects), self.layout,
                     cp(self.workspace), cp(self.support_plane), cp(self.support_inliers),
                     dict(self.info), cp(self.depth_true), cp(self.depth_completed),
                     cp(self.depth_sigma), cp(self.confidence), dict(self.sheets))


def layout_to_list(layout: Layout | None) -> list[float] | None:
    """The numbers of the ``frames.layout`` column (or None): 7 (table_z, bin centre x y, bin
    inner x y, bin height, bin wall), then the 6 of ``layout.distractor`` when there is one."""
    if layout is None:
        return None
    out = [float(layout.table_z), *map(float, layout.bin_center), *map(float, layout.bin_inner),
           float(layout.bin_height), float(layout.bin_wall)]
    if layout.distractor is not None:
        out.extend(float(x) for x in layout.distractor)
    return out


def layout_from_list(values) -> Layout | None:
    """Inverse of :func:`layout_to_list`: 7 numbers (no distractor) or 13."""
    if values is None:
        return None
    v = [float(x) for x in values]
    if len(v) not in (7, 13):
        raise ValueError(f"a layout has 7 or 13 numbers, got {len(v)}")
    return Layout(table_z=v[0], bin_center=np.array(v[1:3]), bin_inner=np.array(v[3:5]),
                  bin_height=v[5], bin_wall=v[6],
                  distractor=tuple(v[7:13]) if len(v) == 13 else None)


#: The float32 (H, W) arrays every frame's record holds (NaN-filled where the field is None).
_FLOAT_ARRAYS = ("depth_true", "depth_completed", "depth_sigma", "confidence")
_COMPLETION = ("depth_completed", "depth_sigma", "confidence")


def frame_record(frame: Frame, *, source: str, kind: str) -> tuple[dict, dict[str, np.ndarray]]:
    """A frame as one ``frames`` row (schemas.FRAMES columns) and its arrays.

    Every frame gets the same array names: ``depth_true``, ``depth_completed``,
    ``depth_sigma`` and ``confidence`` are NaN-filled float32 (H, W) where the field is None;
    ``has_depth_true`` / ``has_completion`` say which hold data (``has_completion``: all three
    completion arrays are set; a partial set is written but not restored)."""
    h, w = frame.depth.shape
    row = {
        "frame_id": frame.frame_id, "source": source, "kind": kind, "width": int(w), "height": int(h),
        "K": [float(x) for x in np.asarray(frame.K, dtype=np.float64).reshape(9)],
        "cam_to_base": [float(x) for x in np.asarray(frame.cam_to_base, dtype=np.float64).reshape(16)],
        "valid_depth_fraction": float(np.isfinite(frame.depth).mean()),
        "has_masks": frame.masks is not None,
        "object_ids": [o.object_id for o in frame.objects],
        "object_poses": [[float(x) for x in np.asarray(o.pose, dtype=np.float64).reshape(16)]
                         for o in frame.objects],
        "reflective": [bool(o.reflective) for o in frame.objects],
        "transparent": [bool(getattr(o, "transparent", False)) for o in frame.objects],
        "layout": layout_to_list(frame.layout),
        "support_plane": (None if frame.support_plane is None
                          else [float(x) for x in np.asarray(frame.support_plane).reshape(4)]),
        "support_inlier_share": _share(frame.support_inliers, frame.depth),
        "workspace_share": (None if frame.workspace is None
                            else float(np.asarray(frame.workspace, dtype=bool).mean())),
        "workspace_source": frame.info.get("workspace_source"),
        "workspace_margin_px": frame.info.get("workspace_margin_px"),
        "masks_source": frame.info.get("masks_source") if frame.masks is not None else None,
        "pose_source": frame.info.get("pose_source"),
        "color_resampled": frame.info.get("color_resampled"),
        "has_depth_true": frame.depth_true is not None,
        "has_completion": all(getattr(frame, k) is not None for k in _COMPLETION),
        "background": frame.info.get("background"),
        "object_classes": [o.object_class for o in frame.objects],
        "materials": [o.material for o in frame.objects],
        "deformable": [bool(o.deformable) for o in frame.objects],
        "rests_on": [[int(x) for x in o.rests_on] for o in frame.objects],
        "scene_layout": frame.info.get("layout"),
    }
    def u8(a):
        return (np.zeros((h, w), np.uint8) if a is None
                else np.ascontiguousarray(np.asarray(a, dtype=bool), dtype=np.uint8))

    arrays = {"color": np.ascontiguousarray(frame.color, dtype=np.uint8),
              "depth": np.ascontiguousarray(frame.depth, dtype=np.float32),
              "masks": (np.zeros((h, w), np.int16) if frame.masks is None
                        else np.ascontiguousarray(frame.masks, dtype=np.int16)),
              "workspace": u8(frame.workspace), "support": u8(frame.support_inliers)}
    sv, sf, nv, nf = [], [], [], []
    for o in frame.objects:
        m = frame.sheets.get(o.object_id)
        v = np.zeros((0, 3)) if m is None else np.asarray(m.vertices, dtype=np.float64)
        f = np.zeros((0, 3), np.int32) if m is None else np.asarray(m.faces, dtype=np.int32)
        sv.append(v)
        sf.append(f)
        nv.append(len(v))
        nf.append(len(f))
    row["sheet_vertex_counts"], row["sheet_face_counts"] = nv, nf
    arrays["sheet_vertices"] = np.ascontiguousarray(np.concatenate(sv) if sv else np.zeros((0, 3)),
                                                    dtype=np.float64)
    arrays["sheet_faces"] = np.ascontiguousarray(np.concatenate(sf) if sf else np.zeros((0, 3)),
                                                 dtype=np.int32)
    for k in _FLOAT_ARRAYS:
        a = getattr(frame, k)
        if a is not None and np.shape(a) != (h, w):
            raise ValueError(f"frame {frame.frame_id}: {k} has shape {np.shape(a)}, not {(h, w)}")
        arrays[k] = (np.full((h, w), np.nan, np.float32) if a is None
                     else np.ascontiguousarray(a, dtype=np.float32))
    return row, arrays


def _share(inliers, depth) -> float | None:
    """Share of the valid-depth pixels that are support inliers (None: no support)."""
    if inliers is None:
        return None
    valid = np.isfinite(depth)
    n = int(valid.sum())
    return float((np.asarray(inliers, dtype=bool) & valid).sum() / n) if n else 0.0


def frame_from_record(row: dict, arrays: dict[str, np.ndarray]) -> Frame:
    """Inverse of :func:`frame_record` (bit-identical arrays)."""
    ids = row["object_ids"]
    transparent = row.get("transparent")
    if transparent is None:  # rows written before the column existed
        transparent = [False] * len(ids)
    n = len(ids)
    classes = row.get("object_classes") or [""] * n
    materials = row.get("materials") or [""] * n
    deformable = row.get("deformable") or [False] * n
    rests = row.get("rests_on") or [[]] * n
    objects = [SceneObject(oid, np.asarray(pose, dtype=np.float64).reshape(4, 4), bool(refl),
                           bool(tr), object_class=cls or "", material=mat or "",
                           deformable=bool(dfm), rests_on=tuple(int(x) for x in (ro or ())))
               for oid, pose, refl, tr, cls, mat, dfm, ro in zip(
                   ids, row["object_poses"], row["reflective"], transparent, classes, materials,
                   deformable, rests)]
    sheets = {}
    nv, nf = row.get("sheet_vertex_counts"), row.get("sheet_face_counts")
    if nv and any(nv) and "sheet_vertices" in arrays:
        import trimesh

        v_all, f_all = np.asarray(arrays["sheet_vertices"]), np.asarray(arrays["sheet_faces"])
        v0 = f0 = 0
        for oid, a, b in zip(ids, nv, nf):
            if a:
                sheets[oid] = trimesh.Trimesh(vertices=v_all[v0:v0 + a].copy(),
                                              faces=f_all[f0:f0 + b].astype(np.int64),
                                              process=False)
            v0, f0 = v0 + a, f0 + b
    plane = row.get("support_plane")
    info = {k: row[k] for k in ("workspace_source", "workspace_margin_px", "masks_source",
                                "pose_source", "color_resampled", "background")
            if row.get(k) is not None}
    if row.get("scene_layout") is not None:
        info["layout"] = row["scene_layout"]

    def opt(name, flag):
        return arrays[name] if row.get(flag) and name in arrays else None
    return Frame(
        frame_id=row["frame_id"], color=arrays["color"], depth=arrays["depth"],
        K=np.asarray(row["K"], dtype=np.float64).reshape(3, 3),
        cam_to_base=np.asarray(row["cam_to_base"], dtype=np.float64).reshape(4, 4),
        masks=arrays["masks"] if row["has_masks"] else None, objects=objects,
        layout=layout_from_list(row["layout"]),
        workspace=(arrays["workspace"].astype(bool) if "workspace" in arrays
                   and row.get("workspace_share") is not None else None),
        support_plane=None if plane is None else np.asarray(plane, dtype=np.float64),
        support_inliers=(arrays["support"].astype(bool) if "support" in arrays
                         and plane is not None else None),
        info=info,
        depth_true=opt("depth_true", "has_depth_true"),
        depth_completed=opt("depth_completed", "has_completion"),
        depth_sigma=opt("depth_sigma", "has_completion"),
        confidence=opt("confidence", "has_completion"),
        sheets=sheets,
    )
