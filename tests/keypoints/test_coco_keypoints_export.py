"""The `coco_keypoints` export: loads in pycocotools, same bytes for the same inputs."""
from __future__ import annotations

import contextlib
import io
import json
import random

import pytest

from exports.coco_keypoints import write_coco_keypoints


def records(coco_gt):
    images = [{k: img[k] for k in ("id", "file_name", "width", "height")} for img in coco_gt["images"]]
    persons = []
    for a in coco_gt["annotations"]:
        kps = a["keypoints"]
        persons.append({"id": a["id"], "image_id": a["image_id"], "bbox": a["bbox"],
                        "keypoints": [[kps[3 * j], kps[3 * j + 1], kps[3 * j + 2]] for j in range(17)],
                        "segmentation": a["segmentation"] if isinstance(a["segmentation"], list) else []})
    return images, persons


def test_export_loads_in_pycocotools_and_evaluates_itself_perfectly(tmp_path, coco_gt):
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    images, persons = records(coco_gt)
    counts = write_coco_keypoints(images, persons, tmp_path)
    assert counts["images"] == 4 and counts["persons"] == len(persons)
    path = tmp_path / "person_keypoints.json"
    with contextlib.redirect_stdout(io.StringIO()):
        coco = COCO(str(path))
        assert coco.loadCats(1)[0]["keypoints"][9] == "left_wrist"
        assert len(coco.loadCats(1)[0]["skeleton"]) == 19
        res = coco.loadRes([{"image_id": a["image_id"], "category_id": 1, "keypoints": a["keypoints"], "score": 1}
                            for a in coco.dataset["annotations"] if a["num_keypoints"]])
        ev = COCOeval(coco, res, "keypoints")
        ev.evaluate(), ev.accumulate(), ev.summarize()
    assert ev.stats[0] == pytest.approx(1.0)
    ann = {a["id"]: a for a in coco.dataset["annotations"]}
    for a in coco_gt["annotations"]:
        assert ann[a["id"]]["num_keypoints"] == a["num_keypoints"]
        assert ann[a["id"]]["area"] > 0


def test_same_inputs_in_any_order_give_the_same_bytes(tmp_path, coco_gt):
    images, persons = records(coco_gt)
    write_coco_keypoints(images, persons, tmp_path / "a")
    rng = random.Random(3)
    rng.shuffle(images)
    rng.shuffle(persons)
    write_coco_keypoints(images, persons, tmp_path / "b")
    a = (tmp_path / "a" / "person_keypoints.json").read_bytes()
    assert a == (tmp_path / "b" / "person_keypoints.json").read_bytes()
    ids = [(x["image_id"], x["id"]) for x in json.loads(a)["annotations"]]
    assert ids == sorted(ids)


def test_parts_not_in_the_image_are_zeroed_and_risk_is_kept(tmp_path):
    images = [{"id": 1, "file_name": "a.jpg", "width": 100, "height": 100}]
    kps = [[10.5, 20, 2]] * 16 + [[55, 66, 0]]
    write_coco_keypoints(images, [{"id": 5, "image_id": 1, "bbox": [0, 0, 50, 60], "keypoints": kps,
                                   "keypoint_risk": [0.01] * 17}], tmp_path)
    ann = json.loads((tmp_path / "person_keypoints.json").read_text())["annotations"][0]
    assert ann["keypoints"][-3:] == [0, 0, 0]
    assert ann["num_keypoints"] == 16
    assert ann["area"] == 3000 and ann["iscrowd"] == 0
    assert ann["keypoint_risk"] == [0.01] * 17


@pytest.mark.parametrize("change, message", [
    ({"keypoints": [[1, 1, 2]] * 16}, "17"),
    ({"keypoints": [[1, 1, 3]] * 17}, "visibility"),
    ({"image_id": 99}, "not among the images"),
    ({"bbox": [0, 0, -1, 5]}, "bbox"),
])
def test_bad_person_records_are_refused(tmp_path, change, message):
    images = [{"id": 1, "file_name": "a.jpg", "width": 100, "height": 100}]
    person = {"id": 5, "image_id": 1, "bbox": [0, 0, 50, 60], "keypoints": [[1, 1, 2]] * 17, **change}
    with pytest.raises(ValueError, match=message):
        write_coco_keypoints(images, [person], tmp_path)
