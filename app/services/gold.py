"""Gold answers as quality control: per-worker accuracy, automatic blocking, k-of-n rules against gold."""
from __future__ import annotations

from sqlalchemy import select
from sqlalchemy.orm import Session

from annotation_tasks import get_kind
from app.models import Answer, Assignment, GoldAnswer, Project, Worker
from app.statuses import counts_as_vote

DEFAULT_MIN_GOLD_ANSWERS = 3


def worker_gold_record(session: Session, project: Project, worker_id: int) -> tuple[int, int]:
    """(gold answers, correct ones) of a worker in a project."""
    rows = session.execute(
        select(Answer.answer, GoldAnswer.answer).join(GoldAnswer, GoldAnswer.task_id == Answer.task_id)
        .where(Answer.project_id == project.id, Answer.worker_id == worker_id)
    ).all()
    kind = get_kind(project.kind)
    return len(rows), sum(kind.agrees(given, gold) for given, gold in rows)


def enforce_gold_threshold(session: Session, project: Project, worker: Worker) -> bool:
    """Block a worker whose gold accuracy fell below the project's `gold_min_accuracy`; True if blocked now.

    The worker's answers stay stored (and in votes.jsonl) but stop counting in consolidation."""
    threshold = (project.config or {}).get("gold_min_accuracy")
    if threshold is None or worker.blocked:
        return False
    minimum = int((project.config or {}).get("gold_min_answers", DEFAULT_MIN_GOLD_ANSWERS))
    total, correct = worker_gold_record(session, project, worker.id)
    if total < minimum or correct / total >= float(threshold):
        return False
    from app.services.persons import block_person  # every identity of the person

    block_person(session, worker, f"gold accuracy {correct}/{total} = {correct / total:.0%} in project {project.id} "
                                  f"is below {float(threshold):.0%}")
    return True


def check_worker(session: Session, project_id: int, worker_id: int) -> bool:
    """`enforce_gold_threshold` by ids: the gold job's work (idempotent: a blocked worker stays blocked,
    a check run again reads the same answers)."""
    project, worker = session.get(Project, project_id), session.get(Worker, worker_id)
    if project is None or worker is None:
        return False
    return enforce_gold_threshold(session, project, worker)


def kofn_against_gold(session: Session, project: Project) -> list[dict]:
    """Precision/recall of every k-of-n rule against the gold subset (how COCO-a chose 3 of 5)."""
    import consolidation as cons

    gold = {task_id: answer for task_id, answer in session.execute(
        select(GoldAnswer.task_id, GoldAnswer.answer).join(Answer, Answer.task_id == GoldAnswer.task_id)
        .where(Answer.project_id == project.id).distinct())}
    rows = session.execute(
        select(Answer.task_id, Answer.answer).join(Assignment, Assignment.id == Answer.assignment_id)
        .join(Worker, Worker.id == Answer.worker_id)
        .where(Answer.project_id == project.id, Answer.task_id.in_(list(gold)),
               counts_as_vote(Assignment.status, Worker.blocked))
    ).all()
    if not rows:
        return []
    tasks = [t for t, _ in rows]
    kind = get_kind(project.kind)
    vote = kind.vote
    if vote is None:
        return []
    votes = [vote(a) for _, a in rows]
    if kind.votes_are_sets:  # each item a worker chose is a yes/no vote on that item
        return cons.set_kofn_precision_recall(tasks, votes, {t: vote(g) for t, g in gold.items()})
    if kind.single_label:
        return cons.kofn_precision_recall(tasks, votes, {t: bool(vote(g)) for t, g in gold.items()})
    return []
