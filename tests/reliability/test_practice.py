"""The practice round and its qualification, on SQLite and PostgreSQL: the server keeps each worker's first
answer to each practice item and scores them itself, shows an item's answer only once it is answered, and
the lease refuses real tasks to a worker below `qualification_min_correct`. Each attack a script could try
(re-sending answers, skipping the round, reading the answers first) is a test that it fails."""
from __future__ import annotations

import json

import pytest
from reliability.kinds import VALID
from sqlalchemy import func, select

from app.models import PracticeAnswer, Worker

ANGLES = (0.0, 90.0, 180.0)
RIGHT = [{"angle_deg": a + 3.0} for a in ANGLES]  # within the orientation kind's agreement of each expected angle
WRONG = [{"angle_deg": a + 135.0} for a in ANGLES]


def _project(svc, min_correct: int | None, n_tasks: int = 2) -> int:
    image = {"url": "/media/a.png", "width": 640, "height": 480}
    practice = [{"payload": {"image": image, "bbox": [10, 10, 100, 20 + i]}, "answer": {"angle_deg": a},
                 "explanation": f"the person faces {a} degrees"} for i, a in enumerate(ANGLES)]
    config = {"practice": practice, **({"qualification_min_correct": min_correct} if min_correct else {})}
    r = svc.admin.post("/api/v1/projects", json={"name": "practice", "kind": "orientation", "config": config,
                                                 "redundancy": 1})
    assert r.status_code == 201, r.text
    pid = r.json()["id"]
    r = svc.admin.post(f"/api/v1/projects/{pid}/tasks",
                       json={"tasks": [{"payload": VALID["orientation"][0]} for _ in range(n_tasks)]})
    assert r.status_code == 201, r.text
    return pid


def _bearer(svc, pid: int, worker: str) -> dict[str, str]:
    """An API client's worker session: its bearer header."""
    r = svc.anon.post(f"/api/v1/projects/{pid}/sessions", json={"worker_id": worker})
    assert r.status_code == 201, r.text
    return {"Authorization": f"Bearer {r.json()['worker_token']}"}


def _practise(svc, pid: int, item: int, answer: dict, headers: dict | None = None):
    return svc.anon.post(f"/annotate/{pid}/practice", json={"item": item, "answer": answer}, headers=headers or {})


def _lease(svc, pid: int, headers: dict | None = None):
    return svc.anon.post(f"/api/v1/projects/{pid}/assignments", json={}, headers=headers or {})


def _worker(svc, external_id: str) -> Worker:
    with svc.app.state.sessionmaker() as session:
        return session.scalars(select(Worker).where(Worker.external_id == external_id)).one()


def _leases_active(svc, pid: int) -> int:
    return svc.admin.get(f"/api/v1/projects/{pid}/progress").json()["leases_active"]


def test_feedback_comes_after_each_answer_and_never_before(service):
    pid = _project(service, min_correct=2)
    page = service.anon.get(f"/annotate/{pid}", params={"worker_id": "trainee"})
    data = json.loads(page.text.split('id="crowdset-data">', 1)[1].split("</script>", 1)[0])
    assert len(data["practice"]["payloads"]) == 3 and data["practice"]["min_correct"] == 2
    assert "angle_deg" not in page.text and "faces 90" not in page.text  # no answer before it is given
    assert _practise(service, pid, 0, RIGHT[0]).status_code == 401  # no session yet
    assert service.anon.post(f"/annotate/{pid}/session", json={"worker_id": "trainee"}).status_code == 201
    state = service.anon.get(f"/annotate/{pid}/practice", headers={"Content-Type": "application/json"}).json()
    assert state == {"n_items": 3, "answered_total": 0, "correct_total": 0, "needed": 2, "complete": False,
                     "qualified": False, "answered": []}

    first = _practise(service, pid, 0, RIGHT[0])  # the page's cookie is the credential
    assert first.status_code == 200, first.text
    assert first.json() == {"item": 0, "answer": RIGHT[0], "correct": True, "expected": {"angle_deg": 0.0},
                            "explanation": "the person faces 0.0 degrees", "first": True, "n_items": 3,
                            "answered_total": 1, "correct_total": 1, "needed": 2, "complete": False,
                            "qualified": False}
    wrong = _practise(service, pid, 1, WRONG[1]).json()
    assert (wrong["correct"], wrong["expected"], wrong["complete"]) == (False, {"angle_deg": 90.0}, False)
    last = _practise(service, pid, 2, RIGHT[2]).json()
    assert (last["correct_total"], last["needed"], last["complete"], last["qualified"]) == (2, 2, True, True)
    state = service.anon.get(f"/annotate/{pid}/practice", headers={"Content-Type": "application/json"}).json()
    assert [(a["item"], a["correct"], a["expected"]) for a in state["answered"]] == [
        (0, True, {"angle_deg": 0.0}), (1, False, {"angle_deg": 90.0}), (2, True, {"angle_deg": 180.0})]
    assert _practise(service, pid, 3, RIGHT[0]).status_code == 404
    assert _worker(service, "trainee").flagged is False
    lease = _lease(service, pid)  # the page's own lease, with its cookie: qualified
    assert lease.status_code == 201, lease.text


