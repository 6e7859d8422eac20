"""The keypoints page through a real browser and server (same pattern as tests/browser/)."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

pytestmark = pytest.mark.browser

ROOT = Path(__file__).resolve().parents[2]
SHARED_DATA = ROOT / ".." / "shared" / "data"
SCREENSHOTS = ROOT / "test-output" / "screenshots"




@pytest.fixture
def page_event_fails():
    """Keypoint pages fail on uncaught errors and on any HTTP error (every image must load)."""
    return lambda event: event.kind == "pageerror" or event.kind == "response"


def scene_point(page, x: float, y: float) -> tuple[float, float]:
    box = page.locator("#scene").bounding_box()
    vb = page.eval_on_selector("#scene", "s => { const v = s.viewBox.baseVal; return [v.width, v.height, v.x, v.y]; }")
    scale = min(box["width"] / vb[0], box["height"] / vb[1])
    return (box["x"] + (box["width"] - vb[0] * scale) / 2 + (x - vb[2]) * scale,
            box["y"] + (box["height"] - vb[1] * scale) / 2 + (y - vb[3]) * scale)


def test_clicking_every_part_stores_a_coco_answer(page, live_server):
    sample = json.loads((SHARED_DATA / "coco_sample" / "test_coco.json").read_text())
    image = sample["images"][0]
    ann = next(a for a in sample["annotations"] if a["image_id"] == image["id"])
    dest = live_server.media_root / "coco" / image["file_name"]
    dest.parent.mkdir(parents=True, exist_ok=True)
    shutil.copy(SHARED_DATA / "coco_sample" / image["file_name"], dest)
    payload = {"image": {"url": f"coco/{image['file_name']}", "width": image["width"], "height": image["height"]},
               "bbox": ann["bbox"], "segmentation": ann["segmentation"], "ann_id": ann["id"]}
    res = live_server.admin.post("/api/v1/projects", json={"name": "kp", "kind": "keypoints", "redundancy": 1})
    assert res.status_code == 201, res.text
    project_id = res.json()["id"]
    res = live_server.admin.post(f"/api/v1/projects/{project_id}/tasks", json={"tasks": [{"payload": payload}]})
    assert res.status_code == 201, res.text

    page.goto(f"{live_server.url}/annotate/{project_id}?worker_id=alice")
    page.wait_for_selector("body[data-ready]", state="attached")
    page.click("#start-button")
    kps = ann["keypoints"]
    truth = [(kps[3 * j], kps[3 * j + 1]) for j in range(17)]
    assert page.locator("#submit-button").is_disabled()
    assert page.inner_text("#current-part") == "Nose"
    for j in range(15):
        if j == 3:
            page.keyboard.press("o")            # left ear: occluded
        if j == 4:
            page.keyboard.press("v")
        page.mouse.click(*scene_point(page, *truth[j]))
    page.keyboard.press("n")                    # left ankle: not in the image
    page.mouse.click(*scene_point(page, 10, 10))  # a slip on the right ankle ...
    page.keyboard.press("u")                    # ... undone
    assert page.inner_text("#current-part") == "Right ankle"
    page.mouse.click(*scene_point(page, *truth[16]))
    assert page.locator(".limb").count() > 10
    # drag the nose a little to the right
    start = scene_point(page, *truth[0])
    page.mouse.move(*start)
    page.mouse.down()
    page.mouse.move(*scene_point(page, truth[0][0] + 20, truth[0][1]), steps=4)
    page.mouse.up()
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(SCREENSHOTS / "keypoints.png"), full_page=True)
    assert page.locator("#submit-button").is_enabled()
    page.click("#submit-button")
    # Either the counter shows the stored answer or, with nothing left, the page has reloaded as the done
    # page (which has no counter: a predicate reading it unguarded throws there).
    page.wait_for_function("() => { const c = document.getElementById('progress-count');"
                           " return (c !== null && c.textContent === '1') || !!document.getElementById('done'); }")

    res = live_server.admin.get(f"/api/v1/projects/{project_id}/answers", params={"format": "jsonl"})
    answers = [json.loads(line) for line in res.text.splitlines() if line.strip()]
    assert len(answers) == 1
    got = answers[0]["answer"]["keypoints"]
    assert [p[2] for p in got] == [2, 2, 2, 1] + [2] * 11 + [0, 2]
    assert got[15] == [0, 0, 0]
    assert got[0][0] == pytest.approx(truth[0][0] + 20, abs=2.5)
    for j in range(1, 15):
        assert got[j][0] == pytest.approx(truth[j][0], abs=1.5) and got[j][1] == pytest.approx(truth[j][1], abs=1.5)
