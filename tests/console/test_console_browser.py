"""The console in Chromium: log in, open every page, check its figures against the API, screenshot it."""
from __future__ import annotations

import json
import re

import httpx
import pytest
from PIL import Image, ImageDraw

import consolidation as cons
from annotation_tasks import vvn

pytestmark = pytest.mark.browser


def api_answers(live, project_id: int) -> list[dict]:
    res = live.admin.get(f"/api/v1/projects/{project_id}/answers")
    assert res.status_code == 200, res.text
    return [json.loads(line) for line in res.text.splitlines() if line.strip()]


def browser_login(page, live, helpers) -> None:
    page.goto(f"{live.url}/admin/")
    assert "/admin/login" in page.url  # no session: the console sends us to the login form
    page.fill("#token", "csa_not-a-real-token")
    page.click("#login-button")
    assert "not a valid admin token" in page.inner_text("#login-error")
    helpers.screenshot(page, "login-error")
    page.fill("#token", live.token)
    page.click("#login-button")
    page.wait_for_url(f"{live.url}/admin/")


def figures(page, scope: str) -> dict[str, str]:
    return page.eval_on_selector_all(
        f"{scope} [data-figure]", "els => Object.fromEntries(els.map(e => [e.dataset.figure, e.textContent.trim()]))")


def wait_export(page) -> None:
    page.wait_for_selector("#download, .status-failed", timeout=20_000)
    assert not page.locator(".status-failed").count(), page.inner_text("main")


def wait_images(page) -> None:
    page.wait_for_function("() => [...document.images].every(i => i.complete && i.naturalWidth > 0)")


def test_depth_project_pages_match_the_api(page, live_server, helpers):
    live = live_server
    pid = helpers.seed_depth_project(live, n_tasks=6, redundancy=3)
    run_id = helpers.consolidate_now(live, pid)
    # One lease still open, so "active leases" has something to show.
    live.admin.post(f"/api/v1/projects/{pid}/tasks", json={"tasks": [{"payload": helpers.depth_payload(0)}]})
    assert live.anon.post(f"/api/v1/projects/{pid}/assignments", json={"worker_id": "dave"}).status_code == 201

    browser_login(page, live, helpers)
    progress = live.admin.get(f"/api/v1/projects/{pid}/progress").json()
    shown = figures(page, f"#project-{pid}-progress")
    for key in ("tasks_complete", "tasks_total", "answers_submitted", "leases_active", "workers"):
        assert shown[key] == str(progress[key]), key
    assert page.locator(f"#project-{pid}-progress progress").get_attribute("value") == str(progress["tasks_complete"])
    helpers.screenshot(page, "overview")

    page.click("text=Depth pairs")
    page.wait_for_url(f"**/admin/projects/{pid}")
    assert "fixed: 3 answers per task" in page.inner_text("#policy")
    helpers.screenshot(page, "project")

    # Pause and start again: the API sees the status the console set.
    page.click("#pause-button")
    page.wait_for_selector("#start-button")
    assert live.admin.get(f"/api/v1/projects/{pid}").json()["status"] == "paused"
    page.click("#start-button")
    page.wait_for_selector("#pause-button")
    assert live.admin.get(f"/api/v1/projects/{pid}").json()["status"] == "active"

    # Workers: the table shows the API's counts, gold accuracy and skill; block one from the table.
    page.click(".tabs >> text=Workers")
    api_workers = {w["worker_id"]: w for w in live.admin.get(f"/api/v1/projects/{pid}/workers").json()}
    for name, w in api_workers.items():
        row = page.locator(f"#workers tr[data-worker='{name}']")
        assert row.locator("[data-col=answers]").inner_text() == str(w["answers"])
        assert row.locator("[data-col=median_seconds]").inner_text() == f"{w['median_seconds']:.1f}"
        if w["gold_accuracy"] is not None:
            assert row.locator("[data-col=gold_accuracy]").inner_text().startswith(f"{100 * w['gold_accuracy']:.0f}%")
        assert f"tpr {w['skill']['tpr']:.2f}" in row.locator("[data-col=skill]").inner_text()
    helpers.screenshot(page, "workers")
    page.once("dialog", lambda d: d.accept())
    page.locator("#workers tr[data-worker='carol'] button:has-text('Block')").click()
    page.wait_for_selector("#workers tr[data-worker='carol'] button:has-text('Unblock')")
    carol = next(w for w in live.admin.get(f"/api/v1/projects/{pid}/workers").json() if w["worker_id"] == "carol")
    assert carol["blocked"] is True
    page.click("#workers tr[data-worker='carol'] a")
    assert page.locator("#answers tbody tr").count() == carol["answers"]
    helpers.screenshot(page, "worker")
    page.click("#unblock-button")
    page.wait_for_selector("#block-button")

    # Quality: kappa and alpha as the consolidation package computes them from the API's answers.
    page.goto(f"{live.url}/admin/projects/{pid}/quality")
    answers = api_answers(live, pid)
    tasks = [a["task_id"] for a in answers]
    labels = [a["answer"]["closer"] for a in answers]
    shown = figures(page, "#agreement")
    assert shown["fleiss_kappa"] == f"{cons.fleiss_kappa(tasks, labels):.3f}"
    assert shown["krippendorff_alpha"] == f"{cons.krippendorff_alpha(tasks, labels):.3f}"
    assert shown["n_votes"] == str(len(answers))
    for name in ("votes", "risk"):
        assert page.locator(f"#plot-{name} img").is_visible()
    assert page.locator("#skill-scatter").is_visible()  # inline, so that its points can carry titles
    wait_images(page)
    helpers.screenshot(page, "quality-depth")

    # Results: "workers disagree" lists exactly the tasks whose answers differ.
    page.goto(f"{live.url}/admin/projects/{pid}/results")
    page.select_option("select[name=show]", "disagree")
    page.wait_for_url("**show=disagree**")
    by_task: dict[int, set] = {}
    for a in answers:
        by_task.setdefault(a["task_id"], set()).add(a["answer"]["closer"])
    split = sorted(t for t, s in by_task.items() if len(s) > 1)
    shown_tasks = sorted(int(x) for x in page.eval_on_selector_all("#results tbody tr",
                                                                   "rs => rs.map(r => r.dataset.task)"))
    assert shown_tasks == split and split
    helpers.screenshot(page, "results-disagree")

    # A task as the annotator saw it, with the votes; correct its result.
    task_id = split[0]
    page.click(f"#results tr[data-task='{task_id}'] a")
    page.wait_for_selector("#scene")
    wait_images(page)
    assert page.locator("#task-answers tbody tr").count() == len([a for a in answers if a["task_id"] == task_id])
    run = live.admin.get(f"/api/v1/projects/{pid}/consolidations/{run_id}").json()
    confidence = run["results"][str(task_id)]["confidence"]
    assert page.inner_text("#result-confidence") == f"{confidence:.2f}"
    helpers.screenshot(page, "task")
    page.select_option("#correction-form select[name=closer]", "1")  # the kind's form, not JSON
    page.fill("#correction-note", "checked by eye")
    page.click("#correction-save")
    page.wait_for_selector("#override-notice")
    run = live.admin.get(f"/api/v1/projects/{pid}/consolidations/{run_id}").json()
    assert run["results"][str(task_id)]["override"] == {"label": 1, "prob": 1.0, "risk": 0.0}
    assert "left ankle closer" in page.inner_text("#result-summary")
    helpers.screenshot(page, "task-corrected")

    # Export the raw votes from the project page: its manifest is the API's; the zip downloads.
    page.goto(f"{live.url}/admin/projects/{pid}")
    page.select_option("#export-form select[name=format]", "votes")
    page.click("#export-form button")
    wait_export(page)
    export_id = int(re.search(r"/admin/exports/(\d+)", page.url).group(1))
    manifest = live.admin.get(f"/api/v1/exports/{export_id}").json()["manifest"]
    for key, value in manifest["counts"].items():
        assert page.inner_text(f"[data-count={key}]") == str(value)
    assert page.locator("#manifest-files tbody tr").count() == len(manifest["files"])
    helpers.screenshot(page, "export")
    with page.expect_download() as download:
        page.click("#download")
    assert download.value.suggested_filename == "votes-v1.zip"
    page.goto(f"{live.url}/admin/exports")
    assert page.locator(f"#exports tr[data-export='{export_id}']").is_visible()
    helpers.screenshot(page, "exports")


