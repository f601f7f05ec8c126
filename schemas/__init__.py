"""Versioned schemas of every dataset graspforge writes.

Each dataset has a :class:`DatasetSpec` with a ``major.minor`` version. A change that
breaks readers (removed or retyped column) bumps the major version, which moves the dataset
to a new ``<dataset>/v<major>/`` folder in the store; adding a column bumps the minor version.
The schema version is part of every cache key, so any bump recomputes what it affects.

Conventions: lengths in metres, angles in radians, masses in kilograms. Points and vectors
are fixed-size ``float64[3]`` list columns. Arrays too large for a table (patches) are Zarr
arrays aligned row for row with a table.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any, Callable

import pyarrow as pa

__all__ = [
    "VEC3",
    "DatasetSpec",
    "ArraySpec",
    "FromParams",
    "OBJECTS",
    "GRASPS",
    "ROBUSTNESS",
    "PATCHES",
    "PATCH_PAIRS",
    "QUARANTINE",
    "STABLE_POSES",
    "FRAMES",
    "CANDIDATES",
    "FRAME_DIAGNOSTICS",
    "DESCRIPTORS",
    "REPLICAS",
    "REPLICA_PARAMS",
    "CANDIDATE_LABELS",
    "PFC_PREDICTIONS",
    "SCENE_PREDICTIONS",
    "REPLICA_PREDICTIONS",
    "METRICS",
    "COMPARISONS",
    "ACCEPTANCE",
    "FEATURE_SELECTION",
    "SUBSET_CURVE",
    "RECTANGLES",
    "REGIONS",
    "GRASP_COVERAGE",
    "CONVEX_PARTS",
    "GRASP_SIM",
    "OBJECT_CATEGORIES",
    "RECTANGLE_PREDICTIONS",
    "RECTANGLE_METRICS",
    "RECTANGLE_COMPARISONS",
    "DATASETS",
    "descriptors_schema",
    "disc_size",
]

VEC3 = pa.list_(pa.float64(), 3)


@dataclass(frozen=True)
class FromParams:
    """An array dimension whose size is a field of the producing stage's params."""

    field: str
    default: int

    def size(self, params: Any = None) -> int:
        return int(getattr(params, self.field)) if params is not None else self.default


@dataclass(frozen=True)
class ArraySpec:
    """One Zarr array of an array dataset: dtype and trailing shape (rows are axis 0).

    A shape entry is a size (int), a named axis of unknown size (str: ``"B"`` replicas, ``"D"``
    descriptors; xarray uses the name) or :class:`FromParams` (the size is a field of the
    producing stage's params, e.g. the patch size: :meth:`resolved`)."""

    name: str
    dtype: str
    shape: tuple[int | str | FromParams, ...]
    description: str

    def resolved(self, params: Any = None) -> "ArraySpec":
        """The spec with every :class:`FromParams` size taken from ``params`` (None: defaults)."""
        if not any(isinstance(d, FromParams) for d in self.shape):
            return self
        return replace(self, shape=tuple(d.size(params) if isinstance(d, FromParams) else d
                                         for d in self.shape))


@dataclass(frozen=True)
class DatasetSpec:
    """A dataset's name, version, format and columns (or arrays).

    Attributes
    ----------
    name : str
        Dataset name; also the DuckDB view name in ``graspforge query``.
    version : str
        ``"major.minor"``; the major selects the store folder ``v<major>``.
    format : str
        ``"parquet"`` (a table) or ``"zarr"`` (arrays aligned with ``aligned_with``).
    schema : pyarrow.Schema
        Columns of the table (for Zarr datasets: the row-index table stored beside the arrays).
    arrays : tuple of ArraySpec
        Zarr arrays (empty for tables).
    aligned_with : str or None
        Table whose row order the arrays follow.
    schema_from : callable, optional
        ``schema_from(params)`` -> the table's schema where it depends on the producing stage's
        params or a registry (``params`` may be None: the defaults); ``schema`` is then the
        default one.
    """

    name: str
    version: str
    format: str
    schema: pa.Schema
    description: str
    arrays: tuple[ArraySpec, ...] = field(default=())
    aligned_with: str | None = None
    schema_from: Callable[[Any], pa.Schema] | None = None
    #: named axis -> labels along it (xarray coordinates), e.g. descriptor names along "D"
    axis_labels: dict[str, Callable[[], Any]] = field(default_factory=dict)

    @property
    def major(self) -> int:
        return int(self.version.split(".")[0])

    def table_schema(self, params: Any = None) -> pa.Schema:
        """The table's schema for the producing stage's ``params`` (None: the defaults)."""
        return self.schema_from(params) if self.schema_from is not None else self.schema

    def resolved(self, params: Any = None) -> "DatasetSpec":
        """The spec with array shapes taken from the producing stage's ``params``."""
        return replace(self, arrays=tuple(a.resolved(params) for a in self.arrays))

    def empty(self) -> pa.Table:
        return self.schema.empty_table()


