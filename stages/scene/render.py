"""Rendered bin scenes (METHODS B1): catalog meshes in stable poses in a bin, seen by a virtual
RGB-D camera with a sensor noise model.

Pure functions: the caller hands over the prepared meshes (object frame, metres), frozen
:class:`RenderParams` and a ``np.random.Generator``; :func:`render_scene` returns a
:class:`~graspforge.stages.scene.rgbd.Frame`. Same meshes + params + generator state → identical
arrays.

Scene
-----
- Base frame: the robot base at the origin, z up; the table top is the plane ``z = table_z``.
- Bin: four wall boxes around an inner rectangle ``bin_inner`` centred at ``bin_center``, from
  the table up to ``table_z + bin_height``; the bin floor is the table top.
- Tabletop (choice: ``bin_height = 0`` rather than a separate flag, so the
  :class:`~graspforge.stages.scene.rgbd.Layout` says it the same way and every consumer of a layout
  already skips walls of zero height): no walls are rendered or recorded; the objects are
  still placed inside ``bin_inner`` (the layout keeps that rectangle), so the same scenes can be
  seen without walls. For oblique views, ``camera_tilt_deg`` 30–45 with the default camera keeps
  the whole placement rectangle up to 0.25 m above the table inside the image (projected
  corners between columns 110–528 and rows 28–338 at 640 × 480), so tabletop objects are fully
  in view (only mutual occlusion); with a bin, the near wall hides objects at such tilts, as it
  does in a real bin. Nothing had to change for that.
- Distractor (``distractor``: ``"turntable"`` or ``"robot_base"``, default None): a tall thing
  that is NOT an object standing on the table beside the bin, the kind of surface a real frame
  shows at its edge (a turntable top is a plane parallel to the table and higher; a robot base
  rises out of view). A turntable is a vertical cylinder (default diameter 0.24 m, top 0.08 m
  above the table), a robot base a vertical box column (default 0.15 × 0.15 m, 0.35 m tall);
  ``distractor_size_m`` / ``distractor_height_m`` override the sizes. Its position is computed,
  not drawn (:func:`distractor_geometry`): centred where the ray through the right image border
  at the principal row meets the plane of its top, so its top straddles the right border, then
  pushed along base +x until it keeps ``distractor_gap_m`` (0.02 m) to the outer face of the
  +x bin wall. With the default camera (0.75 m, tilt 0) a turntable's top is half in view
  (centre x = 0.857 m; 7.0 % of the image is turntable); a robot base has to stand at
  x = 0.805 m to clear the wall, its top is then out of view and its inner side face covers
  6.9 % of the image (up to 0.318 m above the table). It has mask 0, a plain grey albedo, is
  not in ``Frame.objects`` and is recorded in ``Frame.layout.distractor`` (so the ``frames``
  dataset and the candidate labels' collision world have it).
- Table: a square quad of half-size ``table_half_size_m`` at ``z = table_z`` centred under the
  bin (rays beyond it miss: NaN depth, mask 0, black colour).
- Camera: at ``camera_height_m`` above the table, looking at the bin centre on the table; with
  ``camera_tilt_deg = 0`` the optical axis points straight down, image x along base +x and
  image y along base −y. A tilt θ moves the camera along base −y (height unchanged) and turns it
  about its own x axis to keep the bin centre on the optical axis (see :func:`camera_pose`).

Placement (choice)
------------------
Each object gets one stable pose drawn (with the generator, in the given order) by its
probability from ``trimesh.poses.compute_stable_poses`` of its convex hull with the centre of
mass of the mesh (:func:`stable_poses`). Objects are then placed largest footprint first (more
of them fit; ties in the given order), each with up to ``place_tries`` draws of (yaw uniform in
[0, 2π), x/y uniform such that the footprint stays inside the bin with ``place_clearance_m`` to
the walls). A draw is accepted when the object's footprint (2-D convex hull of its convex hull
projected on the table) is separated from every placed footprint by at least
``place_clearance_m`` along one of the polygons' edge normals (separating-axis test: exact for
overlap, slightly conservative for the clearance); objects never overlap in 3-D because their
vertical prisms do not. With ``pack`` (default) an accepted position is then slid toward a bin corner
drawn per object, along x then y, as far as it stays clear (bisection): large YCB objects fill a
0.40 × 0.30 m bin quickly, and without packing a uniformly placed first object often leaves no
room for the rest. An object that cannot be placed is **dropped** (no stacking): it is absent from
``Frame.objects`` and from the masks, so mask ``k`` is the k-th *placed* object,
``Frame.objects[k - 1]``. Every placed object rests on the table: the minimum z of its posed
hull is exactly ``table_z``.

Stacked layouts (METHODS I1, ``layout`` other than ``"scatter"``): objects rest on what lies
beneath them and procedural deformable sheets (cloth, glove, mask) join the scene, placed by
:func:`.stacking.build_stacked` (a height-field drop; its docstring has the rules and the draw
order, which replaces the two placement steps above). ``SceneObject.rests_on`` holds the
support graph, ``Frame.sheets`` the sheets' meshes, ``frame.info["layout"]`` the type. With
``layout_seed`` set, the light and the placement draw from their own generator (trials of one
layout share them) and the scene's generator only feeds the noise. With ``material_looks``
(off by default) the albedo and texture follow each object's material
(:func:`material_look`) and metal pixels lose their depth under a strong highlight
(``metal_glare``, no draw).

Image formation
---------------
One batched embree ray cast per frame (all H·W pixels, one ray through each pixel centre)
against one scene holding the posed objects, the bin walls (if any), the table and the
distractor (if any; a turntable is a 64-facet cylinder); the hit distance is
recomputed in float64 from the hit triangle's plane (:mod:`._geometry`). Depth is the camera z of
the hit, the mask the owner of the hit triangle, the colour ``albedo · (ambient + diffuse ·
max(0, n·l))`` with the flat face normal ``n`` turned toward the camera, a directional light
``l`` drawn per scene (azimuth uniform, elevation in ``light_elevation_deg``), no shadows, plus
Gaussian colour noise ``color_noise`` (in 8-bit levels).

Albedo and texture (choice): each object's look is a pure function of its ``object_id``
(SHA-256 of the id, not Python's salted ``hash``), so it is the same in every scene: two colours
(a base colour and a darker or lighter variant of it) and a pattern evaluated in the *object
frame* (so it moves with the object): stripes of period 8–40 mm along a hashed unit axis, or a
3-D checker of that period. The table is a two-tone 50 mm checker in the base frame, the bin a
plain blue-grey, the distractor a plain grey (0.5).

Backgrounds (``background``, or per scene from ``backgrounds``): ``"patterned"`` (default) is
that checker; ``"matte"`` one plain table albedo (0.57, 0.505, 0.42); ``"reflective"`` a plain
grey (0.40, 0.41, 0.43) plus a Blinn–Phong highlight ``background_specular · max(0, n·h)^40``
(``n = +z``, ``h = unit(l − d)`` for the view ray ``d``) in colour, and depth holes on the
table where the mirror direction of the view ray, ``(dx, dy, −dz)``, is within
``background_glare_deg`` (6°) of the light (a glare spot: only for high lights, the mirrored
rays of a straight-down camera are steep), plus random holes with probability
``background_hole_prob`` (0.01, one uniform (H, W) draw) at table pixels. With ``backgrounds``
non-empty the entry ``floor(u · len)`` is taken, ``u`` hashed from the scene id (SHA-256, salt
``"background"``): no generator draw, so the draw order is unchanged. The background used is
``frame.info["background"]``. Objects seen behind a transparent one get the same table look.

Transparent objects (METHODS H1): an object is transparent when its id is in
``transparent_objects`` or ``u(object_id) < transparent_fraction`` (hashed like reflectivity,
with its own salt ``"transparent"``). A transparent pixel is one whose first hit is a face of a
transparent object; its mask keeps that object's label (ground truth) and ``Frame.depth_true``
(every rendered frame: the noise-free camera z of the first hit, transparent surfaces
included, NaN on a miss) keeps that surface's depth. One extra embree cast of just those
pixels' rays, from the camera, against the scene without the transparent objects gives the
surface behind (depth ``z_b``, owner, shaded colour). Per transparent pixel, with ``θ`` between
the ray and the hit face's normal:

- invalid (NaN) with probability ``p0 + (1 − p0)(1 − |cos θ|)^k``;
- else, with probability ``p_through``, the depth of the surface behind, ``z_b + N(0, σ(z_b)²)``
  (NaN where the ray behind misses);
- else its true depth with inflated noise, ``z + N(0, (transparent_noise_scale · σ(z))²)``;

then edge holes, reflective holes and hole-field holes that fell on the pixel stay NaN and the
depth range applies to the new value. Colour: ``(1 − α)·(shaded colour of the surface
behind) + α·tint + transparent_specular · max(0, n·h)^40`` (α = ``transparent_alpha``; black
behind where the ray behind misses), before the colour noise. Defaults (``p0 = 0.2``,
``k = 1``, ``p_through = 0.375``, ``transparent_noise_scale = 3``), measured over 30 default
640 × 480 scenes of 3–6 YCB objects (the 18 meshes of ``bench/bench_scenes.py``, every object
transparent, ``reflective_fraction = 0``, rng seed 0; 0.87 M transparent pixels): 33.4 % of
the transparent pixels invalid (the model alone: 32.6 %, ``E[(1 − |cos θ|)] = 0.159``; edge
holes add the rest), 25.2 % see-through (depth within 5 σ of the surface behind). At
``camera_tilt_deg = 30``: 43.0 % invalid, 21.7 % see-through (more grazing faces). With the
default ``reflective_fraction = 0.1`` the reflective holes come on top (41.2 % invalid at
tilt 0).

Sensor model (:func:`add_sensor_noise`), in this order, on the noise-free depth ``z``:

1. edges: a pixel whose 4-neighbour differs by more than ``edge_jump_m`` in clean depth, or is a
   miss, is an edge pixel (both sides of the jump);
2. ``z + N(0, σ(z)²)`` with ``σ(z) = noise_a + noise_b · z²`` (axial noise along the optical
   axis, Kinect/RealSense-like);
3. edge pixels become NaN with probability ``edge_hole_prob``;
4. pixels of reflective objects become NaN with probability ``reflective_hole_prob``
   (independently per pixel);
5. depths outside ``depth_range_m`` become NaN.

Then, after the colour noise (so the colour and every earlier draw stay those of the same scene
without holes), structured-light style dropouts (:func:`add_depth_holes`, only when
``hole_fraction > 0``): white noise smoothed by a Gaussian of σ = ``hole_blob_px`` (default
6 px) and thresholded so that exactly ``round(hole_fraction · n_valid)`` of the valid pixels
(those of the highest field) become NaN: correlated blobs independent of the scene, on top of
the edge and reflective holes. ``hole_fraction = 0.3`` on the default scene of the tests
removes 29.8 % of the image (0.3 of the 99.4 % valid pixels). Choice: a fraction of the valid
pixels, exact, rather than a fixed field threshold, so the share does not vary with the field's
blob statistics or with how much was already invalid.

An object is reflective when ``u(object_id) < reflective_fraction`` with ``u`` a uniform number
hashed from the id (choice: reflectivity is a property of the object, like its texture, so the
fraction holds over the catalog, not exactly per scene). Masks and colour are noise-free ground
truth: a pixel keeps its mask label where its depth is a hole.

Random draws, in order: light, the stable pose of every object, the placement draws (largest
footprint first), then the sensor noise, then the colour noise, then (``hole_fraction > 0``
only) the hole field, then (``"reflective"`` background with ``background_hole_prob > 0``
only) one uniform (H, W) for the random table holes, then (only when a placed object is
transparent and has a pixel) three draws over the n transparent pixels in pixel order:
``random(n)`` (invalid), ``random(n)`` (see-through), ``standard_normal(n)`` (noise). The
distractor, the tabletop, the background choice and the extra cast draw nothing. New draws
only come after the existing ones, and with the new parameters at their defaults
(``distractor=None``, ``bin_height > 0``, ``hole_fraction=0``, no transparent object placed,
``background="patterned"``, ``backgrounds=()``) nothing is drawn or built differently: the
arrays are bit-identical to those of the renderer before these parameters existed (the
``transparent_*`` values then do not matter).
"""
from __future__ import annotations

