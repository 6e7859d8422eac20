"""The console's review tools in Chromium: sort the workers table by its headings (with the keyboard too),
read the flags, the labelled skill scatter, reject and approve an answer, mark and remove gold, correct
keypoints through the kind's table."""
from __future__ import annotations

import json

import pytest
from PIL import Image

pytestmark = pytest.mark.browser


@pytest.fixture
def page_event_fails():
    """Any error a page reports fails the test, but the refused correction this module sends on purpose."""
    def fails(event):
        if event.kind == "console":
            return not event.text.startswith("Failed to load resource")  # HTTP errors: the response rule
        if event.kind == "response":
            return not (event.status == 422 and event.url.endswith("/correction"))
        return True
    return fails


def _image(live, rel: str, size=(200, 300)) -> None:
    dest = live.media_root / rel
    dest.parent.mkdir(parents=True, exist_ok=True)
    Image.new("RGB", size, (120, 140, 170)).save(dest)


def _login(page, live) -> None:
    page.goto(f"{live.url}/admin/login")
    page.fill("#token", live.token)
    page.click("#login-button")
    page.wait_for_url(f"{live.url}/admin/")


def _names(page) -> list[str]:
    return page.eval_on_selector_all("#workers tbody tr", "rs => rs.map(r => r.dataset.worker)")


def _depth_project(live, helpers) -> tuple[int, list[int]]:
    """Three truthful workers and dave, who always says the other part."""
    for i in range(8):
        _image(live, f"depth/{i}.png")
    pid = live.admin.post("/api/v1/projects", json={"name": "Review depth", "kind": "pairwise_depth",
                                                   "redundancy": 4}).json()["id"]
    ids = live.admin.post(f"/api/v1/projects/{pid}/tasks", json={"tasks": [
        {"payload": helpers.depth_payload(i)} for i in range(8)]}).json()["task_ids"]
    truth = {t: ids.index(t) % 2 for t in ids}
    helpers.answer_all(live.admin, pid, {
        **{n: (lambda t: {"closer": truth[t["id"]]}) for n in ("alice", "bob", "carol")},
        "dave": lambda t: {"closer": 1 - truth[t["id"]]}}, rounds=10)
    helpers.consolidate_now(live, pid)
    return pid, ids


def test_an_admin_sorts_flags_reviews_and_edits_gold_in_the_console(page, live_server, helpers):
    live = live_server
    pid, ids = _depth_project(live, helpers)
    _login(page, live)

    page.goto(f"{live.url}/admin/projects/{pid}/workers")
    assert _names(page)  # most answers first: every worker answered 8
    page.click("#workers th a[data-sort=worker]")
    page.wait_for_url("**sort=worker&dir=asc")
    assert _names(page) == ["alice", "bob", "carol", "dave"]
    assert page.get_attribute("#workers th:has(a[data-sort=worker])", "aria-sort") == "ascending"
    page.focus("#workers th a[data-sort=worker]")  # the headings are links: the keyboard sorts too
    page.keyboard.press("Enter")
    page.wait_for_url("**sort=worker&dir=desc")
    assert _names(page) == ["dave", "carol", "bob", "alice"]
    dave = page.locator("#workers tr[data-worker=dave] [data-flag=below_chance]")
    assert dave.is_visible() and "random" in dave.get_attribute("title")
    assert not page.locator("#workers tr[data-worker=alice] [data-flag=below_chance]").count()
    assert page.locator("#suspicious-shared_address").is_visible()  # the test clients share one address
    helpers.screenshot(page, "workers-flags")

    # The skill scatter: one numbered point a worker, its <title> naming it, the same points in the table.
    page.goto(f"{live.url}/admin/projects/{pid}/quality")
    titles = page.eval_on_selector_all("#skill-scatter circle title", "ts => ts.map(t => t.textContent)")
    rows = page.eval_on_selector_all("#skill-points tbody tr", "rs => rs.map(r => r.innerText)")
    assert len(titles) == len(rows) == 4
    for title, row in zip(titles, rows):
        number, worker = row.split("\t")[:2]
        assert title.startswith(f"{number}. {worker.split()[0]} (local): tpr")
    below = [t for t in titles if "below chance" in t]
    assert len(below) == 1 and "dave" in below[0]
    page.hover("#skill-scatter .skill-point:has(title:text-matches('dave')) circle")
    helpers.screenshot(page, "quality-skill-scatter")

    # Reject dave's answer on the first task, then approve it again; the API sees each decision.
    page.goto(f"{live.url}/admin/projects/{pid}/tasks/{ids[0]}")
    row = page.locator("#task-answers tr:has(a:has-text('dave'))")
    row.locator("button[value=reject]").click()
    page.wait_for_selector("#task-answers tr:has(a:has-text('dave')) .status-rejected")
    assignment = row.get_attribute("data-assignment")

    def status() -> str:
        rows = [json.loads(r) for r in live.admin.get(f"/api/v1/projects/{pid}/answers").text.splitlines()]
        return next(r["status"] for r in rows if r["assignment_id"] == assignment)

    assert status() == "rejected"
    page.locator("#task-answers tr:has(a:has-text('dave')) button[value=approve]").click()
    page.wait_for_selector("#task-answers tr:has(a:has-text('dave')) .status-approved")
    assert status() == "approved"

    # Gold: mark the task gold with the kind's form, then make it an ordinary task again.
    page.select_option("#gold-form select[name=closer]", "0")
    page.click("#gold-save")
    page.wait_for_selector("#gold-summary")
    assert page.inner_text("#gold-summary") == "left wrist closer"
    assert live.admin.get(f"/api/v1/projects/{pid}/tasks").json()["tasks"][0]["is_gold"] is True
    helpers.screenshot(page, "task-gold")
    page.once("dialog", lambda d: d.accept())
    page.click("#gold-remove")
    page.wait_for_selector("#gold-save:has-text('Mark as gold')")
    assert live.admin.get(f"/api/v1/projects/{pid}/tasks").json()["tasks"][0]["is_gold"] is False


