"""What keeps a worker from sending what they did not choose, or losing what they did: Enter rules, the
minimum time on task, the empty-keypoints question, broken images, drafts over a reload, "k of n", the
keypoints zoom, and a layout with the photo and Submit on screen at 1366×768 and on a 390×844 phone."""
from __future__ import annotations

from pathlib import Path

import pytest

from annotation_tasks import pacing

pytestmark = pytest.mark.browser
SCREENSHOTS = Path(__file__).resolve().parents[2] / "test-output" / "screenshots"

CANDIDATE = {"ann_id": 11, "category": "dog", "bbox": [200, 40, 100, 100]}


def interactions_payload(ui, live, i: int = 0) -> dict:
    url = ui.make_image(live, f"safeguards/scene{i}.png", size=(400, 240))
    return {"image": {"url": url, "width": 400, "height": 240},
            "subject": {"ann_id": 10, "bbox": [120, 30, 70, 190]}, "candidates": [CANDIDATE]}


def depth_payload(ui, live, i: int = 0, url: str | None = None) -> dict:
    url = url or ui.make_image(live, f"safeguards/depth{i}.png", size=(200, 300))
    return {"image": {"url": url, "width": 200, "height": 300},
            "keypoints": [[60.0, 80.0], [140.0, 90.0], [100.0, 220.0]],
            "keypoint_names": ["left_wrist", "right_wrist", "left_ankle"], "pair": [0, 2]}


def keypoints_payload(ui, live, size=(640, 480), bbox=(200, 100, 120, 300)) -> dict:
    url = ui.make_image(live, f"safeguards/kp{size[0]}x{bbox[2]}.png", size=size)
    return {"image": {"url": url, "width": size[0], "height": size[1]}, "bbox": list(bbox)}


def task_id(page) -> str:
    return page.evaluate("document.body.dataset.taskId")


def test_a_clicked_toggle_gives_up_focus_so_enter_submits_what_was_chosen(page, live_server, ui):
    pid = ui.make_project(live_server, "coco_a_interactions",
                          [interactions_payload(ui, live_server, i) for i in range(3)], redundancy=1)
    ui.open_task(page, live_server, pid)
    page.click("#candidate-11")
    assert page.locator("#candidate-11").get_attribute("aria-pressed") == "true"
    assert page.evaluate("document.activeElement === document.body")  # the toggle gave up the focus
    first = task_id(page)
    page.keyboard.press("Enter")  # submits; does not press the toggle again
    ui.wait_for_next_task(page, first)
    # The next task as it loaded ("no interactions") is not sent by Enter: nothing was chosen.
    second = task_id(page)
    page.keyboard.press("Enter")
    assert "Nothing changed yet" in page.inner_text("#hint")
    assert task_id(page) == second
    # Held Enter: one answer, however long the key repeats.
    page.keyboard.press("1")
    page.keyboard.down("Enter")
    ui.wait_for_next_task(page, second)
    for _ in range(8):
        page.keyboard.down("Enter")  # auto-repeat
    page.keyboard.up("Enter")
    page.wait_for_timeout(300)
    answers = ui.stored_answers(live_server, pid)
    assert [a["answer"]["interactions"] for a in answers] == [[11], [11]]


def test_enter_waits_for_the_kinds_minimum_time_on_task(page, live_server, ui):
    live_server.settings.min_seconds_on_task = None  # the server's default: each kind's threshold
    pid = ui.make_project(live_server, "pairwise_depth", [depth_payload(ui, live_server)], redundancy=1)
    ui.open_task(page, live_server, pid)
    page.keyboard.press("1")
    page.keyboard.press("Enter")
    assert "Too quick" in page.inner_text("#hint")
    assert page.locator("#submit-button").is_disabled()
    assert ui.stored_answers(live_server, pid) == []
    page.wait_for_function("() => !document.getElementById('submit-button').disabled",
                           timeout=pacing.MIN_SECONDS_ON_TASK["pairwise_depth"] * 1000 + 3000)
    page.keyboard.press("Enter")
    page.wait_for_selector("#done")
    (answer,) = ui.stored_answers(live_server, pid)
    assert answer["answer"] == {"closer": 0} and answer["flagged_fast"] is False


