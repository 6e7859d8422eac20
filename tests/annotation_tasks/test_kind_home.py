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


def _kind_switches(path) -> list[str]:
    """`x == "<kind>"`, `x != "<kind>"`, `x in ("<kind>", ...)` in one module (not `"keypoints" in record`,
    a field's name)."""
    import ast

    def names(node) -> set:
        constants = node.elts if isinstance(node, (ast.Tuple, ast.List, ast.Set)) else [node]
        return {c.value for c in constants if isinstance(c, ast.Constant) and isinstance(c.value, str)}

    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if not isinstance(node, ast.Compare):
            continue
        left = node.left
        for op, right in zip(node.ops, node.comparators):
            if isinstance(op, (ast.Eq, ast.NotEq)):
                compared = names(left) | names(right)
            elif isinstance(op, (ast.In, ast.NotIn)):
                compared = names(right)
            else:
                compared = set()
            if compared & set(KINDS):
                found.append(f"{path}:{node.lineno}: {ast.unparse(node)}")
            left = right
    return found


def test_no_module_of_the_web_layer_or_services_switches_on_a_kind_name():
    """What differs between kinds is a `TaskKind` field, set in the kind's own module: a kind added or
    changed there reaches every page, rule and export without an edit elsewhere."""
    from pathlib import Path

    app = Path(__file__).resolve().parents[2] / "app"
    modules = sorted(app.rglob("*.py"))
    assert len(modules) > 50
    assert [hit for path in modules for hit in _kind_switches(path)] == []
    # The scan finds what it looks for.
    assert _kind_switches(Path(exporting.__file__).with_name("adaptive.py")) == []
    probe = app.parent / "test-output" / "kind_switch_probe.py"
    probe.parent.mkdir(exist_ok=True)
    probe.write_text('def f(kind, record):\n    return (kind == "keypoints" or kind in ("orientation", "x")\n'
                     '            or "keypoints" in record)\n')
    assert len(_kind_switches(probe)) == 2