def disc_size(size_px: int = 15, radius_px: float = 7.5) -> int:
    """Number of patch pixels whose centre lies within ``radius_px`` of the patch centre."""
    c = (size_px - 1) / 2.0
    return sum(
        1
        for i in range(size_px)
        for j in range(size_px)
        if (i - c) ** 2 + (j - c) ** 2 <= radius_px**2
    )


OBJECTS = DatasetSpec(
    name="objects",
    version="1.0",
    format="parquet",
    description="One row per usable mesh: geometry after repair, in metres (METHODS A1).",
    schema=pa.schema(
        [
            ("object_id", pa.string()),
            ("source", pa.string()),
            ("path", pa.string()),  # relative to the catalog root
            ("fingerprint", pa.string()),  # sha256 of the mesh file bytes
            ("units", pa.string()),  # declared units of the file
            ("scale", pa.float64()),  # file units -> metres, including any extra scale
            ("n_vertices", pa.int64()),
            ("n_faces", pa.int64()),
            ("watertight", pa.bool_()),
            ("repairs", pa.list_(pa.string())),  # repairs applied, e.g. "fill_holes"
            ("n_bodies", pa.int32()),
            ("area_m2", pa.float64()),
            ("volume_m3", pa.float64()),  # null when not watertight
            ("extents", VEC3),  # axis-aligned bounding-box size, m
            ("mass_kg", pa.float64()),  # null when the catalog gives none
            ("com", VEC3),  # centre of mass, m, object frame
            ("com_method", pa.string()),  # "volume" (uniform density) or "surface"
        ]
    ),
)

GRASPS = DatasetSpec(
    name="grasps",
    version="1.1",
    format="parquet",
    description="Antipodal (or user-supplied) parallel-jaw grasps in the object frame (METHODS A2).",
    schema=pa.schema(
        [
            ("grasp_id", pa.int64()),  # 63-bit hash of (object_id, origin or "antipodal/outermost", sample index)
            ("object_id", pa.string()),
            ("origin", pa.string()),  # "antipodal" or the name of a kind: grasps source
            ("sample_index", pa.int64()),  # candidate index (sampled) or row index (user)
            ("contact_rule", pa.string()),  # "first_exit" or "outermost" (sampled, METHODS A2); "jaws" (user)
            ("center", VEC3),  # midpoint of c1 and c2, m
            ("axis", VEC3),  # unit closing axis v, from c1 toward c2
            ("approach", VEC3),  # unit approach direction, perpendicular to axis
            ("width", pa.float64()),  # |c2 - c1|, m
            ("c1", VEC3),
            ("c2", VEC3),
            ("n1", VEC3),  # outward unit normals at the contacts
            ("n2", VEC3),
            ("friction", pa.float64()),  # mu used to build the friction cones
            ("antipodality", pa.float64()),  # max angle between the axis and the contact normal lines, rad
            ("approach_index", pa.int32()),  # which of the K approach angles was free; -1 if given
            ("n_free_approaches", pa.int32()),  # collision-free approaches among those checked
        ]
    ),
)

ROBUSTNESS = DatasetSpec(
    name="robustness",
    version="1.0",
    format="parquet",
    description="Monte-Carlo probability of force closure per grasp (METHODS A3).",
    schema=pa.schema(
        [
            ("grasp_id", pa.int64()),
            ("object_id", pa.string()),
            ("profile", pa.string()),
            ("n_samples", pa.int32()),
            ("n_success", pa.int32()),
            ("pfc", pa.float64()),  # (S + 1) / (N + 2)
            ("pfc_mean", pa.float64()),  # S / N
        ]
    ),
)

#: the patch side, pixels: ``size_px`` of the patch stages' params (default 15)
_PATCH_PX = FromParams("size_px", 15)

PATCHES = DatasetSpec(
    name="patches",
    version="1.0",
    format="zarr",
    description="Local surface patch pairs at both contacts (METHODS A4), row-aligned with grasps.",
    schema=pa.schema([("grasp_id", pa.int64()), ("object_id", pa.string())]),
    arrays=(
        ArraySpec("depth", "float32", (2, _PATCH_PX, _PATCH_PX),
                  "signed offset of the surface from the contact plane along the closing "
                  "direction, m (positive = into the object); misses hold the sentinel"),
        ArraySpec("mask", "bool", (2, _PATCH_PX, _PATCH_PX), "True where the pixel's ray hit the surface"),
    ),
    aligned_with="grasps",
)