import functools
import hashlib
import math
from collections import OrderedDict
from dataclasses import dataclass
import time
from types import SimpleNamespace

import numpy as np
import trimesh
from scipy.spatial import ConvexHull

from graspforge.stages.common.geometry import center_of_mass, first_hit_faces, hit_distance, hit_tables, intersector
from graspforge.stages.common.errors import BadInput
from graspforge.stages.scene.rgbd import Frame, Layout, SceneObject

__all__ = [
    "PoseParams",
    "RenderParams",
    "render_scene",
    "render_depth",
    "camera_pose",
    "pixel_rays",
    "backproject",
    "add_sensor_noise",
    "choose_objects",
    "stable_poses",
    "bin_walls",
    "scene_layout",
    "object_look",
    "is_reflective",
    "is_transparent",
    "scene_background",
    "BACKGROUNDS",
    "add_depth_holes",
    "distractor_geometry",
    "distractor_mesh",
    "DISTRACTOR_DEFAULTS",
]

#: Default (footprint size x y, height above the table) of each distractor kind, m.
DISTRACTOR_DEFAULTS = {"turntable": ((0.24, 0.24), 0.08), "robot_base": ((0.15, 0.15), 0.35)}
#: Table looks (``RenderParams.background``).
BACKGROUNDS = ("patterned", "matte", "reflective")
#: Plain table albedos of the "matte" and "reflective" backgrounds.
_MATTE_RGB = (0.57, 0.505, 0.42)
_GLOSSY_RGB = (0.40, 0.41, 0.43)
#: Blinn–Phong exponent of the specular terms (transparent objects, reflective table).
_SHININESS = 40.0
#: Facets around a rendered turntable (the inscribed 64-gon is within 0.15 mm of the circle
#: of a 0.12 m radius; the collision check of ``candidate_labels`` uses the exact cylinder).
_TURNTABLE_SECTIONS = 64


