"""Corrections and gold answers through each kind's form (annotation_tasks/forms.py), not raw JSON: the form
the task page shows posts back the answer it was filled with, the kind's schema checks what an author sends
(a clear 422 otherwise), and the record fields the correction replaces are what the exports read."""
from __future__ import annotations

import html
import re

import pytest
from hypothesis import given
from hypothesis import strategies as st

from annotation_tasks import KINDS, AnswerInvalid, get_kind, vvn
from annotation_tasks.forms import FormField, answer_from_form, number_text

IMAGE = {"url": "kinds/im.png", "width": 200, "height": 300}
REGION = {"ann_id": 1, "bbox": [20.0, 30.0, 80.0, 200.0]}
ALONE = sorted(vvn.allowed_action_ids(False))
EMOTIONS = sorted(vvn.adverb_ids("emotion"))
PAIR_ACTIONS = sorted(vvn.allowed_action_ids(True))
LOCATION, DISTANCE = sorted(vvn.adverb_ids("location")), sorted(vvn.adverb_ids("distance"))

PAYLOADS = {
    "pairwise_depth": {"image": IMAGE, "keypoints": [[60.0, 80.0], [140.0, 90.0], [100.0, 220.0]],
                       "keypoint_names": ["left_wrist", "right_wrist", "left_ankle"], "pair": [0, 2]},
    "orientation": {"image": IMAGE, "bbox": [20.0, 30.0, 80.0, 200.0]},
    "coco_a_interactions": {"image": IMAGE, "subject": REGION,
                            "candidates": [{"ann_id": 2, "bbox": [120.0, 40.0, 50.0, 50.0], "category": "cup"},
                                           {"ann_id": 3, "bbox": [10.0, 200.0, 60.0, 60.0], "category": "dog"}]},
    "coco_a_actions": {"image": IMAGE, "subject": REGION},
    "portrait_reorder": {"subject_id": "s1", "portraits": [{"portrait_id": f"p{j}", "url": f"kinds/p{j}.png"}
                                                           for j in range(3)]},
    "keypoints": {"image": IMAGE, "bbox": [20.0, 30.0, 80.0, 200.0],
                  "keypoint_names": ["nose", "left_wrist", "right_wrist"], "skeleton": [[1, 2], [1, 3]]},
}
#: What the three workers answer (the second disagrees), what the author corrects to, and a bad correction
#: with the words of the kind's refusal.
CASES = {
    "pairwise_depth": ([{"closer": 0}, {"closer": 1}, {"closer": 0}], {"closer": ["1"]},
                       ({"closer": ["3"]}, "closer")),
    "orientation": ([{"angle_deg": 40.0}, {"angle_deg": 80.0}, {"angle_deg": 50.0}], {"angle_deg": ["15.5"]},
                    ({"angle_deg": ["400"]}, "[0, 360)")),
    "coco_a_interactions": ([{"interactions": [2]}, {"interactions": [2, 3]}, {"interactions": [2]}],
                            {"interactions": ["3"]}, ({"interactions": ["3"], "occluded": ["1"]}, "occluded")),
    "coco_a_actions": ([{"visual_actions": ALONE[:1], "adverbs": EMOTIONS[:1]},
                        {"visual_actions": ALONE[:2], "adverbs": EMOTIONS[1:2]},
                        {"visual_actions": ALONE[:1], "adverbs": EMOTIONS[:1]}],
                       {"visual_actions": [str(ALONE[3]), str(ALONE[5])], "adverbs": [str(EMOTIONS[2])]},
                       ({"visual_actions": [str(ALONE[3])]}, "exactly one emotion adverb")),
    "portrait_reorder": ([{"order": ["p0", "p1", "p2"]}, {"order": ["p1", "p0", "p2"]}, {"order": ["p0", "p1", "p2"]}],
                         {"order": ["p2", "p0", "p1"]}, ({"order": ["p2", "p2", "p1"]}, "placed twice")),
    "keypoints": ([{"keypoints": [[50.0, 60.0, 2], [40.0, 120.0, 2], [90.0, 120.0, 1]]},
                   {"keypoints": [[56.0, 60.0, 2], [40.0, 126.0, 2], [0, 0, 0]]},
                   {"keypoints": [[52.0, 61.0, 2], [41.0, 121.0, 2], [91.0, 119.0, 1]]}],
                  {"keypoints.0.x": ["55"], "keypoints.0.y": ["65.5"], "keypoints.0.v": ["2"],
                   "keypoints.1.x": ["44"], "keypoints.1.y": ["130"], "keypoints.1.v": ["1"],
                   "keypoints.2.x": ["7"], "keypoints.2.y": ["8"], "keypoints.2.v": ["0"]},
                  ({"keypoints.0.x": ["500"], "keypoints.0.y": ["10"], "keypoints.0.v": ["2"],
                    "keypoints.1.v": ["0"], "keypoints.2.v": ["0"]}, "outside the 200x300 image")),
}


