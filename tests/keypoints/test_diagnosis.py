"""Error diagnosis (Ronchi & Perona 2017) on hand-built persons, and worker scoring."""
from __future__ import annotations

import json

import numpy as np
import pytest

from annotation_tasks.keypoints import COCO_KEYPOINT_NAMES, COCO_SIGMAS, COCO_SKELETON
from evaluation.coco_eval import evaluate_images, load_data
from evaluation.diagnosis import diagnose, ks_distance, optimal_scores, worker_error_counts

NAMES = list(COCO_KEYPOINT_NAMES)
AREA = 20000.0
SIGMAS = np.array(COCO_SIGMAS)


def skeleton_points(x0: float, y0: float) -> np.ndarray:
    """A front-facing person, 17 parts well apart (left parts on the image's right)."""
    layout = {"nose": (50, 20), "left_eye": (58, 12), "right_eye": (42, 12), "left_ear": (66, 18),
              "right_ear": (34, 18), "left_shoulder": (80, 50), "right_shoulder": (20, 50),
              "left_elbow": (95, 90), "right_elbow": (5, 90), "left_wrist": (100, 130), "right_wrist": (0, 130),
              "left_hip": (70, 140), "right_hip": (30, 140), "left_knee": (72, 200), "right_knee": (28, 200),
              "left_ankle": (75, 260), "right_ankle": (25, 260)}
    return np.array([[x0 + layout[n][0], y0 + layout[n][1], 2] for n in NAMES], dtype=float)


def gt_file(persons: list[np.ndarray], image_size=(600, 400)) -> dict:
    anns = []
    for i, kps in enumerate(persons):
        xs, ys = kps[:, 0], kps[:, 1]
        anns.append({"id": i + 1, "image_id": 1, "category_id": 1, "iscrowd": 0, "area": AREA,
                     "bbox": [xs.min(), ys.min(), xs.max() - xs.min(), ys.max() - ys.min()],
                     "keypoints": kps.ravel().tolist(), "num_keypoints": int((kps[:, 2] > 0).sum())})
    return {"images": [{"id": 1, "width": image_size[0], "height": image_size[1], "file_name": "a.jpg"}],
            "annotations": anns,
            "categories": [{"id": 1, "name": "person", "keypoints": NAMES,
                            "skeleton": [list(p) for p in COCO_SKELETON]}]}


def det(kps: np.ndarray, score: float = 1.0, image_id: int = 1) -> dict:
    return {"image_id": image_id, "category_id": 1, "keypoints": np.asarray(kps, float).ravel().tolist(),
            "score": score}


def j(name: str) -> int:
    return NAMES.index(name)


def test_each_error_type_is_detected():
    a, b = skeleton_points(40, 40), skeleton_points(330, 40)
    d = a.copy()
    d[j("nose"), 0] += ks_distance(0.7, AREA, SIGMAS)[j("nose")]      # jitter: ks .7 with its own part
    d[j("left_wrist"), :2] = a[j("right_wrist"), :2]                   # inversion: on its right wrist
    d[j("left_knee"), :2] = b[j("left_knee"), :2]                      # swap: on the other person's knee
    d[j("right_ankle"), :2] = [590, 5]                                 # miss: nowhere near any part
    report = diagnose(gt_file([a, b]), [det(d)])
    labels = dict(zip(NAMES, report["detections"][0]["labels"]))
    assert report["detections"][0]["gt_id"] == 1
    assert labels["nose"] == "jitter"
    assert labels["left_wrist"] == "inversion"
    assert labels["left_knee"] == "swap"
    assert labels["right_ankle"] == "miss"
    assert labels["left_eye"] == "good" and labels["right_wrist"] == "good"
    counts = report["keypoint_errors"]["counts"]
    assert counts == {"good": 13, "jitter": 1, "inversion": 1, "swap": 1, "miss": 1}
    assert report["keypoint_errors"]["per_keypoint"]["swap"][j("left_knee")] == 1


def test_correcting_misses_recovers_the_ap_they_cost():
    a = skeleton_points(40, 40)
    d = a.copy()
    far = [j(n) for n in ("left_hip", "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle",
                          "left_wrist", "right_wrist", "left_elbow", "right_elbow")]
    d[far, :2] = [[590, 390]]
    steps = {s["step"]: s for s in diagnose(gt_file([a]), [det(d)])["correction_steps"]}
    assert steps["original"]["AP"] == 0.0          # OKS = 7/17 < .5
    assert steps["miss"]["AP"] == pytest.approx(1.0)
    assert steps["miss"]["AP_gain"] == pytest.approx(1.0)
    assert steps["jitter"]["AP_gain"] == 0.0


def test_inversions_corrected_cost_nothing_after():
    a = skeleton_points(40, 40)
    flipped = a.copy()
    for left in [n for n in NAMES if n.startswith("left_")]:
        right = "right_" + left[5:]
        flipped[[j(left), j(right)]] = a[[j(right), j(left)]]
    report = diagnose(gt_file([a]), [det(flipped)])
    assert report["keypoint_errors"]["counts"]["inversion"] == 16
    steps = {s["step"]: s for s in report["correction_steps"]}
    assert steps["original"]["AP"] < 1.0
    assert steps["inversion"]["AP"] == pytest.approx(1.0)