def _patch_pairs_schema(params: Any = None) -> pa.Schema:
    """patch_pairs columns; the disc feature lists hold one value per patch pixel inside the
    inscribed disc, so their length follows ``size_px`` of the patch params."""
    n_disc = disc_size(int(params.size_px) if params is not None else 15)
    return pa.schema(
        [
            ("grasp_id", pa.int64()),
            ("object_id", pa.string()),
            ("origin", pa.string()),
            ("c1", VEC3),
            ("c2", VEC3),
            ("n1", VEC3),
            ("n2", VEC3),
            ("axis", VEC3),
            ("friction", pa.float64()),
            ("width", pa.float64()),
            ("antipodality", pa.float64()),
            ("com_distance", pa.float64()),  # |grasp centre - centre of mass|, m
            ("d1", pa.list_(pa.float32(), n_disc)),  # inscribed-disc depths at contact 1, m
            ("d2", pa.list_(pa.float32(), n_disc)),
            ("d1_hit_fraction", pa.float64()),
            ("d2_hit_fraction", pa.float64()),
            ("profile", pa.string()),
            ("n_samples", pa.int32()),
            ("n_success", pa.int32()),
            ("pfc", pa.float64()),
            ("pfc_mean", pa.float64()),
        ]
    )


PATCH_PAIRS = DatasetSpec(
    name="patch_pairs",
    version="1.0",
    format="parquet",
    description="Per-grasp feature table for training: geometry, disc features, labels (METHODS A4).",
    schema=_patch_pairs_schema(),
    schema_from=_patch_pairs_schema,
)

QUARANTINE = DatasetSpec(
    name="quarantine",
    version="1.0",
    format="parquet",
    description="Catalog entries a stage could not use, with the reason (the run went on).",
    schema=pa.schema(
        [
            ("entry", pa.string()),  # "<source>/<entry id>"
            ("source", pa.string()),
            ("stage", pa.string()),
            ("reason", pa.string()),
            ("path", pa.string()),
            ("fingerprint", pa.string()),
        ]
    ),
)

MAT4 = pa.list_(pa.float64(), 16)  # row-major 4x4 transform
MAT3 = pa.list_(pa.float64(), 9)   # row-major 3x3 matrix

FRAMES = DatasetSpec(
    name="frames",
    version="1.3",
    format="zarr",
    description="One row per RGB-D frame, real or rendered (METHODS B1); images in frames.zarr/<frame_id>/.",
    schema=pa.schema(
        [
            ("frame_id", pa.string()),
            ("source", pa.string()),
            ("kind", pa.string()),  # "rendered" or "real"
            ("width", pa.int32()),
            ("height", pa.int32()),
            ("K", MAT3),
            ("cam_to_base", MAT4),
            ("valid_depth_fraction", pa.float64()),
            ("has_masks", pa.bool_()),
            ("object_ids", pa.list_(pa.string())),  # rendered: objects in mask order (mask k -> k-1)
            ("object_poses", pa.list_(MAT4)),  # object -> base
            ("reflective", pa.list_(pa.bool_())),
            ("transparent", pa.list_(pa.bool_())),  # per object, like reflective (METHODS H1)
            # rendered: table_z, bin centre x y, bin inner x y, bin height (0: no bin), bin wall (m),
            # then with a distractor 6 more: kind (1 turntable, 2 robot base), centre x y, size x y,
            # height (m); 7 or 13 numbers; null if unknown
            ("layout", pa.list_(pa.float64())),
            # the surface the objects rest on, camera frame: n·p + d = 0, n toward the camera; null: none found
            ("support_plane", pa.list_(pa.float64(), 4)),
            ("support_inlier_share", pa.float64()),  # share of valid-depth pixels on the support plane
            ("workspace_share", pa.float64()),  # share of the image inside the workspace
            ("workspace_source", pa.string()),  # auto, mask, polygon, box_px, box
            ("workspace_margin_px", pa.float64()),  # auto: the region's erosion, px (objects are segmented within it)
            ("masks_source", pa.string()),  # render, segmask; null without masks
            ("pose_source", pa.string()),  # declared, support (estimated from the support plane), render
            ("color_resampled", pa.string()),  # "WxH->WxH" when colour was resampled to the depth grid
            ("has_depth_true", pa.bool_()),  # depth_true holds data (rendered scenes)
            ("has_completion", pa.bool_()),  # depth_completed, depth_sigma and confidence hold data
            ("background", pa.string()),  # rendered: table look (patterned, matte, reflective); null: unknown
            # per object, like reflective (METHODS I1): class, material ("" unknown), a deformable sheet,
            # the labels (1-based) of the objects it rests on (empty: the table / bin floor)
            ("object_classes", pa.list_(pa.string())),
            ("materials", pa.list_(pa.string())),
            ("deformable", pa.list_(pa.bool_())),
            ("rests_on", pa.list_(pa.list_(pa.int32()))),
            ("scene_layout", pa.string()),  # rendered stacked layouts: the interaction type; null: scatter / real
            # per object: vertices and faces of its sheet in sheet_vertices / sheet_faces (0: not a sheet)
            ("sheet_vertex_counts", pa.list_(pa.int32())),
            ("sheet_face_counts", pa.list_(pa.int32())),
        ]
    ),
    arrays=(
        ArraySpec("color", "uint8", ("H", "W", 3), "RGB"),
        ArraySpec("depth", "float32", ("H", "W"), "camera-frame z, m, NaN invalid"),
        ArraySpec("masks", "int16", ("H", "W"), "0 background, k >= 1 object k-1 (rendered) or segmask instance"),
        ArraySpec("workspace", "uint8", ("H", "W"), "1 inside the workspace"),
        ArraySpec("support", "uint8", ("H", "W"), "1 on the support plane (inliers)"),
        ArraySpec("depth_true", "float32", ("H", "W"),
                  "noise-free camera z of the first surface hit, m, NaN miss; NaN-filled unless has_depth_true"),
        ArraySpec("depth_completed", "float32", ("H", "W"),
                  "completed depth, m; NaN-filled unless has_completion"),
        ArraySpec("depth_sigma", "float32", ("H", "W"),
                  "sigma of the completed depth, m; NaN-filled unless has_completion"),
        ArraySpec("confidence", "float32", ("H", "W"),
                  "confidence of the completed depth; NaN-filled unless has_completion"),
        ArraySpec("sheet_vertices", "float64", ("V", 3),
                  "deformable sheets' vertices, base frame, m, objects in order (sheet_vertex_counts)"),
        ArraySpec("sheet_faces", "int32", ("F", 3),
                  "deformable sheets' faces, indices into each sheet's own vertices (sheet_face_counts)"),
    ),
)

