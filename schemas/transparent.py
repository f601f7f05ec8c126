"""Datasets of the transparent-object system (METHODS H, papers/001): the missing-depth sweep
and the study's metrics, selections and paired tests."""
from __future__ import annotations

import pyarrow as pa

__all__ = ["DEPTH_SWEEP", "DEPTH_SWEEP_LEVELS", "TRANSPARENT_METRICS", "TRANSPARENT_SELECTIONS",
           "TRANSPARENT_COMPARISONS", "SPECS"]


def _spec(**kw):
    from graspforge.schemas import DatasetSpec

    return DatasetSpec(**kw)


def _array(*a):
    from graspforge.schemas import ArraySpec

    return ArraySpec(*a)


def _sweep_names() -> list[str]:
    from graspforge.stages.scene.depth_sweep import sweep_feature_names

    return sweep_feature_names()


HIST = pa.list_(pa.int64())

DEPTH_SWEEP = _spec(
    name="depth_sweep",
    version="1.0",
    format="zarr",
    description="Descriptors (METHODS B3 and the confidence groups w, f, c of H3) recomputed at "
                "every missing-depth level (level 0 nominal): values[candidate, level, descriptor], "
                "row-aligned with candidates (METHODS H5).",
    schema=pa.schema([("candidate_id", pa.int64()), ("frame_id", pa.string())]),
    arrays=(_array("values", "float32", ("L", "D"), "descriptor values per missing-depth level"),),
    aligned_with="candidates",
    axis_labels={"D": _sweep_names},
)

DEPTH_SWEEP_LEVELS = _spec(
    name="depth_sweep_levels",
    version="1.0",
    format="parquet",
    description="Per frame and missing-depth level: the ratio, the pixels removed, and histograms "
                "of 1 - confidence over valid pixels with wrong (|d - d_true| > 1 cm) and right "
                "depth (METHODS H2, H5).",
    schema=pa.schema(
        [
            ("frame_id", pa.string()),
            ("level", pa.int32()),  # 0 nominal
            ("missing_ratio", pa.float64()),  # r: share of each target object's valid depth removed
            ("n_target_valid", pa.int64()),  # valid depth pixels of the target objects before removal
            ("n_removed", pa.int64()),
            ("valid_depth_fraction", pa.float64()),  # of the image, after removal
            # histograms of 1 - c on [0, 1] (hist_bins bins), workspace pixels; null without true depth
            ("hist_wrong", HIST),
            ("hist_right", HIST),
            ("transparent_hist_wrong", HIST),  # the same over the transparent objects' pixels
            ("transparent_hist_right", HIST),
        ]
    ),
)

TRANSPARENT_METRICS = _spec(
    name="transparent_metrics",
    version="1.0",
    format="parquet",
    description="The transparent-object study (METHODS H4, H5): grasp success per method and "
                "missing ratio with Wilson intervals, ECE, AP per split, the rejection sweep and "
                "the confidence's ROC-AUC.",
    schema=pa.schema(
        [
            ("method", pa.string()),  # rgb_only, raw_depth, completed, concat, gated, no_gate; "" confidence
            ("split", pa.string()),  # test (all test frames), seen, unseen, reflective
            ("missing_ratio", pa.float64()),
            # success, ece, ap, auc, reliability, rejection_success, rejection_share, confidence_auc,
            # confidence_auc_transparent
            ("metric", pa.string()),
            ("setting", pa.string()),  # "" main; threshold=t (rejection); bin=k (reliability)
            ("value", pa.float64()),
            ("lo", pa.float64()),  # 95 % interval (Wilson for success, cluster bootstrap otherwise)
            ("hi", pa.float64()),
            ("n", pa.int64()),  # frames (success) or candidates / pixels counted
            ("extra", pa.float64()),  # reliability: mean predicted probability of the bin
        ]
    ),
)

TRANSPARENT_SELECTIONS = _spec(
    name="transparent_selections",
    version="1.0",
    format="parquet",
    description="The top-1 candidate each method selects per test frame and missing ratio, and "
                "its ground-truth feasibility (METHODS H5).",
    schema=pa.schema(
        [
            ("frame_id", pa.string()),
            ("split", pa.string()),  # seen, unseen, reflective
            ("method", pa.string()),
            ("missing_ratio", pa.float64()),
            ("candidate_id", pa.int64()),
            ("object_id", pa.string()),
            ("p", pa.float64()),  # calibrated probability of the selected candidate
            ("feasible", pa.bool_()),
        ]
    ),
)

TRANSPARENT_COMPARISONS = _spec(
    name="transparent_comparisons",
    version="1.0",
    format="parquet",
    description="Exact paired sign-flip tests of per-frame success, the gated fusion against each "
                "other method, per missing ratio, Holm-adjusted over the family (METHODS H5).",
    schema=pa.schema(
        [
            ("method", pa.string()),
            ("reference", pa.string()),
            ("missing_ratio", pa.float64()),
            ("difference", pa.float64()),  # success(method) - success(reference), share of frames
            ("p_value", pa.float64()),
            ("p_holm", pa.float64()),
            ("n_frames", pa.int32()),
            ("test", pa.string()),  # exact, monte_carlo or trivial
        ]
    ),
)

SPECS = (DEPTH_SWEEP, DEPTH_SWEEP_LEVELS, TRANSPARENT_METRICS, TRANSPARENT_SELECTIONS,
         TRANSPARENT_COMPARISONS)