def test_background_false_positives_and_false_negatives_are_counted():
    a, b = skeleton_points(40, 40), skeleton_points(330, 40)
    noise = np.c_[np.linspace(250, 300, 17), np.full(17, 390.0), np.ones(17)]
    report = diagnose(gt_file([a, b]), [det(a, 0.4), det(noise, 0.9)])
    assert report["background_false_positives"]["count"] == 1
    assert report["background_false_positives"]["max_score"] == 0.9
    assert report["false_negatives"]["count"] == 1
    steps = {s["step"]: s for s in report["correction_steps"]}
    assert steps["background_fp"]["AP"] >= steps["score"]["AP"]
    assert steps["false_negatives"]["AP"] == pytest.approx(1.0)


def test_optimal_scores_follow_the_best_assignment():
    a, b = skeleton_points(40, 40), skeleton_points(330, 40)
    near_a = a.copy()
    near_a[:, 0] += 4
    gt = gt_file([a, b])
    data = load_data(gt, [det(near_a, 0.9), det(b, 0.1), det(b, 0.5)])
    evals = evaluate_images(data, thresholds=[0.5], area_range=(0, 1e10), max_dets=100)
    scores = optimal_scores(evals)
    oks = evals[0].oks
    assert scores[1] == pytest.approx(oks[list(evals[0].dt_ids).index(1)].max())
    assert sorted([scores[2], scores[3]]) == pytest.approx([0.0, 1.0])   # one duplicate of b is left over


def test_occlusion_and_crowding_cells_hold_their_persons():
    a, b = skeleton_points(40, 40), skeleton_points(90, 40)      # overlapping boxes
    c = skeleton_points(420, 40)
    c[:8, 2] = 0                                                # 9 labelled parts
    report = diagnose(gt_file([a, b, c]), [det(a), det(b), det(c)])
    cells = {(x["overlaps"], x["keypoints"]): x for x in report["occlusion_crowding"]["cells"]}
    assert cells[("1-2", "16-17")]["n_persons"] == 2
    assert cells[("0", "6-10")]["n_persons"] == 1
    assert cells[("0", "6-10")]["AP"] == pytest.approx(1.0)
    assert sum(x["n_persons"] for x in cells.values()) == 3


def test_worker_answers_are_scored_by_error_type():
    a, b = skeleton_points(40, 40), skeleton_points(330, 40)
    gold = {10: {"image_id": 1, "keypoints": a.tolist(), "area": AREA},
            11: {"image_id": 1, "keypoints": b.tolist(), "area": AREA}}
    clicks = a.copy()
    clicks[j("left_wrist"), :2] = a[j("right_wrist"), :2]
    clicks[j("left_knee"), :2] = b[j("left_knee"), :2]
    clicks[j("nose")] = [0, 0, 0]
    counts = worker_error_counts([{"person_id": 10, "keypoints": clicks.tolist()},
                                  {"person_id": 11, "keypoints": b.tolist()},
                                  {"person_id": 99, "keypoints": b.tolist()}], gold)
    assert counts["inversion"] == 1 and counts["swap"] == 1 and counts["skipped"] == 1
    assert counts["good"] == 14 + 17
    assert counts["n_answers"] == 2 and counts["unknown_person"] == 1


@pytest.mark.slow  # a report with plots: ~3 s of CPU
def test_cli_writes_report_and_plots(tmp_path, coco_gt, make_detections, capsys):
    from app.cli import main

    gt_path, dt_path = tmp_path / "gt.json", tmp_path / "dt.json"
    gt_path.write_text(json.dumps(coco_gt))
    dt_path.write_text(json.dumps(make_detections(coco_gt, 3)))
    out = tmp_path / "out"
    assert main(["evaluate", "keypoints", "--gt", str(gt_path), "--dt", str(dt_path), "--out", str(out)]) == 0
    report = json.loads((out / "report.json").read_text())
    assert set(report["metrics"]) >= {"AP", "AP50", "AR_large"}
    assert [s["step"] for s in report["diagnosis"]["correction_steps"]] == [
        "original", "miss", "swap", "inversion", "jitter", "score", "background_fp", "false_negatives"]
    for name in report["plots"]:
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert {"error_prc.png", "error_pies.png", "prc.png"} <= set(report["plots"])
    assert "AP=" in capsys.readouterr().out
    dt_path.write_text("{not json")
    assert main(["evaluate", "keypoints", "--gt", str(gt_path), "--dt", str(dt_path), "--out", str(out)]) == 2


def test_images_without_detections_are_false_negatives(coco_gt):
    first = coco_gt["images"][0]["id"]
    dts = [{"image_id": a["image_id"], "category_id": 1, "keypoints": a["keypoints"], "score": 1.0}
           for a in coco_gt["annotations"] if a["image_id"] != first and a["num_keypoints"]]
    report = diagnose(coco_gt, dts)
    assert report["false_negatives"]["count"] == sum(
        1 for a in coco_gt["annotations"] if a["image_id"] == first and a["num_keypoints"] and a["area"] >= 32 ** 2)
    assert report["keypoint_errors"]["counts"]["good"] > 0
    assert report["correction_steps"][-1]["AP"] == pytest.approx(1.0)