def test_keypoints_are_corrected_in_a_table_of_parts(page, live_server, helpers):
    live = live_server
    _image(live, "kinds/im.png")
    pid = live.admin.post("/api/v1/projects", json={"name": "Review keypoints", "kind": "keypoints",
                                                   "redundancy": 3}).json()["id"]
    payload = {"image": {"url": "kinds/im.png", "width": 200, "height": 300}, "bbox": [20.0, 30.0, 80.0, 200.0],
               "keypoint_names": ["nose", "left_wrist", "right_wrist"], "skeleton": [[1, 2], [1, 3]]}
    task_id = live.admin.post(f"/api/v1/projects/{pid}/tasks",
                              json={"tasks": [{"payload": payload}]}).json()["task_ids"][0]
    helpers.answer_all(live.admin, pid, {w: (lambda t, s=s: {"keypoints": [[50.0 + s, 60.0, 2], [40.0, 120.0, 2],
                                                                           [90.0, 120.0 + s, 1]]})
                                         for w, s in (("a", 0), ("b", 3), ("c", 6))})
    run_id = helpers.consolidate_now(live, pid)
    _login(page, live)
    page.goto(f"{live.url}/admin/projects/{pid}/tasks/{task_id}")
    form = page.locator("#correction-form")
    assert form.locator("table.keypoint-form tbody tr").count() == 3
    assert form.locator("input[aria-label='nose x']").input_value() != ""  # filled from the result
    form.locator("input[aria-label='nose x']").fill("70")
    form.locator("input[aria-label='nose y']").fill("65")
    form.locator("select[aria-label='right wrist visibility']").select_option("0")
    page.click("#correction-save")
    page.wait_for_selector("#override-notice")
    record = live.admin.get(f"/api/v1/projects/{pid}/consolidations/{run_id}").json()["results"][str(task_id)]
    points = record["override"]["keypoints"]
    assert points[0] == [70.0, 65.0, 2] and points[2] == [0.0, 0.0, 0]
    assert page.inner_text("#result-summary").startswith("2 of 3 parts placed")
    helpers.screenshot(page, "task-keypoints-correction")
    # A part outside the image is refused with the kind's own words, on a page with a way back.
    page.locator("#correction-form input[aria-label='left wrist x']").fill("900")
    page.click("#correction-save")
    page.wait_for_selector("#error-messages")
    assert "outside the 200x300 image" in page.inner_text("#error-messages")
    helpers.screenshot(page, "correction-refused")
    page.click("#error-back")
    page.wait_for_selector("#correction-form")
    record = live.admin.get(f"/api/v1/projects/{pid}/consolidations/{run_id}").json()["results"][str(task_id)]
    assert record["override"]["keypoints"] == points  # nothing changed
