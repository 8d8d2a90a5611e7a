"""Metrics (numpy/torch/pycocoevalcap only): planning, captions, counterfactual AP/AR, images, facts."""

from doe_ros.eval.metrics.captions import caption_scores
from doe_ros.eval.metrics.counterfactual import counterfactual_scores, extract_categories
from doe_ros.eval.metrics.facts import FactSpec, fact_accuracy, fact_confusion
from doe_ros.eval.metrics.images import (
    FeatureExtractor,
    InceptionFeatures,
    RandomConvFeatures,
    fid,
    fid_from_features,
    frechet_distance,
    psnr,
    ssim,
)
from doe_ros.eval.metrics.planning import (
    OMNIDRIVE,
    STP3,
    Agent,
    CollisionConfig,
    PlanningAccumulator,
    box_collisions,
    l2_errors,
)

__all__ = [
    "OMNIDRIVE", "STP3", "Agent", "CollisionConfig", "FactSpec", "FeatureExtractor", "InceptionFeatures",
    "PlanningAccumulator", "RandomConvFeatures", "box_collisions", "caption_scores", "counterfactual_scores",
    "extract_categories", "fact_accuracy", "fact_confusion", "fid", "fid_from_features", "frechet_distance",
    "l2_errors", "psnr", "ssim",
]
