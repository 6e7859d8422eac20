"""A stateful property test of the vote counts: random sequences of lease, answer, return, expire, reject,
approve, block and unblock, on SQLite and PostgreSQL. After every step each task's `answers_count` equals
its counted rows (answers of submitted or approved assignments) and never exceeds what the task needs.

The bug it guards against (reject an answer, let its slot refill, approve the first again: two votes on a
task needing one; now a 409) takes 5 particular steps: this machine finds it without the fix in about 400
examples (6 minutes), so the suite runs fewer and tests/service/test_scheduling.py replays that sequence."""
from __future__ import annotations

from datetime import timedelta
from pathlib import Path

import pytest
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, initialize, invariant, rule, run_state_machine_as_test
from sqlalchemy import func, select
from support import depth_payload, open_worker_session

from app.clock import utcnow
from app.db import make_engine, make_sessionmaker
from app.models import Answer, Assignment, Task, Worker
from app.services import projects
from app.services.errors import ServiceError
from app.worker_core import answering, leasing, review

N_TASKS = 1  # one task: each sequence's steps all meet on it (two made the refill bug 10x rarer)
LEASE_SECONDS = 60
WORKERS = [f"w{i}" for i in range(3)]  # each example has its own (named after its project)


def counts_machine(make_session):
    class Counts(RuleBasedStateMachine):
        held: list  # every lease taken, answered or not (the newest last)

        @initialize(redundancy=st.integers(1, 2))
        def project(self, redundancy):
            self.now = utcnow()
            self.held = []
            self.answered = []  # leases whose answer was stored (reviews pick from these)
            self.rejected = []
            self.credentials = {}  # worker -> the digest of their session's token (one session each)
            self.credential_of = {}  # assignment id -> the credential of the session that leased it
            with make_session() as session:
                project = projects.create_project(
                    session, name="counts", kind="pairwise_depth", redundancy=redundancy,
                    lease_seconds=LEASE_SECONDS, adaptive=None, instructions=None, config={}, now=self.now,
                    commit=False, identity="open")
                projects.add_tasks(session, project, [{"external_id": f"t{i}", "payload": depth_payload(i)}
                                                      for i in range(N_TASKS)], self.now, commit=False)
                session.commit()
                self.pid = project.id

        def _try(self, operation, *args):
            with make_session() as session:
                try:
                    return operation(session, *args)
                except ServiceError:  # a refusal (403, 404, 409) is an allowed outcome; the counts must hold
                    session.rollback()
                    return None

        def _pick(self, back: int):
            return self.held[-1 - back % len(self.held)] if self.held else None

        @rule(worker=st.sampled_from(WORKERS))
        def lease(self, worker):
            if worker not in self.credentials:
                with make_session() as session:
                    self.credentials[worker] = open_worker_session(session, self.pid, f"p{self.pid}-{worker}",
                                                                   self.now)
            credential = self.credentials[worker]
            got = self._try(leasing.lease_next, self.pid, credential, self.now)
            if got is not None:
                self.held.append(got)
                self.credential_of[got.assignment_id] = credential

        @rule(worker=st.sampled_from(WORKERS))
        def lease_and_answer(self, worker):
            self.lease(worker)
            self.answer(0)

        @rule(back=st.integers(0, 3))
        def answer(self, back):
            held = self._pick(back)
            if held is not None:
                if self._try(answering.submit_answer, held.assignment_id, held.submit_token, {"closer": 1}, None,
                             None, self.now, 0.0, self.credential_of[held.assignment_id]) is not None \
                        and held not in self.answered:
                    self.answered.append(held)

        @rule(back=st.integers(0, 3))
        def give_back(self, back):
            held = self._pick(back)
            if held is not None:
                self._try(answering.return_assignment, held.assignment_id, held.submit_token,
                          self.credential_of[held.assignment_id])

        @rule()
        def expire(self):
            self.now += timedelta(seconds=LEASE_SECONDS + 1)

        @rule(back=st.integers(0, 3))
        def reject(self, back):
            if self.answered:
                held = self.answered[-1 - back % len(self.answered)]
                if self._try(review.review_assignment, held.assignment_id, "reject", self.now) is not None:
                    self.rejected.append(held)

        @rule(back=st.integers(0, 3), rejected_one=st.booleans())
        def approve(self, back, rejected_one):
            chosen = self.rejected if rejected_one else self.answered
            if chosen:
                held = chosen[-1 - back % len(chosen)]
                self._try(review.review_assignment, held.assignment_id, "approve", self.now)

        @rule(worker=st.sampled_from(WORKERS), blocked=st.booleans())
        def block(self, worker, blocked):
            with make_session() as session:
                wid = session.scalar(select(Worker.id).where(Worker.external_id == f"p{self.pid}-{worker}"))
                session.commit()
            if wid is not None:
                self._try(projects.set_worker_blocked, wid, blocked, "test" if blocked else None)

        @invariant()
        def counts_match_rows_and_requirements(self):
            if not hasattr(self, "pid"):
                return
            with make_session() as session:
                counted = dict(session.execute(
                    select(Answer.task_id, func.count()).join(Assignment, Assignment.id == Answer.assignment_id)
                    .where(Answer.project_id == self.pid, Assignment.status.in_(("submitted", "approved")))
                    .group_by(Answer.task_id)).all())
                tasks = session.execute(select(Task.id, Task.answers_count, Task.required_answers, Task.status)
                                        .where(Task.project_id == self.pid)).all()
                session.commit()
            for task_id, answers_count, required, status in tasks:
                assert answers_count == counted.get(task_id, 0), (task_id, answers_count, counted)
                assert answers_count <= required, (task_id, answers_count, required)
                assert (status == "complete") == (answers_count >= required), (task_id, status, answers_count)

    return Counts


@pytest.mark.slow
def test_answers_count_equals_counted_rows_and_never_exceeds_the_requirement(database_url, tmp_path):
    if database_url.startswith("sqlite"):  # in memory where there is one: thousands of small commits
        import shutil
        import tempfile

        shm = Path("/dev/shm")
        folder = Path(tempfile.mkdtemp(dir=shm if shm.is_dir() else tmp_path))
        shutil.copyfile(database_url.removeprefix("sqlite:///"), folder / "counts.db")
        database_url = f"sqlite:///{folder / 'counts.db'}"
    engine = make_engine(database_url)
    try:
        machine = counts_machine(make_sessionmaker(engine))
        run_state_machine_as_test(machine, settings=settings(
            max_examples=50, stateful_step_count=30, deadline=None, derandomize=True,
            suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much]))
    finally:
        engine.dispose()