@dataclass(frozen=True)
class RenderParams:
    """Parameters of :func:`render_scene` (a catalog ``kind: rendered_scenes`` source).

    Attributes
    ----------
    width, height : int
        Image size, pixels.
    fx, fy : float
        Focal lengths, pixels.
    cx, cy : float or None
        Principal point, pixels; None → ``(width − 1)/2``, ``(height − 1)/2`` (image centre).
    camera_height_m : float
        Height of the camera centre above the table, m.
    camera_tilt_deg : float
        Angle between the optical axis and the vertical, degrees, in [0, 80] (see
        :func:`camera_pose`).
    objects_per_scene : (int, int)
        Inclusive range of the number of objects per scene (used by :func:`choose_objects`).
    table_z : float
        Height of the table top in the base frame, m.
    table_half_size_m : float
        Half side of the square table quad, m.
    bin_center : (float, float)
        Bin centre (x, y) in the base frame, m.
    bin_inner : (float, float)
        Inner size of the bin along base x and y, m.
    bin_height : float
        Height of the walls above the table, m; 0: no bin (a tabletop scene: no walls are
        rendered or recorded, the objects are still placed inside ``bin_inner``).
    bin_wall : float
        Wall thickness, m.
    place_tries : int
        Placement draws per object before it is dropped.
    place_clearance_m : float
        Smallest gap between footprints, and between a footprint and the walls, m.
    pack : bool
        Slide each accepted placement toward a random bin corner (see the module docstring).
    noise_a : float
        Constant term of the depth noise σ, m.
    noise_b : float
        Quadratic term of the depth noise σ, 1/m (σ = a + b z²).
    edge_jump_m : float
        Depth difference between 4-neighbours that makes both pixels edge pixels, m.
    edge_hole_prob : float
        Probability that an edge pixel becomes a hole.
    reflective_fraction : float
        Fraction of the catalog's objects that are reflective (hashed from the id).
    reflective_hole_prob : float
        Probability that a pixel of a reflective object becomes a hole.
    depth_range_m : (float, float)
        Valid sensor range; depths outside become NaN, m.
    ambient, diffuse : float
        Shading weights.
    light_elevation_deg : (float, float)
        Range of the light's elevation above the table, degrees.
    color_noise : float
        σ of the Gaussian noise added to the colour, 8-bit levels.
    distractor : str or None
        A tall non-object beside the bin at the right image border: ``"turntable"`` (vertical
        cylinder), ``"robot_base"`` (vertical box column) or None (default: none). See
        :func:`distractor_geometry`.
    distractor_size_m : float, (float, float) or None
        Footprint extents along base x and y, m (a turntable: its diameter, one number); None:
        the kind's default (:data:`DISTRACTOR_DEFAULTS`). Stored as a pair.
    distractor_height_m : float or None
        Height of its top above the table, m; None: the kind's default.
    distractor_gap_m : float
        Smallest gap between the distractor's footprint and the outer faces of the bin
        walls, m.
    hole_fraction : float
        Share of the valid depth pixels removed as blobs after the sensor noise, in [0, 1)
        (see :func:`add_depth_holes`); 0 (default) draws nothing.
    hole_blob_px : float
        σ (pixels) of the Gaussian filter that smooths the white noise of the hole field:
        the blobs' size scale.
    transparent_objects : tuple of str
        Ids of objects rendered transparent (METHODS H1; YAML gives a list, stored as a tuple).
    transparent_fraction : float
        An object is also transparent when ``u(object_id) < transparent_fraction`` (a uniform
        number hashed from the id with its own salt, independent of the reflective one).
    transparent_p0 : float
        Floor of the invalid probability at a transparent pixel,
        ``p0 + (1 − p0)(1 − |cos θ|)^k`` (θ: between the view ray and the face normal).
    transparent_k : float
        Exponent ``k`` of that probability (> 0).
    transparent_p_through : float
        Probability that a valid transparent pixel returns the depth of the first opaque
        surface behind it (else its own depth with inflated noise).
    transparent_noise_scale : float
        Factor on σ(z) at transparent pixels that return their own (true) depth.
    transparent_tint : (float, float, float)
        RGB tint in [0, 1] blended into a transparent pixel's colour.
    transparent_alpha : float
        Weight of the tint: colour = (1 − α)·(surface behind) + α·tint + specular.
    transparent_specular : float
        Weight of the Blinn–Phong specular term (``max(0, n·h)^40``, h the half vector of the
        light and the view direction) added to a transparent pixel's colour.
    background : str
        The table's look: ``"patterned"`` (default: the two-tone 50 mm checker), ``"matte"``
        (one plain colour) or ``"reflective"`` (plain colour, a specular highlight and depth
        holes where the view ray's mirror direction is within ``background_glare_deg`` of the
        light, plus random holes with probability ``background_hole_prob``).
    backgrounds : tuple of str
        When non-empty, each scene's background is this tuple's entry chosen by a hash of the
        scene id (no generator draw); ``background`` is then ignored.
    background_specular : float
        Weight of the table's specular highlight (``"reflective"`` only).
    background_glare_deg : float
        Angle between the mirrored view ray and the light below which a reflective table
        pixel is a depth hole, degrees.
    background_hole_prob : float
        Probability of a random depth hole at a reflective table pixel.
    layout : str
        ``"scatter"`` (default: every object on the bin floor, apart, as described above) or
        a stacked interaction type of METHODS I1 (:data:`.stacking.LAYOUT_TYPES`:
        ``rigid_on_deformable``, ``deformable_on_rigid``, ``adjacent``, ``multi_layer``),
        built by :func:`.stacking.build_stacked` with procedural deformable sheets.
    layouts : tuple of str
        For a catalog source: scene ``i`` takes ``layouts[i mod len]`` as its ``layout`` (the
        plan sets it; the renderer reads only ``layout``).
    layout_seed : int or None
        When set, the light and every placement draw come from a generator of this seed and
        only the sensor and colour noise from the scene's generator: several *trials* of one
        layout (METHODS I5: the same objects in the same places, independent sensor noise).
    deformable_kinds : tuple of str
        Sheet kinds a stacked layout draws from (:data:`.stacking.DEFORMABLE_KINDS`).
    sheet_grid : int
        Vertices along each side of a sheet's grid.
    sheet_thickness_m : float
        Height of a sheet above what it lies on, m.
    fold_amplitude_m : (float, float)
        Range of the fold ridges' amplitude, m.
    object_classes : tuple of (object_id, class, material)
        The objects' classes and materials (the plan fills it from the mesh source's
        ``categories`` table); carried into :class:`~.rgbd.SceneObject`.
    material_looks : bool
        Render by material (METHODS I1): albedo and texture statistics per material
        (:func:`material_look`) and metal parts with specular depth holes. False (default):
        every object keeps its hashed look.
    metal_glare : float
        With ``material_looks``: a metal pixel's depth is a hole where the Blinn–Phong term
        ``max(0, n·h)^40`` of its face exceeds this (a glare spot; no random draw).
    """

    width: int = 640
    height: int = 480
    fx: float = 600.0
    fy: float = 600.0
    cx: float | None = None
    cy: float | None = None
    camera_height_m: float = 0.75
    camera_tilt_deg: float = 0.0
    objects_per_scene: tuple[int, int] = (3, 6)
    table_z: float = 0.0
    table_half_size_m: float = 2.0
    bin_center: tuple[float, float] = (0.5, 0.0)
    bin_inner: tuple[float, float] = (0.40, 0.30)
    bin_height: float = 0.10
    bin_wall: float = 0.01
    place_tries: int = 50
    place_clearance_m: float = 0.003
    pack: bool = True
    noise_a: float = 0.0005
    noise_b: float = 0.0019
    edge_jump_m: float = 0.01
    edge_hole_prob: float = 0.5
    reflective_fraction: float = 0.1
    reflective_hole_prob: float = 0.5
    depth_range_m: tuple[float, float] = (0.1, 10.0)
    ambient: float = 0.35
    diffuse: float = 0.65
    light_elevation_deg: tuple[float, float] = (35.0, 80.0)
    color_noise: float = 2.0
    distractor: str | None = None
    distractor_size_m: tuple[float, float] | None = None
    distractor_height_m: float | None = None
    distractor_gap_m: float = 0.02
    hole_fraction: float = 0.0
    hole_blob_px: float = 6.0
    transparent_objects: tuple[str, ...] = ()
    transparent_fraction: float = 0.0
    transparent_p0: float = 0.2
    transparent_k: float = 1.0
    transparent_p_through: float = 0.375
    transparent_noise_scale: float = 3.0
    transparent_tint: tuple[float, float, float] = (0.80, 0.90, 0.95)
    transparent_alpha: float = 0.3
    transparent_specular: float = 0.5
    background: str = "patterned"
    backgrounds: tuple[str, ...] = ()
    background_specular: float = 0.6
    background_glare_deg: float = 6.0
    background_hole_prob: float = 0.01
    layout: str = "scatter"
    layouts: tuple[str, ...] = ()
    layout_seed: int | None = None
    deformable_kinds: tuple[str, ...] = ("cloth", "glove", "mask")
    sheet_grid: int = 32
    sheet_thickness_m: float = 0.002
    fold_amplitude_m: tuple[float, float] = (0.003, 0.010)
    object_classes: tuple = ()
    material_looks: bool = False
    metal_glare: float = 0.25

    def __post_init__(self) -> None:
        # YAML gives lists: store tuples of floats / ints (hashable, frozen).
        for k in ("bin_center", "bin_inner", "depth_range_m", "light_elevation_deg"):
            v = tuple(float(x) for x in getattr(self, k))
            if len(v) != 2:
                raise ValueError(f"{k} must have 2 numbers, got {getattr(self, k)!r}")
            object.__setattr__(self, k, v)
        ops = tuple(int(x) for x in self.objects_per_scene)
        if len(ops) != 2 or not 0 <= ops[0] <= ops[1]:
            raise ValueError(f"objects_per_scene must be (lo, hi) with 0 <= lo <= hi, got {ops!r}")
        object.__setattr__(self, "objects_per_scene", ops)
        if int(self.width) < 1 or int(self.height) < 1:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")
        if not (self.fx > 0 and self.fy > 0):
            raise ValueError(f"fx, fy must be > 0, got {self.fx}, {self.fy}")
        if not self.camera_height_m > self.bin_height:
            raise ValueError("camera_height_m must be above the bin walls")
        if not 0.0 <= self.camera_tilt_deg <= 80.0:
            raise ValueError(f"camera_tilt_deg must be in [0, 80], got {self.camera_tilt_deg}")
        if min(self.bin_inner) <= 0 or self.bin_wall <= 0 or self.bin_height < 0:
            raise ValueError("bin_inner and bin_wall must be > 0, bin_height >= 0 (0: no bin)")
        if self.noise_a < 0 or self.noise_b < 0:
            raise ValueError("noise_a and noise_b must be >= 0")
        for k in ("edge_hole_prob", "reflective_fraction", "reflective_hole_prob"):
            if not 0.0 <= getattr(self, k) <= 1.0:
                raise ValueError(f"{k} must be in [0, 1], got {getattr(self, k)!r}")
        if int(self.place_tries) < 1:
            raise ValueError("place_tries must be >= 1")
        if not 0.0 <= self.hole_fraction < 1.0:
            raise ValueError(f"hole_fraction must be in [0, 1), got {self.hole_fraction!r}")
        if not self.hole_blob_px > 0:
            raise ValueError(f"hole_blob_px must be > 0, got {self.hole_blob_px!r}")
        ids = self.transparent_objects
        ids = (ids,) if isinstance(ids, str) else tuple(str(x) for x in ids)
        object.__setattr__(self, "transparent_objects", ids)
        for k in ("transparent_fraction", "transparent_p0", "transparent_p_through",
                  "transparent_alpha", "background_hole_prob"):
            if not 0.0 <= getattr(self, k) <= 1.0:
                raise ValueError(f"{k} must be in [0, 1], got {getattr(self, k)!r}")
        if not self.transparent_k > 0:
            raise ValueError(f"transparent_k must be > 0, got {self.transparent_k!r}")
        for k in ("transparent_noise_scale", "transparent_specular", "background_specular"):
            if not getattr(self, k) >= 0:
                raise ValueError(f"{k} must be >= 0, got {getattr(self, k)!r}")
        if not 0.0 <= self.background_glare_deg <= 90.0:
            raise ValueError(f"background_glare_deg must be in [0, 90], got "
                             f"{self.background_glare_deg!r}")
        tint = tuple(float(x) for x in self.transparent_tint)
        if len(tint) != 3 or not all(0.0 <= x <= 1.0 for x in tint):
            raise ValueError(f"transparent_tint must be 3 numbers in [0, 1], got "
                             f"{self.transparent_tint!r}")
        object.__setattr__(self, "transparent_tint", tint)
        bgs = self.backgrounds
        bgs = (bgs,) if isinstance(bgs, str) else tuple(str(x) for x in bgs)
        for b in (self.background, *bgs):
            if b not in BACKGROUNDS:
                raise ValueError(f"background must be one of {BACKGROUNDS}, got {b!r}")
        object.__setattr__(self, "backgrounds", bgs)
        from graspforge.stages.scene.stacking import DEFORMABLE_KINDS, LAYOUT_TYPES

        lays = self.layouts
        lays = (lays,) if isinstance(lays, str) else tuple(str(x) for x in lays)
        for lay in (self.layout, *lays):
            if lay not in ("scatter", *LAYOUT_TYPES):
                raise ValueError(f"layout must be 'scatter' or one of {LAYOUT_TYPES}, got {lay!r}")
        object.__setattr__(self, "layouts", lays)
        kinds = self.deformable_kinds
        kinds = (kinds,) if isinstance(kinds, str) else tuple(str(x) for x in kinds)
        if not kinds or any(k not in DEFORMABLE_KINDS for k in kinds):
            raise ValueError(f"deformable_kinds must be a non-empty subset of {DEFORMABLE_KINDS}, "
                             f"got {self.deformable_kinds!r}")
        object.__setattr__(self, "deformable_kinds", kinds)
        if self.layout_seed is not None:
            if isinstance(self.layout_seed, bool) or int(self.layout_seed) != self.layout_seed \
                    or self.layout_seed < 0:
                raise ValueError(f"layout_seed must be a non-negative integer, got {self.layout_seed!r}")
            object.__setattr__(self, "layout_seed", int(self.layout_seed))
        if int(self.sheet_grid) < 8:  # coarser grids leave a glove's or mask's outline no cell
            raise ValueError(f"sheet_grid must be >= 8, got {self.sheet_grid!r}")
        fa = tuple(float(x) for x in self.fold_amplitude_m)
        if len(fa) != 2 or not 0.0 <= fa[0] <= fa[1]:
            raise ValueError(f"fold_amplitude_m must be (lo, hi) with 0 <= lo <= hi, got {fa!r}")
        object.__setattr__(self, "fold_amplitude_m", fa)
        if not self.sheet_thickness_m >= 0:
            raise ValueError(f"sheet_thickness_m must be >= 0, got {self.sheet_thickness_m!r}")
        oc = []
        for row in self.object_classes:
            if len(row) != 3:
                raise ValueError(f"object_classes rows are (object_id, class, material), got {row!r}")
            oc.append(tuple("" if x is None else str(x) for x in row))
        object.__setattr__(self, "object_classes", tuple(oc))
        if self.distractor is None:
            return
        if self.distractor not in DISTRACTOR_DEFAULTS:
            raise ValueError(f"distractor must be None or one of {sorted(DISTRACTOR_DEFAULTS)}, "
                             f"got {self.distractor!r}")
        size, height = DISTRACTOR_DEFAULTS[self.distractor]
        if self.distractor_size_m is not None:
            v = self.distractor_size_m
            size = ((float(v),) * 2 if np.ndim(v) == 0 else tuple(float(x) for x in v))
        if self.distractor_height_m is not None:
            height = float(self.distractor_height_m)
        if len(size) != 2 or min(size) <= 0:
            raise ValueError(f"distractor_size_m must be one or two sizes > 0, m, got {size!r}")
        if self.distractor == "turntable" and size[0] != size[1]:
            raise ValueError(f"a turntable is round: distractor_size_m must be one diameter, "
                             f"got {size!r}")
        if not 0.0 < height < self.camera_height_m:
            raise ValueError(f"distractor_height_m must be in (0, camera_height_m), got {height!r}")
        if not self.distractor_gap_m >= 0:
            raise ValueError(f"distractor_gap_m must be >= 0, got {self.distractor_gap_m!r}")
        object.__setattr__(self, "distractor_size_m", size)
        object.__setattr__(self, "distractor_height_m", height)

    @property
    def K(self) -> np.ndarray:
        """Intrinsics, float64 (3, 3)."""
        cx = (self.width - 1) / 2.0 if self.cx is None else float(self.cx)
        cy = (self.height - 1) / 2.0 if self.cy is None else float(self.cy)
        return np.array([[self.fx, 0.0, cx], [0.0, self.fy, cy], [0.0, 0.0, 1.0]])