def test_a_worker_who_skips_the_practice_round_leases_nothing(service):
    pid = _project(service, min_correct=2)
    # An API client's first contact (a lease naming a worker id) and a session's lease: both refused.
    direct = service.anon.post(f"/api/v1/projects/{pid}/assignments", json={"worker_id": "skipper"})
    assert direct.status_code == 403, direct.text
    assert "complete the practice round first" in direct.json()["detail"]
    assert "2 of its 3 practice items" in direct.json()["detail"]
    headers = _bearer(service, pid, "skipper2")
    assert _lease(service, pid, headers).status_code == 403
    # One right answer is not enough, and neither is the page's cookie instead of the token.
    assert _practise(service, pid, 0, RIGHT[0], headers).json()["correct"] is True
    refused = _lease(service, pid, headers)
    assert refused.status_code == 403 and "1 answered so far" in refused.json()["detail"]
    assert service.anon.post(f"/annotate/{pid}/session", json={"worker_id": "page-skipper"}).status_code == 201
    assert _lease(service, pid).status_code == 403
    assert _leases_active(service, pid) == 0
    # A project without a threshold leases at once: its practice round is a courtesy, not a gate.
    free = _project(service, min_correct=None)
    assert _lease(service, free, _bearer(service, free, "anyone")).status_code == 201


def test_resending_answers_changes_nothing_the_first_answer_counts(service):
    pid = _project(service, min_correct=3)
    headers = _bearer(service, pid, "resender")
    for item in range(3):
        reply = _practise(service, pid, item, WRONG[item], headers).json()
        assert reply["first"] is True and reply["correct"] is False
    # Having read every expected answer, the script sends the right ones: its score stays 0 of 3.
    for item in range(3):
        again = _practise(service, pid, item, RIGHT[item], headers)
        assert again.status_code == 200, again.text
        body = again.json()
        assert (body["first"], body["correct"], body["answer"]) == (False, False, WRONG[item])
        assert (body["correct_total"], body["qualified"]) == (0, False)
    # The old request shape (the page re-sending every answer so far) is refused, not scored.
    old = service.anon.post(f"/annotate/{pid}/practice", json={"answers": RIGHT}, headers=headers)
    assert old.status_code == 422
    refused = _lease(service, pid, headers)
    assert refused.status_code == 403 and "0 of its 3 practice items were answered right" in refused.json()["detail"]
    worker = _worker(service, "resender")
    assert worker.flagged and "practice round: 0 of 3 right (needed 3)" in worker.flag_reason
    with service.app.state.sessionmaker() as session:
        assert session.scalar(select(func.count()).select_from(PracticeAnswer)) == 3