def test_an_all_empty_keypoints_answer_needs_confirmation(page, live_server, ui):
    pid = ui.make_project(live_server, "keypoints", [keypoints_payload(ui, live_server)], redundancy=1)
    ui.open_task(page, live_server, pid)
    for _ in range(17):
        page.keyboard.press("n")
    page.keyboard.press("Enter")
    page.locator("#confirm-submit").wait_for()
    assert "no keypoints" in page.inner_text("#message")
    page.keyboard.press("Enter")  # Enter does not answer the question
    assert ui.stored_answers(live_server, pid) == []
    page.click("#confirm-submit")
    page.wait_for_selector("#done")
    (answer,) = ui.stored_answers(live_server, pid)
    assert answer["answer"]["keypoints"] == [[0, 0, 0]] * 17


@pytest.fixture
def page_event_fails():
    """This module breaks images on purpose: only uncaught errors and CSP violations fail a test."""
    return lambda event: event.kind == "pageerror" or (event.kind == "console" and "CSP" in event.text)


def test_a_broken_image_blocks_submit_and_its_report_gives_the_task_back(page, live_server, ui):
    broken = depth_payload(ui, live_server, 0, url="safeguards/missing.png")
    pid = ui.make_project(live_server, "pairwise_depth", [broken, depth_payload(ui, live_server, 1)], redundancy=1)
    ui.open_task(page, live_server, pid)
    for _ in range(2):  # whichever task comes first, the broken one shows its error
        if "missing" in page.evaluate("JSON.stringify(window.crowdsetApp.lease.task.payload)"):
            break
        page.keyboard.press("1")
        page.click("#submit-button")
        page.wait_for_selector("body[data-image-failed], #done", state="attached")
    page.locator("#report-image-button").wait_for()
    assert "did not load" in page.inner_text("#message")
    page.keyboard.press("1")
    assert page.locator("#submit-button").is_disabled()
    ui.screenshot(page, "broken_image")
    page.click("#report-image-button")
    page.wait_for_function("() => !document.body.dataset.imageFailed || !!document.getElementById('done')")
    (report,) = live_server.admin.get(f"/api/v1/projects/{pid}/problems").json()
    assert report["problem"] == "image_failed" and "missing.png" in report["detail"]
    progress = live_server.admin.get(f"/api/v1/projects/{pid}/progress").json()
    assert progress["leases_active"] <= 1  # the broken task's lease was given back


def test_the_answer_in_progress_survives_a_reload_and_progress_reads_k_of_n(page, live_server, ui):
    pid = ui.make_project(live_server, "keypoints", [keypoints_payload(ui, live_server)] * 3, redundancy=1,
                          config={"max_tasks_per_worker": 2})
    ui.open_task(page, live_server, pid)
    assert page.inner_text("#progress") == "Done 0 of 2"
    for x, y in ((260, 130), (250, 125), (270, 125)):  # the nose, then the eyes right beside it
        page.mouse.click(*ui.scene_point(page, x, y))
    assert page.locator(".kp-handle").count() == 3
    before = task_id(page)
    page.reload()
    page.wait_for_selector("body[data-ready]", state="attached")
    page.wait_for_function("() => document.querySelectorAll('.kp-handle').length === 3")
    assert task_id(page) == before
    assert page.inner_text("#current-part") == "Left ear"
    page.keyboard.press("u")  # the undo history came back too
    assert page.locator(".kp-handle").count() == 2
    for _ in range(15):
        page.keyboard.press("n")
    page.click("#submit-button")
    page.wait_for_function("() => document.getElementById('progress-count').textContent === '1'")
    assert page.inner_text("#progress") == "Done 1 of 2"
    (answer,) = ui.stored_answers(live_server, pid)
    assert [p[2] for p in answer["answer"]["keypoints"][:3]] == [2, 2, 0]


