"""The keypoints task kind: payload and answer contract, validation messages, task generation."""
from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from annotation_tasks import AnswerInvalid, get_kind
from annotation_tasks.keypoints import COCO_KEYPOINT_NAMES, external_id, flip_index, persons_from_coco

KIND = get_kind("keypoints")
PAYLOAD = {"image": {"url": "coco/a.jpg", "width": 640, "height": 480, "coco_image_id": 7},
           "bbox": [100, 50, 200, 300], "ann_id": 11}


def answer(points=None):
    points = points if points is not None else [[150 + i, 100 + i, 2] for i in range(17)]
    return {"keypoints": points}


def test_a_complete_answer_is_accepted_and_keeps_coco_coding():
    points = [[150 + i, 100 + i, 2] for i in range(17)]
    points[3] = [0, 0, 0]
    points[4] = [10.5, 479.0, 1]
    parsed = KIND.parse_answer(PAYLOAD, answer(points))
    assert [list(p) for p in parsed.keypoints] == points


def test_wrong_number_of_parts_names_the_field():
    with pytest.raises(AnswerInvalid) as exc:
        KIND.parse_answer(PAYLOAD, answer([[1, 1, 2]] * 16))
    assert exc.value.field == "keypoints"
    assert "17" in exc.value.message


@pytest.mark.parametrize("v", [3, -1, 7])
def test_visibility_outside_coco_codes_is_refused(v):
    points = [[150, 100, 2]] * 17
    points = [list(p) for p in points]
    points[5][2] = v
    with pytest.raises(AnswerInvalid) as exc:
        KIND.parse_answer(PAYLOAD, answer(points))
    assert exc.value.field == "keypoints[5]"
    assert "left_shoulder" in exc.value.message


@pytest.mark.parametrize("point", [[641, 10, 2], [10, -0.5, 1], [-3, 5, 2], [5, 480.01, 2]])
def test_points_outside_the_image_are_refused(point):
    points = [[150, 100, 2] for _ in range(17)]
    points[9] = point
    with pytest.raises(AnswerInvalid) as exc:
        KIND.parse_answer(PAYLOAD, answer(points))
    assert exc.value.field == "keypoints[9]"
    assert "outside" in exc.value.message


def test_a_part_not_in_the_image_must_be_at_the_origin():
    points = [[150, 100, 2] for _ in range(17)]
    points[0] = [150, 100, 0]
    with pytest.raises(AnswerInvalid) as exc:
        KIND.parse_answer(PAYLOAD, answer(points))
    assert exc.value.field == "keypoints[0]"


def test_malformed_answers_fail_the_schema():
    with pytest.raises(ValidationError):
        KIND.parse_answer(PAYLOAD, {"keypoints": [[1, 2]] * 17})
    with pytest.raises(ValidationError):
        KIND.parse_answer(PAYLOAD, {"keypoints": [[1, 2, 2]] * 17, "extra": 1})
    with pytest.raises(ValidationError):
        KIND.parse_answer(PAYLOAD, {"keypoints": [[float("nan"), 2, 2]] * 17})


def test_a_custom_skeleton_sets_the_number_of_parts():
    payload = dict(PAYLOAD, keypoint_names=["head", "left_hand", "right_hand"], skeleton=[[1, 2], [1, 3]])
    KIND.parse_answer(payload, answer([[10, 10, 2], [20, 20, 1], [0, 0, 0]]))
    with pytest.raises(AnswerInvalid):
        KIND.parse_answer(payload, answer([[10, 10, 2]] * 17))


@pytest.mark.parametrize("bad", [
    {"bbox": [0, 0, 0, 10]},
    {"keypoint_names": ["a", "b"]},                                  # own names need a skeleton
    {"keypoint_names": ["a", "b"], "skeleton": [[1, 3]]},            # index past the names
    {"keypoint_names": ["a", "a"], "skeleton": [[1, 2]]},
    {"segmentation": [[1, 2, 3, 4]]},
])
def test_bad_payloads_are_refused(bad):
    with pytest.raises(ValidationError):
        KIND.parse_payload({**PAYLOAD, **bad})


@settings(max_examples=60, deadline=None)
@given(st.data())
def test_any_in_image_answer_is_accepted(data):
    width, height = data.draw(st.integers(1, 4000)), data.draw(st.integers(1, 4000))
    payload = {**PAYLOAD, "image": {"url": "x.jpg", "width": width, "height": height}}
    points = []
    for _ in range(17):
        v = data.draw(st.sampled_from([0, 1, 2]))
        if v == 0:
            points.append([0, 0, 0])
        else:
            points.append([data.draw(st.floats(0, width)), data.draw(st.floats(0, height)), v])
    KIND.parse_answer(payload, answer(points))


def test_flip_index_swaps_left_and_right():
    flip = flip_index(COCO_KEYPOINT_NAMES)
    assert flip[0] == 0
    assert COCO_KEYPOINT_NAMES[flip[COCO_KEYPOINT_NAMES.index("left_wrist")]] == "right_wrist"
    assert [flip[f] for f in flip] == list(range(17))


def test_tasks_from_the_coco_sample(coco_gt):
    persons = persons_from_coco(coco_gt)
    payloads = KIND.generate_tasks(persons, image_url="coco/{file_name}")
    areas = [a["bbox"][2] * a["bbox"][3] for a in coco_gt["annotations"] if not a["iscrowd"]]
    assert len(payloads) == sum(a >= 32 ** 2 for a in areas)
    for p in payloads:
        KIND.parse_payload(p)
        assert p["image"]["url"].startswith("coco/")
    assert len({external_id(p) for p in payloads}) == len(payloads)
