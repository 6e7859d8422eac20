"""Identities of one person linked by an admin (issue 26, item 3): a block, `max_tasks_per_worker` and one
vote per task follow the person across every identity and session linked to it, through the HTTP API, on
SQLite and PostgreSQL."""
from __future__ import annotations

from fastapi.testclient import TestClient
from sqlalchemy import select
from support import make_project, settle_jobs

from app.models import Assignment, Worker


def _client(svc, ip: str) -> TestClient:
    return TestClient(svc.app, client=(ip, 40000), raise_server_exceptions=False)


def _bearer(token: str) -> dict:
    return {"Authorization": f"Bearer {token}"}


class Identity:
    """A worker id with its session of one project, on its own address."""

    def __init__(self, svc, pid: int, claim: dict, ip: str):
        self.svc, self.pid, self.ip = svc, pid, ip
        with _client(svc, ip) as c:
            r = c.post(f"/api/v1/projects/{pid}/sessions", json=claim)
        assert r.status_code == 201, r.text
        self.token = r.json()["worker_token"]
        external = claim.get("worker_id") or claim.get("PROLIFIC_PID")
        with svc.app.state.sessionmaker() as session:
            self.id = session.scalar(select(Worker.id).where(Worker.external_id == external))

    def lease(self):
        with _client(self.svc, self.ip) as c:
            return c.post(f"/api/v1/projects/{self.pid}/assignments", json={}, headers=_bearer(self.token))

    def answer(self, lease: dict, closer: int = 1):
        with _client(self.svc, self.ip) as c:
            return c.post(f"/api/v1/assignments/{lease['assignment_id']}/answer", headers=_bearer(self.token),
                          json={"submit_token": lease["submit_token"], "answer": {"closer": closer}})


def _link(svc, worker: int, *others: int):
    return svc.admin.post(f"/api/v1/workers/{worker}/link", json={"worker_ids": list(others)})


def test_admins_link_and_unlink_identities_of_one_person(service):
    pid = make_project(service, n_tasks=2, identity="open")
    a, b, c = (Identity(service, pid, {"worker_id": name}, f"198.51.100.{i}") for i, name in
               enumerate(("alice", "alice-again", "carol"), start=1))
    assert service.anon.post(f"/api/v1/workers/{a.id}/link", json={"worker_ids": [b.id]}).status_code == 401
    assert _link(service, 999999, a.id).status_code == 404
    assert _link(service, a.id, 999999).status_code == 404
    refused = _link(service, a.id, a.id)
    assert refused.status_code == 422 and "at least one other worker" in refused.text
    r = _link(service, b.id, a.id)
    assert r.status_code == 200, r.text
    assert r.json()["person_id"] == min(a.id, b.id)
    assert {w["id"] for w in r.json()["workers"]} == {a.id, b.id}
    # Linking a third identity to either one joins the same person.
    r = _link(service, c.id, b.id)
    assert r.json()["person_id"] == min(a.id, b.id, c.id) and len(r.json()["workers"]) == 3
    person = service.admin.get(f"/api/v1/workers/{c.id}/person").json()
    assert {w["worker_id"] for w in person["workers"]} == {"alice", "alice-again", "carol"}
    # Unlinking the person's first identity names the person after the lowest identity left.
    left = service.admin.post(f"/api/v1/workers/{a.id}/unlink").json()
    assert left["person_id"] == min(b.id, c.id) and {w["id"] for w in left["workers"]} == {b.id, c.id}
    assert service.admin.get(f"/api/v1/workers/{a.id}/person").json() == {
        "person_id": None, "workers": [{"id": a.id, "worker_id": "alice", "source": "local", "blocked": False,
                                        "flagged": False, "person_id": None}]}
    last = service.admin.post(f"/api/v1/workers/{b.id}/unlink").json()
    assert last["person_id"] is None and [w["person_id"] for w in last["workers"]] == [None]  # carol alone again