def test_all_17_parts_can_be_placed_on_a_30_by_96_pixel_person(page, live_server, ui):
    bbox = (300, 200, 30, 96)
    pid = ui.make_project(live_server, "keypoints", [keypoints_payload(ui, live_server, (640, 480), bbox)],
                          redundancy=1)
    ui.open_task(page, live_server, pid)
    assert float(page.get_attribute("#scene", "data-zoom")) > 2  # a small person starts zoomed in
    # 17 parts inside the person's 30×96 box, neighbours 2-4 image pixels apart (eyes, ears beside the nose).
    x0, y0 = bbox[0], bbox[1]
    layout = [(15, 6), (13, 5), (17, 5), (11, 6), (19, 6), (9, 18), (21, 18), (7, 32), (23, 32), (6, 45),
              (24, 45), (11, 50), (19, 50), (11, 70), (19, 70), (11, 90), (19, 90)]
    page.keyboard.press("+")  # zoom in further with the keys, then back to the person
    page.keyboard.press("z")
    for dx, dy in layout:
        page.mouse.click(*ui.scene_point(page, x0 + dx, y0 + dy))
    assert page.locator(".kp-handle").count() == 17
    page.mouse.move(*ui.scene_point(page, x0 + 15, y0 + 40))
    assert page.locator("#magnifier-box").is_visible()
    ui.screenshot(page, "keypoints_small_person")
    page.click("#submit-button")
    page.wait_for_selector("#done")
    (answer,) = ui.stored_answers(live_server, pid)
    for (dx, dy), (x, y, v) in zip(layout, answer["answer"]["keypoints"]):
        assert v == 2
        assert x == pytest.approx(x0 + dx, abs=0.6) and y == pytest.approx(y0 + dy, abs=0.6)


def test_wheel_zooms_about_the_pointer_and_a_drag_still_moves_a_point(page, live_server, ui):
    pid = ui.make_project(live_server, "keypoints", [keypoints_payload(ui, live_server)], redundancy=1)
    ui.open_task(page, live_server, pid)
    assert page.get_attribute("#scene", "data-zoom") == "1"
    page.mouse.move(*ui.scene_point(page, 260, 200))
    page.mouse.wheel(0, -100)
    assert float(page.get_attribute("#scene", "data-zoom")) > 1
    page.mouse.click(*ui.scene_point(page, 260, 200))
    start = ui.scene_point(page, 260, 200)
    page.mouse.move(*start)
    page.mouse.down()
    page.mouse.move(*ui.scene_point(page, 270, 200), steps=5)
    page.mouse.up()
    assert page.locator(".kp-handle").count() == 1  # dragged, not a second part placed
    x = float(page.get_attribute(".kp-handle", "cx"))
    assert x == pytest.approx(270, abs=1)


def _layout_payloads(ui, live) -> dict[str, list[dict]]:
    from reliability.kinds import VALID

    portraits = []
    for i in range(7):
        url = ui.make_image(live, f"layout/p{i}.png", size=(300, 400), colour=(90 + i * 10, 90, 90))
        portraits.append({"portrait_id": f"p{i}", "url": url})
    actions_payload = dict(VALID["coco_a_actions"][0])
    actions_payload["image"] = {"url": ui.make_image(live, "layout/actions.png", size=(640, 480)),
                                "width": 640, "height": 480}
    actions_payload["object"] = {"ann_id": 2, "category": "bat", "bbox": [200, 100, 80, 30]}
    return {
        "pairwise_depth": [depth_payload(ui, live)],
        "coco_a_interactions": [interactions_payload(ui, live)],
        "coco_a_actions": [actions_payload],
        "keypoints": [keypoints_payload(ui, live)],
        "orientation": [{"image": {"url": ui.make_image(live, "layout/o.png", size=(300, 400)), "width": 300,
                                   "height": 400}, "bbox": [80, 60, 140, 300]}],
        "portrait_reorder": [{"subject_id": "s", "portraits": portraits}],
    }


IMAGE_OF_KIND = {"portrait_reorder": "#preview-image"}


def _in_viewport(page, selector: str) -> dict:
    return page.eval_on_selector(selector, """el => { const r = el.getBoundingClientRect();
        return {top: r.top, bottom: r.bottom, h: window.innerHeight, w: window.innerWidth}; }""")


