"""The descriptor registry (METHODS B3): every scene descriptor's name, group, physical origin
and compute-cost class.

``origin`` names what a descriptor measures independently of its scale: descriptors of one
origin at different radii form a correlation family (screening groups them). ``cost`` is the
compute-cost class of the group that produces it (screening measures the time of any subset by
the groups it needs).
"""
from __future__ import annotations

from dataclasses import dataclass

__all__ = ["Descriptor", "GROUPS", "REGISTRY", "RADII_PX", "CONTACT_RADII_PX", "names", "by_group"]

#: The five groups of METHODS B3.
GROUPS = {
    "a": "appearance: colour and texture statistics at several radii",
    "d": "depth edges: discontinuity and symmetry along the jaw lines, hole ratio",
    "g": "geometry: normals, curvature and plane-fit residual at several radii",
    "q": "antipodal: normal-to-closing-direction angles at the jaw contacts, width vs extent",
    "r": "reachability and clearance: finger clearance, bin walls, neighbours, tilt, workspace",
}


@dataclass(frozen=True)
class Descriptor:
    """One descriptor.

    Attributes
    ----------
    name : str
        Column name in the ``descriptors`` dataset, ``<group>_<origin>[_r<radius>]``.
    group : str
        One of :data:`GROUPS`.
    origin : str
        Physical origin (correlation family).
    cost : str
        Compute-cost class (``"cheap"``, ``"medium"``, ``"expensive"``).
    unit : str
        Unit of the value (``"m"``, ``"rad"``, ``"1"`` …).
    description : str
    """

    name: str
    group: str
    origin: str
    cost: str
    unit: str
    description: str


#: Window radii of the multi-scale descriptors, px: a window of radius ``r`` is the
#: ``(2r + 1)²`` square centred on the pixel (clipped to the image).
RADII_PX: tuple[int, ...] = (4, 8, 16, 32)
#: Window radii of the contact-normal fits of group q, px.
CONTACT_RADII_PX: tuple[int, ...] = (4, 8, 16)

# (group, origin, unit, description, radii or None); the cost class is the group's
# Cost classes from bench/bench_descriptors.py: every group stands alone at ~50-70 ms per
# 640x480 frame, dominated by its shared integral images (colour for a, depth for d, g, q, r);
# r adds the most own work (segmentation, KD-trees). Screening should use the measured
# DescriptorResult.seconds; the classes are a coarse label.
_COST = {"a": "medium", "d": "medium", "g": "medium", "q": "medium", "r": "expensive"}