def make_image(live, rel: str, size=(320, 240)) -> str:
    dest = live.media_root / rel
    dest.parent.mkdir(parents=True, exist_ok=True)
    img = Image.new("RGB", size, (96, 120, 150))
    draw = ImageDraw.Draw(img)
    draw.rectangle((40, 60, 120, 220), fill=(200, 170, 140))
    draw.rectangle((180, 120, 280, 200), fill=(90, 160, 90))
    img.save(dest)
    return rel


def interactions_payload(url: str) -> dict:
    return {"image": {"url": url, "width": 320, "height": 240},
            "subject": {"ann_id": 1, "bbox": [40, 60, 80, 160]},
            "candidates": [{"ann_id": 2, "category": "dog", "bbox": [180, 120, 100, 80]},
                           {"ann_id": 3, "category": "ball", "bbox": [130, 20, 40, 40],
                            "segmentation": [[130, 20, 170, 20, 170, 60, 130, 60]]},
                           {"ann_id": 4, "category": "chair", "bbox": [250, 10, 60, 90]}]}


def test_coco_a_interactions_quality_shows_the_kofn_curve_against_gold(page, live_server, helpers):
    live = live_server
    url = make_image(live, "coco/a.png")
    res = live.admin.post("/api/v1/projects", json={"name": "COCO-a interactions", "kind": "coco_a_interactions",
                                                   "redundancy": 5})
    pid = res.json()["id"]
    tasks = [{"payload": interactions_payload(url), **({"gold": {"interactions": [2]}} if i < 3 else {})}
             for i in range(4)]
    live.admin.post(f"/api/v1/projects/{pid}/tasks", json={"tasks": tasks})
    picks = {"w1": [2], "w2": [2, 3], "w3": [2], "w4": [3], "w5": [2, 4]}
    helpers.answer_all(live.admin, pid, {w: (lambda t, s=s: {"interactions": s}) for w, s in picks.items()})
    helpers.consolidate_now(live, pid)

    browser_login(page, live, helpers)
    page.goto(f"{live.url}/admin/projects/{pid}/quality")
    answers = api_answers(live, pid)
    gold_tasks = sorted({a["task_id"] for a in answers})[:3]
    expected = cons.set_kofn_precision_recall(
        [a["task_id"] for a in answers if a["task_id"] in gold_tasks],
        [a["answer"]["interactions"] for a in answers if a["task_id"] in gold_tasks],
        {t: [2] for t in gold_tasks})
    def shown(value: float) -> str:
        return "–" if value != value else f"{value:.3f}"  # NaN: nothing kept at that k

    for row in expected:
        cells = page.locator(f"#kofn tr[data-k='{row['k']}'] td").all_inner_texts()
        assert cells[1] == shown(row["precision"]) and cells[2] == shown(row["recall"])
    wait_images(page)
    helpers.screenshot(page, "quality-interactions")

    page.goto(f"{live.url}/admin/projects/{pid}/tasks/{gold_tasks[0]}")
    wait_images(page)
    assert page.locator("#scene polygon").count() == 4  # the subject and three candidates
    assert "objects 2" in page.inner_text("#result-summary")
    helpers.screenshot(page, "task-interactions")