def test_a_block_follows_the_person_across_platforms_and_sessions(service):
    """A Prolific participant who also holds an invitation-free id of another project: blocking one blocks
    the other, on leases, answers and new sessions, and unblocking one unblocks both."""
    open_pid = make_project(service, n_tasks=3, identity="open")
    study_pid = make_project(service, n_tasks=3, identity="prolific", config={"prolific_study_id": "ST1"})
    casual = Identity(service, open_pid, {"worker_id": "mallory"}, "198.51.100.20")
    participant = Identity(service, study_pid, {"PROLIFIC_PID": "P_MALLORY", "STUDY_ID": "ST1", "SESSION_ID": "S1"},
                           "198.51.100.21")
    held = participant.lease()
    assert held.status_code == 201
    assert _link(service, casual.id, participant.id).status_code == 200
    r = service.admin.post(f"/api/v1/workers/{casual.id}/block", json={"reason": "sock puppet"})
    assert r.status_code == 200 and r.json()["blocked"] is True
    assert participant.lease().status_code == 403
    assert participant.answer(held.json()).status_code == 403  # the lease taken before the block
    assert casual.lease().status_code == 403
    with _client(service, "198.51.100.22") as c:  # a new session under the linked identity, elsewhere
        again = c.post(f"/api/v1/projects/{open_pid}/sessions", json={"worker_id": "mallory"})
    assert again.status_code == 403 and "blocked" in again.text
    with service.app.state.sessionmaker() as session:
        reasons = dict(session.execute(select(Worker.id, Worker.blocked_reason)).all())
    assert reasons[casual.id] == "sock puppet" and f"linked to blocked worker {casual.id}" in reasons[participant.id]
    assert service.admin.post(f"/api/v1/workers/{participant.id}/unblock").json()["blocked"] is False
    assert casual.lease().status_code == 201 and participant.lease().status_code == 201


def test_linking_to_a_blocked_identity_blocks_the_new_one(service):
    pid = make_project(service, n_tasks=3, identity="open")
    old = Identity(service, pid, {"worker_id": "banned"}, "198.51.100.30")
    new = Identity(service, pid, {"worker_id": "banned-again"}, "198.51.100.31")
    assert service.admin.post(f"/api/v1/workers/{old.id}/block").status_code == 200
    assert new.lease().status_code == 201  # not linked yet: another person as far as the service knows
    r = _link(service, new.id, old.id)
    assert r.status_code == 200 and all(w["blocked"] for w in r.json()["workers"])
    assert new.lease().status_code == 403


def test_one_person_gets_one_slot_of_a_task_through_linked_identities(service):
    """Two linked identities in one project: the second never gets a task the first holds or answered."""
    pid = make_project(service, n_tasks=2, redundancy=3, identity="open")
    first = Identity(service, pid, {"worker_id": "twin1"}, "198.51.100.40")
    second = Identity(service, pid, {"worker_id": "twin2"}, "198.51.100.41")
    other = Identity(service, pid, {"worker_id": "someone"}, "198.51.100.42")
    assert _link(service, first.id, second.id).status_code == 200
    held = first.lease().json()  # held, not answered: its task is the person's already
    got = second.lease()
    assert got.status_code == 201 and got.json()["task"]["id"] != held["task"]["id"]
    assert first.answer(held).status_code == 200 and second.answer(got.json()).status_code == 200
    # Both tasks are the person's now: nothing is left for either identity, while a third worker gets one.
    assert first.lease().status_code == 204 and second.lease().status_code == 204
    assert other.lease().status_code == 201
    with service.app.state.sessionmaker() as session:
        tasks = session.execute(select(Assignment.task_id, Assignment.worker_id)
                                .where(Assignment.worker_id.in_([first.id, second.id]))).all()
    assert len({task for task, _ in tasks}) == len(tasks) == 2
    # Unlinked, they are two people as far as leasing goes.
    assert service.admin.post(f"/api/v1/workers/{second.id}/unlink").status_code == 200
    assert second.lease().status_code == 201


