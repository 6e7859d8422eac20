"""An answer that also leases the worker's next task (`lease_next`), on SQLite and PostgreSQL."""
from __future__ import annotations

import threading
from collections import Counter
from concurrent.futures import ThreadPoolExecutor

from sqlalchemy import func, select
from support import answer, lease, make_project

from app.models import Answer, Assignment


def answer_next(svc, lease_body, closer=1, csid=None, token=None):
    body = {"submit_token": token or lease_body["submit_token"], "answer": {"closer": closer}, "lease_next": True}
    if csid:
        body["client_submission_id"] = csid
    return svc.anon.post(f"/api/v1/assignments/{lease_body['assignment_id']}/answer", json=body)


def _assignments(svc, status=None) -> int:
    with svc.app.state.sessionmaker() as session:
        query = select(func.count()).select_from(Assignment)
        if status:
            query = query.where(Assignment.status == status)
        return session.scalar(query)


def test_a_worker_walks_the_project_one_request_per_task(service):
    pid = make_project(service, n_tasks=4, redundancy=1)
    current = lease(service, pid, "solo").json()
    seen = [current["task"]["id"]]
    while True:
        r = answer_next(service, current)
        assert r.status_code == 200, r.text
        body = r.json()
        assert body["status"] == "submitted" and body["receipt"]
        if body["next_status"] == "nothing_left":
            assert body["next"] is None
            break
        assert body["next_status"] == "leased"
        current = body["next"]
        assert set(current) == {"assignment_id", "submit_token", "expires_at", "task"}
        assert current["task"]["kind"] == "pairwise_depth" and current["task"]["payload"]["pair"]
        seen.append(current["task"]["id"])
    assert len(seen) == len(set(seen)) == 4
    assert lease(service, pid, "solo").status_code == 204
    with service.app.state.sessionmaker() as session:
        assert session.scalar(select(func.count()).select_from(Answer)) == 4


def test_without_lease_next_the_answer_is_unchanged(service):
    pid = make_project(service, n_tasks=2, redundancy=1)
    r = answer(service, lease(service, pid, "w").json())
    assert r.status_code == 200
    assert set(r.json()) == {"status", "receipt", "task_complete", "duplicate"}
    assert _assignments(service) == 1  # no second task was leased


def test_a_refused_answer_leases_nothing(service):
    pid = make_project(service, n_tasks=3, redundancy=1)
    first = lease(service, pid, "w").json()
    other = lease(service, pid, "x").json()
    assert answer_next(service, first, token=other["submit_token"]).status_code == 403
    bad = service.anon.post(f"/api/v1/assignments/{first['assignment_id']}/answer",
                            json={"submit_token": first["submit_token"], "answer": {"closer": 5}, "lease_next": True})
    assert bad.status_code == 422
    assert _assignments(service) == 2 and _assignments(service, "leased") == 2
    ok = answer_next(service, first)
    assert ok.status_code == 200 and ok.json()["next_status"] == "leased"
    assert answer_next(service, first).status_code == 409  # answered: no second answer, no lease
    assert _assignments(service) == 3


def test_a_retried_answer_resumes_the_same_next_lease(service):
    pid = make_project(service, n_tasks=3, redundancy=1)
    first = lease(service, pid, "w").json()
    one = answer_next(service, first, csid="c1").json()
    again = answer_next(service, first, csid="c1").json()
    assert again["duplicate"] is True and again["receipt"] == one["receipt"]
    assert again["next"]["assignment_id"] == one["next"]["assignment_id"]  # not a second slot
    assert _assignments(service, "leased") == 1
    # The retry issued a fresh token (as a reload does); the lost response's token no longer works.
    assert answer(service, one["next"]).status_code == 403
    assert answer(service, again["next"]).status_code == 200


def test_a_busy_lease_leaves_the_answer_stored_and_says_retry(service, monkeypatch):
    from app.worker_core import leasing, worker_sql

    pid = make_project(service, n_tasks=2, redundancy=1)
    first = lease(service, pid, "w").json()

    def busy(*args, **kwargs):
        raise worker_sql.RetryLater()

    monkeypatch.setattr(leasing, "lease_in", busy)
    r = answer_next(service, first)
    assert r.status_code == 200 and r.json()["next_status"] == "retry" and r.json()["next"] is None
    monkeypatch.undo()
    assert _assignments(service, "submitted") == 1
    assert lease(service, pid, "w").status_code == 201  # the lease route then serves the next task


def test_concurrent_workers_never_over_assign(service):
    pid = make_project(service, n_tasks=12, redundancy=2)
    lock = threading.Lock()
    statuses = Counter()

    def work(w: int):
        r = lease(service, pid, f"h{w}")
        if r.status_code == 204:
            return
        assert r.status_code == 201, r.text
        current = r.json()
        while current is not None:
            a = answer_next(service, current, closer=w % 2, csid=f"{w}-{current['task']['id']}")
            assert a.status_code == 200, a.text
            body = a.json()
            with lock:
                statuses[body["next_status"]] += 1
            if body["next_status"] == "retry":
                r = lease(service, pid, f"h{w}")
                current = r.json() if r.status_code == 201 else None
            else:
                current = body["next"]

    with ThreadPoolExecutor(6) as pool:
        list(pool.map(work, range(6)))
    tasks = service.admin.get(f"/api/v1/projects/{pid}/tasks").json()["tasks"]
    assert [t["answers_count"] for t in tasks] == [2] * 12
    assert all(t["status"] == "complete" for t in tasks)
    with service.app.state.sessionmaker() as session:
        pairs = session.execute(select(Answer.task_id, Answer.worker_id)).all()
        assert len(pairs) == len(set(pairs)) == 24
        assert session.scalar(select(func.count()).select_from(Assignment).where(Assignment.status == "leased")) == 0