CANDIDATES = DatasetSpec(
    name="candidates",
    version="1.1",
    format="parquet",
    description="Parallel-jaw grasp candidates per frame (METHODS B2); camera and base frames.",
    schema=pa.schema(
        [
            ("candidate_id", pa.int64()),  # 63-bit hash of (frame_id, index)
            ("frame_id", pa.string()),
            ("index", pa.int32()),  # rank after non-maximum suppression
            ("u", pa.float64()),  # centre pixel column
            ("v", pa.float64()),  # centre pixel row
            ("angle", pa.float64()),  # in-plane angle of the closing axis in the image, rad
            ("opening", pa.float64()),  # jaw opening, m
            ("center", VEC3),  # grasp centre, camera frame, m
            ("axis", VEC3),  # unit closing axis, camera frame
            ("approach", VEC3),  # unit approach direction, camera frame
            ("center_base", VEC3),
            ("axis_base", VEC3),
            ("approach_base", VEC3),
            ("object_index", pa.int32()),  # mask id under the centre; 0 none, -1 unknown (no masks)
            ("score", pa.float64()),  # the ranking score used by non-maximum suppression
            ("instance", pa.int32()),  # object hypothesis under the centre (masks or depth segments), >= 1
            ("valid_depth_fraction", pa.float64()),  # share of real (not hole-filled) depth along the closing line
        ]
    ),
)

FRAME_DIAGNOSTICS = DatasetSpec(
    name="frame_diagnostics",
    version="1.0",
    format="parquet",
    description="Per frame: candidates found, the shares behind them, and why a frame has too few.",
    schema=pa.schema(
        [
            ("frame_id", pa.string()),
            ("source", pa.string()),
            ("kind", pa.string()),  # real or rendered
            ("candidates", pa.int32()),
            ("min_candidates", pa.int32()),
            ("support_inlier_share", pa.float64()),  # of valid-depth pixels; null: no support surface
            ("foreground_share", pa.float64()),  # of workspace pixels: above the support (or masked)
            ("valid_depth_share", pa.float64()),  # of all pixels
            ("workspace_share", pa.float64()),  # of all pixels
            ("instances", pa.int32()),  # object hypotheses inside the workspace
            ("passing_lines", pa.int32()),  # (centre, angle) lines passing every test
            ("antipodal_lines", pa.int32()),  # lines passing the antipodal test
            ("lines", pa.int32()),  # lines evaluated
            ("flagged", pa.bool_()),  # candidates < min_candidates
            ("reason", pa.string()),  # null unless flagged
        ]
    ),
)


def _descriptor_names() -> list[str]:
    from .descriptors import names

    return list(names())


def _descriptor_schema() -> pa.Schema:
    from .descriptors import names

    return pa.schema([("candidate_id", pa.int64()), ("frame_id", pa.string())]
                     + [(n, pa.float32()) for n in names()])


DESCRIPTORS = DatasetSpec(
    name="descriptors",
    version="1.0",
    format="parquet",
    description="Nominal descriptors per candidate: one float32 column per registry entry (METHODS B3).",
    schema=pa.schema([("candidate_id", pa.int64()), ("frame_id", pa.string())]),
    schema_from=lambda params=None: descriptors_schema(),
)

REPLICAS = DatasetSpec(
    name="replicas",
    version="1.0",
    format="zarr",
    description="Descriptors recomputed on B perturbed copies of each frame (METHODS B4): "
                "values[candidate, replica, descriptor], row-aligned with candidates.",
    schema=pa.schema([("candidate_id", pa.int64()), ("frame_id", pa.string())]),
    arrays=(ArraySpec("values", "float32", ("B", "D"), "descriptor values per replica"),),
    aligned_with="candidates",
    axis_labels={"D": lambda: list(_descriptor_names())},
)

