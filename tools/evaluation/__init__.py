"""Evaluation of detections and poses against ground truth: VOC 11-point AP, pose errors, the `binpick eval` JSON."""