# --------------------------------------------------------------------------- camera


def camera_pose(params: RenderParams) -> np.ndarray:
    """Camera → base transform of the virtual camera, float64 (4, 4).

    The camera looks at ``a = (bin_center, table_z)``. Its centre is at
    ``a + (0, −h tanθ, h)`` with ``h = camera_height_m`` and ``θ = camera_tilt_deg``; its axes
    (OpenCV) are ``z = unit(a − centre)``, ``x = +x_base``, ``y = z × x``. At θ = 0: z = −z_base,
    y = −y_base.
    """
    h = float(params.camera_height_m)
    th = math.radians(params.camera_tilt_deg)
    a = np.array([params.bin_center[0], params.bin_center[1], params.table_z])
    c = a + np.array([0.0, -h * math.tan(th), h])
    z = (a - c) / np.linalg.norm(a - c)
    x = np.array([1.0, 0.0, 0.0])
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, c
    return T


def pixel_rays(K: np.ndarray, width: int, height: int) -> np.ndarray:
    """Unit camera-frame directions through every pixel centre, float64 (H, W, 3).

    ``d ∝ K⁻¹ (u, v, 1)ᵀ`` with u the column, v the row (pixel centres at integers).
    """
    Ki = np.linalg.inv(np.asarray(K, dtype=np.float64))
    u = np.arange(width, dtype=np.float64)
    v = np.arange(height, dtype=np.float64)
    d = (Ki[:, 0][None, None, :] * u[None, :, None] + Ki[:, 1][None, None, :] * v[:, None, None]
         + Ki[:, 2][None, None, :])
    d /= np.linalg.norm(d, axis=2, keepdims=True)
    return d


def backproject(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Camera-frame points of a depth image, float64 (H, W, 3), m.

    ``p = z · K⁻¹ (u, v, 1)ᵀ`` for depth ``z`` (camera z, m); NaN depth gives NaN points.
    """
    depth = np.asarray(depth, dtype=np.float64)
    h, w = depth.shape
    Ki = np.linalg.inv(np.asarray(K, dtype=np.float64))
    u = np.arange(w, dtype=np.float64)
    v = np.arange(h, dtype=np.float64)
    r = (Ki[:, 0][None, None, :] * u[None, :, None] + Ki[:, 1][None, None, :] * v[:, None, None]
         + Ki[:, 2][None, None, :])
    r /= r[..., 2:3]  # K⁻¹(u, v, 1) has z = 1 for an upper-triangular K; normalise in general
    return r * depth[..., None]


# --------------------------------------------------------------------------- ray casting


class _Tables:
    """Planar float64 face normals and first vertices (the interface of ``HitTables``)."""

    __slots__ = ("n", "p")

    def __init__(self, normals: np.ndarray, p0: np.ndarray):
        self.n = tuple(np.ascontiguousarray(normals[:, i]) for i in range(3))
        self.p = tuple(np.ascontiguousarray(p0[:, i]) for i in range(3))


class _EmbreeScene:
    """An embree scene over float64 vertices, scaled like trimesh's wrapper (``scene``,
    ``origin``, ``scale``), so :func:`._geometry.first_hit_faces` can cast on it."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        self.origin = vertices.min(axis=0)
        diag = float(np.linalg.norm(np.ptp(vertices, axis=0)))
        self.scale = 100.0 / diag if diag > 0 else 1.0
        self.scene = rtcore_scene.EmbreeScene()
        TriangleMesh(scene=self.scene,
                     vertices=((vertices - self.origin) * self.scale).astype(np.float32),
                     indices=np.ascontiguousarray(faces, dtype=np.int32))


def _first_hits(isect, tab, o, d):
    """Embree's first hit of each ray, the distance recomputed in float64 and the hit face's
    normal; rays that miss (or hit behind the origin) get ``tri = −1``, ``t = NaN``.

    ``o`` and ``d``: 3 planar component arrays (origins, directions). Returns ``tri`` int64,
    ``t`` float64 and ``nrm`` (3 planar arrays)."""
    tri = np.asarray(first_hit_faces(isect, o, d), dtype=np.int64)
    t, _, nrm = hit_distance(tab, tri, o, d)
    miss = (tri < 0) | ~np.isfinite(t) | (t <= 0)
    tri[miss] = -1
    t[miss] = np.nan
    return tri, t, nrm


def _cast_pixels(isect, tab, K, cam_to_base, width, height):
    """One ray per pixel from the camera centre: hit triangle, camera depth, hit data.

    Returns tri int64 (H·W,), depth float64 (H·W,) (NaN miss), t (H·W,), the base-frame unit
    directions (3 planar arrays) and the hit face normals (3 planar arrays).
    """
    dc = pixel_rays(K, width, height).reshape(-1, 3)
    R = np.asarray(cam_to_base, dtype=np.float64)[:3, :3]
    c = np.asarray(cam_to_base, dtype=np.float64)[:3, 3]
    db = dc @ R.T
    d = tuple(np.ascontiguousarray(db[:, i]) for i in range(3))
    n = len(dc)
    o = tuple(np.broadcast_to(c[i], (n,)) for i in range(3))
    tri, t, nrm = _first_hits(isect, tab, o, d)
    depth = t * dc[:, 2]
    return tri, depth, t, d, nrm


def render_depth(mesh: trimesh.Trimesh, K: np.ndarray, cam_to_base: np.ndarray, width: int,
                 height: int) -> tuple[np.ndarray, np.ndarray]:
    """Noise-free depth of a base-frame mesh seen from a camera (one embree cast, all pixels).

    Parameters
    ----------
    mesh : trimesh.Trimesh
        Geometry in the base frame, m.
    K : float64 (3, 3)
        Intrinsics.
    cam_to_base : float64 (4, 4)
        Camera → base transform (OpenCV camera frame).
    width, height : int
        Image size, pixels.

    Returns
    -------
    depth : float64 (H, W)
        Camera z of the first hit through each pixel centre, m; NaN for a miss.
    tri : int64 (H, W)
        Index of the hit face of ``mesh``; −1 for a miss.
    """
    tri, depth, *_ = _cast_pixels(intersector(mesh), hit_tables(mesh), K, cam_to_base,
                                  width, height)
    return depth.reshape(height, width), tri.reshape(height, width)


# --------------------------------------------------------------------------- objects


def _digest(object_id: str, salt: str) -> np.ndarray:
    """32 hashed bytes of ``(salt, object_id)`` as uniform numbers in [0, 1), float64 (8,)."""
    h = hashlib.sha256(f"{salt}\0{object_id}".encode()).digest()
    return np.frombuffer(h, dtype="<u4").astype(np.float64) / 2.0**32


def is_reflective(object_id: str, fraction: float) -> bool:
    """Whether the object is rendered reflective: ``u(object_id) < fraction`` (hashed, stable)."""
    return bool(_digest(object_id, "reflective")[0] < fraction)


def is_transparent(object_id: str, params: RenderParams) -> bool:
    """Whether the object is rendered transparent: listed in ``params.transparent_objects``, or
    ``u(object_id) < params.transparent_fraction`` (hashed with the salt ``"transparent"``,
    independent of :func:`is_reflective`'s)."""
    if object_id in params.transparent_objects:
        return True
    return bool(params.transparent_fraction > 0
                and _digest(object_id, "transparent")[0] < params.transparent_fraction)


def scene_background(scene_id: str, params: RenderParams) -> str:
    """The table look of a scene: ``params.background``, or with ``params.backgrounds``
    non-empty the entry ``floor(u · len)`` with ``u`` hashed from the scene id (salt
    ``"background"``; no generator draw)."""
    if not params.backgrounds:
        return params.background
    u = _digest(scene_id, "background")[0]
    return params.backgrounds[min(int(u * len(params.backgrounds)), len(params.backgrounds) - 1)]


def _hsv_to_rgb(h: float, s: float, v: float) -> np.ndarray:
    import colorsys

    return np.array(colorsys.hsv_to_rgb(h, s, v))


def object_look(object_id: str) -> dict:
    """The procedural look of an object, a pure function of its id.

    Returns
    -------
    dict
        ``color_a``, ``color_b``: float64 (3,) RGB albedos in [0, 1]; ``pattern``: ``"stripes"``
        or ``"checker"``; ``period``: m; ``axis``: float64 (3,) unit stripe axis (object frame).
    """
    u = _digest(object_id, "look")
    a = _hsv_to_rgb(u[0], 0.35 + 0.55 * u[1], 0.45 + 0.5 * u[2])
    factor = 0.55 if u[3] < 0.5 else 1.35
    b = np.clip(a * factor + (0.0 if factor < 1 else 0.1), 0.0, 1.0)
    z = 2.0 * u[5] - 1.0
    phi = 2.0 * math.pi * u[6]
    r = math.sqrt(max(0.0, 1.0 - z * z))
    axis = np.array([r * math.cos(phi), r * math.sin(phi), z])
    return {"color_a": a, "color_b": b, "pattern": "stripes" if u[4] < 0.5 else "checker",
            "period": 0.008 + 0.032 * u[7], "axis": axis}


