"""Browser fixtures: Debian's Chromium driven by Playwright against the live server."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from PIL import Image, ImageDraw

ROOT = Path(__file__).resolve().parents[2]
SHARED_DATA = ROOT / ".." / "shared" / "data"
SCREENSHOTS = ROOT / "test-output" / "screenshots"




def screenshot(page, name: str) -> Path:
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    path = SCREENSHOTS / f"{name}.png"
    page.screenshot(path=str(path), full_page=True)
    return path


def make_project(live, kind: str, payloads: list[dict], **fields) -> int:
    body = {"name": fields.pop("name", f"{kind} test"), "kind": kind, **fields}
    res = live.admin.post("/api/v1/projects", json=body)
    assert res.status_code == 201, res.text
    project_id = res.json()["id"]
    res = live.admin.post(f"/api/v1/projects/{project_id}/tasks",
                          json={"tasks": [{"payload": p} for p in payloads]})
    assert res.status_code == 201, res.text
    return project_id


def stored_answers(live, project_id: int) -> list[dict]:
    res = live.admin.get(f"/api/v1/projects/{project_id}/answers", params={"format": "jsonl"})
    assert res.status_code == 200, res.text
    return [json.loads(line) for line in res.text.splitlines() if line.strip()]


def open_task(page, live, project_id: int, query: str = "worker_id=alice", start: bool = True):
    response = page.goto(f"{live.url}/annotate/{project_id}?{query}")
    if response.ok:
        try:
            page.wait_for_selector("body[data-ready], #done, #page-message", state="attached", timeout=20_000)
        except Exception as exc:
            raise AssertionError(f"the page did not start; errors: {page.js_errors}; "
                                 f"network: {getattr(page, 'network_log', [])}") from exc
    if start:
        page.click("#start-button")
        page.wait_for_selector("#workspace", state="visible")
    return response


def submit_and_wait(page, count: int) -> None:
    """Submit with the button and wait until the session counter reaches `count`."""
    page.click("#submit-button")
    page.wait_for_function(
        "n => { const el = document.getElementById('progress-count');"
        " return el ? el.textContent === n : !!document.getElementById('done'); }", arg=str(count))


def wait_for_next_task(page, previous_task_id: str) -> None:
    page.wait_for_function(
        "prev => document.body.dataset.taskId && document.body.dataset.taskId !== prev", arg=previous_task_id
    )


def scene_point(page, x: float, y: float, selector: str = "#scene") -> tuple[float, float]:
    """Screen coordinates of an image pixel in a scene (the SVG's viewBox is the image)."""
    box = page.locator(selector).bounding_box()
    vb = page.eval_on_selector(selector, "s => { const v = s.viewBox.baseVal; return [v.width, v.height, v.x, v.y]; }")
    scale = min(box["width"] / vb[0], box["height"] / vb[1])
    ox = box["x"] + (box["width"] - vb[0] * scale) / 2
    oy = box["y"] + (box["height"] - vb[1] * scale) / 2
    return ox + (x - vb[2]) * scale, oy + (y - vb[3]) * scale  # a zoomed scene's viewBox starts inside the image


def coco_sample() -> dict:
    return json.loads((SHARED_DATA / "coco_sample" / "test_coco.json").read_text())


def copy_coco_image(live, file_name: str) -> str:
    dest = live.media_root / "coco" / file_name
    dest.parent.mkdir(parents=True, exist_ok=True)
    shutil.copy(SHARED_DATA / "coco_sample" / file_name, dest)
    return f"coco/{file_name}"


def make_image(live, rel: str, size=(320, 240), colour=(120, 140, 170), label: str = "") -> str:
    dest = live.media_root / rel
    dest.parent.mkdir(parents=True, exist_ok=True)
    img = Image.new("RGB", size, colour)
    draw = ImageDraw.Draw(img)
    if label:
        draw.text((10, 10), label, fill=(255, 255, 255))
    img.save(dest)
    return rel


@pytest.fixture
def ui():
    """The helpers above, as a fixture: test modules cannot import conftest under importlib mode."""
    from types import SimpleNamespace

    return SimpleNamespace(
        screenshot=screenshot, make_project=make_project, stored_answers=stored_answers, open_task=open_task,
        submit_and_wait=submit_and_wait, wait_for_next_task=wait_for_next_task, scene_point=scene_point,
        coco_sample=coco_sample, copy_coco_image=copy_coco_image, make_image=make_image,
    )
