"""Two `crowdset worker` processes on one database (PostgreSQL, and SQLite) run each job exactly once, and
stop within seconds on SIGTERM."""
from __future__ import annotations

import os
import signal
import subprocess
import time

import pytest
from reliability.harness import PYTHON, REPO
from sqlalchemy import func, select
from support import depth_payload, open_worker_session

from app.clock import utcnow
from app.db import make_engine, make_sessionmaker
from app.models import Consolidation, ConsolidationResult, Job
from app.services import consolidate, projects
from app.worker_core import answering, leasing

pytestmark = pytest.mark.slow

N_PROJECTS, N_TASKS, RUNS_PER_PROJECT = 4, 10, 10


def seed(make_session) -> list[int]:
    """Projects with one answer per task, and RUNS_PER_PROJECT queued consolidations of each: their job ids."""
    now = utcnow()
    job_ids = []
    for p in range(N_PROJECTS):
        with make_session() as session:
            project = projects.create_project(session, name=f"p{p}", kind="pairwise_depth", redundancy=1,
                                              lease_seconds=900, adaptive=None, instructions=None, config={},
                                              now=now, commit=False, identity="open")
            projects.add_tasks(session, project, [{"external_id": f"t{i}", "payload": depth_payload(i)}
                                                  for i in range(N_TASKS)], now, commit=False)
            session.commit()
            pid = project.id
        for i in range(N_TASKS):
            with make_session() as session:
                credential = open_worker_session(session, pid, f"w{p}-{i}", now)
                got = leasing.lease_next(session, pid, credential, now)
                assert got is not None
                answering.submit_answer(session, got.assignment_id, got.submit_token, {"closer": i % 2}, None,
                                         None, now, credential_hash=credential)
        for _ in range(RUNS_PER_PROJECT):
            with make_session() as session:
                run = consolidate.start(session, session.get(type(project), pid), "mv", {}, now)
                job_ids.append(session.scalar(select(Job.id).where(Job.dedup_key == consolidate.job_key(run.id))))
    return job_ids


def test_two_workers_run_each_job_exactly_once(database_url, tmp_path):
    engine = make_engine(database_url)
    make_session = make_sessionmaker(engine)
    job_ids = seed(make_session)
    workers = [subprocess.Popen([PYTHON, "-m", "app.cli", "worker", "--database-url", database_url,
                                 "--exports-root", str(tmp_path / "exports"), "--poll-seconds", "0.05",
                                 "--lease-seconds", "30"],
                                cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                env={**os.environ})
               for _ in range(2)]
    try:
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline:
            with make_session() as session:
                left = session.scalar(select(func.count()).select_from(Job).where(Job.status != "done"))
                session.commit()
            if left == 0:
                break
            assert all(w.poll() is None for w in workers), [w.communicate()[0] for w in workers]
            time.sleep(0.2)
        assert left == 0, f"{left} jobs not done"
    finally:
        stopped_at = time.monotonic()
        for w in workers:
            w.send_signal(signal.SIGTERM)
        outputs = []
        for w in workers:
            try:
                outputs.append(w.communicate(timeout=10)[0])
            except subprocess.TimeoutExpired:
                w.kill()
                outputs.append(w.communicate()[0])
                raise AssertionError("a worker did not stop within 10 s of SIGTERM") from None
    assert time.monotonic() - stopped_at < 10
    assert all(w.returncode == 0 for w in workers), outputs
    ran = [{int(line.split()[-1]) for line in out.splitlines() if line.startswith("ran job ")} for out in outputs]
    assert ran[0] | ran[1] == set(job_ids)
    assert ran[0] & ran[1] == set()  # no job run by both
    assert ran[0] and ran[1], "both workers took jobs"
    with make_session() as session:
        assert session.scalars(select(Job.attempts)).all() == [1] * len(job_ids)
        runs = session.scalars(select(Consolidation)).all()
        assert {r.status for r in runs} == {"done"} and len(runs) == len(job_ids)
        counts = dict(session.execute(select(ConsolidationResult.consolidation_id, func.count())
                                      .group_by(ConsolidationResult.consolidation_id)).all())
        assert counts == {r.id: N_TASKS for r in runs}
        session.commit()
    engine.dispose()
