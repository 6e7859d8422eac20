"""`projects.worker_stats` (plain columns, gold answers only where gold) against the plain path it
replaced: one ORM row per answer with its JSON, on both databases."""
from __future__ import annotations

import random
import statistics
from datetime import timedelta

import pytest
from sqlalchemy import insert, select, update
from support import insert_blank_tasks, insert_project_and_workers, insert_votes

from app.clock import utcnow
from app.db import make_engine, make_sessionmaker
from app.models import Answer, Assignment, GoldAnswer, Project, Worker
from app.services import projects
from app.statuses import AssignmentStatus


def plain_worker_stats(session, project) -> list[dict]:
    """The reference: every answer as an ORM row with its worker, its JSON and its task's gold."""
    rows = session.execute(
        select(Worker, Answer.active_ms, Answer.started_at, Answer.submitted_at, Answer.answer,
               GoldAnswer.answer, Assignment.status)
        .join(Answer, Answer.worker_id == Worker.id)
        .join(Assignment, Assignment.id == Answer.assignment_id)
        .outerjoin(GoldAnswer, GoldAnswer.task_id == Answer.task_id)
        .where(Answer.project_id == project.id)
        .order_by(Worker.id)).all()
    stats: dict[int, dict] = {}
    times: dict[int, list[float]] = {}
    for worker, active_ms, started, submitted, answer, gold, status in rows:
        s = stats.setdefault(worker.id, {
            "worker_id": worker.external_id, "source": worker.source, "id": worker.id, "answers": 0, "rejected": 0,
            "gold_answers": 0, "gold_correct": 0, "blocked": worker.blocked, "flagged": worker.flagged,
            "flag_reason": worker.flag_reason, "person_id": worker.person_id,
            "skill": (worker.skill or {}).get(str(project.id))})
        s["answers"] += 1
        s["rejected"] += status == AssignmentStatus.REJECTED
        times.setdefault(worker.id, []).append(
            active_ms / 1000 if active_ms is not None else (submitted - started).total_seconds())
        if gold is not None:
            s["gold_answers"] += 1
            s["gold_correct"] += projects.answers_agree(project.kind, answer, gold)
    for wid, s in stats.items():
        s["median_seconds"] = statistics.median(times[wid])
        s["gold_accuracy"] = s["gold_correct"] / s["gold_answers"] if s["gold_answers"] else None
    return list(stats.values())


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_worker_stats_equal_the_plain_path(database_url, seed):
    rng = random.Random(seed)
    now = utcnow()
    engine = make_engine(database_url)
    n_tasks, n_workers = 60, 12
    with engine.begin() as conn:
        insert_project_and_workers(conn, kind="pairwise_depth", redundancy=3, n_workers=n_workers, created_at=now)
        insert_blank_tasks(conn, n_tasks, now)
        votes = [(3 * (t - 1) + v, t, w) for t in range(1, n_tasks + 1)
                 for v, w in enumerate(rng.sample(range(1, n_workers - 1), 3))]  # one vote a worker per task
        insert_votes(conn, votes, lambda v, t, w: {"closer": rng.randint(0, 1)}, now)
        for v, _, _ in rng.sample(votes, 20):
            conn.execute(update(Assignment).where(Assignment.id == f"{v:032x}").values(status="rejected"))
        for v, _, _ in rng.sample(votes, 25):  # no active time: the wall time between lease and answer counts
            conn.execute(update(Answer).where(Answer.assignment_id == f"{v:032x}").values(
                active_ms=None, submitted_at=now + timedelta(seconds=v + rng.randint(1, 40))))
        conn.execute(insert(GoldAnswer), [{"task_id": t, "answer": {"closer": rng.randint(0, 1)}, "created_at": now}
                                          for t in rng.sample(range(1, n_tasks + 1), 15)])
        conn.execute(update(Worker).where(Worker.id == 2).values(blocked=True, flagged=True, flag_reason="gold"))
        conn.execute(update(Worker).where(Worker.id == 3).values(skill={"1": 0.8, "2": 0.1}))
    with make_sessionmaker(engine)() as session:
        project = session.get(Project, 1)
        got = projects.worker_stats(session, project)
        want = plain_worker_stats(session, project)
    engine.dispose()
    assert sorted(got, key=lambda s: s["id"]) == sorted(want, key=lambda s: s["id"])
    assert {s["id"] for s in got} <= set(range(1, n_workers - 1))  # workers without answers are not listed
    assert any(s["gold_answers"] for s in got) and any(s["rejected"] for s in got)
