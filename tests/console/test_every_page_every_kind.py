"""Every console page opens for every task kind once the project is consolidated (the keypoints 500 of
issue #30: a per-part `risk` list read as one number), and the console's preview leases nothing."""
from __future__ import annotations

import re

import pytest
from fastapi.routing import APIRoute

from annotation_tasks import KINDS, vvn

IMAGE = {"url": "kinds/im.png", "width": 200, "height": 300}
REGION = {"ann_id": 1, "bbox": [20.0, 30.0, 80.0, 200.0]}
KEYPOINT_NAMES = ["nose", "left_wrist", "right_wrist"]


def _payload(kind: str, i: int) -> dict:
    image = {**IMAGE, "coco_image_id": 100 + i}
    return {
        "pairwise_depth": {"image": image, "keypoints": [[60.0, 80.0], [140.0, 90.0], [100.0, 220.0]],
                           "keypoint_names": ["left_wrist", "right_wrist", "left_ankle"], "pair": [0, 2]},
        "orientation": {"image": image, "bbox": [20.0, 30.0, 80.0, 200.0]},
        "coco_a_interactions": {"image": image, "subject": REGION,
                                "candidates": [{"ann_id": 2, "bbox": [120.0, 40.0, 50.0, 50.0], "category": "cup"},
                                               {"ann_id": 3, "bbox": [10.0, 200.0, 60.0, 60.0], "category": "dog"}]},
        "coco_a_actions": {"image": image, "subject": REGION},
        "portrait_reorder": {"subject_id": f"s{i}", "portraits": [{"portrait_id": f"p{j}", "url": f"kinds/p{j}.png"}
                                                                  for j in range(3)]},
        "keypoints": {"image": image, "bbox": [20.0, 30.0, 80.0, 200.0], "keypoint_names": KEYPOINT_NAMES,
                      "skeleton": [[1, 2], [1, 3]]},
    }[kind]


def _answer(kind: str, worker: int, task: dict) -> dict:
    """Workers that mostly agree and sometimes do not, so every figure has something to show."""
    odd = worker == 2
    if kind == "pairwise_depth":
        return {"closer": int(odd)}
    if kind == "orientation":
        return {"angle_deg": 40.0 + 30 * worker}
    if kind == "coco_a_interactions":
        return {"interactions": [2, 3] if odd else [2], "occluded": False}
    if kind == "coco_a_actions":
        alone = sorted(vvn.allowed_action_ids(False))
        emotion = next(a.id for a in vvn.adverbs() if a.category == "emotion")
        return {"visual_actions": alone[:2] if odd else alone[:1], "adverbs": [emotion]}
    if kind == "portrait_reorder":
        return {"order": ["p1", "p0", "p2"] if odd else ["p0", "p1", "p2"]}
    shift = 6.0 * worker
    return {"keypoints": [[50.0 + shift, 60.0, 2], [40.0, 120.0 + shift, 2], [0, 0, 0] if odd else [90.0, 120.0, 1]]}


def _seed(svc, helpers, kind: str) -> int:
    res = svc.admin.post("/api/v1/projects", json={"name": f"every page {kind}", "kind": kind, "redundancy": 3})
    assert res.status_code == 201, res.text
    pid = res.json()["id"]
    tasks = [{"external_id": f"{kind}-{i}", "payload": _payload(kind, i),
              **({"gold": _answer(kind, 0, {})} if i == 0 else {})} for i in range(3)]
    res = svc.admin.post(f"/api/v1/projects/{pid}/tasks", json={"tasks": tasks})
    assert res.status_code == 201, res.text
    names = ["ann", "ben", "cat"]
    assert helpers.answer_all(svc.admin, pid, {name: (lambda t, w=w: _answer(kind, w, t))
                                               for w, name in enumerate(names)}) == 9
    return pid


def _get_pages() -> list[str]:
    from app.routers.console import router

    return [r.path for r in router.routes if isinstance(r, APIRoute) and "GET" in r.methods
            and r.path not in ("/admin/login", "/admin/exports/{export_id}", "/admin/exports/{export_id}/download")]


@pytest.mark.parametrize("kind", sorted(KINDS))
def test_every_console_page_opens_for_every_kind_after_a_consolidation(console, helpers, kind):
    svc, client = console
    pid = _seed(svc, helpers, kind)
    run_id = helpers.consolidate_now(svc, pid)
    task_ids = [t["id"] for t in svc.admin.get(f"/api/v1/projects/{pid}/tasks").json()["tasks"]]
    worker_id = 1
    plots = re.findall(r'/admin/projects/\d+/plots/(\w+)\.svg', client.get(f"/admin/projects/{pid}/quality").text)
    opened = []
    for path in _get_pages():
        names = plots if "{name}" in path else [None]
        tasks = task_ids if "{task_id}" in path else [None]
        for name in names:
            for task_id in tasks:
                url = path.replace("{project_id}", str(pid)).replace("{worker_id}", str(worker_id)) \
                    .replace("{name}", str(name)).replace("{task_id}", str(task_id))
                for query in ([""] if not url.endswith("/results") else
                              ["", "?show=low&threshold=1", "?show=disagree", "?show=overridden"]):
                    res = client.get(url + query, follow_redirects=False)
                    assert res.status_code == 200, f"{kind}: {url}{query} answered {res.status_code}: {res.text[:300]}"
                    opened.append(url + query)
    assert len(opened) >= 12 + len(task_ids)
    # The results page shows every task with its consolidated summary and a confidence for each.
    results = client.get(f"/admin/projects/{pid}/results").text
    assert all(f'data-task="{t}"' in results for t in task_ids)
    assert f"Consolidation #{run_id}" in results
    # And an export of the run's own format starts from the project's page (its format is the kind's).
    assert f"<option>{KINDS[kind].export_format}</option>" in client.get(f"/admin/projects/{pid}").text


