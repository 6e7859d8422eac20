"""The answering rules the task pages rely on, on SQLite and PostgreSQL: the too-fast rule is on by default
with each kind's own threshold, and "report a problem" records the problem and gives the task back (the
practice round: test_practice.py)."""
from __future__ import annotations

import json

import pytest
from reliability.kinds import VALID

from annotation_tasks import pacing
from app.settings import Settings


def _project(svc, kind: str, n_tasks: int = 1, redundancy: int = 1) -> int:
    payload, _ = VALID[kind]
    r = svc.admin.post("/api/v1/projects", json={"name": kind, "kind": kind, "redundancy": redundancy})
    assert r.status_code == 201, r.text
    pid = r.json()["id"]
    r = svc.admin.post(f"/api/v1/projects/{pid}/tasks",
                       json={"tasks": [{"external_id": f"t{i}", "payload": payload} for i in range(n_tasks)]})
    assert r.status_code == 201, r.text
    return pid


def _lease(svc, pid: int, worker: str) -> dict:
    r = svc.anon.post(f"/api/v1/projects/{pid}/assignments", json={"worker_id": worker})
    assert r.status_code == 201, r.text
    return r.json()


def _answer(svc, pid: int, worker: str, kind: str, active_ms: int):
    lease = _lease(svc, pid, worker)
    r = svc.anon.post(f"/api/v1/assignments/{lease['assignment_id']}/answer",
                      headers={"Authorization": f"Bearer {lease['worker_token']}"},
                      json={"submit_token": lease["submit_token"], "answer": VALID[kind][1], "active_ms": active_ms})
    assert r.status_code == 200, r.text  # a fast answer is kept, and flags its worker


def _flags(svc, pid: int) -> dict[str, bool]:
    return {w["worker_id"]: w["flagged"] for w in svc.admin.get(f"/api/v1/projects/{pid}/workers").json()}


def test_the_too_fast_rule_is_on_by_default_with_a_threshold_per_kind(service):
    assert Settings.model_fields["min_seconds_on_task"].default is None  # the server's default: per kind
    service.settings.min_seconds_on_task = None
    # 1.2 s is too fast to read an orientation (1.5 s) but not to pick the closer of two parts (1 s).
    assert pacing.MIN_SECONDS_ON_TASK["orientation"] > 1.2 > pacing.MIN_SECONDS_ON_TASK["pairwise_depth"]
    depth = _project(service, "pairwise_depth", n_tasks=1, redundancy=3)
    orientation = _project(service, "orientation", n_tasks=1, redundancy=3)
    for pid, kind in ((depth, "pairwise_depth"), (orientation, "orientation")):
        _answer(service, pid, f"{kind}-held-enter", kind, 300)
        _answer(service, pid, f"{kind}-quick", kind, 1200)
        _answer(service, pid, f"{kind}-careful", kind, 6000)
    assert _flags(service, depth) == {"pairwise_depth-held-enter": True, "pairwise_depth-quick": False,
                                      "pairwise_depth-careful": False}
    assert _flags(service, orientation) == {"orientation-held-enter": True, "orientation-quick": True,
                                            "orientation-careful": False}
    workers = service.admin.get(f"/api/v1/projects/{orientation}/workers").json()
    reason = next(w["flag_reason"] for w in workers if w["worker_id"] == "orientation-quick")
    assert "1200 ms" in reason and "1.5 s" in reason


def test_a_set_threshold_overrides_the_kinds_and_zero_turns_the_rule_off(service):
    service.settings.min_seconds_on_task = 0.0
    pid = _project(service, "orientation", redundancy=2)
    _answer(service, pid, "a", "orientation", 10)
    service.settings.min_seconds_on_task = 0.2
    _answer(service, pid, "b", "orientation", 300)
    assert _flags(service, pid) == {"a": False, "b": False}


def _problem(svc, pid: int, lease: dict, token: str | None = None, **fields):
    body = {"assignment_id": lease["assignment_id"], "submit_token": lease["submit_token"],
            "problem": "image_failed", "detail": "/media/a.png", **fields}
    return svc.anon.post(f"/annotate/{pid}/problem", json=body,
                         headers={"Authorization": f"Bearer {token or lease['worker_token']}"})