def posted(fields: list[FormField]) -> dict[str, list[str]]:
    """What a browser posts for a form as the page filled it in."""
    out: dict[str, list[str]] = {}
    for f in fields:
        if f.widget == "keypoints":
            for i, (x, y, v) in enumerate(f.value):
                out[f"{f.name}.{i}.x"], out[f"{f.name}.{i}.y"], out[f"{f.name}.{i}.v"] = [x], [y], [v]
        elif f.widget == "checkbox":
            if f.value:
                out[f.name] = ["1"]
        elif f.widget in ("checkboxes", "order"):
            out[f.name] = list(f.value)
        elif f.value is not None:
            out.setdefault(f.name, []).append(str(f.value))
    return out


def _seed(svc, helpers, kind: str) -> tuple[int, int, int]:
    res = svc.admin.post("/api/v1/projects", json={"name": f"correct {kind}", "kind": kind, "redundancy": 3})
    pid = res.json()["id"]
    res = svc.admin.post(f"/api/v1/projects/{pid}/tasks", json={"tasks": [{"payload": PAYLOADS[kind]}]})
    task_id = res.json()["task_ids"][0]
    answers = iter(CASES[kind][0])
    assert helpers.answer_all(svc.admin, pid, {w: (lambda t: next(answers)) for w in ("ann", "ben", "cat")}) == 3
    return pid, task_id, helpers.consolidate_now(svc, pid)


@pytest.mark.parametrize("kind", sorted(KINDS))
def test_each_kind_corrects_its_result_through_its_own_form(console, helpers, kind):
    svc, client = console
    pid, task_id, run_id = _seed(svc, helpers, kind)
    url = f"/admin/projects/{pid}/tasks/{task_id}"
    text = client.get(url).text
    assert 'id="correction-form"' in text and 'id="gold-form"' in text
    csrf = helpers.page_csrf(text)
    kind_ = get_kind(kind)
    correction = CASES[kind][1]
    for name in correction:  # the page offers every field the correction posts
        assert f'name="{name}"' in text, name

    bad, words = CASES[kind][2]
    res = client.post(f"{url}/correction", data={"csrf_token": csrf, **bad}, follow_redirects=False)
    assert res.status_code == 422 and words in res.text, res.text
    assert client.post(f"{url}/correction", data=correction, follow_redirects=False).status_code == 403  # no CSRF

    res = client.post(f"{url}/correction", data={"csrf_token": csrf, "note": "by eye", **correction},
                      follow_redirects=False)
    assert res.status_code == 303, res.text
    record = svc.admin.get(f"/api/v1/projects/{pid}/consolidations/{run_id}").json()["results"][str(task_id)]
    answer = answer_from_form(kind_.answer_form(PAYLOADS[kind], None), correction)
    kind_.parse_answer(PAYLOADS[kind], answer)  # the correction is a valid answer of the kind
    plain = {k: v for k, v in record.items() if not k.startswith("override")}
    assert record["override"] == kind_.correction_fields(answer, PAYLOADS[kind], plain)
    assert record["override_note"] == "by eye"
    page = client.get(url).text
    summary = re.search(r'id="result-summary">([^<]*)<', page).group(1)
    assert html.unescape(summary) == kind_.result_summary(record, PAYLOADS[kind])
    # The form now shows the corrected result: posting it unchanged stores the same correction.
    refilled = kind_.answer_form(PAYLOADS[kind], kind_.result_as_answer({**plain, **record["override"]},
                                                                         PAYLOADS[kind]))
    assert answer_from_form(refilled, posted(refilled)) == answer


def _cases_answers():
    return [(kind, a) for kind, (answers, _, _) in sorted(CASES.items()) for a in answers]


@pytest.mark.parametrize("kind, answer", _cases_answers())
def test_a_form_filled_with_an_answer_posts_that_answer_back(kind, answer):
    kind_ = get_kind(kind)
    fields = kind_.answer_form(PAYLOADS[kind], answer)
    back = answer_from_form(fields, posted(fields))
    stored = kind_.parse_answer(PAYLOADS[kind], answer).model_dump(mode="json")
    assert kind_.parse_answer(PAYLOADS[kind], back).model_dump(mode="json") == stored


@given(st.floats(min_value=0, max_value=360, exclude_max=True, allow_nan=False))
def test_any_angle_survives_the_orientation_form(angle):
    kind = get_kind("orientation")
    fields = kind.answer_form(PAYLOADS["orientation"], {"angle_deg": angle})
    back = answer_from_form(fields, posted(fields))
    kind.parse_answer(PAYLOADS["orientation"], back)  # still in [0, 360)
    diff = abs(back["angle_deg"] - angle) % 360
    assert min(diff, 360 - diff) <= 0.005 + 1e-9  # the form shows two decimals


