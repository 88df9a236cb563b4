"""Evaluation: KITTI 2015 scene-flow metrics, the evaluators, error maps and the submission writer."""

from .error_maps import disparity_error_image, flow_error_image, scene_flow_error_image
from .evaluator import (
    ConstantSceneFlowModel,
    evaluate_constant_baseline,
    evaluate_eigen,
    evaluate_kitti2015,
    evaluate_predictions,
    format_table,
    predict_kitti_outputs,
    predict_scene_flow,
)
from .metrics import (
    OUTLIER_ABS_PX,
    OUTLIER_REL,
    DepthMetricAccumulator,
    SceneFlowMetricAccumulator,
    compute_depth_errors,
    eigen_depth_metrics,
    outlier_mask,
    project_velodyne_to_depth,
)
from .submission import check_submission, write_submission, zip_submission

__all__ = [
    "OUTLIER_ABS_PX",
    "OUTLIER_REL",
    "SceneFlowMetricAccumulator",
    "DepthMetricAccumulator",
    "compute_depth_errors",
    "outlier_mask",
    "eigen_depth_metrics",
    "project_velodyne_to_depth",
    "predict_scene_flow",
    "predict_kitti_outputs",
    "evaluate_kitti2015",
    "evaluate_predictions",
    "evaluate_constant_baseline",
    "evaluate_eigen",
    "ConstantSceneFlowModel",
    "format_table",
    "disparity_error_image",
    "flow_error_image",
    "scene_flow_error_image",
    "write_submission",
    "check_submission",
    "zip_submission",
]
