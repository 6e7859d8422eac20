"""Answers that mean the same compare equal, and orders that differ do not: a ranking of portraits and
keypoints by part keep their order in gold checks, vote keys and disagreement, sets of ids do not."""
from __future__ import annotations

from annotation_tasks import KINDS, get_kind
from annotation_tasks.review import canonical, vote_key


def test_a_different_ranking_of_the_same_portraits_is_another_answer():
    kind = get_kind("portrait_reorder")
    gold = {"order": ["a", "b", "c", "d"]}
    assert kind.agrees({"order": ["a", "b", "c", "d"]}, gold)
    assert not kind.agrees({"order": ["b", "a", "c", "d"]}, gold)
    assert vote_key({"order": ["b", "a", "c", "d"]}) != vote_key(gold)
    assert abs(kind.disagreement([gold, gold, {"order": ["d", "c", "b", "a"]}]) - 1 / 3) < 1e-12


def test_keypoints_keep_each_part_and_its_coordinates_in_place():
    left, right = [10.0, 20.0, 2], [30.0, 20.0, 2]
    assert vote_key({"keypoints": [left, right]}) != vote_key({"keypoints": [right, left]})
    assert canonical({"keypoints": [[5.0, 1.0, 2]]}) == {"keypoints": [[5.0, 1.0, 2]]}  # x before y, not sorted
    assert vote_key({"keypoints": [left, right]}) == vote_key({"keypoints": [list(left), list(right)]})


def test_sets_of_ids_compare_equal_in_any_order():
    kind = get_kind("coco_a_interactions")
    assert kind.agrees({"interactions": [3, 2], "occluded": False}, {"occluded": False, "interactions": [2, 3]})
    assert vote_key({"interactions": [3, 2], "occluded": False}) == vote_key({"interactions": [2, 3],
                                                                               "occluded": False})


def test_an_ordered_field_name_belongs_to_one_kind_only():
    """`canonical` serves every kind with one set of ordered names: no other kind may answer a list by it."""
    for kind in KINDS.values():
        for name in kind.ordered_fields:
            assert name in kind.answer_model.model_fields, (kind.name, name)
            others = [k.name for k in KINDS.values() if k is not kind and name in k.answer_model.model_fields]
            assert not others, f"{name!r} is ordered in {kind.name} but also an answer field of {others}"
