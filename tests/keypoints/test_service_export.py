"""Keypoints through the service: crowd clicks over HTTP → part_clicks → a `coco_keypoints` export
that pycocotools loads; and adaptive redundancy that stops a person once its parts are sure."""
from __future__ import annotations

import contextlib
import io
import json
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest
from support import settle_jobs

from annotation_tasks.keypoints import generate_tasks, persons_from_coco

COCO_SAMPLE = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "coco_sample" / "test_coco.json"
NOISE_PX = 1.5


def truth_of(coco: dict) -> dict[int, np.ndarray]:
    return {a["id"]: np.array(a["keypoints"], dtype=float).reshape(17, 3) for a in coco["annotations"]}


def clicks_near(truth: np.ndarray, payload: dict, rng, sd: float = NOISE_PX) -> list[list[float]]:
    """A careful worker: every labelled part within a pixel or two, unlabelled parts left out."""
    w, h = payload["image"]["width"], payload["image"]["height"]
    out = []
    for x, y, v in truth:
        if v == 0:
            out.append([0, 0, 0])
        else:
            out.append([float(np.clip(x + rng.normal(0, sd), 0, w)), float(np.clip(y + rng.normal(0, sd), 0, h)),
                        int(v)])
    return out


def create_project(client, tasks: list[dict], **body) -> tuple[int, list[int]]:
    res = client.post("/api/v1/projects", json={"name": "COCO persons", "kind": "keypoints", **body})
    assert res.status_code == 201, res.text
    pid = res.json()["id"]
    res = client.post(f"/api/v1/projects/{pid}/tasks", json={"tasks": tasks})
    assert res.status_code == 201, res.text
    return pid, res.json()["task_ids"]


def answer_once(client, project_id: int, worker: str, decide) -> dict | None:
    """One lease and answer by `worker`; the leased task, or None when nothing is left for them."""
    res = client.post(f"/api/v1/projects/{project_id}/assignments", json={"worker_id": worker, "source": "local"})
    if res.status_code == 204:
        return None
    assert res.status_code == 201, res.text
    lease = res.json()
    res = client.post(f"/api/v1/assignments/{lease['assignment_id']}/answer",
                      json={"submit_token": lease["submit_token"], "answer": decide(lease["task"])})
    assert res.status_code == 200, res.text
    return lease["task"]


def wait_done(client, url: str) -> dict:
    deadline = time.monotonic() + 30
    while True:
        body = client.get(url).json()
        if body["status"] in ("done", "failed") or time.monotonic() > deadline:
            return body
        time.sleep(0.05)


@pytest.fixture(scope="module")
def coco() -> dict:
    return json.loads(COCO_SAMPLE.read_text())


