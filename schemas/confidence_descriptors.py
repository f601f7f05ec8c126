"""The confidence-descriptor registry (METHODS H3): descriptors of grasp candidates computed on
a completed depth ``d̂`` with a per-pixel depth confidence ``c ∈ [0, 1]``.

Three groups:

- **w** a compact but faithful subset of the depth-derived groups d, g, q of
  :mod:`graspforge.schemas.descriptors`, recomputed on ``d̂`` with ``c`` as per-pixel weights
  (in place of the binary valid mask);
- **f** the same descriptors (same origins, same order) on ``d̂`` with unit weights: the
  completion without its confidence (a baseline for w);
- **c** depth-confidence cues: ``c`` in the jaw windows, the completed share of the closing
  line, ``1 − mean c`` in the centre windows.

Names are ``<group>_<origin>[_r<radius>]``. ``origin`` names the physical quantity: the same
quantity in w and f shares its origin (e.g. ``jaw_jump_min``), so screening that groups by
origin sees w and f of one quantity as one correlation family. Computed by
:mod:`graspforge.stages.scene.confidence_descriptors`.
"""
from __future__ import annotations

from graspforge.schemas.descriptors import RADII_PX, Descriptor

__all__ = ["CONFIDENCE_GROUPS", "CONFIDENCE_REGISTRY", "WF_SPECS", "CUE_SPECS",
           "CONTACT_RADIUS_PX", "names", "by_group"]

CONFIDENCE_GROUPS = {
    "w": "weighted: confidence-weighted depth geometry on the completed depth (jaw jumps, line "
         "profile, window std, plane fits, contacts, extent; c as per-pixel weights)",
    "f": "filled: the same descriptors on the completed depth with unit weights (completion "
         "without confidence)",
    "c": "cues: depth-confidence cues (c in the jaw windows, completed share of the closing "
         "line, 1 - mean c in the centre windows)",
}

#: Window radius of the contact-normal plane fits of groups w and f, px.
CONTACT_RADIUS_PX: int = 8

# cost classes (bench/bench_confidence_descriptors.py): w and f each build a ten-channel
# weighted integral image over the candidates' region (like the depth preparation of
# descriptors.py); c reads two channels only
_COST = {"w": "medium", "f": "medium", "c": "cheap"}

# (origin, unit, description, radii or None): the descriptors of groups w and f (same list)
WF_SPECS: tuple[tuple[str, str, str, tuple[int, ...] | None], ...] = (
    # from group d (the depth profile: each sample is the weighted mean depth of a small window)
    ("jaw_jump_min", "m", "smaller depth jump (jaw end - centre, camera z) of the two jaw ends",
     None),
    ("jaw_jump_max", "m", "larger depth jump of the two jaw ends", None),
    ("jaw_asymmetry", "m", "|jump at jaw end 1 - jump at jaw end 2|", None),
    ("profile_symmetry", "m",
     "weighted mean |z(s) - z(-s)| of the closing-line depth profile (0 = mirror symmetric)",
     None),
    ("line_jump_max", "m", "largest step between neighbouring samples of the closing line", None),
    ("line_std", "m", "weighted standard deviation of the depth along the closing line", None),
    ("depth_std", "m", "weighted standard deviation of the depth in the window", RADII_PX),
    # from group g (weighted PCA plane fit of the back-projected window points)
    ("tilt", "rad", "angle between the weighted plane-fit normal and the reversed approach",
     RADII_PX),
    ("residual", "m", "weighted RMS distance of the window points to the plane (sqrt of the "
     "least weighted-covariance eigenvalue)", RADII_PX),
    ("curvature", "1", "surface variation of the weighted fit: least eigenvalue / eigenvalue sum",
     RADII_PX),
    ("normal_spread", "rad",
     "angle between the weighted plane normals at the smallest and the largest radius", None),
    # from group q (contacts on the closing-line profile, normals from weighted plane fits)
    ("angle_min", "rad",
     "smaller unsigned angle between a jaw contact's normal line and the closing axis "
     f"(weighted plane fit, radius {CONTACT_RADIUS_PX} px)", None),
    ("angle_max", "rad", "larger contact normal-to-axis angle", None),
    ("opposition", "rad", "angle between n1 and -n2 of the contact normals (0 = exactly opposed)",
     None),
    ("contact_width", "m", "distance between the two jaw contacts", None),
    ("width_ratio", "1", "contact width / opening", None),
    ("extent_ratio", "1",
     "object extent along the closing axis (depth segmentation of the profile) / opening", None),
)

# (origin, unit, description, radii or None): group c
CUE_SPECS: tuple[tuple[str, str, str, tuple[int, ...] | None], ...] = (
    ("jaw_conf_mean_min", "1", "smaller mean confidence of the two jaw-end windows (radius 4 px)",
     None),
    ("jaw_conf_mean_max", "1", "larger mean confidence of the two jaw-end windows", None),
    ("jaw_conf_min_min", "1", "least confidence in either jaw-end window", None),
    ("jaw_conf_min_max", "1", "the larger of the two jaw-end windows' least confidences", None),
    ("line_filled_share", "1",
     "share of the closing-line samples whose depth was completed (filled, not measured)", None),
    ("line_conf_mean", "1", "mean confidence along the closing line", None),
    ("line_conf_min", "1", "least confidence along the closing line", None),
    ("uncertainty", "1", "1 - mean confidence in the centre window", RADII_PX),
)


def _expand(group, specs):
    out = []
    for origin, unit, desc, radii in specs:
        if radii is None:
            out.append(Descriptor(f"{group}_{origin}", group, origin, _COST[group], unit, desc))
        else:
            out += [Descriptor(f"{group}_{origin}_r{r}", group, origin, _COST[group], unit,
                               f"{desc} (radius {r} px)") for r in radii]
    return out


def _build() -> tuple[Descriptor, ...]:
    pre = {"w": "c-weighted: ", "f": "unit weights: "}
    out = []
    for g in ("w", "f"):
        out += [Descriptor(d.name, d.group, d.origin, d.cost, d.unit, pre[g] + d.description)
                for d in _expand(g, WF_SPECS)]
    out += _expand("c", CUE_SPECS)
    return tuple(out)


#: Every confidence descriptor, one entry per output column, in column order.
CONFIDENCE_REGISTRY: tuple[Descriptor, ...] = _build()


def names(groups=None) -> list[str]:
    """Descriptor names in registry order, restricted to ``groups`` (None: all)."""
    return [d.name for d in CONFIDENCE_REGISTRY if groups is None or d.group in groups]


def by_group() -> dict[str, list[Descriptor]]:
    out: dict[str, list[Descriptor]] = {g: [] for g in CONFIDENCE_GROUPS}
    for d in CONFIDENCE_REGISTRY:
        out[d.group].append(d)
    return out
