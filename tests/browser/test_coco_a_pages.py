"""The two COCO-a pages (interactions, actions) through a real browser and server."""
from __future__ import annotations

import pytest

from annotation_tasks import vvn

pytestmark = pytest.mark.browser

# Candidate 1 is a diamond: the corners of its box lie outside its polygon.
DIAMOND = {"ann_id": 11, "category": "frisbee", "bbox": [200, 40, 100, 100],
           "segmentation": [[250, 40, 300, 90, 250, 140, 200, 90]]}
BOXED = {"ann_id": 12, "category": "dog", "bbox": [40, 150, 80, 60]}  # no polygon: its box counts
OTHER = {"ann_id": 13, "category": "person", "bbox": [330, 150, 50, 70]}


def interactions_payload(ui, live) -> dict:
    url = ui.make_image(live, "interactions/scene.png", size=(400, 240))
    return {
        "image": {"url": url, "width": 400, "height": 240},
        "subject": {"ann_id": 10, "bbox": [120, 30, 70, 190],
                    "segmentation": [[130, 30, 180, 30, 190, 220, 120, 220]]},
        "candidates": [DIAMOND, BOXED, OTHER],
    }


def test_interactions_clicks_inside_polygons_toggle_candidates(page, live_server, ui):
    project_id = ui.make_project(live_server, "coco_a_interactions",
                                 [interactions_payload(ui, live_server) for _ in range(2)], redundancy=1)
    ui.open_task(page, live_server, project_id)
    submit = page.locator("#submit-button")
    assert submit.is_enabled()  # "no interactions" is a valid answer
    assert "no interactions" in submit.inner_text()

    page.mouse.click(*ui.scene_point(page, 205, 45))  # inside the diamond's box, outside its polygon
    assert page.locator("#candidate-11").get_attribute("aria-pressed") == "false"
    page.mouse.click(*ui.scene_point(page, 250, 95))  # inside the diamond
    assert page.locator("#candidate-11").get_attribute("aria-pressed") == "true"
    assert "selected" in page.locator('[data-ann-id="11"]').get_attribute("class")
    page.mouse.click(*ui.scene_point(page, 50, 160))  # inside the dog's box
    page.keyboard.press("3")  # candidate 3 by key
    page.keyboard.press("Control+z")  # ...undone
    assert page.locator("#candidate-13").get_attribute("aria-pressed") == "false"
    ui.screenshot(page, "coco_a_interactions")
    first_task = page.evaluate("document.body.dataset.taskId")
    page.keyboard.press("Enter")
    ui.wait_for_next_task(page, first_task)

    # Second task: flag the subject as occluded; selections are cleared and locked.
    page.keyboard.press("1")
    page.keyboard.press("o")
    assert page.locator("#occluded").is_checked()
    assert page.locator("#candidate-11").get_attribute("aria-pressed") == "false"
    page.mouse.click(*ui.scene_point(page, 250, 95))
    assert page.locator("#candidate-11").get_attribute("aria-pressed") == "false"
    ui.submit_and_wait(page, 2)
    page.wait_for_selector("#done")

    answers = sorted(ui.stored_answers(live_server, project_id), key=lambda a: a["task_id"])
    assert answers[0]["answer"] == {"occluded": False, "interactions": [11, 12]}
    assert answers[1]["answer"] == {"occluded": True, "interactions": []}


def actions_payload(ui, live, with_object: bool) -> dict:
    sample = ui.coco_sample()
    image = sample["images"][0]
    people = [a for a in sample["annotations"] if a["image_id"] == image["id"]]
    url = ui.copy_coco_image(live, image["file_name"])
    subject = {"ann_id": people[0]["id"], "bbox": people[0]["bbox"], "segmentation": people[0]["segmentation"]}
    obj = None
    if with_object:
        obj = {"ann_id": 999, "category": "skis", "bbox": [250, 340, 300, 60]}
    return {"image": {"url": url, "width": image["width"], "height": image["height"]}, "subject": subject,
            "object": obj}


def test_actions_filter_as_you_type_and_adverbs_by_setting(page, live_server, ui):
    payloads = [actions_payload(ui, live_server, with_object=False), actions_payload(ui, live_server, with_object=True)]
    project_id = ui.make_project(live_server, "coco_a_actions", payloads, redundancy=1)
    ui.open_task(page, live_server, project_id)

    # Subject alone: 4 groups offered (posture, solo, communication, perception) and the emotions.
    groups = page.locator("#action-groups fieldset.group:visible legend").all_inner_texts()
    assert [g.lower() for g in groups] == ["posture", "solo actions", "communication", "perception"]
    assert page.locator("#adverbs-emotion").is_visible()
    assert not page.locator("#adverbs-location").is_visible()
    page.keyboard.type("ski")  # typing anywhere filters
    assert page.locator("#action-filter").input_value() == "ski"
    assert page.locator("#action-groups .chip:visible").all_inner_texts() == ["ski"]
    page.keyboard.press("Enter")  # ticks the first match and clears the search
    assert page.locator("#action-filter").input_value() == ""
    page.keyboard.type("stand")
    page.keyboard.press("Enter")
    assert page.locator("#submit-button").is_disabled()  # the emotion is still missing
    page.keyboard.press("4")  # happiness
    ui.screenshot(page, "coco_a_actions_alone")
    first_task = page.evaluate("document.body.dataset.taskId")
    page.keyboard.press("Control+Enter")
    ui.wait_for_next_task(page, first_task)

    # Subject-object pair: interaction groups, location and distance, no emotion.
    groups = page.locator("#action-groups fieldset.group:visible").count()
    assert groups == 6
    assert not page.locator("#adverbs-emotion").is_visible()
    page.locator("#action-filter").fill("ride")
    page.locator("#action-groups .chip:visible", has_text="ride").first.click()
    page.keyboard.press("Escape")
    page.keyboard.press("4")  # location: in front (4th)
    assert page.locator("#submit-button").is_disabled()
    page.locator("#adverbs-distance .chip", has_text="full contact").click()
    ui.screenshot(page, "coco_a_actions_pair")
    ui.submit_and_wait(page, 2)
    page.wait_for_selector("#done")

    by_name = {a.name: a.id for a in vvn.actions()}
    adverbs = {a.name: a.id for a in vvn.adverbs()}
    answers = sorted(ui.stored_answers(live_server, project_id), key=lambda a: a["task_id"])
    assert sorted(answers[0]["answer"]["visual_actions"]) == sorted([by_name["ski"], by_name["stand"]])
    assert answers[0]["answer"]["adverbs"] == [adverbs["happiness"]]
    assert answers[1]["answer"]["visual_actions"] == [by_name["ride"]]
    assert answers[1]["answer"]["adverbs"] == [adverbs["in_front"], adverbs["full_contact"]]
