"""Frozen-encoder evaluation: kNN and linear classification probes, a linear segmentation probe, PCA images, a model
benchmark and the RGB-style baseline input.

Modules: :mod:`.features` (input presets, :class:`FeatureOptions`, extraction, feature cache), :mod:`.knn`,
:mod:`.linear`, :mod:`.seg`, :mod:`.pca`, :mod:`.bench_models`, :mod:`.baselines`, :mod:`.embed` (a set's features
to Parquet / npy), :mod:`.similarity` (linear CKA of one encoder's features to another's), :mod:`.results` (typed
probe results) and :mod:`.suite` (:func:`evaluate_encoder` for one model's
table row, :func:`compare_presets`, :func:`format_eval_table`).
"""
from __future__ import annotations

from ..models.encoder import Encoder, as_encoder
from .baselines import RgbMinMaxTransform, rgb_minmax
from .features import PRESETS, FeatureOptions, FeatureSet, SetPaths, extract_features
from .knn import knn_classify, run_knn, weighted_knn
from .linear import linear_probe, run_linear
from .results import EvalRow, KnnProbeResult, LinearProbeResult, ProbeResult, SegProbeResult
from .seg import confusion_matrix, iou_from_confusion, miou, run_seg
from .similarity import SimilarityResult, feature_similarity, linear_cka
from .suite import PROBES, compare_presets, evaluate_encoder, format_eval_table

#: another name of the one encoder type
EncoderAdapter = Encoder

__all__ = [
    "PRESETS", "PROBES", "Encoder", "EncoderAdapter", "EvalRow", "FeatureOptions", "FeatureSet", "KnnProbeResult",
    "LinearProbeResult", "ProbeResult", "RgbMinMaxTransform", "SegProbeResult", "SetPaths", "SimilarityResult",
    "as_encoder", "compare_presets", "confusion_matrix", "evaluate_encoder", "extract_features",
    "feature_similarity", "format_eval_table", "iou_from_confusion", "knn_classify", "linear_cka", "linear_probe",
    "miou", "rgb_minmax", "run_knn", "run_linear", "run_seg", "weighted_knn",
]
