"""Leasing under concurrency, expiry, idempotency and refusals, on SQLite and PostgreSQL."""
from __future__ import annotations

import threading
from collections import Counter
from concurrent.futures import ThreadPoolExecutor

import pytest
from sqlalchemy import func, select
from support import answer, lease, make_project, open_worker_session

from app.models import Answer, Assignment, Task


def test_many_threads_lease_and_answer_k_per_task_and_no_worker_twice(service):
    """20 workers × 50 tasks, k = 3: every task gets exactly 3 answers from 3 different workers."""
    from app.worker_core import answering, leasing

    pid = make_project(service, n_tasks=50, redundancy=3)
    make_session = service.app.state.sessionmaker
    errors: list[BaseException] = []

    def work(w: int) -> int:
        done = 0
        with make_session() as session:
            credential = open_worker_session(session, pid, f"w{w}", service.clock())
        try:
            while True:
                with make_session() as session:
                    got = leasing.lease_next(session, pid, credential, service.clock())
                if got is None:
                    return done
                with make_session() as session:
                    answering.submit_answer(session, got.assignment_id, got.submit_token, {"closer": w % 2},
                                             f"c-{got.assignment_id}", 1000, service.clock(), 0.0, credential)
                done += 1
        except BaseException as exc:  # surfaced below
            errors.append(exc)
            raise

    with ThreadPoolExecutor(20) as pool:
        totals = list(pool.map(work, range(20)))
    assert not errors
    assert sum(totals) == 150
    with make_session() as session:
        per_task = Counter(session.scalars(select(Answer.task_id)))
        assert set(per_task.values()) == {3} and len(per_task) == 50
        pairs = session.execute(select(Answer.task_id, Answer.worker_id)).all()
        assert len(pairs) == len(set(pairs))
        assert session.scalar(select(func.count()).select_from(Task).where(Task.status == "complete")) == 50


def test_http_threads_never_over_assign(service):
    pid = make_project(service, n_tasks=10, redundancy=2)
    lock = threading.Lock()
    statuses = Counter()

    def work(w: int):
        while True:
            r = lease(service, pid, f"h{w}")
            with lock:
                statuses[r.status_code] += 1
            if r.status_code == 204:
                return
            assert r.status_code == 201, r.text
            a = answer(service, r.json(), closer=1, csid=f"{w}-{r.json()['task']['id']}")
            assert a.status_code == 200, a.text

    with ThreadPoolExecutor(8) as pool:
        list(pool.map(work, range(8)))
    assert statuses[201] == 20
    tasks = service.admin.get(f"/api/v1/projects/{pid}/tasks").json()["tasks"]
    assert [t["answers_count"] for t in tasks] == [2] * 10
    assert all(t["status"] == "complete" for t in tasks)


def test_worker_never_gets_a_task_twice_and_gets_204_when_done(service):
    pid = make_project(service, n_tasks=2, redundancy=3)
    seen = []
    for _ in range(2):
        r = lease(service, pid, "solo")
        assert r.status_code == 201
        seen.append(r.json()["task"]["id"])
        assert answer(service, r.json()).status_code == 200
    assert len(set(seen)) == 2
    assert lease(service, pid, "solo").status_code == 204


def test_reloading_resumes_the_held_lease(service):
    pid = make_project(service, n_tasks=3, redundancy=1)
    first = lease(service, pid, "w").json()
    again = lease(service, pid, "w").json()
    assert again["assignment_id"] == first["assignment_id"]
    # The token of the earlier page no longer works; the new one does.
    assert answer(service, first).status_code == 403
    assert answer(service, again).status_code == 200


def test_expired_lease_frees_its_slot_and_late_answer_rules(service):
    pid = make_project(service, n_tasks=1, redundancy=1, lease_seconds=60)
    a = lease(service, pid, "slow").json()
    assert lease(service, pid, "other").status_code == 204  # the only slot is leased
    service.clock.advance(61)
    # Expired, but nobody took the slot: the late answer is accepted.
    assert answer(service, a).status_code == 200

    pid2 = make_project(service, n_tasks=1, redundancy=1, lease_seconds=60)
    slow = lease(service, pid2, "slow").json()
    service.clock.advance(61)
    fast = lease(service, pid2, "fast")
    assert fast.status_code == 201
    assert answer(service, fast.json()).status_code == 200
    late = answer(service, slow)
    assert late.status_code == 409 and "expired" in late.json()["detail"]
    assert service.admin.get(f"/api/v1/projects/{pid2}/progress").json()["answers_submitted"] == 1


def test_retried_answer_is_stored_once(service):
    pid = make_project(service, n_tasks=1, redundancy=2)
    a = lease(service, pid, "w").json()
    first = answer(service, a, csid="same-id")
    again = answer(service, a, csid="same-id")
    assert first.status_code == again.status_code == 200
    assert again.json()["duplicate"] is True and first.json()["receipt"] == again.json()["receipt"]
    other = answer(service, a, csid="different")
    assert other.status_code == 409
    lines = service.admin.get(f"/api/v1/projects/{pid}/answers").text.strip().splitlines()
    assert len(lines) == 1


@pytest.mark.parametrize("bad", [{"closer": 2}, {"closer": "0"}, {}, {"closer": 1, "extra": True}, [1], None])
def test_invalid_answer_is_422_and_stores_nothing(service, bad):
    pid = make_project(service, n_tasks=1, redundancy=1)
    a = lease(service, pid, "w").json()
    r = service.anon.post(f"/api/v1/assignments/{a['assignment_id']}/answer",
                          json={"submit_token": a["submit_token"], "answer": bad})
    assert r.status_code == 422
    assert r.json()["detail"]
    with service.app.state.sessionmaker() as session:
        assert session.scalar(select(func.count()).select_from(Answer)) == 0
        assert session.get(Assignment, a["assignment_id"]).status == "leased"
    assert answer(service, a).status_code == 200  # the lease is still usable