def test_the_expected_answers_cannot_be_read_before_answering(service):
    pid = _project(service, min_correct=2)
    headers = _bearer(service, pid, "peeker")
    # An answer that does not fit the item is refused before anything is stored or shown.
    bad = _practise(service, pid, 0, {"angle": 1}, headers)
    assert bad.status_code == 422 and "expected" not in bad.text and "faces" not in bad.text
    out_of_range = _practise(service, pid, 5, RIGHT[0], headers)
    assert out_of_range.status_code == 404 and "faces" not in out_of_range.text
    state = service.anon.get(f"/annotate/{pid}/practice", headers=headers).json()
    assert state["answered"] == [] and "faces" not in json.dumps(state)
    # Answering one item shows that item's answer only.
    _practise(service, pid, 1, RIGHT[1], headers)
    state = service.anon.get(f"/annotate/{pid}/practice", headers=headers).json()
    assert [a["item"] for a in state["answered"]] == [1]
    assert "faces 0.0" not in json.dumps(state) and "faces 180.0" not in json.dumps(state)
    # Another worker's answers are theirs: a new worker starts with none answered.
    other = _bearer(service, pid, "other")
    assert service.anon.get(f"/annotate/{pid}/practice", headers=other).json()["answered"] == []
    # No credential, or another project's: nothing.
    assert service.anon.get(f"/annotate/{pid}/practice").status_code == 401
    elsewhere = _project(service, min_correct=1)
    assert service.anon.get(f"/annotate/{elsewhere}/practice", headers=headers).status_code == 401


def test_an_edited_item_is_asked_again_and_a_passed_worker_keeps_leasing(service):
    pid = _project(service, min_correct=2)
    headers = _bearer(service, pid, "learner")
    for item in range(2):
        assert _practise(service, pid, item, RIGHT[item], headers).json()["correct"] is True
    assert _lease(service, pid, headers).status_code == 201
    assert _lease(service, pid, headers).status_code == 201  # resumes the lease it holds
    config = service.admin.get(f"/api/v1/projects/{pid}").json()["config"]
    config["practice"][1]["answer"] = {"angle_deg": 270.0}
    assert service.admin.patch(f"/api/v1/projects/{pid}", json={"config": config}).status_code == 200
    # Item 1 is a new item now: its old answer no longer counts, and the worker answers it again.
    state = service.anon.get(f"/annotate/{pid}/practice", headers=headers).json()
    assert [a["item"] for a in state["answered"]] == [0] and state["correct_total"] == 1
    assert _lease(service, pid, headers).status_code == 403
    assert _practise(service, pid, 1, {"angle_deg": 268.0}, headers).json()["first"] is True
    assert _lease(service, pid, headers).status_code == 201


@pytest.mark.parametrize("min_correct", [1])
def test_a_blocked_or_paused_refusal_comes_before_the_practice_check(service, min_correct):
    pid = _project(service, min_correct=min_correct)
    headers = _bearer(service, pid, "paused-out")
    assert service.admin.patch(f"/api/v1/projects/{pid}", json={"status": "paused"}).status_code == 200
    assert _lease(service, pid, headers).status_code == 204  # nothing to lease, whatever the practice says


def test_two_answers_in_flight_to_one_item_keep_the_first(service):
    """A script sending two answers to one item at once: the one that commits first counts, the other gets
    its verdict (`first: false`). On PostgreSQL the second insert waits on the unique key, then finds the
    first; on SQLite the second transaction waits to begin."""
    import threading
    from datetime import datetime, timezone

    from app.models import WorkerSession
    from app.services import practice as practice_svc
    from app.worker_core import practice as rules

    pid = _project(service, min_correct=1)
    _bearer(service, pid, "racer")
    maker = service.app.state.sessionmaker
    now = datetime.now(timezone.utc)
    with maker() as first:
        held = first.scalars(select(WorkerSession).where(WorkerSession.project_id == pid)).one()
        config = service.admin.get(f"/api/v1/projects/{pid}").json()["config"]
        first.add(PracticeAnswer(project_id=pid, worker_id=held.worker_id, session_id=held.id,
                                 item_key=rules.item_key(config["practice"][0]), item_index=0, answer=WRONG[0],
                                 correct=False, created_at=now))
        first.flush()  # written, not committed: the second request comes in now
        replies: list[dict] = []

        def second() -> None:
            with maker() as other:
                mine = other.get(WorkerSession, held.id)
                replies.append(practice_svc.answer(other, pid, mine, 0, RIGHT[0], now))

        thread = threading.Thread(target=second)
        thread.start()
        thread.join(0.5)
        first.commit()
        thread.join(30)
    assert len(replies) == 1, "the second answer did not finish"
    assert (replies[0]["first"], replies[0]["answer"], replies[0]["correct"]) == (False, WRONG[0], False)
    with maker() as session:
        assert session.scalar(select(func.count()).select_from(PracticeAnswer)) == 1
