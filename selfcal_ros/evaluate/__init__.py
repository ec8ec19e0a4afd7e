"""Evaluation: Eigen-protocol depth metrics and the learned K against the true one (`selfcal evaluate`)."""
from selfcal_ros.evaluate.metrics import (DepthMetricAccumulator, depth_errors, eigen_image_metrics,
                                          garg_crop_mask, intrinsics_error)

__all__ = ["DepthMetricAccumulator", "depth_errors", "eigen_image_metrics", "garg_crop_mask", "intrinsics_error"]