def _check_layout(page, live, ui, pid: int, kind: str, name: str) -> None:
    page.goto(f"{live.url}/annotate/{pid}?worker_id={name}")
    page.wait_for_selector("body[data-ready]", state="attached")
    page.click("#start-button")
    page.wait_for_selector("#workspace", state="visible")
    assert page.evaluate("window.scrollY") == 0  # after Start the page is at its top
    assert page.evaluate("document.documentElement.scrollWidth <= window.innerWidth"), "horizontal scroll"
    assert page.evaluate("(s => s.scrollHeight <= s.clientHeight + 2)(document.getElementById('stage'))"), \
        f"{name}: the photo's box does not hold its content (it spills over the controls)"
    submit = _in_viewport(page, "#submit-button")
    assert 0 <= submit["top"] and submit["bottom"] <= submit["h"], f"{name}: Submit is off screen: {submit}"
    image = _in_viewport(page, IMAGE_OF_KIND.get(kind, "#scene"))
    visible = min(image["bottom"], image["h"]) - max(image["top"], 0)
    assert visible >= 0.6 * min(image["bottom"] - image["top"], image["h"]) and visible > 80, \
        f"{name}: the photo is cut off: {image}"
    page.screenshot(path=str(SCREENSHOTS / f"layout_{name}.png"))  # the viewport, as the worker sees it
    # Scrolled down to the last control, the photo and Submit are still on screen.
    page.evaluate("window.scrollTo(0, document.documentElement.scrollHeight)")
    page.wait_for_timeout(100)
    image = _in_viewport(page, IMAGE_OF_KIND.get(kind, "#scene"))
    assert min(image["bottom"], image["h"]) - max(image["top"], 0) > 80, f"{name}: scrolled, the photo is gone: {image}"
    submit = _in_viewport(page, "#submit-button")
    assert 0 <= submit["top"] and submit["bottom"] <= submit["h"], f"{name}: scrolled, Submit is off screen"


@pytest.mark.slow
def test_photo_and_submit_are_on_screen_at_1366x768_for_every_kind(page, live_server, ui):
    page.set_viewport_size({"width": 1366, "height": 768})
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    for kind, payloads in _layout_payloads(ui, live_server).items():
        pid = ui.make_project(live_server, kind, payloads, redundancy=1)
        _check_layout(page, live_server, ui, pid, kind, f"desktop_{kind}")


@pytest.mark.slow
def test_photo_and_submit_are_on_screen_on_a_phone_for_every_kind(phone_page, live_server, ui):
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    for kind, payloads in _layout_payloads(ui, live_server).items():
        pid = ui.make_project(live_server, kind, payloads, redundancy=1)
        _check_layout(phone_page, live_server, ui, pid, kind, f"phone_{kind}")


def test_practice_round_gives_feedback_then_the_real_tasks(page, live_server, ui):
    practice = [{"payload": depth_payload(ui, live_server, 10 + i), "answer": {"closer": i % 2},
                 "explanation": f"practice item {i + 1}"} for i in range(2)]
    pid = ui.make_project(live_server, "pairwise_depth", [depth_payload(ui, live_server, 20)], redundancy=1,
                          config={"practice": practice, "qualification_min_correct": 1})
    ui.open_task(page, live_server, pid)
    assert page.evaluate("document.body.dataset.taskId") == "practice-1"
    assert "Practice 1 of 2" in page.inner_text("#message")
    page.keyboard.press("1")  # right (closer 0)
    page.keyboard.press("Enter")
    page.locator("#practice-next").wait_for()
    assert "Right!" in page.inner_text("#message") and "practice item 1" in page.inner_text("#message")
    # A reload resumes the round on the server's record: item 1 is answered, so item 2 is next.
    page.reload()
    page.wait_for_selector("body[data-ready]", state="attached")
    page.wait_for_function("() => document.body.dataset.taskId === 'practice-2'")
    page.keyboard.press("1")  # wrong (closer 1 expected)
    page.keyboard.press("Enter")
    page.locator("#practice-next").wait_for()
    assert "Not quite" in page.inner_text("#message")
    assert "The expected answer: pink (Left ankle) is closer" in page.inner_text("#message")
    page.click("#practice-next")
    page.wait_for_function("() => /^[0-9]+$/.test(document.body.dataset.taskId || '')")
    page.keyboard.press("2")
    ui.submit_and_wait(page, 1)
    (answer,) = ui.stored_answers(live_server, pid)  # practice answers are not data
    assert answer["answer"] == {"closer": 1}
    # Passed on the server: a reload goes straight to the real tasks (nothing is left: the done page).
    page.reload()
    page.wait_for_selector("#done", state="attached")


