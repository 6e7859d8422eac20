"""The results tab's "low confidence" and "disagree" filters, paged in SQL (`console_views.results_page`),
list exactly the tasks, in exactly the order, that the plain scan lists: every task's record and counted
votes read in Python, filtered and sorted with `TaskKind.confidence` and `TaskKind.disagreement`."""
from __future__ import annotations

import random
from datetime import datetime, timedelta, timezone

import pytest
from sqlalchemy import insert, select

from annotation_tasks import KINDS, get_kind
from annotation_tasks.review import vote_key
from app.models import Answer, Assignment, Consolidation, ConsolidationResult, Project, Task, Worker
from app.services import console_views
from app.services import results as results_store
from app.statuses import AssignmentStatus, counts_as_vote

NOW = datetime(2026, 1, 1, tzinfo=timezone.utc)

# A few answers per kind, so that tasks tie, split and agree; pairs that differ only in a list's order
# mean the same (`canonical_key`), and orientation's votes are angles whose spread is the disagreement.
ANSWERS = {
    "pairwise_depth": [{"closer": 0}, {"closer": 1}],
    "orientation": [{"angle_deg": a} for a in (0.0, 10.0, 10, 350.0, 90.0, 180.0)],
    "coco_a_interactions": [{"interactions": [2, 3], "occluded": False}, {"interactions": [3, 2], "occluded": False},
                            {"interactions": [], "occluded": True}],
    "coco_a_actions": [{"visual_actions": [1, 5], "adverbs": [2]}, {"visual_actions": [5, 1], "adverbs": [2]},
                       {"visual_actions": [], "adverbs": []}],
    "portrait_reorder": [{"order": ["p0", "p1", "p2"]}, {"order": ["p2", "p1", "p0"]}, {"order": ["p0", "p1"]}],
    "keypoints": [{"keypoints": [[1.0, 2.0, 2], [0, 0, 0]]}, {"keypoints": [[1.5, 2.0, 2], [0, 0, 0]]}],
}
RECORDS = [None, {}, {"confidence": 0.2}, {"confidence": 0.5}, {"confidence": 0.5}, {"confidence": 0.9},
           {"confidence": 1.0}, {"label": 1}]
STATUSES = [AssignmentStatus.SUBMITTED, AssignmentStatus.APPROVED, AssignmentStatus.REJECTED]


