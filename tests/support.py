"""Helpers shared by test modules (importable because tests/ is on the pytest pythonpath)."""
from __future__ import annotations

from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"


# A valid pairwise_depth payload for service tests.
def depth_payload(i: int = 0) -> dict:
    return {
        "image": {"url": f"/media/im{i:04d}.png", "width": 100, "height": 200},
        "keypoints": [[10.0, 20.0], [30.0, 40.0], [50.0, 60.0]],
        "keypoint_names": ["nose", "left_wrist", "right_wrist"],
        "pair": [1, 2],
    }


def record_bincount_tables(monkeypatch) -> list[int]:
    """Make `np.bincount` note the length of every table it returns: the slots a chunked count fills."""
    import numpy as np

    lengths: list[int] = []
    real = np.bincount

    def recording(*args, **kwargs):
        out = real(*args, **kwargs)
        lengths.append(len(out))
        return out

    monkeypatch.setattr(np, "bincount", recording)
    return lengths


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# Worker-route helpers for a `pairwise_depth` project, over the service fixture's clients.
def make_project(svc, n_tasks=5, redundancy=3, **extra) -> int:
    r = svc.admin.post("/api/v1/projects", json={"name": "depth", "kind": "pairwise_depth",
                                                 "redundancy": redundancy, **extra})
    assert r.status_code == 201, r.text
    pid = r.json()["id"]
    r = svc.admin.post(f"/api/v1/projects/{pid}/tasks",
                       json={"tasks": [{"external_id": f"t{i}", "payload": depth_payload(i)} for i in range(n_tasks)]})
    assert r.status_code == 201, r.text
    return pid


def lease(svc, pid, worker):
    return svc.anon.post(f"/api/v1/projects/{pid}/assignments", json={"worker_id": worker})


def answer(svc, lease_body, closer=1, csid=None, token=None):
    body = {"submit_token": token or lease_body["submit_token"], "answer": {"closer": closer}}
    if csid:
        body["client_submission_id"] = csid
    return svc.anon.post(f"/api/v1/assignments/{lease_body['assignment_id']}/answer", json=body)


def insert_project_and_workers(conn, *, kind: str, redundancy: int, n_workers: int, created_at,
                               name: str = "p") -> None:
    """Project 1 (active, fixed redundancy) and workers 1..n_workers ("local", "w0"...), inserted in bulk
    with Core: the start of a database seeded for a test without going through the service."""
    from sqlalchemy import insert

    from app.models import Project, Worker

    conn.execute(insert(Project).values(id=1, name=name, kind=kind, redundancy=redundancy, lease_seconds=900,
                                        adaptive=None, instructions="", config={}, status="active",
                                        created_at=created_at))
    conn.execute(insert(Worker), [dict(id=w + 1, source="local", external_id=f"w{w}", blocked=False, flagged=False,
                                       skill={}, created_at=created_at) for w in range(n_workers)])


def insert_depth_tasks(conn, *, n_tasks: int, per_image: int, n_joints: int, answers: int, created_at) -> None:
    """Tasks 1..n_tasks of project 1: complete `pairwise_depth` pairs, `per_image` pairs to an image."""
    import itertools

    from sqlalchemy import insert

    from app.models import Task

    pairs = list(itertools.combinations(range(n_joints), 2))
    conn.execute(insert(Task), [dict(
        id=t + 1, project_id=1, external_id=f"im{t // per_image:03d}_{t}", status="complete",
        required_answers=answers, answers_count=answers, is_gold=False, created_at=created_at,
        payload={"image": {"url": f"images/im{t // per_image:03d}.jpg", "width": 300, "height": 300},
                 "keypoints": [[float(3 * k + t % 7), float(5 * k)] for k in range(n_joints)],
                 "keypoint_names": [f"j{k}" for k in range(n_joints)], "pair": list(pairs[(t * 5) % len(pairs)]),
                 "visibility": [2] * n_joints}) for t in range(n_tasks)])


def insert_votes(conn, votes, answer_of, created_at, *, spaced: bool = True) -> None:
    """A submitted assignment and its answer for each `(vote number, task id, worker id)` of project 1;
    `spaced`: vote v leased v seconds after `created_at` and submitted 3 s later (else all at it)."""
    from datetime import timedelta

    from sqlalchemy import insert

    from app.models import Answer, Assignment

    def at(v: int, extra: int = 0):
        return created_at + timedelta(seconds=v + extra) if spaced else created_at

    votes = list(votes)
    conn.execute(insert(Assignment), [dict(
        id=f"{v:032x}", project_id=1, task_id=t, worker_id=w, status="submitted", submit_token_hash=f"{v:064x}",
        leased_at=at(v), expires_at=created_at + timedelta(hours=1) if spaced else created_at,
        submitted_at=at(v, 3)) for v, t, w in votes])
    conn.execute(insert(Answer), [dict(
        assignment_id=f"{v:032x}", project_id=1, task_id=t, worker_id=w, answer=answer_of(v, t, w),
        client_submission_id=None, started_at=at(v), submitted_at=at(v, 3), active_ms=2500 if spaced else None,
        flagged_fast=False) for v, t, w in votes])


def insert_blank_tasks(conn, n_tasks: int, created_at) -> None:
    """Tasks 1..n_tasks of project 1, open, empty payloads (for tests that read votes only)."""
    from sqlalchemy import insert

    from app.models import Task

    conn.execute(insert(Task), [dict(id=t + 1, project_id=1, external_id=f"t{t}", status="open", required_answers=5,
                                     answers_count=0, is_gold=False, created_at=created_at, payload={})
                                for t in range(n_tasks)])


def assignments_indexes_down_and_up(url: str, down_to: str) -> tuple[dict, dict, dict]:
    """Migrate an empty database to head, down to `down_to` and up again: the `assignments` indexes
    ({name: columns}) at each step. Also checks that at head the migrated table matches the models."""
    import sqlalchemy as sa
    from alembic import command
    from alembic.autogenerate import compare_metadata
    from alembic.migration import MigrationContext

    from app.db import make_engine
    from app.migrate import alembic_config
    from app.models import Base

    cfg = alembic_config(url)
    command.upgrade(cfg, "head")
    engine = make_engine(url)

    def indexes() -> dict[str, list[str]]:
        return {ix["name"]: ix["column_names"] for ix in sa.inspect(engine).get_indexes("assignments")}

    try:
        head = indexes()
        with engine.connect() as conn:
            diffs = compare_metadata(MigrationContext.configure(conn), Base.metadata)
        assert [d for d in diffs if "assignments" in repr(d)] == []
        command.downgrade(cfg, down_to)
        down = indexes()
        command.upgrade(cfg, "head")
        return head, down, indexes()
    finally:
        engine.dispose()
