"""Helpers shared by test modules (importable because tests/ is on the pytest pythonpath)."""
from __future__ import annotations

import contextlib
import io
import math
import re as _re
from dataclasses import dataclass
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
    insert_sessions(conn, project_id=1, workers=range(n_workers), created_at=created_at)


def worker_token(w, project_id: int = 1) -> str:
    """The worker token seeded for worker `w` ("w<w>", database id w + 1) of a project."""
    return f"csw_test-p{project_id}-w{w}"


def worker_credential(w, project_id: int = 1) -> str:
    """What the worker routes hand the scheduling core for `worker_token(w)`: its digest."""
    from app.security import hash_token

    return hash_token(worker_token(w, project_id))


def insert_sessions(conn, *, project_id: int, workers, created_at, first_session_id: int | None = None) -> None:
    """A worker session of `project_id` for each worker number in `workers` (session id = worker id by default)."""
    from sqlalchemy import insert

    from app.models import WorkerSession

    workers = list(workers)
    conn.execute(insert(WorkerSession), [dict(
        id=(first_session_id + i) if first_session_id is not None else w + 1, project_id=project_id, worker_id=w + 1,
        token_hash=worker_credential(w, project_id), client_ip="127.0.0.1", created_at=created_at)
        for i, w in enumerate(workers)])


def open_worker_session(session, project_id: int, worker_id: str, now) -> str:
    """A session for `worker_id` in a project, whatever its identity mode (test seeding, as an admin's
    import would): the digest `lease_in` / `lease_next` take."""
    import secrets

    from sqlalchemy import select

    from app.models import Worker, WorkerSession
    from app.security import hash_token

    worker = session.scalars(select(Worker).where(Worker.source == "local", Worker.external_id == worker_id)).first()
    if worker is None:
        worker = Worker(source="local", external_id=worker_id, created_at=now, skill={})
        session.add(worker)
        session.flush()
    digest = hash_token("csw_" + secrets.token_urlsafe(16))
    session.add(WorkerSession(project_id=project_id, worker_id=worker.id, token_hash=digest, created_at=now))
    session.commit()
    return digest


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


# ------------------------------------------------------------------ worker credentials in tests -------
_LEASE_PATH = _re.compile(r"/api/v1/projects/([0-9]+)/(assignments|sessions)$")
_ASSIGNMENT_PATH = _re.compile(r"/api/v1/assignments/([^/]+)/(answer|return)$")


class CredentialJar:
    """What a well-behaved worker client keeps, so that tests written before worker sessions still act as
    one: the worker token of each (project, worker id) it opened a session for, and which session leased
    each assignment; sent back as `Authorization: Bearer` on the worker routes. A request that sets its own
    Authorization header is left alone (the credential tests do, or use a plain client)."""

    def __init__(self):
        self.tokens: dict[tuple[str, str], str] = {}
        self.by_assignment: dict[str, str] = {}

    def token_for(self, project_id, worker_id: str) -> str | None:
        return self.tokens.get((str(project_id), worker_id))

    def before(self, method: str, url, kwargs: dict):
        if method.upper() != "POST":
            return None
        path = str(url).split("?")[0]
        headers = dict(kwargs.get("headers") or {})
        if any(k.lower() == "authorization" for k in headers):
            return None
        body = kwargs.get("json") if isinstance(kwargs.get("json"), dict) else {}
        token = None
        lease = _LEASE_PATH.search(path)
        if lease:
            token = self.tokens.get((lease.group(1), str(body.get("worker_id"))))
            context = ("lease", lease.group(1), str(body.get("worker_id")), lease.group(2))
        else:
            answer = _ASSIGNMENT_PATH.search(path)
            if not answer:
                return None
            token = self.by_assignment.get(answer.group(1))
            context = ("answer", None, None, None)
        if token and not (lease and lease.group(2) == "sessions"):
            headers["Authorization"] = f"Bearer {token}"
            kwargs["headers"] = headers
        return context + (token,)

    def after(self, context, response) -> None:
        if context is None:
            return
        kind, project_id, worker_id, route, token = context
        body = None
        if response.headers.get("content-type", "").startswith("application/json"):
            try:
                body = response.json()
            except ValueError:
                body = None
        new = response.headers.get("x-worker-token") or (body or {}).get("worker_token") if isinstance(body, dict) \
            else response.headers.get("x-worker-token")
        if kind == "lease" and new:
            self.tokens[(project_id, worker_id)] = token = new
        if not isinstance(body, dict) or not token:
            return
        if kind == "lease" and route == "assignments" and response.status_code == 201:
            self.by_assignment[body["assignment_id"]] = token
        nxt = body.get("next")
        if kind == "answer" and isinstance(nxt, dict):
            self.by_assignment[nxt["assignment_id"]] = token


def with_credentials(client_class):
    """`client_class` (an httpx Client) that keeps a `CredentialJar` as `.jar`."""

    class CredentialClient(client_class):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            self.jar = CredentialJar()

        def request(self, method, url, **kwargs):
            context = self.jar.before(method, url, kwargs)
            response = super().request(method, url, **kwargs)
            self.jar.after(context, response)
            return response

    CredentialClient.__name__ = f"Credential{client_class.__name__}"
    return CredentialClient


def assert_close_in_content(a, b, path="$", *, same_types=False):
    """Equal in content: the same keys and lists, numbers within 1e-9 (and, with `same_types`, scalars of
    the same type: an id written 3 must not come back 3.0)."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and sorted(a) == sorted(b), path
        for k in a:
            assert_close_in_content(a[k], b[k], f"{path}.{k}", same_types=same_types)
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            assert_close_in_content(x, y, f"{path}[{i}]", same_types=same_types)
    elif isinstance(a, float) or isinstance(b, float):
        assert math.isclose(a, b, rel_tol=0, abs_tol=1e-9), path
    else:
        assert a == b and (not same_types or type(a) is type(b)), path


@dataclass
class CliResult:
    returncode: int
    stdout: str
    stderr: str


def run_cli(*args, cwd):
    """`crowdset ARGS` in this process (the subprocess smoke test is tests/consolidation/test_cli.py)."""
    from app import cli as crowdset_cli

    out, err = io.StringIO(), io.StringIO()
    with contextlib.chdir(cwd), contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = crowdset_cli.main(list(args))
    return CliResult(code, out.getvalue(), err.getvalue())


def settle_jobs(app, timeout: float = 30.0) -> None:
    """Run the jobs (refits, gold checks, stage transitions) until none is queued or running: what an
    answer left to a job (app/jobs) is then done. The app's own runner may take some meanwhile; a job
    waiting for its retry (a transient error) is waited for too."""
    import time
    from datetime import timedelta

    from sqlalchemy import and_, func, or_, select

    from app.clock import utcnow
    from app.jobs import JobRunner
    from app.models import Job

    runner = app.state.job_runner or JobRunner(app.state.sessionmaker, app.state.settings)
    deadline = time.monotonic() + timeout
    while True:
        if runner.run_one() is not None:
            continue
        with app.state.sessionmaker() as session:
            busy = session.scalar(select(func.count()).select_from(Job).where(or_(
                and_(Job.status == "queued", Job.run_after <= utcnow() + timedelta(seconds=timeout)),
                Job.status == "running")))
            session.commit()
        if not busy:
            return
        if time.monotonic() > deadline:
            raise AssertionError(f"{busy} job(s) still queued or running after {timeout} s")
        time.sleep(0.01)
