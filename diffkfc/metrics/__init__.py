"""Metrics (SPEC §6): ADE, K-Err, KS, foot skating, Diversity, FID, R-Precision, tables.

Imports numpy (and scipy inside functions) only; ``diffkfc eval`` lives in
:mod:`diffkfc.metrics.evaluate`.
"""
from .contrastive import ContrastiveEvaluator, train_contrastive_evaluator
from .evaluator import Evaluator, builtin_evaluator, evaluator_metrics, load_evaluator
from .motion import (
    activation_statistics,
    ade,
    as_frame_mask,
    diversity,
    euclidean_distance_matrix,
    fid,
    foot_skating_ratio,
    frechet_distance,
    keyframe_error,
    keyframe_smoothness,
    matching_score,
    motion_descriptor,
    multimodality,
    r_precision,
)
from .table import METRICS, TABLE2_COLUMNS, MetricSpec, MetricTable, mean_ci

__all__ = [
    "ade", "keyframe_error", "keyframe_smoothness", "foot_skating_ratio", "motion_descriptor",
    "diversity", "multimodality", "activation_statistics", "fid", "frechet_distance", "r_precision",
    "matching_score", "euclidean_distance_matrix", "as_frame_mask",
    "MetricTable", "MetricSpec", "METRICS", "TABLE2_COLUMNS", "mean_ci",
    "Evaluator", "evaluator_metrics", "load_evaluator", "builtin_evaluator",
    "ContrastiveEvaluator", "train_contrastive_evaluator",
]