def test_a_participant_below_the_qualification_gets_no_task(page, live_server, ui):
    practice = [{"payload": depth_payload(ui, live_server, 30), "answer": {"closer": 1}}]
    pid = ui.make_project(live_server, "pairwise_depth", [depth_payload(ui, live_server, 31)], redundancy=1,
                          config={"practice": practice, "qualification_min_correct": 1})
    ui.open_task(page, live_server, pid)
    page.keyboard.press("1")
    page.keyboard.press("Enter")
    page.wait_for_selector("body[data-practice=failed]", state="attached")
    assert "no tasks for you" in page.inner_text("#message")
    page.reload()  # the server remembers the first answer: no second try
    page.wait_for_selector("body[data-practice=failed]", state="attached")
    assert "no tasks for you" in page.inner_text("#message")
    assert ui.stored_answers(live_server, pid) == []
    assert live_server.admin.get(f"/api/v1/projects/{pid}/progress").json()["leases_active"] == 0


def test_prolific_participant_sees_k_of_n_and_gets_the_code_only_at_the_cap(page, live_server, ui):
    pid = ui.make_project(live_server, "pairwise_depth", [depth_payload(ui, live_server, 40 + i) for i in range(4)],
                          redundancy=1, identity="prolific",
                          config={"prolific_study_id": "s1", "max_tasks_per_worker": 2, "min_tasks": 2,
                                  "completion_code": "CAP2"})
    ui.open_task(page, live_server, pid, query="PROLIFIC_PID=p1&STUDY_ID=s1&SESSION_ID=x1")
    assert page.inner_text("#progress") == "Done 0 of 2"
    page.keyboard.press("1")
    ui.submit_and_wait(page, 1)
    assert page.inner_text("#progress") == "Done 1 of 2"
    page.keyboard.press("2")
    page.click("#submit-button")
    page.wait_for_selector("#done")
    assert page.inner_text("#completion-code") == "CAP2"
    assert len(ui.stored_answers(live_server, pid)) == 2  # two tasks stay for other participants


def test_pinch_zooms_the_keypoints_photo_on_a_phone(phone_page, live_server, ui):
    pid = ui.make_project(live_server, "keypoints", [keypoints_payload(ui, live_server)], redundancy=1)
    phone_page.goto(f"{live_server.url}/annotate/{pid}?worker_id=pincher")
    phone_page.wait_for_selector("body[data-ready]", state="attached")
    phone_page.tap("#start-button")
    assert phone_page.get_attribute("#scene", "data-zoom") == "1"
    box = phone_page.locator("#scene").bounding_box()
    cx, cy = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
    cdp = phone_page.context.new_cdp_session(phone_page)

    def touch(kind: str, spread: float) -> None:
        fingers = [{"x": cx - spread, "y": cy, "id": 0}, {"x": cx + spread, "y": cy, "id": 1}]
        points = [] if kind == "touchEnd" else fingers
        cdp.send("Input.dispatchTouchEvent", {"type": kind, "touchPoints": points})

    touch("touchStart", 20)
    for spread in (30, 45, 60, 80):
        touch("touchMove", spread)
    touch("touchEnd", 0)
    assert float(phone_page.get_attribute("#scene", "data-zoom")) > 2  # fingers 4x further apart
    assert phone_page.locator(".kp-handle").count() == 0  # a pinch places no part