def test_max_tasks_per_worker_caps_the_person(service):
    pid = make_project(service, n_tasks=6, redundancy=3, identity="open", config={"max_tasks_per_worker": 3})
    first = Identity(service, pid, {"worker_id": "capped1"}, "198.51.100.50")
    second = Identity(service, pid, {"worker_id": "capped2"}, "198.51.100.51")
    assert _link(service, first.id, second.id).status_code == 200
    for who in (first, second, first):
        lease = who.lease()
        assert lease.status_code == 201
        assert who.answer(lease.json()).status_code == 200
    assert second.lease().status_code == 204 and first.lease().status_code == 204
    loner = Identity(service, pid, {"worker_id": "unlinked"}, "198.51.100.52")
    for _ in range(3):
        lease = loner.lease()
        assert lease.status_code == 201 and loner.answer(lease.json()).status_code == 200
    assert loner.lease().status_code == 204  # the cap itself is unchanged for an identity alone


def test_a_failed_gold_check_blocks_the_whole_person(service):
    from support import depth_payload

    pid = service.admin.post("/api/v1/projects", json={
        "name": "g", "kind": "pairwise_depth", "redundancy": 2, "identity": "open",
        "config": {"gold_rate": 1.0, "gold_min_accuracy": 0.7, "gold_min_answers": 3}}).json()["id"]
    service.admin.post(f"/api/v1/projects/{pid}/tasks", json={"tasks": [
        {"payload": depth_payload(i), "gold": {"closer": 1}} for i in range(4)]})
    liar = Identity(service, pid, {"worker_id": "liar"}, "198.51.100.70")
    alias = Identity(service, pid, {"worker_id": "liar-alias"}, "198.51.100.71")
    assert _link(service, liar.id, alias.id).status_code == 200
    for _ in range(3):
        lease = liar.lease()
        assert lease.status_code == 201 and liar.answer(lease.json(), closer=0).status_code == 200
    settle_jobs(service.app)  # the gold check is a job after the answer (docs/jobs.md)
    assert liar.lease().status_code == 403
    assert alias.lease().status_code == 403  # the alias never answered a gold task


def test_predictors_are_not_people(service):
    from app.clock import utcnow

    pid = make_project(service, n_tasks=1, identity="open")
    person = Identity(service, pid, {"worker_id": "human"}, "198.51.100.60")
    with service.app.state.sessionmaker() as session:
        machine = Worker(source="machine", external_id="resnet", blocked=False, flagged=False, skill={},
                         created_at=utcnow())
        session.add(machine)
        session.commit()
        machine_id = machine.id
    r = _link(service, person.id, machine_id)
    assert r.status_code == 422 and "predictors" in r.text


def test_the_migration_adds_the_indexed_person_column_and_back(empty_database_url):
    import sqlalchemy as sa
    from alembic import command
    from alembic.autogenerate import compare_metadata
    from alembic.migration import MigrationContext

    from app.db import make_engine
    from app.migrate import alembic_config
    from app.models import Base

    cfg = alembic_config(empty_database_url)
    command.upgrade(cfg, "head")
    engine = make_engine(empty_database_url)

    def person_indexes() -> list:
        return [ix["column_names"] for ix in sa.inspect(engine).get_indexes("workers") if "person_id" in
                ix["column_names"]]

    try:
        with engine.connect() as conn:
            diffs = compare_metadata(MigrationContext.configure(conn), Base.metadata)
        assert [d for d in diffs if "person_id" in repr(d)] == []
        assert person_indexes() == [["person_id"]]
        command.downgrade(cfg, "0010_i34_machine_worker")
        assert "person_id" not in {c["name"] for c in sa.inspect(engine).get_columns("workers")}
        command.upgrade(cfg, "head")
        assert person_indexes() == [["person_id"]]
    finally:
        engine.dispose()