REPLICA_PARAMS = DatasetSpec(
    name="replica_params",
    version="1.0",
    format="parquet",
    description="The perturbation of every replica of every frame (METHODS B4).",
    schema=pa.schema(
        [
            ("frame_id", pa.string()),
            ("replica", pa.int32()),
            ("brightness", pa.float64()),  # additive, fraction of full scale
            ("contrast", pa.float64()),  # multiplicative about the mean
            ("dropout_fraction", pa.float64()),  # fraction of valid depth pixels removed
            ("offset_t", VEC3),  # hand-eye translation offset, m
            ("offset_r", VEC3),  # hand-eye rotation offset (rotation vector), rad
        ]
    ),
)

CANDIDATE_LABELS = DatasetSpec(
    name="candidate_labels",
    version="1.0",
    format="parquet",
    description="Ground-truth feasibility of rendered-scene candidates and its components (METHODS B5).",
    schema=pa.schema(
        [
            ("candidate_id", pa.int64()),
            ("frame_id", pa.string()),
            ("object_id", pa.string()),  # target object under the centre (null if none)
            ("pfc", pa.float64()),  # robustness in the object's frame (null if no target)
            ("n_samples", pa.int32()),
            ("collision_free", pa.bool_()),  # gripper vs every object, the bin and the table
            ("reachable", pa.bool_()),
            ("feasible", pa.bool_()),
        ]
    ),
)

STABLE_POSES = DatasetSpec(
    name="stable_poses",
    version="1.0",
    format="parquet",
    description="Stable resting poses of the objects that rendered scenes use (METHODS B1).",
    schema=pa.schema(
        [
            ("object_id", pa.string()),
            ("pose_index", pa.int32()),
            ("rotation", MAT3),  # object -> table-aligned rotation, row-major
            ("probability", pa.float64()),
        ]
    ),
)

# --- dataset stages (METHODS A5, D, E): predictions, metrics, tests -------------------------

PFC_PREDICTIONS = DatasetSpec(
    name="pfc_predictions",
    version="1.0",
    format="parquet",
    description="Out-of-fold PFC predictions of the patch-pair regression and its baselines (METHODS A5).",
    schema=pa.schema(
        [
            ("grasp_id", pa.int64()),
            ("object_id", pa.string()),  # the cluster: outer folds never split an object
            ("fold", pa.int32()),  # outer fold whose test part holds the row
            ("model", pa.string()),  # "forest", "median", "antipodality_line"
            ("pfc", pa.float64()),  # label: S/N of the Monte-Carlo trials
            ("n_samples", pa.int32()),
            ("prediction", pa.float64()),
        ]
    ),
)

SCENE_PREDICTIONS = DatasetSpec(
    name="scene_predictions",
    version="1.0",
    format="parquet",
    description="Out-of-fold feasibility scores of the scene forest and its baselines (METHODS D, E).",
    schema=pa.schema(
        [
            ("candidate_id", pa.int64()),
            ("frame_id", pa.string()),  # the cluster: outer folds never split a scene
            ("fold", pa.int32()),
            ("model", pa.string()),  # "forest", "forest_uncalibrated", "logistic", "svm_rbf", "xgboost", "sklearn_rf"
            ("label", pa.bool_()),  # candidate_labels.feasible
            ("score", pa.float64()),  # probability of feasibility in [0, 1]
            ("clearance_m", pa.float64()),  # descriptor clearance_min (acceptance input)
            ("reach_margin_m", pa.float64()),  # distance inside the reach shell (acceptance input)
        ]
    ),
)

REPLICA_PREDICTIONS = DatasetSpec(
    name="replica_predictions",
    version="1.1",
    format="parquet",
    description="Forest scores of test candidates under each perturbation condition (METHODS E robustness).",
    schema=pa.schema(
        [
            ("candidate_id", pa.int64()),
            ("frame_id", pa.string()),
            ("fold", pa.int32()),
            ("model", pa.string()),  # "forest" (selected features) or "forest_all" (every descriptor)
            ("replica", pa.int32()),  # -1 for the clean frame
            ("condition", pa.string()),  # "clean", "lighting", "depth_dropout", "calibration", "all"
            ("label", pa.bool_()),
            ("score", pa.float64()),  # calibrated forest probability
        ]
    ),
)

METRICS = DatasetSpec(
    name="metrics",
    version="1.0",
    format="parquet",
    description="Metrics with 95 % cluster-bootstrap intervals, per path, model and condition (METHODS E).",
    schema=pa.schema(
        [
            ("path", pa.string()),  # "scene" or "pfc"
            ("model", pa.string()),
            ("condition", pa.string()),  # "clean" unless a perturbation condition
            ("metric", pa.string()),  # accuracy, precision, recall, f1, roc_auc, ece_width, ece_freq, brier, mae, weighted_auc
            ("value", pa.float64()),
            ("ci_low", pa.float64()),
            ("ci_high", pa.float64()),
            ("n_rows", pa.int64()),
            ("n_clusters", pa.int64()),
            ("n_resamples", pa.int32()),
        ]
    ),
)

