"""Machine votes (a predictor's answers as a worker of source "machine") and the risk_first lease order."""
from __future__ import annotations

import json

import numpy as np
import pytest
from sqlalchemy import select
from support import answer, lease, make_project

from app.models import Project, Task


def _jsonl(rows) -> str:
    return "\n".join(json.dumps(r) for r in rows)


def _upload(svc, pid, rows, predictor="depth-v1", fmt="jsonl"):
    data = rows if isinstance(rows, str) else _jsonl(rows)
    return svc.admin.post(f"/api/v1/projects/{pid}/predictions", json={"predictor": predictor, "format": fmt,
                                                                       "data": data})


def _stream(response) -> list[dict]:
    return [json.loads(line) for line in response.text.splitlines() if line.strip()]


def test_uploaded_predictions_are_listed_and_marked_as_machine_votes(service):
    pid = make_project(service, n_tasks=4, redundancy=1)
    r = _upload(service, pid, [{"task": "t0", "answer": {"closer": 1}, "score": 0.9},
                               {"task": "t1", "answer": {"closer": 0}}])
    assert r.status_code == 201, r.text
    assert r.json()["stored"] == 2 and r.json()["worker"] == "machine:depth-v1"
    listed = _stream(service.admin.get(f"/api/v1/projects/{pid}/predictions"))
    assert {(v["task_external_id"], v["answer"]["closer"], v["score"]) for v in listed} == {("t0", 1, 0.9),
                                                                                            ("t1", 0, None)}
    assert all(v["machine"] is True and v["worker_source"] == "machine" for v in listed)
    # Uploaded again (CSV this time): replaced, not added.
    r = _upload(service, pid, 'task,answer,score\nt0,"{""closer"": 0}",0.6\n', fmt="csv")
    assert r.status_code == 201, r.text
    listed = _stream(service.admin.get(f"/api/v1/projects/{pid}/predictions"))
    assert len(listed) == 2 and {v["task_external_id"]: v["answer"]["closer"] for v in listed}["t0"] == 0

    got = lease(service, pid, "alice").json()
    assert answer(service, got, closer=1).status_code == 200
    people = _stream(service.admin.get(f"/api/v1/projects/{pid}/answers"))
    assert len(people) == 1 and not any(row.get("machine") for row in people)  # excluded by default
    both = _stream(service.admin.get(f"/api/v1/projects/{pid}/answers", params={"include_machine": "true"}))
    assert len(both) == 3 and sum(bool(row.get("machine")) for row in both) == 2
    r = service.admin.get(f"/api/v1/projects/{pid}/answers", params={"include_machine": "true", "format": "csv"})
    assert r.status_code == 422 and "JSONL" in r.text


@pytest.mark.parametrize("rows, message", [
    ([{"task": "nope", "answer": {"closer": 1}}], "no task 'nope'"),
    ([{"task": "t0", "answer": {"closer": 2}}], "does not fit"),
    ([{"task": "t0", "answer": {"closer": 1}, "score": 1.5}], "between 0 and 1"),
    ([{"task": "t0", "answer": {"closer": 1}, "confidence": 1}], "unknown fields"),
    ("{not json", "not JSON"),
    ("", "no predictions"),
])
def test_a_bad_upload_is_refused_whole_with_a_message(sqlite_service, rows, message):
    pid = make_project(sqlite_service, n_tasks=2)
    good = [{"task": "t1", "answer": {"closer": 1}}]
    data = rows if isinstance(rows, str) else _jsonl(good + rows)
    r = _upload(sqlite_service, pid, data)
    assert r.status_code == 422 and message in r.text, r.text
    assert _stream(sqlite_service.admin.get(f"/api/v1/projects/{pid}/predictions")) == []


def test_a_predictor_name_and_the_project_must_exist(sqlite_service):
    pid = make_project(sqlite_service, n_tasks=1)
    assert _upload(sqlite_service, pid, [{"task": "t0", "answer": {"closer": 1}}], predictor="../x").status_code == 422
    assert _upload(sqlite_service, 999, [{"task": "t0", "answer": {"closer": 1}}]).status_code == 404
    assert sqlite_service.anon.post(f"/api/v1/projects/{pid}/predictions",
                                    json={"predictor": "x", "data": ""}).status_code == 401


def test_machine_votes_take_no_slot_and_no_count(service):
    pid = make_project(service, n_tasks=3, redundancy=1)
    assert _upload(service, pid, [{"task": f"t{i}", "answer": {"closer": 1}, "score": 0.99}
                                  for i in range(3)]).status_code == 201
    for i in range(3):
        got = lease(service, pid, f"w{i}")
        assert got.status_code == 201
        assert answer(service, got.json()).status_code == 200
    with service.app.state.sessionmaker() as session:
        tasks = session.scalars(select(Task).where(Task.project_id == pid)).all()
        assert [(t.answers_count, t.status) for t in tasks] == [(1, "complete")] * 3