#: Per material (METHODS I1, ``material_looks``): hue range (None: any), saturation and value
#: ranges, the pattern, its period range (m) and the second colour's factor on the first.
_MATERIAL_LOOKS = {
    "metal": (None, (0.0, 0.12), (0.45, 0.75), "stripes", (0.002, 0.004), 1.15),   # brushed
    "plastic": (None, (0.60, 0.90), (0.60, 0.90), "checker", (0.040, 0.060), 0.92),  # near uniform
    "wood": ((0.06, 0.10), (0.45, 0.65), (0.50, 0.75), "stripes", (0.003, 0.008), 0.75),  # grain
    "paper": (None, (0.30, 0.80), (0.60, 0.90), "checker", (0.010, 0.025), None),  # print on white
    "fabric": (None, (0.30, 0.70), (0.35, 0.80), "checker", (0.002, 0.004), 0.80),  # weave
    "foam": ((0.12, 0.35), (0.50, 0.80), (0.70, 0.90), "checker", (0.0015, 0.0025), 0.92),  # pores
    "leather": ((0.05, 0.09), (0.50, 0.70), (0.25, 0.45), "checker", (0.001, 0.002), 0.85),
}


def material_look(object_id: str, material: str) -> dict:
    """The look of an object of a material (``material_looks``): the same keys as
    :func:`object_look`, with the colour statistics and texture scale of
    :data:`_MATERIAL_LOOKS` (hashed from the id, salt ``"material"``); an unlisted material
    (ceramic, glass, rubber, unknown) keeps :func:`object_look`."""
    spec = _MATERIAL_LOOKS.get(material)
    if spec is None:
        return object_look(object_id)
    hue, sat, val, pattern, period, factor = spec
    u = _digest(object_id, "material")
    h = u[0] if hue is None else hue[0] + (hue[1] - hue[0]) * u[0]
    a = _hsv_to_rgb(h, sat[0] + (sat[1] - sat[0]) * u[1], val[0] + (val[1] - val[0]) * u[2])
    b = np.full(3, 0.92) if factor is None else np.clip(a * factor, 0.0, 1.0)
    look = object_look(object_id)
    look.update(color_a=a, color_b=b, pattern=pattern,
                period=period[0] + (period[1] - period[0]) * u[3])
    return look


def _material_of(object_id: str, params: "RenderParams") -> str:
    for oid, _, mat in params.object_classes:
        if oid == object_id:
            return mat
    return "fabric" if object_id.split("-")[0] in _SHEET_KINDS and "-" in object_id else ""


def _look_of(object_id: str, params: "RenderParams") -> dict:
    if params.material_looks:
        return material_look(object_id, _material_of(object_id, params))
    return object_look(object_id)


def _reflective_of(object_id: str, params: "RenderParams") -> bool:
    """Reflective by the hashed fraction (random holes at ``reflective_hole_prob``)."""
    return is_reflective(object_id, params.reflective_fraction)


def _is_metal(object_id: str, params: "RenderParams") -> bool:
    """Made of metal with ``material_looks``: specular depth holes where the highlight is."""
    return bool(params.material_looks and _material_of(object_id, params) == "metal")


_SHEET_KINDS = ("cloth", "glove", "mask")


_STABLE_CACHE: "OrderedDict[bytes, tuple[np.ndarray, np.ndarray, np.ndarray]]" = OrderedDict()
_STABLE_CACHE_SIZE = 512


def _fingerprint(mesh: trimesh.Trimesh) -> bytes:
    hsh = hashlib.sha1(np.ascontiguousarray(mesh.vertices, dtype=np.float64).tobytes())
    hsh.update(np.ascontiguousarray(mesh.faces, dtype=np.int64).tobytes())
    return hsh.digest()


@dataclass(frozen=True)
class PoseParams:
    """Parameters of :func:`stable_poses`.

    Attributes
    ----------
    grid_m : float
        The convex hull's vertices are snapped to a grid of this pitch (m) before the stable
        poses are computed; 0 keeps the hull as it is. Round scans have hulls of thousands of
        tiny facets (a 16k-face racquetball: 16,000 facets, 21 s in ``compute_stable_poses``);
        at 1 mm the same hull has ~1,400 facets (0.4 s) and the poses of boxy objects keep
        their probabilities within a few per cent (near-spheres have no preferred pose anyway).
    """

    grid_m: float = 0.001