def test_the_results_page_is_paginated_in_sql_and_its_filters_count_what_they_show(console, helpers, monkeypatch):
    from app.routers.console import results as results_tab

    svc, client = console
    pid = helpers.seed_depth_project(svc, n_tasks=7)  # carol flips on every second task: 3 disagree
    helpers.consolidate_now(svc, pid)
    monkeypatch.setattr(results_tab, "PAGE_SIZE", 3)
    all_ids = [t["id"] for t in svc.admin.get(f"/api/v1/projects/{pid}/tasks").json()["tasks"]]
    seen = []
    for page in (1, 2, 3):
        html = client.get(f"/admin/projects/{pid}/results", params={"page": page}).text
        assert "7 tasks" in html and f"page {page} of 3" in html
        seen += [int(t) for t in re.findall(r'data-task="(\d+)"', html)]
    assert seen == all_ids  # every task once, in id order
    disagree = client.get(f"/admin/projects/{pid}/results", params={"show": "disagree"}).text
    assert "3 tasks" in disagree
    shown = [int(t) for t in re.findall(r'data-task="(\d+)"', disagree)]
    assert sorted(shown) == all_ids[1::2]


def test_the_console_preview_shows_a_task_and_leases_nothing(console, helpers):
    from sqlalchemy import func, select

    from app.models import Assignment, Worker

    svc, client = console
    res = svc.admin.post("/api/v1/projects", json={"name": "preview", "kind": "pairwise_depth", "redundancy": 1})
    pid = res.json()["id"]
    svc.admin.post(f"/api/v1/projects/{pid}/tasks", json={"tasks": [{"payload": _payload("pairwise_depth", 0)}]})
    project_page = client.get(f"/admin/projects/{pid}").text
    assert f'href="/admin/projects/{pid}/preview"' in project_page and "worker_id=preview" not in project_page
    page = client.get(f"/admin/projects/{pid}/preview")
    assert page.status_code == 200 and 'id="preview-banner"' in page.text and "nothing is leased" in page.text
    assert '"preview": true' in page.text and '"assignment_id": null' in page.text  # the page's data: no lease
    with svc.app.state.sessionmaker() as session:
        assert session.scalar(select(func.count()).select_from(Assignment)) == 0
        assert session.scalar(select(func.count()).select_from(Worker)) == 0


@pytest.mark.parametrize("path", ["/", "/console"])
def test_the_front_door_leads_to_the_console(sqlite_service, path):
    res = sqlite_service.anon.get(path, follow_redirects=False)
    assert res.status_code in (302, 303, 307) and res.headers["location"] == "/admin"


def _plain_rows(session, project, run, show: str, threshold: float) -> list[int]:
    """The results tab as it was before SQL pagination: every task, its record and votes in memory, filtered
    and sorted in Python. The paginated pages must list exactly these tasks, in this order."""
    from sqlalchemy import select

    from annotation_tasks import get_kind
    from app.models import Task
    from app.services import console_views
    from app.services import results as results_store

    kind = get_kind(project.kind)
    records = {int(t): r for t, r in results_store.as_dict(session, run.id).items()} if run else {}
    tasks = list(session.scalars(select(Task).where(Task.project_id == project.id).order_by(Task.id)))
    answers = console_views.task_answers(session, project.id, [t.id for t in tasks])
    rows = []
    for task in tasks:
        counted = [a["answer"].answer for a in answers.get(task.id, []) if a["counts_as_vote"]]
        record = records.get(task.id)
        confidence, split = kind.confidence(record), kind.disagreement(counted)
        if show == "low" and not (confidence is not None and confidence < threshold):
            continue
        if show == "disagree" and not split > 0:
            continue
        if show == "overridden" and not (record and "override" in record):
            continue
        rows.append((confidence, split, task.id))
    if show in ("low", "disagree"):
        rows.sort(key=lambda r: (r[0] if r[0] is not None else 2, -r[1]))
    return [task_id for _, _, task_id in rows]


@pytest.mark.parametrize("page_size", [1, 2, 50])
def test_paginated_results_list_what_the_plain_in_memory_page_lists(sqlite_service, helpers, page_size):
    from sqlalchemy import select

    from annotation_tasks.review import vote_key
    from app.models import Answer, Project
    from app.services import console_views, consolidate
    from app.services import results as results_store

    svc = sqlite_service
    pid = helpers.seed_depth_project(svc, n_tasks=9)
    run_id = helpers.consolidate_now(svc, pid)
    with svc.app.state.sessionmaker() as session:
        # The worker core stored each answer's vote key, which the "disagree" filter groups by.
        stored = session.execute(select(Answer.answer, Answer.vote_key).where(Answer.project_id == pid)).all()
        assert stored and all(key == vote_key(answer) for answer, key in stored)
        task_ids = sorted(t for t, _ in results_store.iterate(session, run_id))
        results_store.set_override(session, run_id, task_ids[2], {"label": 1}, note="checked")
        session.commit()
        project = session.get(Project, pid)
        run = consolidate.latest(session, pid)
        for show, threshold in (("all", 0.8), ("low", 0.8), ("low", 1.0), ("disagree", 0.8), ("overridden", 0.8)):
            expected = _plain_rows(session, project, run, show, threshold)
            listed, page, pages = [], 1, None
            while True:
                shown = console_views.results_page(session, project, run, show=show, threshold=threshold, page=page,
                                                   page_size=page_size)
                assert shown.total == len(expected)
                pages = shown.pages
                listed += [r["task"].id for r in shown.rows]
                if page >= pages:
                    break
                page += 1
            assert listed == expected, (show, threshold)
            assert pages == max(1, -(-len(expected) // page_size))