def _set_risks(svc, pid, risks: dict[str, float | None]) -> None:
    with svc.app.state.sessionmaker() as session:
        for task in session.scalars(select(Task).where(Task.project_id == pid)):
            task.risk = risks[task.external_id]
        session.commit()


def _leased_order(svc, pid, n) -> list[str]:
    order = []
    for i in range(n):
        got = lease(svc, pid, f"reader{i}")
        assert got.status_code == 201, got.text
        with svc.app.state.sessionmaker() as session:
            order.append(session.get(Task, got.json()["task"]["id"]).external_id)
    return order


def test_risk_first_leases_the_least_certain_task_first(service):
    pid = make_project(service, n_tasks=4, redundancy=1, config={"lease_order": "risk_first"})
    _set_risks(service, pid, {"t0": 0.1, "t1": 0.4, "t2": None, "t3": 0.3})
    assert _leased_order(service, pid, 4) == ["t2", "t1", "t3", "t0"]  # not scored counts as riskiest


def test_the_fairness_floor_serves_fresh_tasks_before_riskier_answered_ones(service):
    # redundancy 2: a task takes two leases before it is full; t0 has one answer already
    for floor, expected in ((1, ["t1", "t1", "t2"]), (0, ["t0", "t1", "t1"])):
        pid = make_project(service, n_tasks=3, redundancy=2, config={"lease_order": "risk_first", "lease_floor": floor})
        first = lease(service, pid, "early").json()
        assert answer(service, first).status_code == 200
        _set_risks(service, pid, {"t0": 0.45, "t1": 0.2, "t2": 0.1})  # t0 has the answer and the top risk
        assert _leased_order(service, pid, 3) == expected, floor


def test_the_old_order_stays_the_default(service):
    pid = make_project(service, n_tasks=3, redundancy=1)
    _set_risks(service, pid, {"t0": 0.0, "t1": 0.1, "t2": 0.4})
    assert _leased_order(service, pid, 3) == ["t0", "t1", "t2"]


@pytest.mark.parametrize("config, field", [({"lease_order": "fastest"}, "lease_order"),
                                           ({"lease_order": "risk_first", "lease_floor": -1}, "lease_floor"),
                                           ({"lease_floor": "2"}, "lease_floor")])
def test_a_bad_lease_setting_is_refused(sqlite_service, config, field):
    r = sqlite_service.admin.post("/api/v1/projects", json={"name": "p", "kind": "pairwise_depth", "config": config})
    assert r.status_code == 422 and field in r.text
    pid = make_project(sqlite_service, n_tasks=1)
    r = sqlite_service.admin.patch(f"/api/v1/projects/{pid}", json={"config": config})
    assert r.status_code == 422 and field in r.text


def test_the_machine_is_learned_from_the_people_and_lowers_the_risk_it_agrees_with(sqlite_service):
    """A predictor that agrees with the crowd earns a record; a coin-flipper's stays uninformative."""
    from app.services import adaptive

    svc = sqlite_service
    n = 40
    pid = make_project(svc, n_tasks=n, redundancy=3,
                       adaptive={"min_votes": 3, "max_votes": 3, "min_risk": 0.01})
    truth = {f"t{i}": i % 2 for i in range(n)}
    with svc.app.state.sessionmaker() as session:
        ids = {t.id: t.external_id for t in session.scalars(select(Task).where(Task.project_id == pid))}
    for w in ("a", "b", "c"):
        while True:
            got = lease(svc, pid, w)
            if got.status_code != 201:
                break
            task = ids[got.json()["task"]["id"]]
            # b errs on every fifth task: the people are not unanimous everywhere
            closer = truth[task] if not (w == "b" and int(task[1:]) % 5 == 0) else 1 - truth[task]
            assert answer(svc, got.json(), closer=closer).status_code == 200
    rng = np.random.default_rng(0)
    assert _upload(svc, pid, [{"task": t, "answer": {"closer": v}, "score": 0.95} for t, v in truth.items()],
                   predictor="good").status_code == 201
    assert _upload(svc, pid, [{"task": t, "answer": {"closer": int(rng.integers(2))}, "score": 0.95}
                              for t in truth], predictor="coin").status_code == 201
    with svc.app.state.sessionmaker() as session:
        project = session.get(Project, pid)
        adaptive.forget(pid)
        model, code_of = adaptive._model(session, project)
        good = model.worker_record(code_of[adaptive.machine_name("good", 0.95)])
        coin = model.worker_record(code_of[adaptive.machine_name("coin", 0.95)])
        assert good["accuracy"] > 0.85 and abs(coin["accuracy"] - 0.5) < 0.2
        # A new vote of b on a task: the good machine agreeing makes it surer than b alone.
        b = next(code for name, code in code_of.items() if name.endswith(":b"))
        _, alone = model.task_posterior([b], [1])
        _, with_good = model.task_posterior([b, code_of[adaptive.machine_name("good", 0.95)]], [1, 1])
        assert with_good < alone / 2