COMPARISONS = DatasetSpec(
    name="comparisons",
    version="1.0",
    format="parquet",
    description="Paired exact sign-flip tests on per-cluster differences, Holm-corrected per family.",
    schema=pa.schema(
        [
            ("path", pa.string()),
            ("family", pa.string()),  # the Holm family, e.g. "scene:brier"
            ("model", pa.string()),  # compared against the reference
            ("reference", pa.string()),
            ("metric", pa.string()),  # per-cluster metric differenced (model - reference)
            ("mean_difference", pa.float64()),
            ("p_value", pa.float64()),
            ("p_holm", pa.float64()),
            ("n_clusters", pa.int64()),
            ("exact", pa.bool_()),
        ]
    ),
)

ACCEPTANCE = DatasetSpec(
    name="acceptance",
    version="1.0",
    format="parquet",
    description="Coverage and accepted precision at acceptance thresholds, with Wilson intervals.",
    schema=pa.schema(
        [
            ("model", pa.string()),
            ("threshold", pa.float64()),
            ("n", pa.int64()),
            ("n_accepted", pa.int64()),
            ("n_true_accepted", pa.int64()),
            ("coverage", pa.float64()),  # accepted / all candidates
            ("coverage_low", pa.float64()),
            ("coverage_high", pa.float64()),
            ("accepted_precision", pa.float64()),  # feasible among accepted (NaN if none)
            ("precision_low", pa.float64()),
            ("precision_high", pa.float64()),
        ]
    ),
)

FEATURE_SELECTION = DatasetSpec(
    name="feature_selection",
    version="1.0",
    format="parquet",
    description="Screening provenance per outer fold (-1: the frozen final set): why each descriptor left or stayed (METHODS C).",
    schema=pa.schema(
        [
            ("fold", pa.int32()),  # outer fold whose training part was screened; -1 = all rows
            ("variant", pa.string()),  # "main", or an ablation / ranked baseline (folds only)
            ("feature_index", pa.int32()),  # column in the descriptor registry
            ("name", pa.string()),
            ("family", pa.string()),  # descriptor group a/d/g/q/r (physical origin)
            ("stability", pa.float64()),  # S_j (Eq. 2)
            ("stability_eps", pa.float64()),
            ("stability_threshold", pa.float64()),
            ("mutual_information", pa.float64()),  # nats
            ("gate", pa.float64()),  # G_j (Eq. 3)
            ("gate_threshold", pa.float64()),
            ("group_id", pa.int32()),  # correlation group (Spearman, same family)
            ("cpi_mean", pa.float64()),  # conditional permutation importance (Eq. 4)
            ("cpi_std", pa.float64()),
            ("cpi_rank", pa.int32()),
            ("redundancy", pa.float64()),  # R_j (Eq. 5)
            ("max_rho_above", pa.float64()),
            ("redundant_with", pa.int32()),
            ("rank", pa.int32()),  # position in the R order
            ("k_star", pa.int32()),
            ("selected", pa.bool_()),
            ("reason", pa.string()),  # unstable, gate, redundant, beyond_k, selected
        ]
    ),
)

SUBSET_CURVE = DatasetSpec(
    name="subset_curve",
    version="1.0",
    format="parquet",
    description="J(k) = E_val(k) + beta T_inf(k)/T_inf(p) + gamma k/p over nested prefixes, per outer fold (METHODS C).",
    schema=pa.schema(
        [
            ("fold", pa.int32()),
            ("variant", pa.string()),
            ("k", pa.int32()),
            ("e_val", pa.float64()),  # inner-fold validation error (1 - balanced accuracy)
            ("e_val_std", pa.float64()),
            ("t_inf_s", pa.float64()),  # measured-profile latency per scene, s
            ("j", pa.float64()),
            ("chosen", pa.bool_()),  # k == k*
        ]
    ),
)

RECTANGLES = DatasetSpec(
    name="rectangles",
    version="1.0",
    format="parquet",
    description="Labelled candidates of rendered scenes as grasp rectangles, pixels (METHODS G1).",
    schema=pa.schema(
        [
            ("candidate_id", pa.int64()),
            ("frame_id", pa.string()),
            # (x0, y0, ..., x3, y3): corner 0 -> 1 along the closing direction (the opening),
            # 1 -> 2 across a jaw; x = column, y = row
            ("corners", pa.list_(pa.float64(), 8)),
            ("positive", pa.bool_()),  # feasible: robust, collision-free and reachable
        ]
    ),
)