def test_orientation_and_actions_plots_render(page, live_server, helpers):
    live = live_server
    url = make_image(live, "people/p.png")
    res = live.admin.post("/api/v1/projects", json={"name": "Orientation", "kind": "orientation", "redundancy": 3})
    orient = res.json()["id"]
    live.admin.post(f"/api/v1/projects/{orient}/tasks", json={"tasks": [
        {"payload": {"image": {"url": url, "width": 320, "height": 240}, "bbox": [40, 60, 80, 160],
                     "keypoints": [[50.0 + 4 * j, 70.0 + 9 * j] for j in range(14)]}}
        for _ in range(5)]})
    angles = {"a": 10.0, "b": 350.0, "c": 40.0}
    helpers.answer_all(live.admin, orient, {w: (lambda t, x=x: {"angle_deg": x}) for w, x in angles.items()})
    helpers.consolidate_now(live, orient)

    res = live.admin.post("/api/v1/projects", json={"name": "Actions", "kind": "coco_a_actions", "redundancy": 3})
    actions = res.json()["id"]
    live.admin.post(f"/api/v1/projects/{actions}/tasks", json={"tasks": [
        {"payload": {"image": {"url": url, "width": 320, "height": 240},
                     "subject": {"ann_id": 1, "bbox": [40, 60, 80, 160]}, "object": None}} for _ in range(4)]})
    allowed = sorted(vvn.allowed_action_ids(False))
    emotion = sorted(vvn.adverb_ids("emotion"))[0]
    helpers.answer_all(live.admin, actions, {
        f"w{i}": (lambda t, i=i: {"visual_actions": allowed[: 1 + i] + allowed[10 + i: 11 + i], "adverbs": [emotion]})
        for i in range(3)})

    browser_login(page, live, helpers)
    page.goto(f"{live.url}/admin/projects/{orient}/quality")
    answers = api_answers(live, orient)
    spreads = sorted(cons.circular_std([a["answer"]["angle_deg"] for a in answers if a["task_id"] == t])
                     for t in {a["task_id"] for a in answers})
    assert figures(page, "#agreement")["median_angle_spread"] == f"{spreads[len(spreads) // 2]:.1f}°"
    wait_images(page)
    helpers.screenshot(page, "quality-orientation")
    first_task = min(a["task_id"] for a in answers)
    page.goto(f"{live.url}/admin/projects/{orient}/tasks/{first_task}")
    assert page.locator("#dial line").count() == 4  # three workers and the mean
    helpers.screenshot(page, "task-orientation")

    # An author correction reaches the CO_LSP export and its manifest.
    page.fill("#correction-form input[name=angle_deg]", "15")
    page.fill("#correction-note", "the torso turns right")
    page.click("#correction-save")
    page.wait_for_selector("#override-notice")
    assert page.inner_text("#result-summary").startswith("15°")
    page.goto(f"{live.url}/admin/projects/{orient}")
    page.select_option("#export-form select[name=format]", "co_lsp")
    page.click("#export-form button")
    wait_export(page)
    export_id = int(re.search(r"/admin/exports/(\d+)", page.url).group(1))
    manifest = live.admin.get(f"/api/v1/exports/{export_id}").json()["manifest"]
    assert manifest["counts"]["author_corrections"] == 1
    assert page.inner_text("[data-count=author_corrections]") == "1"

    page.goto(f"{live.url}/admin/projects/{actions}/quality")
    wait_images(page)
    svg = httpx.get(f"{live.url}/admin/projects/{actions}/plots/actions.svg",
                    cookies=page.context.cookies() and {c["name"]: c["value"] for c in page.context.cookies()})
    assert svg.status_code == 200 and vvn.actions_by_id()[allowed[0]].name in svg.text
    helpers.screenshot(page, "quality-actions")
