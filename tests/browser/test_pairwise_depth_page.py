"""The pairwise_depth page through a real browser and server."""
from __future__ import annotations

import pytest

pytestmark = pytest.mark.browser


def depth_payload(ui, live, i: int) -> dict:
    sample = ui.coco_sample()
    image = sample["images"][i % len(sample["images"])]
    ann = next(a for a in sample["annotations"] if a["image_id"] == image["id"])
    kps = ann["keypoints"]
    names = sample["categories"][0]["keypoints"]
    url = ui.copy_coco_image(live, image["file_name"])
    return {
        "image": {"url": url, "width": image["width"], "height": image["height"]},
        "keypoints": [[kps[3 * k], kps[3 * k + 1]] for k in range(17)],
        "keypoint_names": names,
        "pair": [9, 10],  # left wrist, right wrist
    }


def test_two_answers_by_keyboard_and_mouse_are_stored(page, live_server, ui):
    project_id = ui.make_project(live_server, "pairwise_depth", [depth_payload(ui, live_server, i) for i in range(2)],
                                 redundancy=1)
    ui.open_task(page, live_server, project_id, start=False)
    # A new worker sees the instructions first, the task only after "Start".
    assert page.locator("#instructions").is_visible()
    assert not page.locator("#workspace").is_visible()
    ui.screenshot(page, "pairwise_depth_instructions")
    page.click("#start-button")

    assert page.locator("#choice-0").inner_text().startswith("Left wrist is closer")
    assert page.locator("#choice-1").inner_text().startswith("Right wrist is closer")
    assert page.locator("#submit-button").is_disabled()
    page.keyboard.press("2")
    assert page.locator("#choice-1").get_attribute("aria-pressed") == "true"
    page.keyboard.press("u")  # undo
    assert page.locator("#submit-button").is_disabled()
    page.keyboard.press("1")
    ui.screenshot(page, "pairwise_depth")
    first_task = page.evaluate("document.body.dataset.taskId")
    posts: list[str] = []
    page.on("request", lambda request: posts.append(request.url) if request.method == "POST" else None)
    page.wait_for_timeout(300)
    page.keyboard.press("Enter")
    ui.wait_for_next_task(page, first_task)  # the next task arrives without a page load
    # ... with the answer's response: one request per task, no separate lease.
    assert len(posts) == 1 and posts[0].endswith("/answer"), posts

    page.click("#choice-1")
    ui.submit_and_wait(page, 2)
    page.wait_for_selector("#done")
    assert "No more tasks" in page.inner_text("h1")

    answers = sorted(ui.stored_answers(live_server, project_id), key=lambda a: a["task_id"])
    assert [a["answer"] for a in answers] == [{"closer": 0}, {"closer": 1}]
    assert all(a["worker_source"] == "local" for a in answers)
    assert answers[0]["active_ms"] >= 300