def _regions_schema(params: Any = None) -> pa.Schema:
    """regions columns; ``features`` holds 5 maps x 3 channels x (8 + 2 + thumbnail_px²) values
    and ``crop`` crop_px² values, so their lengths follow the ``regions`` params."""
    t = int(params.thumbnail_px) if params is not None else 8
    c = int(params.crop_px) if params is not None else 64
    xy = pa.list_(pa.float64(), 2)
    return pa.schema(
        [
            ("frame_id", pa.string()),
            ("region_id", pa.int32()),  # 0..n-1 within the frame: object rows first, then surfels
            ("level", pa.string()),  # "object" (hypothesis) or "surfel"
            ("hypothesis", pa.int32()),  # its object hypothesis: mask instance or depth segment id, >= 1
            ("object_id", pa.string()),  # rendered: the object of frame.objects (mask k -> k-1); else null
            ("parent_region", pa.int32()),  # surfels: the object row's region_id; -1 on object rows
            ("n_px", pa.int32()),  # pixels of the region
            ("centroid_px", xy),  # mean pixel (x = column, y = row), px
            ("axis_angle", pa.float64()),  # major axis of the pixel scatter in the image, rad, [0, pi)
            ("extent_px", xy),  # std of pixel coordinates along the major and minor axes, px (>= 0.5)
            ("centroid_m", VEC3),  # mean back-projected point, camera frame, m
            ("normal", VEC3),  # unit mean normal (toward the camera), camera frame
            ("depth_m", pa.float64()),  # median depth of the region's pixels, m
            # masks: share of the instance's mask pixels with valid depth (surfels 1);
            # depth segments: share of pixels with measured (not hole-filled) depth
            ("valid_share", pa.float64()),
            # pooled region maps (stages/scene/regions.py: region_feature_names): per map
            # (colour, colour_derivative, normals, angle, distance) and channel: 8-bin histogram
            # (sums to 1), mean, std, thumbnail_px² thumbnail; units of the map (Lab, Lab/px, 1, rad, m)
            ("features", pa.list_(pa.float32(), 15 * (10 + t * t))),
            # object rows: min-pooled obstacle depth (support inliers and invalid = NaN), m,
            # crop_px x crop_px row-major; null on surfel rows
            ("crop", pa.list_(pa.float32(), c * c)),
            ("crop_origin_px", xy),  # top-left corner (x0, y0) of the crop window, image px; null on surfels
            ("crop_cell_px", pa.float64()),  # side of a crop cell, image px; null on surfels
            ("hypothesis_source", pa.string()),  # "masks" or "depth"
        ]
    )


REGIONS = DatasetSpec(
    name="regions",
    version="1.0",
    format="parquet",
    description="Object hypotheses and their surfels per frame with pooled region maps and, per "
                "object, an obstacle-depth crop (METHODS G2).",
    schema=_regions_schema(),
    schema_from=_regions_schema,
)

GRASP_COVERAGE = DatasetSpec(
    name="grasp_coverage",
    version="1.1",
    format="parquet",
    description="Grasps per usable object and, for objects with none or few, why (METHODS A2).",
    schema=pa.schema(
        [
            ("object_id", pa.string()),
            ("source", pa.string()),
            ("n_grasps", pa.int64()),  # rows of grasps, every origin
            ("n_sampled", pa.int64()),  # antipodal (sampled) grasps kept
            # the sampler's counts, per candidate pair (draw × contact rule), in the order a
            # pair is tested (null: not counted)
            ("drawn", pa.int64()),
            ("no_exit", pa.int64()),  # no second contact
            ("too_wide", pa.int64()),  # wider than the gripper's opening
            ("blocked", pa.int64()),  # a jaw of the open gripper would start inside the body
            ("too_thin", pa.int64()),  # closer than min_contact_dist
            ("outside_cone", pa.int64()),
            ("antipodal", pa.int64()),
            ("unique", pa.int64()),  # after de-duplication
            ("checked", pa.int64()),  # collision-checked
            ("status", pa.string()),  # covered | few | none | user only | not counted
            ("reason", pa.string()),  # empty when covered
        ]
    ),
)

CONVEX_PARTS = DatasetSpec(
    name="convex_parts",
    version="1.0",
    format="parquet",
    description="Approximate convex decomposition (CoACD) of each mesh, for the physics check (METHODS A6).",
    schema=pa.schema(
        [
            ("object_id", pa.string()),
            ("part_index", pa.int32()),
            ("n_vertices", pa.int32()),  # vertices of the part (its convex hull is the collider)
            ("volume_m3", pa.float64()),  # volume of the part's convex hull
        ]
    ),
)

GRASP_SIM = DatasetSpec(
    name="grasp_sim",
    version="1.0",
    format="parquet",
    description="Simulated grasp outcome in MuJoCo: close, lift, shake (METHODS A6).",
    schema=pa.schema(
        [
            ("grasp_id", pa.int64()),
            ("object_id", pa.string()),
            ("origin", pa.string()),  # "antipodal" or the user-grasp source
            ("success", pa.bool_()),  # the object still touches both pads after the shake
            ("failure_mode", pa.string()),  # none | collision | missed | slipped | dropped
            ("displacement_m", pa.float64()),  # object translation in the hand, closure -> end; NaN if not closed
            ("rotation_rad", pa.float64()),  # object rotation in the hand, closure -> end; NaN if not closed
            ("mass_kg", pa.float64()),  # simulated object mass
        ]
    ),
)