def stable_poses(mesh: trimesh.Trimesh, params: PoseParams = PoseParams()
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Stable resting rotations of a mesh and their probabilities (METHODS B1).

    ``trimesh.poses.compute_stable_poses`` on the mesh's convex hull (vertices snapped to
    ``params.grid_m``), with the mesh's centre of
    mass (:func:`._geometry.center_of_mass`; the hull's own centroid if that is not strictly
    inside the hull), no centre-of-mass sampling (deterministic). The result is kept in a
    bounded process-wide cache keyed by a hash of the mesh's vertices and faces (the cost is
    0.1–0.7 s for a 16k-face YCB mesh; the cache makes it once per object per process).

    Returns
    -------
    rotations : float64 (P, 3, 3)
        Object → table-aligned rotations (the object rests on a plane z = const after it).
    probs : float64 (P,)
        Probabilities, normalised to sum 1, decreasing.
    hull_vertices : float64 (V, 3)
        Vertices of the convex hull, object frame, m.
    """
    key = _fingerprint(mesh) + repr(params.grid_m).encode()
    hit = _STABLE_CACHE.get(key)
    if hit is not None:
        _STABLE_CACHE.move_to_end(key)
        return hit
    try:
        with np.errstate(all="ignore"):
            hull = mesh.convex_hull
            if params.grid_m > 0:
                snapped = np.unique(np.round(hull.vertices / params.grid_m) * params.grid_m, axis=0)
                hull = trimesh.convex.convex_hull(snapped)
            vol = float(hull.volume)
    except Exception as exc:  # qhull failure on flat/degenerate geometry
        raise BadInput(f"no convex hull (flat or degenerate mesh?): {exc}") from None
    ext = np.ptp(np.asarray(mesh.vertices), axis=0)
    if not vol > 0 or ext.min() <= 1e-6 * ext.max():
        raise BadInput("flat mesh: its convex hull has no volume, so it has no stable pose")
    com, _ = center_of_mass(mesh)
    dots = np.einsum("ij,ij->i", com - hull.triangles_center, hull.face_normals)
    if not np.all(dots < 0):  # compute_stable_poses loops forever on a com outside the hull
        com = np.asarray(hull.center_mass, dtype=np.float64)
        dots = np.einsum("ij,ij->i", com - hull.triangles_center, hull.face_normals)
        if not np.all(dots < 0):
            raise BadInput("degenerate mesh: no centre of mass strictly inside its convex hull")
    T, P = trimesh.poses.compute_stable_poses(hull, center_mass=com, sigma=0.0, n_samples=1,
                                              seed=0)
    if len(P) == 0:
        raise BadInput("no stable pose found for the mesh")
    P = np.asarray(P, dtype=np.float64)
    out = (np.asarray(T, dtype=np.float64)[:, :3, :3].copy(), P / P.sum(),
           np.asarray(hull.vertices, dtype=np.float64).copy())
    _STABLE_CACHE[key] = out
    while len(_STABLE_CACHE) > _STABLE_CACHE_SIZE:
        _STABLE_CACHE.popitem(last=False)
    return out


def choose_objects(object_ids: list[str], params: RenderParams, rng: np.random.Generator
                   ) -> list[str]:
    """The objects of one scene: a count uniform in ``objects_per_scene`` (capped at the number
    of ids), drawn without replacement, in draw order."""
    lo, hi = params.objects_per_scene
    n = min(int(rng.integers(lo, hi + 1)), len(object_ids))
    idx = rng.choice(len(object_ids), size=n, replace=False)
    return [object_ids[i] for i in idx]


def _polygon(points: np.ndarray) -> np.ndarray:
    """Counter-clockwise 2-D convex hull vertices of ``points`` (N, 2)."""
    try:
        h = ConvexHull(points)
        return points[h.vertices]
    except Exception:  # degenerate footprint (a segment): its bounding box
        lo, hi = points.min(axis=0), points.max(axis=0) + 1e-9
        return np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]])


def _polygon_area(p: np.ndarray) -> float:
    x, y = p[:, 0], p[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def _separated(a: np.ndarray, b: np.ndarray, gap: float) -> bool:
    """Whether convex polygons ``a``, ``b`` are at least ``gap`` apart along some edge normal
    (separating-axis test; a positive answer is exact, a negative one means they are closer
    than ``gap`` along every edge normal, i.e. overlap or nearly touch)."""
    axes = []
    for p in (a, b):
        e = np.roll(p, -1, axis=0) - p
        nrm = np.stack([e[:, 1], -e[:, 0]], axis=1)
        ln = np.linalg.norm(nrm, axis=1)
        axes.append(nrm[ln > 0] / ln[ln > 0, None])
    ax = np.concatenate(axes)
    pa = a @ ax.T
    pb = b @ ax.T
    sep = (pa.max(axis=0) + gap <= pb.min(axis=0)) | (pb.max(axis=0) + gap <= pa.min(axis=0))
    return bool(sep.any())


def _slide(poly, t, xr, yr, footprints, gap, corner, steps: int = 10) -> np.ndarray:
    """Slide a feasible footprint position ``t`` toward the bin corner ``corner`` (signs of x
    and y), first along x then along y, as far as it stays feasible (bisection, ``steps`` halvings
    on each axis): a cheap packing that leaves room for the next objects."""
    t = np.array(t, dtype=np.float64)
    for ax, rng_ in ((0, xr), (1, yr)):
        end = rng_[1] if corner[ax] > 0 else rng_[0]
        ok, bad = 0.0, 1.0  # fractions of the way to ``end``
        start = t[ax]
        trial = t.copy()
        trial[ax] = end
        if all(_separated(poly + trial, q, gap) for q in footprints):
            t[ax] = end
            continue
        for _ in range(steps):
            mid = 0.5 * (ok + bad)
            trial[ax] = start + mid * (end - start)
            if all(_separated(poly + trial, q, gap) for q in footprints):
                ok = mid
            else:
                bad = mid
        t[ax] = start + ok * (end - start)
    return t


def _rot_z(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _place_objects(meshes: dict[str, trimesh.Trimesh], params: RenderParams,
                   rng: np.random.Generator, poses_of: dict | None = None
                   ) -> list[tuple[str, trimesh.Trimesh, np.ndarray]]:
    """Poses (object → base) of the objects that fit, in order (see the module docstring)."""
    cx, cy = params.bin_center
    hx, hy = params.bin_inner[0] / 2.0, params.bin_inner[1] / 2.0
    gap = float(params.place_clearance_m)
    # stable pose of every object first (draw order = the given order)
    chosen = []
    for oid, mesh in meshes.items():
        known = (poses_of or {}).get(oid)
        rots, probs, hv = known if known is not None else stable_poses(mesh)
        s = int(rng.choice(len(probs), p=probs))
        pv = hv @ rots[s].T
        chosen.append((oid, mesh, rots[s], hv, _polygon_area(_polygon(pv[:, :2]))))
    # place the largest footprints first (packs more objects), keep the given order in the output
    order = sorted(range(len(chosen)), key=lambda i: (-chosen[i][4], i))
    poses: dict[int, np.ndarray] = {}
    footprints: list[np.ndarray] = []
    for i in order:
        oid, mesh, base_rot, hv, _ = chosen[i]
        corner = np.where(rng.random(2) < 0.5, -1.0, 1.0)  # direction of the packing slide
        for _ in range(int(params.place_tries)):
            yaw, fx, fy = rng.random(3)
            R = _rot_z(2.0 * math.pi * yaw) @ base_rot
            pv = hv @ R.T
            lo, hi = pv[:, :2].min(axis=0), pv[:, :2].max(axis=0)
            xr = (cx - hx + gap - lo[0], cx + hx - gap - hi[0])
            yr = (cy - hy + gap - lo[1], cy + hy - gap - hi[1])
            if xr[0] > xr[1] or yr[0] > yr[1]:
                continue  # does not fit in the bin at this yaw
            t = np.array([xr[0] + fx * (xr[1] - xr[0]), yr[0] + fy * (yr[1] - yr[0]),
                          params.table_z - pv[:, 2].min()])
            base_poly = _polygon(pv[:, :2])
            poly = base_poly + t[:2]
            if all(_separated(poly, q, gap) for q in footprints):
                if params.pack:
                    t[:2] = _slide(base_poly, t[:2], xr, yr, footprints, gap, corner)
                    poly = base_poly + t[:2]
                pose = np.eye(4)
                pose[:3, :3], pose[:3, 3] = R, t
                poses[i] = pose
                footprints.append(poly)
                break
    placed = [(chosen[i][0], chosen[i][1], poses[i]) for i in range(len(chosen)) if i in poses]
    return placed


# --------------------------------------------------------------------------- scene geometry


def scene_layout(params: RenderParams) -> Layout:
    """The :class:`~graspforge.stages.scene.rgbd.Layout` of the params' table, bin (``bin_height``
    0: none) and distractor."""
    return Layout(table_z=float(params.table_z), bin_center=np.array(params.bin_center),
                  bin_inner=np.array(params.bin_inner), bin_height=float(params.bin_height),
                  bin_wall=float(params.bin_wall), distractor=distractor_geometry(params))


def distractor_geometry(params: RenderParams) -> tuple | None:
    """Where the params' distractor stands: ``(kind code, x, y, size_x, size_y, height)``
    (:attr:`~graspforge.stages.scene.rgbd.Layout.distractor`), or None without one.

    Placement (choice, no random draw): the ray through the right image border at the
    principal row (pixel column ``width − 0.5``, row ``cy``) meets the plane of the
    distractor's top (``table_z + height``) at ``P``; the footprint is centred at ``P`` (its
    top straddles the right border, half of it in view), pushed further along base +x (the
    camera's x axis, the image's right at every tilt) when needed so that it keeps
    ``distractor_gap_m`` to the outer face of the +x bin wall (the same with no bin: the
    placement rectangle plus ``bin_wall``). A distractor pushed that way may show only its
    inner side face (a robot base taller than the camera's view at that distance).
    """
    if params.distractor is None:
        return None
    sx, sy = params.distractor_size_m
    hgt = float(params.distractor_height_m)
    cam = camera_pose(params)
    K = params.K
    d = cam[:3, :3] @ (np.linalg.inv(K) @ np.array([params.width - 0.5, K[1, 2], 1.0]))
    c = cam[:3, 3]
    top = float(params.table_z) + hgt
    if not d[2] < 0:
        raise ValueError("the right image border does not look down: no distractor position")
    p = c + ((top - c[2]) / d[2]) * d
    x_min = (params.bin_center[0] + 0.5 * params.bin_inner[0] + params.bin_wall
             + params.distractor_gap_m + 0.5 * sx)
    code = Layout.DISTRACTOR_KINDS.index(params.distractor) + 1
    return (float(code), float(max(p[0], x_min)), float(p[1]), float(sx), float(sy), hgt)


def distractor_mesh(layout: Layout) -> trimesh.Trimesh | None:
    """The distractor of a layout as a base-frame mesh (its bottom on the table), or None: a
    turntable is a vertical cylinder of 64 facets around, a robot base a vertical box."""
    if layout.distractor is None:
        return None
    _, x, y, sx, sy, hgt = layout.distractor
    tf = np.eye(4)
    tf[:3, 3] = (x, y, float(layout.table_z) + 0.5 * hgt)
    if layout.distractor_kind == "turntable":
        return trimesh.creation.cylinder(radius=0.5 * sx, height=hgt,
                                         sections=_TURNTABLE_SECTIONS, transform=tf)
    return trimesh.creation.box(extents=(sx, sy, hgt), transform=tf)


def bin_walls(layout: Layout) -> trimesh.Trimesh:
    """The four wall boxes of a bin, base frame (bottoms on the table, no floor)."""
    cx, cy = (float(v) for v in layout.bin_center)
    ix, iy = (float(v) for v in layout.bin_inner)
    w, h, z0 = float(layout.bin_wall), float(layout.bin_height), float(layout.table_z)
    boxes = []
    for ext, off in (((ix + 2 * w, w, h), (0.0, iy / 2 + w / 2)),
                     ((ix + 2 * w, w, h), (0.0, -iy / 2 - w / 2)),
                     ((w, iy, h), (ix / 2 + w / 2, 0.0)),
                     ((w, iy, h), (-ix / 2 - w / 2, 0.0))):
        tf = np.eye(4)
        tf[:3, 3] = (cx + off[0], cy + off[1], z0 + h / 2)
        boxes.append(trimesh.creation.box(extents=ext, transform=tf))
    return trimesh.util.concatenate(boxes)


@functools.lru_cache(maxsize=16)
def _wall_arrays(table_z, center, inner, height, wall):
    """Vertices, faces and face normals of :func:`bin_walls` (cached per layout; read-only)."""
    m = bin_walls(Layout(table_z, np.array(center), np.array(inner), height, wall))
    out = (np.asarray(m.vertices, dtype=np.float64).copy(), np.asarray(m.faces).copy(),
           np.asarray(m.face_normals, dtype=np.float64).copy())
    for a in out:
        a.setflags(write=False)
    return out


def _table_quad(params: RenderParams) -> tuple[np.ndarray, np.ndarray]:
    cx, cy = params.bin_center
    s = float(params.table_half_size_m)
    z = float(params.table_z)
    v = np.array([[cx - s, cy - s, z], [cx + s, cy - s, z], [cx + s, cy + s, z],
                  [cx - s, cy + s, z]])
    return v, np.array([[0, 1, 2], [0, 2, 3]])


#: Owner codes of non-object faces (objects are 1..N).
_BIN, _TABLE, _DISTRACTOR = -1, -2, -3


def _build_scene(placed, params: RenderParams, skip=()):
    """Combined geometry: embree scene, face tables and per-face owner (k ≥ 1 object).

    ``skip``: labels k of placed objects to leave out (the others keep their label)."""
    verts, faces, normals, owner = [], [], [], []
    off = 0
    for k, (_, mesh, pose) in enumerate(placed, start=1):
        if k in skip:
            continue
        R, t = pose[:3, :3], pose[:3, 3]
        v = np.asarray(mesh.vertices, dtype=np.float64) @ R.T + t
        verts.append(v)
        faces.append(np.asarray(mesh.faces, dtype=np.int64) + off)
        normals.append(np.asarray(mesh.face_normals, dtype=np.float64) @ R.T)
        owner.append(np.full(len(mesh.faces), k, dtype=np.int16))
        off += len(v)
    parts = []
    if params.bin_height > 0:
        wv, wf, wn = _wall_arrays(float(params.table_z), params.bin_center, params.bin_inner,
                                  float(params.bin_height), float(params.bin_wall))
        parts.append((wv, wf, wn, _BIN))
    tv, tf = _table_quad(params)
    parts.append((tv, tf, np.tile([0.0, 0.0, 1.0], (2, 1)), _TABLE))
    dm = distractor_mesh(scene_layout(params))
    if dm is not None:
        parts.append((np.asarray(dm.vertices, dtype=np.float64), np.asarray(dm.faces),
                      np.asarray(dm.face_normals, dtype=np.float64), _DISTRACTOR))
    for v, f, n, code in parts:
        verts.append(v)
        faces.append(f + off)
        normals.append(n)
        owner.append(np.full(len(f), code, dtype=np.int16))
        off += len(v)
    V = np.concatenate(verts)
    F = np.concatenate(faces)
    tab = _Tables(np.concatenate(normals), V[F[:, 0]])
    isect = SimpleNamespace(_scene=_EmbreeScene(V, F))
    return isect, tab, np.concatenate(owner)


# --------------------------------------------------------------------------- shading, noise


def _light(params: RenderParams, rng: np.random.Generator) -> np.ndarray:
    az, el = rng.random(2)
    az *= 2.0 * math.pi
    lo, hi = params.light_elevation_deg
    el = math.radians(lo + el * (hi - lo))
    return np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])


def _shade(tri, t, d, nrm, label, placed, params: RenderParams, light: np.ndarray,
           c: np.ndarray, background: str = "patterned"):
    """Float RGB in [0, 1] of every pixel (flat shading, procedural albedo), (H·W, 3)."""
    n = len(tri)
    hit = tri >= 0
    nx, ny, nz = (np.where(hit, c, 0.0) for c in nrm)
    # turn normals toward the camera (open / thin meshes, back faces)
    flip = (nx * d[0] + ny * d[1] + nz * d[2]) > 0
    sgn = np.where(flip, -1.0, 1.0)
    lam = np.maximum(0.0, sgn * (nx * light[0] + ny * light[1] + nz * light[2]))
    shade = params.ambient + params.diffuse * lam
    tt = np.where(hit, t, 0.0)
    px, py, pz = (c[i] + tt * d[i] for i in range(3))
    albedo = np.zeros((n, 3))
    # table: two-tone 50 mm checker in the base frame
    tab = label == _TABLE
    if background == "patterned":
        chk = (np.floor(px[tab] / 0.05) + np.floor(py[tab] / 0.05)).astype(np.int64) & 1
        albedo[tab] = np.where(chk[:, None] == 1, [0.62, 0.55, 0.46], [0.52, 0.46, 0.38])
    else:
        albedo[tab] = _MATTE_RGB if background == "matte" else _GLOSSY_RGB
    albedo[label == _BIN] = [0.35, 0.42, 0.55]
    albedo[label == _DISTRACTOR] = [0.5, 0.5, 0.5]
    for k, (oid, _, pose) in enumerate(placed, start=1):
        sel = np.flatnonzero(label == k)
        if len(sel) == 0:
            continue
        R, tr = pose[:3, :3], pose[:3, 3]
        q = np.stack([px[sel] - tr[0], py[sel] - tr[1], pz[sel] - tr[2]], axis=1) @ R  # R^T p
        look = _look_of(oid, params)
        if look["pattern"] == "stripes":
            f = np.floor(q @ look["axis"] / look["period"]).astype(np.int64) & 1
        else:
            f = np.floor(q / look["period"]).astype(np.int64).sum(axis=1) & 1
        albedo[sel] = np.where(f[:, None] == 1, look["color_b"], look["color_a"])
    return albedo * np.where(hit, shade, 0.0)[:, None]


def _specular(nrm, d, light: np.ndarray) -> np.ndarray:
    """Blinn–Phong term ``max(0, n·h)^_SHININESS`` of flat faces (normal components ``nrm``,
    turned toward the camera) seen along unit directions ``d``; ``h = unit(l − d)``."""
    hx, hy, hz = light[0] - d[0], light[1] - d[1], light[2] - d[2]
    hn = np.sqrt(hx * hx + hy * hy + hz * hz)
    hn[hn == 0] = 1.0
    nd = nrm[0] * d[0] + nrm[1] * d[1] + nrm[2] * d[2]
    sgn = np.where(nd > 0, -1.0, 1.0)
    nh = sgn * (nrm[0] * hx + nrm[1] * hy + nrm[2] * hz) / hn
    return np.maximum(nh, 0.0) ** _SHININESS


def _table_gloss(d, label, light: np.ndarray, params: RenderParams):
    """Specular term (weighted) and glare holes of a reflective table at the pixels of
    ``label == _TABLE``: the table normal is +z, the mirror direction of a ray ``d`` is
    ``(dx, dy, −dz)``; glare where its angle to the light is below ``background_glare_deg``."""
    tab = label == _TABLE
    n = len(label)
    spec = params.background_specular * _specular(
        (np.zeros(n), np.zeros(n), np.ones(n)), d, light)
    cosm = d[0] * light[0] + d[1] * light[1] - d[2] * light[2]
    glare = cosm >= math.cos(math.radians(params.background_glare_deg))
    return np.where(tab, spec, 0.0), tab & glare


def _edge_pixels(depth: np.ndarray, jump: float) -> np.ndarray:
    """Pixels with a 4-neighbour more than ``jump`` away in depth, or a valid/miss border."""
    z = np.where(np.isfinite(depth), depth, np.inf)
    e = np.zeros(depth.shape, dtype=bool)
    with np.errstate(invalid="ignore"):
        dh = np.abs(z[:, 1:] - z[:, :-1])
        dv = np.abs(z[1:, :] - z[:-1, :])
    jh = (dh > jump) & ~(np.isinf(z[:, 1:]) & np.isinf(z[:, :-1]))
    jv = (dv > jump) & ~(np.isinf(z[1:, :]) & np.isinf(z[:-1, :]))
    e[:, 1:] |= jh
    e[:, :-1] |= jh
    e[1:, :] |= jv
    e[:-1, :] |= jv
    return e & np.isfinite(depth)


def add_sensor_noise(depth: np.ndarray, *, reflective: np.ndarray | None, params: RenderParams,
                     rng: np.random.Generator) -> np.ndarray:
    """The sensor model of the module docstring applied to a noise-free depth image.

    Parameters
    ----------
    depth : float (H, W)
        Noise-free camera z, m; NaN for a miss.
    reflective : bool (H, W) or None
        Pixels of reflective objects.
    params : RenderParams
        ``noise_a``, ``noise_b``, ``edge_jump_m``, ``edge_hole_prob``, ``reflective_hole_prob``,
        ``depth_range_m``.
    rng : numpy.random.Generator
        Draws, in order: the Gaussian noise (H, W) if σ can be > 0, one uniform (H, W) for the
        edge holes if ``edge_hole_prob > 0``, one for the reflective holes if
        ``reflective_hole_prob > 0`` and ``reflective`` has any pixel.

    Returns
    -------
    float32 (H, W)
        Noisy depth, m, NaN = invalid.
    """
    out, holes = _sensor_noise(depth, reflective=reflective, params=params, rng=rng)
    out[holes | _out_of_range(out, params)] = np.nan
    return out.astype(np.float32)


def _out_of_range(z: np.ndarray, params: RenderParams) -> np.ndarray:
    """Depths outside ``depth_range_m`` (NaN included)."""
    lo, hi = params.depth_range_m
    with np.errstate(invalid="ignore"):
        return ~((z >= lo) & (z <= hi))


def _sensor_noise(depth, *, reflective, params: RenderParams, rng: np.random.Generator):
    """:func:`add_sensor_noise` before the holes are set: the noisy float64 depth and the
    edge and reflective holes (the range test is left to the caller)."""
    z = np.asarray(depth, dtype=np.float64)
    edges = _edge_pixels(z, float(params.edge_jump_m)) if params.edge_hole_prob > 0 else None
    out = z.copy()
    if params.noise_a > 0 or params.noise_b > 0:
        sigma = params.noise_a + params.noise_b * np.square(np.nan_to_num(z))
        out += rng.standard_normal(z.shape) * sigma
    holes = np.zeros(z.shape, dtype=bool)
    if edges is not None:
        holes |= edges & (rng.random(z.shape) < params.edge_hole_prob)
    if reflective is not None and params.reflective_hole_prob > 0 and reflective.any():
        holes |= reflective & (rng.random(z.shape) < params.reflective_hole_prob)
    return out, holes


def add_depth_holes(depth: np.ndarray, *, params: RenderParams,
                    rng: np.random.Generator) -> np.ndarray:
    """Structured-light style dropouts: remove ``hole_fraction`` of the valid pixels as blobs.

    A white-noise image (``rng.standard_normal((H, W))``) is smoothed with
    ``scipy.ndimage.gaussian_filter`` (σ = ``hole_blob_px``, ``mode="reflect"``); the
    ``round(hole_fraction · n_valid)`` valid pixels where the smoothed field is highest become
    NaN (the field thresholded at its ``1 − hole_fraction`` quantile over the valid pixels):
    exactly that share of the valid pixels, in spatially correlated blobs whose size scales
    with ``hole_blob_px``, independent of the scene content.

    Parameters
    ----------
    depth : float (H, W)
        Depth, m, NaN = invalid (the output of :func:`add_sensor_noise`).
    params : RenderParams
        ``hole_fraction``, ``hole_blob_px``.
    rng : numpy.random.Generator
        One ``standard_normal((H, W))`` draw if ``hole_fraction > 0``, none otherwise.

    Returns
    -------
    float32 (H, W)
        A copy with the holes; ``depth`` as float32 when ``hole_fraction == 0``.
    """
    out = np.array(depth, dtype=np.float32)
    if params.hole_fraction <= 0:
        return out
    from scipy.ndimage import gaussian_filter

    field = gaussian_filter(rng.standard_normal(out.shape), sigma=float(params.hole_blob_px),
                            mode="reflect")
    idx = np.flatnonzero(np.isfinite(out))
    k = int(round(float(params.hole_fraction) * len(idx)))
    if k > 0:
        vals = field.reshape(-1)[idx]
        out.reshape(-1)[idx[np.argpartition(-vals, k - 1)[:k]]] = np.nan
    return out


# --------------------------------------------------------------------------- the scene


def render_scene(meshes: dict[str, trimesh.Trimesh], *, scene_id: str, params: RenderParams,
                 rng: np.random.Generator, timings: dict | None = None,
                 poses: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] | None = None) -> Frame:
    """Render one bin scene of the given objects (METHODS B1; see the module docstring).

    Parameters
    ----------
    meshes : dict object_id → trimesh.Trimesh
        The objects to place, in order (object frame, m; prepared by ``objects``). The caller
        chooses them (e.g. with :func:`choose_objects`).
    scene_id : str
        The frame id.
    params : RenderParams
    rng : numpy.random.Generator
        All randomness of the scene (order in the module docstring).
    timings : dict or None
        If given, filled with seconds per phase: ``place``, ``build`` (combined geometry and
        embree scene), ``cast`` (ray cast and float64 distances), ``shade``, ``noise``.
    poses : dict object_id → (rotations, probs, hull_vertices) or None
        Precomputed :func:`stable_poses` of some objects (the pipeline stores them once per
        object); the others are computed here.

    Returns
    -------
    Frame
        ``color`` uint8 (H, W, 3); ``depth`` float32 (H, W), noisy, NaN holes; ``masks`` int16
        (H, W), k ≥ 1 for ``objects[k − 1]`` (placed objects only: an object that does not fit
        is dropped), 0 for bin, table, distractor and misses; ``objects`` with poses object →
        base (the distractor is not an object); ``layout`` (with the distractor);
        ``cam_to_base``; ``K``; ``depth_true`` float32 (H, W), the noise-free depth of the
        first hit (transparent surfaces included); ``info["background"]``, the table look;
        ``SceneObject.transparent``.

    Raises
    ------
    BadInput
        A mesh without a stable pose (flat or degenerate).
    """
    tm = {}
    t0 = time.perf_counter()
    K = params.K
    cam = camera_pose(params)
    c = cam[:3, 3]
    w, h = int(params.width), int(params.height)
    bg = scene_background(scene_id, params)
    # trials of one layout: the light and the placement from the layout's own generator
    place_rng = rng if params.layout_seed is None else np.random.default_rng(params.layout_seed)
    light = _light(params, place_rng)
    if params.layout == "scatter":
        placed = _place_objects(meshes, params, place_rng, poses)
        stacked = None
    else:
        from graspforge.stages.scene.stacking import build_stacked

        stacked = build_stacked(meshes, params.layout, params, place_rng, poses)
        placed = [(it.object_id, it.mesh, it.pose) for it in stacked]
    t1 = time.perf_counter()
    tm["place"] = t1 - t0
    isect, tab, owner = _build_scene(placed, params)
    t2 = time.perf_counter()
    tm["build"] = t2 - t1
    tri, depth, t, d, nrm = _cast_pixels(isect, tab, K, cam, w, h)
    t3 = time.perf_counter()
    tm["cast"] = t3 - t2
    label = np.where(tri >= 0, owner[np.maximum(tri, 0)], 0).astype(np.int16)
    rgb = _shade(tri, t, d, nrm, label, placed, params, light, c, background=bg)
    glare = None
    if bg == "reflective":
        spec, glare = _table_gloss(d, label, light, params)
        rgb += spec[:, None]
    # transparent objects: the surface behind (one cast without them), then the colour blend
    trans_ids = [k for k, (oid, _, _) in enumerate(placed, start=1) if is_transparent(oid, params)]
    tsel = (np.flatnonzero(np.isin(label, trans_ids)) if trans_ids
            else np.zeros(0, dtype=np.int64))
    behind = None
    if len(tsel):
        behind = _behind(placed, trans_ids, tsel, d, nrm, cam, params, light, bg)
        a = float(params.transparent_alpha)
        rgb[tsel] = ((1.0 - a) * behind["rgb"] + a * np.asarray(params.transparent_tint)
                     + params.transparent_specular * behind["spec"][:, None])
    t4 = time.perf_counter()
    tm["shade"] = t4 - t3
    refl_ids = [k for k, (oid, _, _) in enumerate(placed, start=1) if _reflective_of(oid, params)]
    metal_ids = [k for k, (oid, _, _) in enumerate(placed, start=1) if _is_metal(oid, params)]
    metal_holes = None
    if metal_ids:  # specular holes on metal: where the Blinn-Phong highlight is strong (no draw)
        metal_holes = (np.isin(label, metal_ids)
                       & (_specular(nrm, d, light) > params.metal_glare)).reshape(h, w)
    masks = np.maximum(label, 0).reshape(h, w)
    reflective = np.isin(masks, refl_ids) if refl_ids else None
    zt = depth.reshape(h, w)
    noisy, sensor_holes = _sensor_noise(zt, reflective=reflective, params=params, rng=rng)
    noisy[sensor_holes | _out_of_range(noisy, params)] = np.nan
    if metal_holes is not None:
        noisy[metal_holes] = np.nan
    noisy = noisy.astype(np.float32)
    rgb = rgb.astype(np.float32)
    rgb *= np.float32(255.0)
    if params.color_noise > 0:
        noise = rng.standard_normal(rgb.shape, dtype=np.float32)
        noise *= np.float32(params.color_noise)
        rgb += noise
    np.rint(rgb, out=rgb)
    np.clip(rgb, 0, 255, out=rgb)
    color = rgb.astype(np.uint8).reshape(h, w, 3)
    before = noisy
    noisy = add_depth_holes(noisy, params=params, rng=rng)  # draws after the colour noise
    # new draws only after every draw above
    if bg == "reflective":
        holes = glare.reshape(h, w)
        if params.background_hole_prob > 0:
            holes = holes | ((masks == 0) & (label.reshape(h, w) == _TABLE)
                             & (rng.random((h, w)) < params.background_hole_prob))
        noisy[holes] = np.nan
    if len(tsel):
        earlier = (sensor_holes.reshape(-1)[tsel]
                   | (np.isfinite(before.reshape(-1)[tsel]) & np.isnan(noisy.reshape(-1)[tsel])))
        noisy.reshape(-1)[tsel] = _transparent_depth(depth[tsel], behind, earlier, params, rng)
    tm["noise"] = time.perf_counter() - t4
    if timings is not None:
        timings.update(tm)
    classes = {oid: (cls, mat) for oid, cls, mat in params.object_classes}
    objects, sheets = [], {}
    for k, (oid, mesh, pose) in enumerate(placed):
        it = None if stacked is None else stacked[k]
        if it is not None and it.deformable:
            cls, mat = it.kind, "fabric"
            sheets[oid] = mesh
        else:
            cls, mat = classes.get(oid, ("", ""))
        objects.append(SceneObject(oid, pose, _reflective_of(oid, params), is_transparent(oid, params),
                                   object_class=cls, material=mat,
                                   deformable=bool(it is not None and it.deformable),
                                   rests_on=() if it is None else tuple(it.rests_on)))
    info = {"background": bg}
    if params.layout != "scatter":
        info["layout"] = params.layout
    return Frame(frame_id=scene_id, color=color, depth=noisy, K=K, cam_to_base=cam,
                 masks=masks.astype(np.int16), objects=objects, layout=scene_layout(params),
                 info=info, depth_true=zt.astype(np.float32), sheets=sheets)


def _behind(placed, trans_ids, tsel, d, nrm, cam, params: RenderParams, light, bg) -> dict:
    """What the pixels ``tsel`` (first hit on a transparent object) see behind it: one embree
    cast of their rays against the scene without the transparent objects.

    Returns a dict of float64 arrays over ``tsel``: ``depth`` (camera z of the surface behind,
    NaN where the ray then misses), ``label`` (its owner code, 0 for a miss), ``rgb`` (its
    shaded colour, (n, 3)), ``spec`` (the specular term of the transparent face) and ``cos``
    (``|cos θ|`` between the ray and the transparent face's normal)."""
    isect_b, tab_b, owner_b = _build_scene(placed, params, skip=set(trans_ids))
    c = cam[:3, 3]
    ds = tuple(np.ascontiguousarray(x[tsel]) for x in d)
    n = len(tsel)
    o = tuple(np.broadcast_to(c[i], (n,)) for i in range(3))
    tri_b, t_b, nrm_b = _first_hits(isect_b, tab_b, o, ds)
    axis = cam[:3, 2]
    dz = ds[0] * axis[0] + ds[1] * axis[1] + ds[2] * axis[2]
    label_b = np.where(tri_b >= 0, owner_b[np.maximum(tri_b, 0)], 0).astype(np.int16)
    rgb_b = _shade(tri_b, t_b, ds, nrm_b, label_b, placed, params, light, c, background=bg)
    if bg == "reflective":
        rgb_b += _table_gloss(ds, label_b, light, params)[0][:, None]
    nt = tuple(x[tsel] for x in nrm)
    cos = np.abs(nt[0] * ds[0] + nt[1] * ds[1] + nt[2] * ds[2])
    return {"depth": t_b * dz, "label": label_b, "rgb": rgb_b, "spec": _specular(nt, ds, light),
            "cos": np.minimum(cos, 1.0)}


def _transparent_depth(z, behind: dict, earlier: np.ndarray, params: RenderParams,
                       rng: np.random.Generator) -> np.ndarray:
    """Sensor depth at transparent pixels (module docstring): draws ``rng.random(n)`` (invalid),
    ``rng.random(n)`` (see-through), ``rng.standard_normal(n)`` (noise), in this order.

    ``z``: true depth of the transparent surface; ``earlier``: pixels already holes (edge,
    reflective, hole field), kept NaN. Returns float32 (n,)."""
    n = len(z)
    u_inv = rng.random(n)
    u_thr = rng.random(n)
    g = rng.standard_normal(n)
    p0, k = float(params.transparent_p0), float(params.transparent_k)
    p_inv = p0 + (1.0 - p0) * (1.0 - behind["cos"]) ** k
    zb = behind["depth"]
    a, b = float(params.noise_a), float(params.noise_b)
    through = u_thr < params.transparent_p_through
    sig = np.where(through, a + b * np.square(np.nan_to_num(zb)),
                   params.transparent_noise_scale * (a + b * np.square(z)))
    out = np.where(through, zb, z) + sig * g
    out[(u_inv < p_inv) | earlier | _out_of_range(out, params)] = np.nan
    return out.astype(np.float32)