@given(st.floats(min_value=-1e6, max_value=1e6, allow_nan=False))
def test_a_number_is_shown_as_an_html_number_input_reads_it(value):
    text = number_text(value)
    assert re.fullmatch(r"-?\d+(\.\d{1,2})?", text), text  # "53." or "1e-05" would show an empty box
    assert abs(float(text) - value) <= 0.005 + 1e-9


@given(st.dictionaries(st.sampled_from(["angle_deg", "closer", "order", "x"]),
                       st.lists(st.text(max_size=12), max_size=3)))
def test_any_posted_text_gives_an_answer_or_a_clear_refusal(values):
    for kind in ("orientation", "pairwise_depth", "portrait_reorder"):
        fields = get_kind(kind).answer_form(PAYLOADS[kind], None)
        try:
            answer = answer_from_form(fields, values)
        except AnswerInvalid as exc:
            assert exc.message and exc.field
            continue
        assert set(answer) == {f.name for f in fields}


def test_a_pair_asks_for_its_location_and_distance_adverbs():
    payload = {**PAYLOADS["coco_a_actions"], "object": {"ann_id": 5, "bbox": [1, 2, 3, 4], "category": "cup"}}
    kind = get_kind("coco_a_actions")
    fields = kind.answer_form(payload, None)
    assert [f.label for f in fields] == ["Actions", "Location adverb", "Distance adverb"]
    offered = {int(v) for v, _ in fields[0].options}
    assert offered == set(PAIR_ACTIONS)
    answer = answer_from_form(fields, {"visual_actions": [str(PAIR_ACTIONS[0])],
                                       "adverbs": [str(LOCATION[0]), str(DISTANCE[1])]})
    kind.parse_answer(payload, answer)
    assert answer["adverbs"] == [LOCATION[0], DISTANCE[1]]


def test_the_correction_form_needs_a_consolidated_result(console, helpers):
    svc, client = console
    pid = helpers.seed_depth_project(svc, n_tasks=1, gold_tasks=0)
    task_id = svc.admin.get(f"/api/v1/projects/{pid}/tasks").json()["tasks"][0]["id"]
    url = f"/admin/projects/{pid}/tasks/{task_id}"
    text = client.get(url).text
    assert 'id="correction-form"' not in text and 'id="gold-form"' in text  # gold needs no run
    res = client.post(f"{url}/correction", data={"csrf_token": helpers.page_csrf(text), "closer": "1"},
                      follow_redirects=False)
    assert res.status_code == 409 and "run a consolidation first" in res.text


def test_a_refused_correction_is_a_page_with_the_kinds_message_for_a_browser(console, helpers):
    svc, client = console
    pid, task_id, _ = _seed(svc, helpers, "keypoints")
    url = f"/admin/projects/{pid}/tasks/{task_id}"
    csrf = helpers.page_csrf(client.get(url).text)
    bad, words = CASES["keypoints"][2]
    browser = {"Accept": "text/html,application/xhtml+xml", "Referer": f"http://testserver{url}"}
    res = client.post(f"{url}/correction", data={"csrf_token": csrf, **bad}, headers=browser, follow_redirects=False)
    assert res.status_code == 422 and res.headers["content-type"].startswith("text/html")
    assert "HTTP 422." in res.text and words in html.unescape(res.text)
    assert re.search(rf'<a href="{url}" id="error-back">', res.text)  # back to the task
    forged = client.post(f"{url}/correction", data=bad, headers=browser, follow_redirects=False)
    assert forged.status_code == 403 and "CSRF" in forged.text and "<html" in forged.text
    missing = client.get("/admin/projects/99999", headers=browser)
    assert missing.status_code == 404 and "project 99999 not found" in missing.text and "<html" in missing.text
    # API clients (and the console's own JSON callers) still get JSON.
    assert client.get("/admin/projects/99999").json()["detail"] == "project 99999 not found"
    assert svc.admin.get("/api/v1/projects/99999", headers=browser).json()["detail"] == "project 99999 not found"
    # Logging in is still a redirect, not an error page.
    from fastapi.testclient import TestClient

    stranger = TestClient(svc.app)  # no cookie; no `with`: the app is already started
    res = stranger.get("/admin/", headers=browser, follow_redirects=False)
    assert res.status_code == 303 and res.headers["location"].startswith("/admin/login")


def test_every_kind_offers_the_three_pieces_of_a_correction_together():
    for kind in KINDS.values():
        pieces = (kind.answer_form, kind.result_as_answer, kind.correction_fields)
        assert all(p is not None for p in pieces) or all(p is None for p in pieces), kind.name
        assert kind.answer_form is not None, f"{kind.name}: the console would fall back to raw JSON"