OBJECT_CATEGORIES = DatasetSpec(
    name="object_categories",
    version="1.0",
    format="parquet",
    description="One row per mesh: its category and material from the catalog's categories table "
                "(null when not listed; METHODS G, I).",
    schema=pa.schema(
        [
            ("object_id", pa.string()),
            ("source", pa.string()),
            ("category", pa.string()),  # e.g. "can", "box", "fruit"; null: not in the table
            ("material", pa.string()),  # e.g. "metal", "paper"; null: not given
        ]
    ),
)

RECTANGLE_PREDICTIONS = DatasetSpec(
    name="rectangle_predictions",
    version="1.0",
    format="parquet",
    description="Top-1 grasp rectangle per frame, split and variant of the cascaded forests, out of "
                "fold, with the rectangle metric and the physical check (METHODS G4, G5).",
    schema=pa.schema(
        [
            ("frame_id", pa.string()),
            ("split", pa.string()),  # "image" or "object" (5-fold, out of fold)
            ("fold", pa.int32()),
            # surfel_only, object_only, fused, fused_mode, selective, rect_regressor, scene_forest
            ("variant", pa.string()),
            ("object_id", pa.string()),  # the top-1 hypothesis' object
            ("corners", pa.list_(pa.float64(), 8)),  # predicted rectangle, pixels (x0, y0, ..., x3, y3)
            ("n_truth", pa.int32()),  # positive ground-truth rectangles of the frame
            ("correct", pa.bool_()),  # 30 deg and Jaccard > 0.25 with some positive; null: no positive
            ("matched", pa.bool_()),  # some candidate matches it (its physical labels are known)
            ("feasible", pa.bool_()),  # the best-matching candidate is feasible (robust, collision-free, reachable)
        ]
    ),
)

RECTANGLE_METRICS = DatasetSpec(
    name="rectangle_metrics",
    version="1.0",
    format="parquet",
    description="Rectangle and recognition accuracy of the cascaded forests per split, variant and "
                "setting, with 95 % cluster-bootstrap intervals (METHODS G1, G4, G5).",
    schema=pa.schema(
        [
            ("split", pa.string()),
            ("variant", pa.string()),
            ("setting", pa.string()),  # "" main; beta=, omega=, depth=, trees= sweeps; maps=rgbd|rgb|depth
            # rectangle_accuracy, recognition_accuracy, feasible_share, matched_share
            ("metric", pa.string()),
            ("value", pa.float64()),
            ("lo", pa.float64()),  # 2.5 % bootstrap percentile
            ("hi", pa.float64()),  # 97.5 %
            ("n_clusters", pa.int32()),  # frames (image split) or objects (object split)
            # frames counted (rectangle metrics: frames with a positive rectangle) or hypotheses
            # (recognition)
            ("n_rows", pa.int32()),
        ]
    ),
)

RECTANGLE_COMPARISONS = DatasetSpec(
    name="rectangle_comparisons",
    version="1.0",
    format="parquet",
    description="Paired sign-flip tests of rectangle accuracy, fused and selective against "
                "object-only and surfel-only, Holm-adjusted per split (METHODS G).",
    schema=pa.schema(
        [
            ("split", pa.string()),
            ("variant", pa.string()),
            ("reference", pa.string()),
            ("metric", pa.string()),
            ("difference", pa.float64()),  # mean per-cluster accuracy difference, variant - reference
            ("p_value", pa.float64()),
            ("p_holm", pa.float64()),
            ("n_clusters", pa.int32()),
            ("method", pa.string()),  # exact, monte_carlo or trivial
        ]
    ),
)

DATASETS: dict[str, DatasetSpec] = {
    s.name: s for s in (OBJECTS, GRASPS, ROBUSTNESS, PATCHES, PATCH_PAIRS, QUARANTINE, STABLE_POSES, FRAMES,
                        CANDIDATES, FRAME_DIAGNOSTICS, DESCRIPTORS, REPLICAS, REPLICA_PARAMS, CANDIDATE_LABELS,
                        PFC_PREDICTIONS, SCENE_PREDICTIONS, REPLICA_PREDICTIONS, METRICS, COMPARISONS,
                        ACCEPTANCE, FEATURE_SELECTION, SUBSET_CURVE, RECTANGLES, REGIONS, GRASP_COVERAGE,
                        CONVEX_PARTS, GRASP_SIM, OBJECT_CATEGORIES,
                        RECTANGLE_PREDICTIONS, RECTANGLE_METRICS, RECTANGLE_COMPARISONS)
}
# the transparent-object system (METHODS H) keeps its specs in a module of its own
from .transparent import SPECS as _TRANSPARENT_SPECS  # noqa: E402

DATASETS.update({s.name: s for s in _TRANSPARENT_SPECS})


def descriptors_schema() -> pa.Schema:
    """Columns of the ``descriptors`` dataset (from the descriptor registry)."""
    return _descriptor_schema()
# the first-target preselection system (METHODS I) likewise
from .targets import SPECS as _TARGET_SPECS  # noqa: E402

DATASETS.update({s.name: s for s in _TARGET_SPECS})