def test_crowd_clicks_export_as_coco_keypoints_close_to_the_truth(sqlite_service, coco):
    from pycocotools.coco import COCO

    svc = sqlite_service
    payloads = generate_tasks(persons_from_coco(coco), image_url="coco/{file_name}")
    truth = truth_of(coco)
    pid, task_ids = create_project(svc.admin, [{"payload": p} for p in payloads], redundancy=3)
    payload_of = dict(zip(task_ids, payloads))
    rng = np.random.default_rng(7)
    n_answers = 0
    for _ in range(len(task_ids)):
        for worker in ("alice", "bob", "carol"):
            task = answer_once(svc.admin, pid, worker, lambda t: {"keypoints": clicks_near(
                truth[t["payload"]["ann_id"]], t["payload"], rng)})
            n_answers += task is not None
    assert n_answers == 3 * len(task_ids)

    res = svc.admin.post(f"/api/v1/projects/{pid}/consolidations", json={"method": "part_clicks"})
    assert res.status_code == 201, res.text
    run = wait_done(svc.admin, f"/api/v1/projects/{pid}/consolidations/{res.json()['id']}")
    assert run["status"] == "done", run
    # An author corrects one person's nose; the export must carry the correction, not the crowd's.
    corrected_task = task_ids[0]
    fixed = [list(p) for p in run["results"][str(corrected_task)]["keypoints"]]
    fixed[0] = [fixed[0][0] + 30.0, fixed[0][1], 2]
    res = svc.admin.put(f"/api/v1/projects/{pid}/consolidations/{run['id']}/tasks/{corrected_task}/override",
                        json={"result": {"keypoints": fixed}, "note": "nose"})
    assert res.status_code == 200, res.text

    res = svc.admin.post(f"/api/v1/projects/{pid}/exports", json={})
    assert res.status_code == 201, res.text
    assert res.json()["format"] == "coco_keypoints"
    export = wait_done(svc.admin, f"/api/v1/exports/{res.json()['id']}")
    assert export["status"] == "done", export.get("error")
    counts = export["manifest"]["counts"]
    assert counts["persons"] == len(task_ids) and counts["author_corrections"] == 1
    assert counts["persons_finished"] + counts["persons_unfinished"] == len(task_ids)

    archive = svc.admin.get(export["file_url"])
    assert archive.status_code == 200
    out = Path(svc.settings.exports_root) / "unzipped"
    with zipfile.ZipFile(io.BytesIO(archive.content)) as zf:
        zf.extractall(out)
    path = next(out.rglob("person_keypoints.json"))
    with contextlib.redirect_stdout(io.StringIO()):
        exported = COCO(str(path))
    assert sorted(exported.getImgIds()) == sorted({p["image"]["coco_image_id"] for p in payloads})
    anns = {a["id"]: a for a in exported.loadAnns(exported.getAnnIds())}
    assert set(anns) == {p["ann_id"] for p in payloads}
    for task_id, payload in payload_of.items():
        ann = anns[payload["ann_id"]]
        got = np.array(ann["keypoints"], dtype=float).reshape(17, 3)
        want = truth[payload["ann_id"]]
        assert ann["image_id"] == payload["image"]["coco_image_id"]
        assert got[:, 2].tolist() == want[:, 2].tolist()
        labelled = want[:, 2] > 0
        error = np.hypot(*(got[labelled, :2] - want[labelled, :2]).T)
        if task_id == corrected_task:
            assert error[0] == pytest.approx(30, abs=4 * NOISE_PX)
            assert "keypoint_risk" not in ann
            error = error[1:]
        else:
            assert len(ann["keypoint_risk"]) == 17 and max(ann["keypoint_risk"]) <= 1
        assert error.max() < 4 * NOISE_PX, (payload["ann_id"], error.round(1))

    stopping = exported.dataset["info"]["stopping"]
    assert stopping["min_risk"] > 0
    by_id = {s["id"]: s for s in stopping["persons"]}
    assert set(by_id) == set(anns)
    for task_id, payload in payload_of.items():
        rec = by_id[payload["ann_id"]]
        assert rec["task_id"] == task_id and rec["n_votes"] == 3
        assert rec["author_corrected"] == (task_id == corrected_task)
        if task_id != corrected_task:
            assert rec["max_risk"] == pytest.approx(max(anns[payload["ann_id"]]["keypoint_risk"]))
            assert rec["finished"] == (rec["max_risk"] <= stopping["min_risk"] or rec["n_votes"] >= 6)
    assert stopping["persons_finished"] == sum(s["finished"] for s in stopping["persons"])

    # Exports are versioned and the same votes give the same dataset bytes.
    res = svc.admin.post(f"/api/v1/projects/{pid}/exports", json={})
    again = wait_done(svc.admin, f"/api/v1/exports/{res.json()['id']}")
    assert again["status"] == "done" and again["version"] == export["version"] + 1
    second = Path(svc.settings.exports_root) / f"project-{pid}" / f"coco_keypoints-v{again['version']}"
    assert (second / "person_keypoints.json").read_bytes() == path.read_bytes()