def _seed(session, kind: str, seed: int, n_tasks: int = 40, n_workers: int = 7) -> tuple[Project, Consolidation]:
    """A project of `kind` with random counted and uncounted answers (a blocked worker, rejected answers)
    and a run with random records, some of them corrected."""
    rng = random.Random(f"{kind}-{seed}")
    project = Project(name=f"filters {kind} {seed}", kind=kind, created_at=NOW)
    session.add(project)
    session.flush()
    session.execute(insert(Task), [dict(project_id=project.id, external_id=f"t{t}", status="open", required_answers=5,
                                        answers_count=0, is_gold=False, created_at=NOW, payload={})
                                   for t in range(n_tasks)])
    workers = [Worker(source="local", external_id=f"{kind}-{seed}-w{w}", blocked=w == 0, created_at=NOW)
               for w in range(n_workers)]
    session.add_all(workers)
    session.flush()
    tasks = list(session.scalars(select(Task.id).where(Task.project_id == project.id).order_by(Task.id)))
    assignments, answers = [], []
    for task_id in tasks:
        for worker in rng.sample(workers, rng.randint(0, 5)):
            aid = f"{task_id:08d}-{worker.id:08d}"
            assignments.append(dict(id=aid, project_id=project.id, task_id=task_id, worker_id=worker.id,
                                    status=rng.choice(STATUSES), submit_token_hash="x" * 64, leased_at=NOW,
                                    expires_at=NOW + timedelta(hours=1), submitted_at=NOW))
            answers.append(dict(assignment_id=aid, project_id=project.id, task_id=task_id, worker_id=worker.id,
                                answer=rng.choice(ANSWERS[kind]), started_at=NOW, submitted_at=NOW))
    if assignments:
        session.execute(insert(Assignment), assignments)
        session.execute(insert(Answer), answers)
    run = Consolidation(project_id=project.id, method="test", status="done", created_at=NOW)
    session.add(run)
    session.flush()
    records = [(t, r) for t in tasks if (r := rng.choice(RECORDS)) is not None]
    results_store.write(session, run.id, records)
    for task_id, _ in rng.sample(records, len(records) // 4):  # corrections rewrite the row's confidence
        results_store.set_override(session, run.id, task_id, {"confidence": rng.choice([0.1, 0.95])}, note="n")
    session.flush()
    return project, run


def _plain_scan(session, project, run, show: str, threshold: float) -> list[int]:
    """Every task's record and counted votes in memory; filtered and sorted with the kind's own figures."""
    kind = get_kind(project.kind)
    records = dict(session.execute(select(ConsolidationResult.task_id, ConsolidationResult.result)
                                   .where(ConsolidationResult.consolidation_id == run.id)).all()) if run else {}
    votes: dict[int, list[dict]] = {}
    for task_id, answer, status, blocked in session.execute(
            select(Answer.task_id, Answer.answer, Assignment.status, Worker.blocked)
            .join(Assignment, Assignment.id == Answer.assignment_id).join(Worker, Worker.id == Answer.worker_id)
            .where(Answer.project_id == project.id).order_by(Answer.id)):
        if counts_as_vote(status, blocked):
            votes.setdefault(task_id, []).append(answer)
    rows = []
    for task_id in session.scalars(select(Task.id).where(Task.project_id == project.id).order_by(Task.id)):
        confidence, split = kind.confidence(records.get(task_id)), kind.disagreement(votes.get(task_id, []))
        if show == "low" and not (confidence is not None and confidence < threshold):
            continue
        if show == "disagree" and not split > 0:
            continue
        rows.append(((confidence if confidence is not None else 2, -split), task_id))
    return [task_id for _, task_id in sorted(rows)]


def _paged(session, project, run, show: str, threshold: float, page_size: int) -> tuple[list[int], list[int]]:
    listed, totals, page = [], [], 1
    while True:
        shown = console_views.results_page(session, project, run, show=show, threshold=threshold, page=page,
                                           page_size=page_size)
        totals.append(shown.total)
        listed += [r["task"].id for r in shown.rows]
        if page >= shown.pages:
            return listed, totals
        page += 1


@pytest.mark.parametrize("kind", sorted(ANSWERS))
def test_the_sql_filters_list_what_the_plain_scan_lists(database_url, kind):
    from sqlalchemy.orm import Session

    from app.db import make_engine

    assert set(ANSWERS) == set(KINDS)
    engine = make_engine(database_url)
    try:
        with Session(engine) as session:
            for seed in range(3):
                project, run = _seed(session, kind, seed)
                for show, threshold in (("low", 0.6), ("low", 1.0), ("disagree", 0.6)):
                    expected = _plain_scan(session, project, run, show, threshold)
                    for page_size in (3, 50):
                        listed, totals = _paged(session, project, run, show, threshold, page_size)
                        assert listed == expected, (seed, show, threshold, page_size)
                        assert set(totals) == {len(expected)}
                # Without a run: no task is low, the disagreeing ones are listed by disagreement alone.
                assert _paged(session, project, None, "low", 1.0, 50)[0] == []
                assert _paged(session, project, None, "disagree", 0.6, 50)[0] == _plain_scan(
                    session, project, None, "disagree", 0.6)
            session.rollback()
    finally:
        engine.dispose()


def test_the_stored_figures_are_the_kinds_own(sqlite_url):
    """The columns the filters read hold what the kind computes: each answer's `vote_key`, each record's
    confidence (after a correction and after its removal too)."""
    from sqlalchemy.orm import Session

    from app.db import make_engine

    engine = make_engine(sqlite_url)
    with Session(engine) as session:
        project, run = _seed(session, "coco_a_actions", 1)
        kind = get_kind("coco_a_actions")
        stored = session.execute(select(Answer.answer, Answer.vote_key).where(Answer.project_id == project.id)).all()
        assert stored and all(key == vote_key(answer) for answer, key in stored)
        chosen = {"visual_actions": [1, 5], "adverbs": [2]}
        assert vote_key(chosen) == vote_key({"adverbs": [2], "visual_actions": [5, 1]})
        assert vote_key(chosen) != vote_key({"visual_actions": [1], "adverbs": [2]})
        task_id = session.scalar(select(ConsolidationResult.task_id)
                                 .where(ConsolidationResult.consolidation_id == run.id))
        results_store.set_override(session, run.id, task_id, {"visual_actions": []}, fresh=True)
        results_store.clear_override(session, run.id, task_id)
        for record, confidence in session.execute(select(ConsolidationResult.result, ConsolidationResult.confidence)
                                                  .where(ConsolidationResult.consolidation_id == run.id)):
            assert confidence == kind.confidence(record)
    engine.dispose()


def test_the_migration_fills_the_filters_columns_for_the_rows_already_there(empty_database_url):
    import json

    import sqlalchemy as sa
    from alembic import command

    from app.migrate import alembic_config

    url = empty_database_url
    cfg = alembic_config(url)
    command.upgrade(cfg, "0013_i27_refit_backup_jobs")
    engine = sa.create_engine(url)
    at = NOW.replace(tzinfo=None)
    answers = [{"interactions": [3, 2], "occluded": False}, {"interactions": [2, 3], "occluded": False},
               {"interactions": [], "occluded": True}]
    records = {1: {"interactions": [2], "confidence": 0.25}, 2: {"interactions": []}}
    try:
        with engine.begin() as conn:
            conn.execute(sa.text("INSERT INTO projects (id, name, kind, redundancy, lease_seconds, instructions, "
                                 "config, status, identity, created_at) VALUES (1, 'p', 'coco_a_interactions', 3, "
                                 "900, '', '{}', 'active', 'open', :at)"), {"at": at})
            conn.execute(sa.text("INSERT INTO tasks (id, project_id, payload, status, required_answers, answers_count,"
                                 " is_gold, created_at) VALUES (:id, 1, '{}', 'open', 3, 0, false, :at)"),
                         [{"id": t, "at": at} for t in (1, 2)])
            conn.execute(sa.text("INSERT INTO workers (id, source, external_id, blocked, flagged, skill, created_at) "
                                 "VALUES (:id, 'local', :ext, false, false, '{}', :at)"),
                         [{"id": w, "ext": f"w{w}", "at": at} for w in (1, 2, 3)])
            for i, answer in enumerate(answers, start=1):
                conn.execute(sa.text("INSERT INTO assignments (id, project_id, task_id, worker_id, status, "
                                     "submit_token_hash, leased_at, expires_at) VALUES (:id, 1, 1, :w, 'submitted', "
                                     "'h', :at, :at)"), {"id": f"a{i}", "w": i, "at": at})
                conn.execute(sa.text("INSERT INTO answers (assignment_id, project_id, task_id, worker_id, answer, "
                                     "started_at, submitted_at, flagged_fast) VALUES (:id, 1, 1, :w, :answer, :at, "
                                     ":at, false)"), {"id": f"a{i}", "w": i, "answer": json.dumps(answer), "at": at})
            conn.execute(sa.text("INSERT INTO consolidations (id, project_id, method, params, status, worker_skills, "
                                 "created_at) VALUES (1, 1, 'kofn', '{}', 'done', '{}', :at)"), {"at": at})
            for task_id, record in records.items():
                conn.execute(sa.text("INSERT INTO consolidation_results (consolidation_id, task_id, result, "
                                     "overridden) VALUES (1, :t, :r, false)"), {"t": task_id, "r": json.dumps(record)})
        command.upgrade(cfg, "head")
        kind = get_kind("coco_a_interactions")
        with engine.connect() as conn:
            keys = conn.execute(sa.text("SELECT vote_key FROM answers ORDER BY id")).scalars().all()
            confidences = dict(conn.execute(sa.text("SELECT task_id, confidence FROM consolidation_results")).all())
        assert keys == [vote_key(a) for a in answers] and keys[0] == keys[1] != keys[2]
        assert confidences == {t: kind.confidence(r) for t, r in records.items()} == {1: 0.25, 2: None}
        command.downgrade(cfg, "0013_i27_refit_backup_jobs")
        assert "vote_key" not in {c["name"] for c in sa.inspect(engine).get_columns("answers")}
        assert "confidence" not in {c["name"] for c in sa.inspect(engine).get_columns("consolidation_results")}
    finally:
        engine.dispose()
