"""Datasets of the first-target preselection system (METHODS I, papers/002): the per-frame
detections with every term of the score, and the study's outcomes, metrics and paired tests."""
from __future__ import annotations

import pyarrow as pa

__all__ = ["TARGETS", "TARGET_OUTCOMES", "TARGET_METRICS", "TARGET_COMPARISONS", "SPECS"]


def _spec(**kw):
    from graspforge.schemas import DatasetSpec

    return DatasetSpec(**kw)


TARGETS = _spec(
    name="targets",
    version="1.0",
    format="parquet",
    description="Per frame, selection variant and detection (METHODS I2-I4): the detection "
                "(class, material, confidence, mask statistics), every score term raw and "
                "normalised, the pressed risk rho, the hard block and its reason, the score, and "
                "whether this detection is the variant's target.",
    schema=pa.schema(
        [
            ("frame_id", pa.string()),
            ("source", pa.string()),
            # ours; highest (min median depth, no preselection); the ablations no_M, no_P, no_H, no_O,
            # no_A, no_B, no_refinement; the sensitivity variants w_M-20%, w_M+20%, w_P-20%, w_P+20%,
            # tau-20%, tau+20%
            ("variant", pa.string()),
            ("detection", pa.int32()),  # 0 .. n-1 in label order
            ("label", pa.int32()),  # mask label the detection came from (rendered: objects[label-1]); -1 unknown
            ("object_id", pa.string()),  # rendered: the ground-truth object; null for real frames
            ("object_class", pa.string()),  # the detector's class ("" unknown)
            ("material", pa.string()),
            ("confidence", pa.float64()),  # C_i
            ("area_px", pa.int64()),  # a_i of the refined mask
            ("z_mm", pa.float64()),  # median valid depth of the refined mask, mm
            ("refine_path", pa.string()),  # few_depths, band, morphology, component, refined; off
            ("boundary_ratio", pa.float64()),  # contour length / sqrt(area)
            ("iou_sum", pa.float64()),  # sum_j IoU(m_i, m_j)
            ("rho", pa.float64()),  # pressed risk (I4)
            ("E", pa.float64()),
            ("B", pa.float64()),
            ("O", pa.float64()),
            ("A", pa.float64()),
            ("P", pa.float64()),
            ("C", pa.float64()),
            ("M", pa.float64()),
            ("deformable", pa.bool_()),  # s_i
            ("rigid_like", pa.bool_()),  # g_i
            ("blocked", pa.bool_()),  # H_i
            ("block_reason", pa.string()),  # "" when not blocked
            ("score", pa.float64()),  # S_i of the variant's weights
            ("selected", pa.bool_()),  # this detection is the variant's target
        ]
    ),
)

TARGET_OUTCOMES = _spec(
    name="target_outcomes",
    version="1.0",
    format="parquet",
    description="Per frame and method (METHODS I5): the chosen target and its simulated outcome "
                "(acceptable, first-grasp success, severe disturbance) decided from the support "
                "graph and the candidates' ground-truth feasibility: simulation proxies.",
    schema=pa.schema(
        [
            ("frame_id", pa.string()),
            ("layout_id", pa.string()),  # the scene (its trials share it)
            ("layout_type", pa.string()),
            ("trial", pa.int32()),
            ("method", pa.string()),  # ours, highest, best_grasp, and the ablation / sensitivity variants
            ("target_label", pa.int32()),  # -1: no target (all blocked, nothing detected)
            ("object_id", pa.string()),
            ("acceptable", pa.bool_()),
            ("success", pa.bool_()),
            ("disturbance", pa.bool_()),
            ("n_moved", pa.int32()),  # non-target objects moved
            ("candidate_id", pa.int64()),  # the first grasp (null: none, or a deformable target)
            ("reason", pa.string()),  # why the outcome is what it is
        ]
    ),
)

TARGET_METRICS = _spec(
    name="target_metrics",
    version="1.0",
    format="parquet",
    description="The first-target study (METHODS I5): TSA, FSR and SDR per method and layout "
                "type with 95 % layout-cluster bootstrap intervals stratified by type, the "
                "paper's values beside them.",
    schema=pa.schema(
        [
            ("method", pa.string()),
            ("section", pa.string()),  # main, ablation, sensitivity
            ("layout_type", pa.string()),  # all, or one of the four types
            ("metric", pa.string()),  # tsa, fsr, sdr
            ("value", pa.float64()),
            ("lo", pa.float64()),
            ("hi", pa.float64()),
            ("se", pa.float64()),  # bootstrap standard error
            ("n_frames", pa.int32()),
            ("n_layouts", pa.int32()),
            ("difference", pa.float64()),  # value minus ours (ablation / sensitivity tables)
            ("paper", pa.float64()),  # papers/002's value where it reports one, else null
        ]
    ),
)

TARGET_COMPARISONS = _spec(
    name="target_comparisons",
    version="1.0",
    format="parquet",
    description="Exact paired sign-flip tests on per-layout count differences (ours minus a "
                "baseline, counts over the trials), Holm-adjusted over the family of 6 (METHODS I5).",
    schema=pa.schema(
        [
            ("method", pa.string()),
            ("reference", pa.string()),
            ("metric", pa.string()),
            ("difference", pa.float64()),  # mean per-frame difference
            ("p_value", pa.float64()),
            ("p_holm", pa.float64()),
            ("n_layouts", pa.int32()),
            ("n_nonzero", pa.int32()),
            ("test", pa.string()),
        ]
    ),
)

SPECS = (TARGETS, TARGET_OUTCOMES, TARGET_METRICS, TARGET_COMPARISONS)
