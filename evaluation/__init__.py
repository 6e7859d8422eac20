"""Evaluation of pose predictions and of crowd workers: COCO keypoint AP/AR (numpy, equal to
pycocotools) and the error diagnosis of Ronchi & Perona (ICCV 2017)."""
from evaluation.coco_eval import EvaluationInputError, compute_oks, evaluate, load_data
from evaluation.diagnosis import classify_keypoints, diagnose, worker_error_counts

__all__ = ["EvaluationInputError", "classify_keypoints", "compute_oks", "diagnose", "evaluate", "load_data",
           "worker_error_counts"]