_SPECS: tuple[tuple[str, str, str, str, tuple[int, ...] | None], ...] = (
    # a: appearance, colour only (values in [0, 1] of full scale)
    ("a", "red", "1", "mean red in the window", RADII_PX),
    ("a", "green", "1", "mean green in the window", RADII_PX),
    ("a", "blue", "1", "mean blue in the window", RADII_PX),
    ("a", "intensity_std", "1", "standard deviation of the luma (Rec. 601) in the window", RADII_PX),
    ("a", "gradient", "1/px", "mean luma gradient magnitude (central differences) in the window",
     RADII_PX),
    ("a", "saturation", "1", "mean HSV saturation (max - min)/max in the window", RADII_PX),
    ("a", "contrast", "1", "centre-surround contrast |mean luma(r) - mean luma(2r)|", RADII_PX),
    ("a", "jaw_intensity_diff", "1",
     "|mean luma at jaw end 1 - at jaw end 2| (windows of radius 4 px)", None),
    ("a", "line_intensity_std", "1", "luma standard deviation along the closing line", None),
    # d: depth edges, camera-frame depth only
    ("d", "jaw_jump_min", "m", "smaller depth jump (jaw end - centre, camera z) of the two jaw ends",
     None),
    ("d", "jaw_jump_max", "m", "larger depth jump of the two jaw ends", None),
    ("d", "jaw_asymmetry", "m", "|jump at jaw end 1 - jump at jaw end 2|", None),
    ("d", "profile_symmetry", "m",
     "mean |z(s) - z(-s)| of the depth profile along the closing line (0 = mirror symmetric)",
     None),
    ("d", "line_jump_max", "m", "largest step between neighbouring samples of the closing line",
     None),
    ("d", "line_jump_count", "1", "steps larger than the line-jump threshold along the closing line",
     None),
    ("d", "line_mean", "m", "mean depth along the closing line relative to the centre depth", None),
    ("d", "line_std", "m", "standard deviation of the depth along the closing line", None),
    ("d", "jawline_mean_min", "m",
     "smaller mean relative depth of the two jaw lines (finger-width segments at the jaw ends)",
     None),
    ("d", "jawline_mean_max", "m", "larger mean relative depth of the two jaw lines", None),
    ("d", "jawline_std_max", "m", "larger depth standard deviation of the two jaw lines", None),
    ("d", "line_hole_ratio", "1", "fraction of closing-line samples without valid depth", None),
    ("d", "center_depth", "m", "depth (camera z) of the surface at the centre pixel", None),
    ("d", "hole_ratio", "1", "fraction of window pixels without valid depth", RADII_PX),
    ("d", "edge_density", "1", "fraction of window pixels at a depth edge (step > threshold)",
     RADII_PX),
    ("d", "depth_std", "m", "standard deviation of the valid depth in the window", RADII_PX),
    ("d", "prominence", "m",
     "mean valid depth of the window minus the centre depth (> 0: centre nearer, a bump)",
     RADII_PX),
    # g: geometry, camera-frame depth only (PCA plane fit of the back-projected window points)
    ("g", "normal_x", "1", "x of the fitted plane normal (camera frame, toward the camera)",
     RADII_PX),
    ("g", "normal_y", "1", "y of the fitted plane normal (camera frame)", RADII_PX),
    ("g", "normal_z", "1", "z of the fitted plane normal (camera frame)", RADII_PX),
    ("g", "tilt", "rad", "angle between the plane normal and the reversed approach", RADII_PX),
    ("g", "residual", "m", "RMS distance of the window points to the plane (sqrt of the least "
     "covariance eigenvalue)", RADII_PX),
    ("g", "curvature", "1", "surface variation: least eigenvalue / eigenvalue sum", RADII_PX),
    ("g", "plane_offset", "m",
     "signed distance of the centre surface point from the plane (> 0 toward the camera)",
     RADII_PX),
    ("g", "normal_spread", "rad",
     "angle between the plane normals at the smallest and the largest radius", None),
    # q: antipodal, camera-frame depth only (plus the static masks for the extent)
    ("q", "angle_min", "rad",
     "smaller unsigned angle between a jaw contact's normal line and the closing axis",
     CONTACT_RADII_PX),
    ("q", "angle_max", "rad", "larger contact normal-to-axis angle", CONTACT_RADII_PX),
    ("q", "angle_sum", "rad", "sum of the two contact normal-to-axis angles", CONTACT_RADII_PX),
    ("q", "opposition", "rad",
     "angle between n1 and -n2 of the contact normals (0 = exactly opposed)", CONTACT_RADII_PX),
    ("q", "contact_width", "m", "distance between the two jaw contacts", None),
    ("q", "width_ratio", "1", "contact width / opening", None),
    ("q", "extent", "m",
     "object extent along the closing axis through the centre (mask, else depth segmentation)",
     None),
    ("q", "extent_margin", "m", "opening - object extent", None),
    ("q", "extent_ratio", "1", "object extent / opening", None),
    ("q", "opening", "m", "jaw opening of the candidate", None),
    ("q", "contacts_found", "1", "jaw contacts found along the closing line (0, 1 or 2)", None),
    ("q", "contact_offset", "m",
     "|offset of the contacts' midpoint from the centre along the closing axis|", None),
    ("q", "contact_height_diff", "m", "|height difference of the two contacts along the approach|",
     None),
    # r: reachability and clearance, depth and cam_to_base (base-frame quantities)
    ("r", "clearance_min", "m",
     "least free height below the fingertips over both finger footprints (< 0: collision)", None),
    ("r", "clearance_max", "m", "least free height below the fingertips of the freer finger", None),
    ("r", "clearance_mean", "m", "mean free height below the fingertips over both footprints",
     None),
    ("r", "palm_clearance", "m", "least free height below the palm footprint", None),
    ("r", "bin_wall_margin", "m",
     "least signed distance of the finger corners to the bin walls (> 0 inside)", None),
    ("r", "bin_wall_margin_center", "m", "signed distance of the centre to the bin walls", None),
    ("r", "wall_top_margin", "m", "fingertip height above the bin wall tops", None),
    ("r", "neighbor_distance", "m",
     "horizontal distance of the centre to the nearest other object (capped)", None),
    ("r", "neighbor_distance_fingers", "m",
     "horizontal distance of the nearer finger to the nearest other object (capped)", None),
    ("r", "approach_tilt", "rad", "angle between the approach and -z of the base frame", None),
    ("r", "workspace_margin_xy", "m", "least distance of the centre to the workspace x/y faces",
     None),
    ("r", "workspace_margin_z", "m", "least distance of the centre to the workspace z faces", None),
    ("r", "center_height", "m", "grasp centre height above the table", None),
    ("r", "surface_height", "m", "height of the centre's surface point above the table", None),
    ("r", "tip_height", "m", "fingertip height above the table", None),
    ("r", "reach", "m", "distance of the grasp centre from the base origin", None),
    ("r", "reach_xy", "m", "horizontal distance of the grasp centre from the base origin", None),
)


def _build() -> tuple[Descriptor, ...]:
    out = []
    for group, origin, unit, desc, radii in _SPECS:
        if radii is None:
            out.append(Descriptor(f"{group}_{origin}", group, origin, _COST[group], unit, desc))
        else:
            out += [Descriptor(f"{group}_{origin}_r{r}", group, origin, _COST[group], unit,
                               f"{desc} (radius {r} px)") for r in radii]
    return tuple(out)


#: Every descriptor, one entry per output column, in column order (computed by
#: graspforge.stages.scene.descriptors).
REGISTRY: tuple[Descriptor, ...] = _build()


def names() -> list[str]:
    return [d.name for d in REGISTRY]


def by_group() -> dict[str, list[Descriptor]]:
    out: dict[str, list[Descriptor]] = {g: [] for g in GROUPS}
    for d in REGISTRY:
        out[d.group].append(d)
    return out