def test_submit_token_of_another_assignment_is_403(service):
    pid = make_project(service, n_tasks=2, redundancy=1)
    a = lease(service, pid, "a").json()
    b = lease(service, pid, "b").json()
    assert answer(service, a, token=b["submit_token"]).status_code == 403
    r = service.anon.post(f"/api/v1/assignments/{a['assignment_id']}/return", json={"submit_token": "nope"})
    assert r.status_code == 403


def test_return_frees_the_slot_for_another_worker(service):
    pid = make_project(service, n_tasks=1, redundancy=1)
    a = lease(service, pid, "a").json()
    assert lease(service, pid, "b").status_code == 204
    r = service.anon.post(f"/api/v1/assignments/{a['assignment_id']}/return", json={"submit_token": a["submit_token"]})
    assert r.status_code == 200
    assert lease(service, pid, "b").status_code == 201
    assert lease(service, pid, "a").status_code == 204  # a returned task is not offered again
    assert answer(service, a).status_code == 409


def test_blocked_worker_gets_403_and_unblock_restores(service):
    pid = make_project(service, n_tasks=2, redundancy=1)
    held = lease(service, pid, "bad").json()
    workers = service.admin.get(f"/api/v1/projects/{pid}/workers").json()
    assert workers == []  # no answers yet
    with service.app.state.sessionmaker() as session:
        wid = session.get(Assignment, held["assignment_id"]).worker_id
    assert service.admin.post(f"/api/v1/workers/{wid}/block", json={"reason": "spam"}).json()["blocked"] is True
    assert lease(service, pid, "bad").status_code == 403
    assert answer(service, held).status_code == 403
    service.admin.post(f"/api/v1/workers/{wid}/unblock")
    assert answer(service, held).status_code == 200


def test_rejected_answer_reopens_the_task(service):
    pid = make_project(service, n_tasks=1, redundancy=1)
    a = lease(service, pid, "a").json()
    answer(service, a)
    assert service.admin.get(f"/api/v1/projects/{pid}/progress").json()["tasks_complete"] == 1
    assert service.admin.post(f"/api/v1/assignments/{a['assignment_id']}/reject").json()["status"] == "rejected"
    progress = service.admin.get(f"/api/v1/projects/{pid}/progress").json()
    assert progress["tasks_complete"] == 0 and progress["answers_submitted"] == 0
    b = lease(service, pid, "b")
    assert b.status_code == 201
    # The freed slot is b's now: approving a's answer again would count two votes on a task needing one.
    refused = service.admin.post(f"/api/v1/assignments/{a['assignment_id']}/approve")
    assert refused.status_code == 409 and "slot" in refused.json()["detail"]
    answer(service, b.json())
    progress = service.admin.get(f"/api/v1/projects/{pid}/progress").json()
    assert progress["tasks_complete"] == 1 and progress["answers_submitted"] == 1
    assert service.admin.post(f"/api/v1/assignments/{a['assignment_id']}/approve").status_code == 409


def test_rejected_answer_counts_again_when_its_slot_is_free(service):
    pid = make_project(service, n_tasks=1, redundancy=1)
    a = lease(service, pid, "a").json()
    answer(service, a)
    service.admin.post(f"/api/v1/assignments/{a['assignment_id']}/reject")
    assert service.admin.post(f"/api/v1/assignments/{a['assignment_id']}/approve").json()["status"] == "approved"
    progress = service.admin.get(f"/api/v1/projects/{pid}/progress").json()
    assert progress["tasks_complete"] == 1 and progress["answers_submitted"] == 1


def test_unknown_ids_are_404(service):
    assert service.admin.get("/api/v1/projects/999").status_code == 404
    assert service.admin.get("/api/v1/projects/999/progress").status_code == 404
    assert lease(service, 999, "w").status_code == 404
    r = service.anon.post("/api/v1/assignments/deadbeef/answer", json={"submit_token": "x", "answer": {"closer": 0}},
                          headers={"Authorization": "Bearer csw_any"})
    assert r.status_code == 404
    assert service.admin.post("/api/v1/workers/999/block").status_code == 404
    assert service.admin.post("/api/v1/assignments/nope/approve").status_code == 404


def test_online_consolidation_reports_each_tasks_own_vote_count(service):
    """The last task is answered first (3 votes), then the first (2): first-seen and sorted task orders differ."""
    pid = make_project(service, n_tasks=3, redundancy=3)
    counts = {}

    def answer_next(worker: str) -> None:
        got = lease(service, pid, worker).json()
        assert answer(service, got, closer=1).status_code == 200
        counts[got["task"]["id"]] = counts.get(got["task"]["id"], 0) + 1

    for _ in range(2):  # worker a hands back the first two tasks, so its answer goes to the third
        got = lease(service, pid, "a").json()
        r = service.anon.post(f"/api/v1/assignments/{got['assignment_id']}/return",
                              json={"submit_token": got["submit_token"]})
        assert r.status_code == 200, r.text
    for worker in "abcde":
        answer_next(worker)
    assert sorted(counts.values()) == [2, 3] and max(counts, key=counts.get) > min(counts, key=counts.get)
    run = service.admin.post(f"/api/v1/projects/{pid}/consolidations", json={"method": "online"}).json()
    results = service.admin.get(f"/api/v1/projects/{pid}/consolidations/{run['id']}").json()["results"]
    assert {int(t): rec["n_votes"] for t, rec in results.items()} == counts
