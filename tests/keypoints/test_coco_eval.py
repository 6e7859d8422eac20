"""COCO keypoint AP/AR: our numpy evaluation against pycocotools' COCOeval on the same files."""
from __future__ import annotations

import contextlib
import copy
import io

import numpy as np
import pytest

from evaluation.coco_eval import EvaluationInputError, compute_oks, evaluate, load_data


def pycocotools_stats(gt: dict, dts: list[dict]) -> np.ndarray:
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    with contextlib.redirect_stdout(io.StringIO()):
        coco_gt = COCO()
        coco_gt.dataset = copy.deepcopy(gt)
        coco_gt.createIndex()
        coco_dt = coco_gt.loadRes(copy.deepcopy(dts))
        ev = COCOeval(coco_gt, coco_dt, "keypoints")
        ev.evaluate()
        ev.accumulate()
        ev.summarize()
    return np.array(ev.stats)


@pytest.mark.parametrize("seed", range(12))
def test_ap_and_ar_equal_pycocotools(coco_gt, make_detections, seed):
    dts = make_detections(coco_gt, seed)
    ours = evaluate(coco_gt, dts).stats_list()
    np.testing.assert_allclose(ours, pycocotools_stats(coco_gt, dts), atol=1e-6, rtol=0)


def test_detections_with_boxes_use_the_box_area(coco_gt, make_detections):
    dts = make_detections(coco_gt, 4)
    for i, d in enumerate(dts):
        d["bbox"] = [10, 10, 40 + 13 * i, 60 + 7 * i]     # some small, some medium, some large
    np.testing.assert_allclose(evaluate(coco_gt, dts).stats_list(), pycocotools_stats(coco_gt, dts), atol=1e-6)


def test_crowd_ground_truth_matches_many_detections(coco_gt, make_detections):
    gt = copy.deepcopy(coco_gt)
    gt["annotations"][1]["iscrowd"] = 1
    gt["annotations"][4]["iscrowd"] = 1
    dts = make_detections(gt, 5) + make_detections(gt, 6)
    np.testing.assert_allclose(evaluate(gt, dts).stats_list(), pycocotools_stats(gt, dts), atol=1e-6)


def test_perfect_detections_score_one(coco_gt):
    dts = [{"image_id": a["image_id"], "category_id": 1, "keypoints": a["keypoints"], "score": 1.0}
           for a in coco_gt["annotations"] if a["num_keypoints"] > 0]
    stats = evaluate(coco_gt, dts).stats
    assert stats["AP"] == pytest.approx(1.0)
    assert stats["AR"] == pytest.approx(1.0)


def test_oks_is_one_on_the_person_and_falls_with_distance(coco_gt):
    data = load_data(coco_gt, [])
    key = next(k for k, g in data.gts.items() if len(g) > 1)
    persons = data.gts[key]
    oks = compute_oks(persons.keypoints[:, :, :2], persons, data.sigmas)
    labelled = persons.keypoints[:, :, 2].max(axis=1) > 0
    assert np.allclose(np.diag(oks)[labelled], 1.0)
    moved = persons.keypoints[:, :, :2] + 5.0
    assert np.all(compute_oks(moved, persons, data.sigmas).diagonal()[labelled] < 1.0)


def test_bad_detections_are_refused_with_the_record(coco_gt):
    with pytest.raises(EvaluationInputError, match="#0.*image_id"):
        evaluate(coco_gt, [{"image_id": 123456789, "category_id": 1, "keypoints": [0] * 51, "score": 1}])
    with pytest.raises(EvaluationInputError, match="score"):
        evaluate(coco_gt, [{"image_id": 785, "category_id": 1, "keypoints": [0] * 51}])
    with pytest.raises(EvaluationInputError, match="51"):
        evaluate(coco_gt, [{"image_id": 785, "category_id": 1, "keypoints": [0] * 48, "score": 1}])