def test_the_export_format_must_fit_a_keypoints_project(sqlite_service, coco):
    payloads = generate_tasks(persons_from_coco(coco)[:1], image_url="coco/{file_name}")
    pid, _ = create_project(sqlite_service.admin, [{"payload": p} for p in payloads])
    res = sqlite_service.admin.post(f"/api/v1/projects/{pid}/exports", json={"format": "cocoa"})
    assert res.status_code == 422
    assert "does not fit a keypoints project" in res.text


def test_adaptive_redundancy_stops_a_person_once_every_part_is_sure(sqlite_service, coco):
    """Two careful workers settle a person; when the second puts the arms on the wrong sides, the
    person stays open for a third worker, and nobody is asked past max_votes."""
    svc = sqlite_service
    payloads = generate_tasks(persons_from_coco(coco)[:2], image_url="coco/{file_name}")
    truth = truth_of(coco)
    pid, (agreed, disputed) = create_project(
        svc.admin, [{"payload": p} for p in payloads],
        adaptive={"min_risk": 0.02, "min_votes": 2, "max_votes": 3})
    rng = np.random.default_rng(3)
    disputed_ann = payloads[1]["ann_id"]

    def careful(t):
        return {"keypoints": clicks_near(truth[t["payload"]["ann_id"]], t["payload"], rng)}

    def mixes_arms_on_disputed(t):
        clicks = careful(t)
        if t["payload"]["ann_id"] == disputed_ann:
            points = clicks["keypoints"]
            points[7:11] = [points[8], points[7], points[10], points[9]]   # elbows and wrists swapped
        return clicks

    for worker, decide in (("alice", careful), ("bob", mixes_arms_on_disputed)):
        for _ in range(2):
            assert answer_once(svc.admin, pid, worker, decide) is not None
    settle_jobs(svc.app)  # the refit job decides the tasks that reached their votes
    tasks = {t["id"]: t for t in svc.admin.get(f"/api/v1/projects/{pid}/tasks").json()["tasks"]}
    assert tasks[agreed]["status"] == "complete" and tasks[agreed]["answers_count"] == 2
    assert tasks[disputed]["status"] == "open" and tasks[disputed]["required_answers"] == 3

    leased = answer_once(svc.admin, pid, "carol", careful)
    assert leased["id"] == disputed
    assert answer_once(svc.admin, pid, "dave", careful) is None
    settle_jobs(svc.app)
    tasks = {t["id"]: t for t in svc.admin.get(f"/api/v1/projects/{pid}/tasks").json()["tasks"]}
    assert tasks[disputed]["status"] == "complete" and tasks[disputed]["answers_count"] == 3


def test_adaptive_keypoints_risk_falls_as_careful_workers_agree(sqlite_service, coco):
    """The stopping rule's risk itself: high after one click each, low once a second worker agrees."""
    from app.models import Project, Task
    from app.services.adaptive import keypoints_risk

    svc = sqlite_service
    payloads = generate_tasks(persons_from_coco(coco)[:1], image_url="coco/{file_name}")
    pid, (task_id,) = create_project(svc.admin, [{"payload": payloads[0]}],
                                     adaptive={"min_risk": 0.02, "min_votes": 1, "max_votes": 4})
    rng = np.random.default_rng(5)
    truth = truth_of(coco)
    risks = []
    for worker in ("alice", "bob"):
        with svc.app.state.sessionmaker() as session:
            risks.append(keypoints_risk(session, session.get(Project, pid), session.get(Task, task_id)))
        answer_once(svc.admin, pid, worker,
                    lambda t: {"keypoints": clicks_near(truth[t["payload"]["ann_id"]], t["payload"], rng)})
    with svc.app.state.sessionmaker() as session:
        risks.append(keypoints_risk(session, session.get(Project, pid), session.get(Task, task_id)))
    (none, n0), (one, n1), (two, n2) = risks
    assert (n0, n1, n2) == (0, 1, 2) and none == []
    assert max(one) > 0.02 >= max(two)
