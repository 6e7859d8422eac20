"""A task kind's own answers to what the console and the exports ask of it (`TaskKind`)."""
from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from annotation_tasks import KINDS, get_kind
from app.services import exporting

risks = st.lists(st.floats(0, 1), min_size=1, max_size=17)


@given(risks)
def test_a_keypoints_confidence_is_one_minus_its_least_sure_part(risk):
    kind = get_kind("keypoints")
    record = {"keypoints": [[1.0, 2.0, 2]] * len(risk), "risk": risk, "n_votes": 3, "finished": False}
    assert kind.confidence(record) == pytest.approx(1 - max(risk))
    assert kind.confidence({**record, "max_risk": max(risk)}) == pytest.approx(1 - max(risk))
    assert 0.0 <= kind.confidence(record) <= 1.0


@given(st.floats(0, 1), st.floats(0, 0.5))
def test_a_label_confidence_is_the_models_own_else_one_minus_its_risk(confidence, risk):
    kind = get_kind("pairwise_depth")
    assert kind.confidence({"label": 1, "confidence": confidence, "risk": risk}) == confidence
    assert kind.confidence({"label": 1, "risk": risk}) == pytest.approx(1 - risk)


@pytest.mark.parametrize("name", sorted(KINDS))
def test_every_kind_exports_its_own_format_and_the_votes(name):
    kind = get_kind(name)
    assert kind.export_format in exporting.FORMATS
    assert exporting.formats_for(name) == [kind.export_format, "votes"]


@pytest.mark.parametrize("name", sorted(KINDS))
def test_nothing_to_show_is_a_dash_and_no_confidence(name):
    kind = get_kind(name)
    assert kind.answer_summary(None) == "–" and kind.result_summary(None) == "–"
    assert kind.confidence(None) is None and kind.confidence({}) is None


def test_a_pairwise_depth_answer_votes_one_way_everywhere():
    """The vote consolidation reads, the one the scene counts and the one the summary names are the same."""
    kind = get_kind("pairwise_depth")
    payload = {"image": {"url": "a.png", "width": 100, "height": 100}, "keypoints": [[10, 10], [50, 50], [90, 90]],
               "keypoint_names": ["nose", "left_wrist", "right_ankle"], "pair": [2, 0]}
    answers = [{"closer": 1}, {"closer": 1}, {"closer": 0}]
    assert [kind.vote(a) for a in answers] == [1, 1, 0]
    scene = kind.scene(payload, answers, {"label": 1})
    assert [t["text"] for t in scene["texts"]] == ["1/3", "2/3"]
    assert kind.answer_summary(answers[0], payload) == "nose closer"  # pair[1] is the nose
    assert kind.result_summary({"label": 0, "override": {"label": 1}}, payload) == "nose closer"