def test_report_a_problem_records_it_and_gives_the_task_to_someone_else(service):
    pid = _project(service, "pairwise_depth", n_tasks=1, redundancy=1)
    lease = _lease(service, pid, "alice")
    r = _problem(service, pid, lease)
    assert r.status_code == 200, r.text
    assert r.json() == {"status": "returned", "problem": "image_failed"}
    # Alice never gets the broken task again; Bob does (its slot opened).
    again = service.anon.post(f"/api/v1/projects/{pid}/assignments", json={},
                              headers={"Authorization": f"Bearer {lease['worker_token']}"})
    assert again.status_code == 204
    bob = _lease(service, pid, "bob")
    assert bob["task"]["id"] == lease["task"]["id"]
    (report,) = service.admin.get(f"/api/v1/projects/{pid}/problems").json()
    assert report["worker_id"] == "alice" and report["task_id"] == lease["task"]["id"]
    assert report["problem"] == "image_failed" and report["detail"] == "/media/a.png"
    assert report["task_external_id"] == "t0" and report["reports_of_task"] == 1
    # A second report of the same assignment: it is no longer leased.
    assert _problem(service, pid, lease).status_code == 409
    assert len(service.admin.get(f"/api/v1/projects/{pid}/problems").json()) == 1


def test_report_a_problem_needs_the_assignments_own_session_and_a_known_problem(service):
    pid = _project(service, "pairwise_depth", n_tasks=2, redundancy=1)
    alice = _lease(service, pid, "alice")
    bob = _lease(service, pid, "bob")
    assert _problem(service, pid, alice, token=bob["worker_token"]).status_code == 403
    assert _problem(service, pid, alice, submit_token="wrong").status_code == 403
    assert _problem(service, pid, alice, problem="boring").status_code == 422
    other = _project(service, "pairwise_depth")
    assert _problem(service, other, alice).status_code == 404
    no_credential = service.anon.post(f"/annotate/{pid}/problem", json={
        "assignment_id": alice["assignment_id"], "submit_token": alice["submit_token"], "problem": "image_failed"})
    assert no_credential.status_code == 401
    assert service.admin.get(f"/api/v1/projects/{pid}/problems").json() == []
    assert service.anon.get(f"/api/v1/projects/{pid}/problems").status_code == 401


@pytest.mark.parametrize("cap", [None, 3])
def test_the_page_session_says_how_many_answers_and_the_cap(service, cap):
    config = {"max_tasks_per_worker": cap} if cap else {}
    r = service.admin.post("/api/v1/projects", json={"name": "p", "kind": "pairwise_depth", "config": config})
    pid = r.json()["id"]
    service.admin.post(f"/api/v1/projects/{pid}/tasks", json={"tasks": [{"payload": VALID["pairwise_depth"][0]}] * 4})
    first = service.anon.post(f"/annotate/{pid}/session", json={"worker_id": "w"})
    assert first.status_code == 201, first.text
    assert (first.json()["submitted"], first.json()["max_tasks"]) == (0, cap)
    lease = service.anon.post(f"/api/v1/projects/{pid}/assignments", json={}).json()
    r = service.anon.post(f"/api/v1/assignments/{lease['assignment_id']}/answer",
                          json={"submit_token": lease["submit_token"], "answer": {"closer": 0}})
    assert r.status_code == 200, r.text
    again = service.anon.post(f"/annotate/{pid}/session", json={"worker_id": "w"})  # a reload
    assert again.status_code == 200 and (again.json()["submitted"], again.json()["max_tasks"]) == (1, cap)
    page = service.anon.get(f"/annotate/{pid}", params={"worker_id": "w"})
    data = json.loads(page.text.split('id="crowdset-data">', 1)[1].split("</script>", 1)[0])
    assert data["progress"] == {"max_tasks": cap}
    assert data["min_seconds_on_task"] == 0.0  # the tests' settings turn the rule off


def test_the_setting_left_empty_as_env_example_writes_it_means_per_kind(monkeypatch, tmp_path):
    monkeypatch.setenv("CROWDSET_MIN_SECONDS_ON_TASK", "")
    assert Settings(database_url=f"sqlite:///{tmp_path / 'x.db'}").min_seconds_on_task is None
    monkeypatch.setenv("CROWDSET_MIN_SECONDS_ON_TASK", "0")
    assert Settings(database_url=f"sqlite:///{tmp_path / 'x.db'}").min_seconds_on_task == 0.0
