"""What each admin console page reads: the queries behind its tabs, so that the routers only render.

Pages read a bounded amount whatever the project's size: the results tab reads one page of tasks (and
their results and answers) by `LIMIT`/`OFFSET` in SQL, its filters too. The figures they filter and sort
on are columns or SQL expressions: a record's confidence is stored with it (`consolidation_results.confidence`,
app/services/results.py), a task's disagreement is computed from its counted votes' `answers.vote_key`
(or, for circular votes, their angles) by `disagreement_sql`, equal to `TaskKind.disagreement`.
"""
from __future__ import annotations

import math
from collections import defaultdict
from dataclasses import dataclass
from datetime import datetime
from typing import Any, Callable

from sqlalchemy import Float, Numeric, case, cast, func, literal, null, select
from sqlalchemy.orm import Session

from annotation_tasks import KINDS, AnswerInvalid, TaskKind, get_kind, pacing
from annotation_tasks.base import SPREAD_DIGITS
from annotation_tasks.forms import FormValues, answer_from_form
from app.models import (
    Answer,
    Assignment,
    Build,
    Consolidation,
    ConsolidationResult,
    Export,
    GoldAnswer,
    Job,
    Project,
    Task,
    Worker,
)
from app.security import escaped_id
from app.services import consolidate, exporting, quality
from app.services import projects as project_svc
from app.services import results as results_store
from app.services.errors import Conflict, Invalid
from app.services.gold import DEFAULT_MIN_GOLD_ANSWERS
from app.statuses import counts_as_vote
from app.worker_core.answering import validate_answer

RESULT_FILTERS = ("all", "low", "disagree", "overridden")
_POSE_KINDS = sorted(name for name, kind in KINDS.items() if kind.diagnoses_pose_errors)


# ---------------------------------------------------------------- overview and project

def project_card(session: Session, project: Project, now: datetime) -> dict[str, Any]:
    pace = quality.project_pace(session, project, now)
    return {"project": project, "pace": pace, "eta": quality.format_duration(pace["eta_seconds"]),
            "policy": quality.redundancy_policy(project)}


def overview(session: Session, now: datetime) -> dict[str, Any]:
    """Every build with its stages, the projects outside builds, and the latest jobs."""
    builds = []
    for build in session.scalars(select(Build).order_by(Build.id.desc())):
        stages = [{**project_card(session, p, now), "stage": p.stage} for p in build.projects]
        builds.append({"build": build, "stages": stages, "stage_index": (build.state or {}).get("stage_index", 0)})
    loose = [project_card(session, p, now)
             for p in session.scalars(select(Project).where(Project.build_id.is_(None)).order_by(Project.id))]
    jobs = list(session.scalars(select(Job).order_by(Job.id.desc()).limit(20)))
    return {"builds": builds, "projects": loose, "jobs": jobs}


def project_overview(session: Session, project: Project, now: datetime) -> dict[str, Any]:
    """A project's card, its last runs (with their result counts), its exports and what it can run."""
    kind = get_kind(project.kind)
    runs = list(session.scalars(select(Consolidation).where(Consolidation.project_id == project.id)
                                .order_by(Consolidation.id.desc()).limit(20)))
    return {"card": project_card(session, project, now), "runs": runs,
            "result_counts": results_store.counts(session, [r.id for r in runs]),
            "exports": list(session.scalars(select(Export).where(Export.project_id == project.id)
                                            .order_by(Export.id.desc()))),
            "methods": sorted(consolidate.methods_for(project.kind)), "default_method": kind.default_method,
            "formats": sorted(exporting.formats_for(project.kind)), "kind_title": kind.title}


def first_task_payload(session: Session, project_id: int) -> dict | None:
    """The payload the console's preview shows: the project's first task (nothing is leased)."""
    return session.scalars(select(Task.payload).where(Task.project_id == project_id)
                           .order_by(Task.id).limit(1)).first()


def exports_list(session: Session) -> dict[str, Any]:
    rows = session.execute(select(Export, Project.name).outerjoin(Project, Project.id == Export.project_id)
                           .order_by(Export.id.desc())).all()
    return {"exports": [{"export": e, "project_name": n} for e, n in rows],
            "projects": list(session.scalars(select(Project).order_by(Project.id)))}


# ---------------------------------------------------------------- workers

def answer_seconds(answer: Answer) -> float:
    """Active time on the task when the page measured it, else the time from lease to submit."""
    if answer.active_ms is not None:
        return answer.active_ms / 1000
    return (answer.submitted_at - answer.started_at).total_seconds()


def worker_answers(session: Session, worker_id: int, project_id: int | None, limit: int = 500) -> list[dict]:
    """A worker's latest answers (in one project, or all), each with its status and a summary."""
    stmt = (select(Answer, Assignment.status, Project.name, Project.kind)
            .join(Assignment, Assignment.id == Answer.assignment_id)
            .join(Project, Project.id == Answer.project_id)
            .where(Answer.worker_id == worker_id).order_by(Answer.id.desc()).limit(limit))
    if project_id is not None:
        stmt = stmt.where(Answer.project_id == project_id)
    return [{"answer": answer, "status": status, "project_name": project_name, "kind": kind,
             "seconds": answer_seconds(answer), "summary": get_kind(kind).answer_summary(answer.answer)}
            for answer, status, project_name, kind in session.execute(stmt)]


def keypoint_errors(session: Session, worker_id: int, project_id: int | None) -> list[dict]:
    """Per keypoints project, the worker's gold answers diagnosed as pose-estimation errors (what kind
    of mistake a worker makes says more than one accuracy figure: swapped sides can be taught)."""
    from annotation_tasks.keypoints import COCO_KEYPOINT_NAMES
    from evaluation.diagnosis import LABELS, worker_error_counts
    from exports.coco_keypoints import polygon_area

    stmt = (select(Answer.project_id, Answer.task_id, Answer.answer)
            .join(Project, Project.id == Answer.project_id)
            .join(GoldAnswer, GoldAnswer.task_id == Answer.task_id)
            .where(Answer.worker_id == worker_id, Project.kind.in_(_POSE_KINDS)).order_by(Answer.id))
    if project_id is not None:
        stmt = stmt.where(Answer.project_id == project_id)
    answers_by_project: dict[int, list[dict]] = defaultdict(list)
    for pid, task_id, answer in session.execute(stmt):
        answers_by_project[pid].append({"person_id": task_id, "keypoints": answer["keypoints"]})
    out = []
    for pid, answers in sorted(answers_by_project.items()):
        gold = {}
        for task, gold_answer in session.execute(select(Task, GoldAnswer.answer)
                                                 .join(GoldAnswer, GoldAnswer.task_id == Task.id)
                                                 .where(Task.project_id == pid)):
            payload = task.payload
            if list(payload.get("keypoint_names") or COCO_KEYPOINT_NAMES) != list(COCO_KEYPOINT_NAMES):
                continue  # the OKS constants are COCO's: other skeletons have none
            bbox = payload["bbox"]
            image = payload["image"]
            gold[task.id] = {"image_id": image.get("coco_image_id", image["url"]),
                             "keypoints": gold_answer["keypoints"],
                             "area": polygon_area(payload["segmentation"]) if payload.get("segmentation")
                             else bbox[2] * bbox[3]}
        counts = worker_error_counts([a for a in answers if a["person_id"] in gold], gold)
        if not counts["n_answers"]:
            continue
        placed = sum(counts[label] for label in LABELS)
        out.append({"project": session.get(Project, pid), "counts": counts, "placed": placed,
                    "share": {label: counts[label] / placed for label in LABELS} if placed else {}})
    return out


#: The workers tab's sortable columns: each row's sort key (None sorts last whatever the direction).
WORKER_SORTS: dict[str, Callable[[dict], Any]] = {
    "worker": lambda r: r["worker_id"], "source": lambda r: r["source"], "answers": lambda r: r["answers"],
    "rejected": lambda r: r["rejected"], "median_seconds": lambda r: r["median_seconds"],
    "gold_accuracy": lambda r: r["gold_accuracy"], "skill": lambda r: r["skill_rank"],
    "flags": lambda r: len(r["flags"]),
}
#: The direction a column sorts in when first clicked: most answers, most flags, slowest first.
FIRST_DESCENDING = frozenset({"answers", "rejected", "median_seconds", "flags"})
#: A worker's gold accuracy is flagged under the project's `gold_min_accuracy`, or this when it sets none.
GOLD_FLAG_ACCURACY = 0.7


def _skill_rank(skill: Any) -> float | None:
    """One number to sort skills by: the rate sum tpr + tnr of a rate pair, the scalar otherwise."""
    if isinstance(skill, dict):
        if skill.get("tpr") is None or skill.get("tnr") is None:
            return None
        return float(skill["tpr"]) + float(skill["tnr"])
    if isinstance(skill, (int, float)) and not isinstance(skill, bool) and math.isfinite(skill):
        return float(skill)
    return None


def _too_fast_counts(session: Session, project_id: int) -> dict[int, int]:
    """Per worker, the answers the too-fast rule flagged (`Answer.flagged_fast`)."""
    return {int(w): int(n) for w, n in session.execute(
        select(Answer.worker_id, func.count()).where(Answer.project_id == project_id, Answer.flagged_fast.is_(True))
        .group_by(Answer.worker_id))}


def suspicious_reasons(found: dict) -> dict[int, list[str]]:
    """Per worker (row id), why `suspicious.suspicious` lists it, in words."""
    reasons: dict[int, list[str]] = defaultdict(list)
    for key, what in (("shared_address", "an address"), ("shared_user_agent", "a browser (user agent)")):
        for group in found.get(key, []):
            for w in group["workers"]:
                others = len(group["workers"]) - 1
                reasons[w["id"]].append(f"shares {what} with {others} other id{'s' if others != 1 else ''}")
    for pair in found.get("fast_agreeing_pairs", []):
        for me, other in ((pair["workers"][0], pair["workers"][1]), (pair["workers"][1], pair["workers"][0])):
            reasons[me["id"]].append(f"agrees with {other['shown_as']} on {pair['agreement']:.0%} of "
                                     f"{pair['shared_tasks']} shared tasks at {pair['median_seconds']:g} s a task")
    return reasons


def worker_rows(session: Session, project: Project, *, sort: str = "answers", descending: bool | None = None,
                suspicious: dict | None = None, min_seconds_on_task: float | None = None) -> list[dict[str, Any]]:
    """The workers tab: each worker's figures in the project with its flags (skill at or below chance, gold
    failures, too fast, a suspicious group), sorted by a `WORKER_SORTS` column (ties: most answers, id)."""
    if sort not in WORKER_SORTS:
        raise ValueError(f"sort must be one of {sorted(WORKER_SORTS)}")
    run = consolidate.latest(session, project.id)
    method = run.method if run else None
    config = project.config or {}
    gold_threshold = float(config.get("gold_min_accuracy") or GOLD_FLAG_ACCURACY)
    gold_minimum = int(config.get("gold_min_answers", DEFAULT_MIN_GOLD_ANSWERS))
    fast_limit = pacing.min_seconds_on_task(project.kind, min_seconds_on_task)
    fast = _too_fast_counts(session, project.id)
    reasons = suspicious_reasons(suspicious or {})
    rows = project_svc.worker_stats(session, project)
    for row in rows:
        flags = []
        row["shown_as"] = escaped_id(row["worker_id"])
        row["skill_rank"] = _skill_rank(row["skill"])
        row["below_chance"] = quality.skill_below_chance(row["skill"], method)
        if row["below_chance"]:
            flags.append(("below_chance", "below chance",
                          f"estimated skill ({method}) no better than answering at random"))
        row["gold_failures"] = row["gold_answers"] - row["gold_correct"]
        if row["gold_answers"] >= gold_minimum and row["gold_accuracy"] < gold_threshold:
            flags.append(("gold", "gold failures", f"{row['gold_failures']} of {row['gold_answers']} gold answers "
                          f"wrong (under {gold_threshold:.0%})"))
        row["too_fast_answers"] = n_fast = fast.get(row["id"], 0)
        why = [f"{n_fast} answer{'s' if n_fast != 1 else ''} flagged by the too-fast rule"] if n_fast else []
        if fast_limit > 0 and row["median_seconds"] < fast_limit:
            why.append(f"median {row['median_seconds']:.1f} s a task, under the kind's {fast_limit:g} s")
        if why:
            flags.append(("too_fast", "too fast", "; ".join(why)))
        row["suspicious"] = reasons.get(row["id"], [])
        if row["suspicious"]:
            flags.append(("suspicious", "suspicious group", "; ".join(row["suspicious"])))
        row["flags"] = [{"key": k, "text": t, "title": title} for k, t, title in flags]
    rows.sort(key=lambda r: (-r["answers"], r["worker_id"]))
    if descending is None:
        descending = sort in FIRST_DESCENDING
    key = WORKER_SORTS[sort]
    known = [r for r in rows if key(r) is not None]
    known.sort(key=key, reverse=descending)  # stable: ties keep most answers first
    return known + [r for r in rows if key(r) is None]


def skill_points(session: Session, project: Project, run: Consolidation | None) -> list[dict[str, Any]]:
    """The skill scatter's points: each worker of the run with a true-positive and a true-negative rate, with
    its id as the console shows it and whether it lies on or under the chance diagonal."""
    if run is None:
        return []
    workers = {f"{w.source}:{w.external_id}": w for w in session.scalars(
        select(Worker).join(Answer, Answer.worker_id == Worker.id).where(Answer.project_id == project.id).distinct())}
    points = []
    for key, skill in sorted((run.worker_skills or {}).items()):
        if not isinstance(skill, dict) or skill.get("tpr") is None or skill.get("tnr") is None:
            continue
        worker = workers.get(key)
        source, _, external = key.partition(":")
        points.append({"id": worker.id if worker else None, "worker_id": external, "shown_as": escaped_id(external),
                       "source": source, "tpr": float(skill["tpr"]), "tnr": float(skill["tnr"]),
                       "below_chance": quality.skill_below_chance(skill, run.method)})
    at: dict[tuple[float, float], list[dict]] = defaultdict(list)  # points that coincide share one label
    for number, point in enumerate(points, 1):
        point["number"] = number
        at[(round(point["tnr"], 2), round(point["tpr"], 2))].append(point)
    for same in at.values():
        for i, point in enumerate(same):
            point["label"] = ",".join(str(p["number"]) for p in same) if i == 0 else ""
    return points


# ---------------------------------------------------------------- results and tasks

def task_answers(session: Session, project_id: int, task_ids: list[int]) -> dict[int, list[dict]]:
    """The answers of the given tasks in answer order, each with its worker, status and whether it counts
    as a vote (`app.statuses.counts_as_vote`)."""
    out: dict[int, list[dict]] = defaultdict(list)
    if not task_ids:
        return out
    stmt = (select(Answer, Worker, Assignment.status).join(Worker, Worker.id == Answer.worker_id)
            .join(Assignment, Assignment.id == Answer.assignment_id)
            .where(Answer.project_id == project_id, Answer.task_id.in_(task_ids)).order_by(Answer.id))
    for answer, worker, status in session.execute(stmt):
        out[answer.task_id].append({"answer": answer, "worker": worker, "status": status,
                                    "counts_as_vote": counts_as_vote(status, worker.blocked)})
    return out


def _voting_answers(session: Session, project_id: int, task_ids: list[int]) -> dict[int, list[dict]]:
    """`{task id: [answer dict, ...]}` of the answers that count as votes, of the given tasks only."""
    out: dict[int, list[dict]] = defaultdict(list)
    if not task_ids:
        return out
    stmt = (select(Answer.task_id, Answer.answer).join(Worker, Worker.id == Answer.worker_id)
            .join(Assignment, Assignment.id == Answer.assignment_id)
            .where(Answer.project_id == project_id, Answer.task_id.in_(task_ids),
                   counts_as_vote(Assignment.status, Worker.blocked)).order_by(Answer.id))
    for task_id, answer in session.execute(stmt):
        out[task_id].append(answer)
    return out


def _records(session: Session, run: Consolidation | None, task_ids: list[int]) -> dict[int, dict]:
    if run is None or not task_ids:
        return {}
    return dict(session.execute(select(ConsolidationResult.task_id, ConsolidationResult.result).where(
        ConsolidationResult.consolidation_id == run.id, ConsolidationResult.task_id.in_(task_ids))).all())


@dataclass(frozen=True)
class ResultsPage:
    rows: list[dict[str, Any]]
    total: int  # tasks that pass the filter
    page: int
    pages: int


def _rows(session: Session, project: Project, run: Consolidation | None, tasks: list[Task]) -> list[dict[str, Any]]:
    kind = get_kind(project.kind)
    ids = [t.id for t in tasks]
    records = _records(session, run, ids)
    votes = _voting_answers(session, project.id, ids)
    rows = []
    for task in tasks:
        counted = votes.get(task.id, [])
        record = records.get(task.id)
        rows.append({"task": task, "n_answers": len(counted), "result": record, "confidence": kind.confidence(record),
                     "disagreement": kind.disagreement(counted), "overridden": bool(record and "override" in record),
                     "summary": kind.result_summary(record, task.payload)})
    return rows


def _counted(project_id: int, *columns):
    """`columns` of the project's answers that count as votes (`app.statuses.counts_as_vote`)."""
    return (select(*columns).join(Worker, Worker.id == Answer.worker_id)
            .join(Assignment, Assignment.id == Answer.assignment_id)
            .where(Answer.project_id == project_id, counts_as_vote(Assignment.status, Worker.blocked)))


def disagreement_sql(session: Session, kind: TaskKind, project_id: int):
    """`(task_id, disagreement)` of the project's tasks with a counted vote, as a subquery:
    `TaskKind.disagreement` of each task's counted answers, computed in SQL. The share of votes that
    differ from the most common one (answers with equal `vote_key` mean the same); for circular votes
    the circular standard deviation `sqrt(-2 ln R)` of their angles over 90 degrees, rounded alike."""
    if not kind.circular_votes:
        per_key = _counted(project_id, Answer.task_id.label("task_id"), func.count().label("c")).group_by(
            Answer.task_id, Answer.vote_key).subquery()
        n, most = cast(func.sum(per_key.c.c), Float), cast(func.max(per_key.c.c), Float)
        split = case((n < 2, literal(0.0)), else_=literal(1.0) - most / n)
        return select(per_key.c.task_id, split.label("split")).group_by(per_key.c.task_id).subquery()
    if kind.vote_field is None:
        raise ValueError(f"task kind {kind.name!r} has circular votes but no `vote_field` for SQL to read")
    rad = func.radians(Answer.answer[kind.vote_field].as_float())
    per_task = _counted(project_id, Answer.task_id.label("task_id"), func.count().label("n"),
                        func.avg(func.sin(rad)).label("s"), func.avg(func.cos(rad)).label("c")).group_by(
        Answer.task_id).subquery()
    resultant = func.sqrt(per_task.c.s * per_task.c.s + per_task.c.c * per_task.c.c)
    resultant = case((resultant > 1.0, literal(1.0)), (resultant < 1e-300, literal(1e-300)), else_=resultant)
    spread = func.degrees(func.sqrt(literal(-2.0) * func.ln(resultant))) / 90.0
    spread = case((spread > 1.0, literal(1.0)), else_=spread)
    if session.get_bind().dialect.name == "postgresql":  # round(double, int) does not exist there
        spread = cast(func.round(cast(spread, Numeric), SPREAD_DIGITS), Float)
    else:
        spread = func.round(spread, SPREAD_DIGITS)
    split = case((per_task.c.n < 2, literal(0.0)), else_=spread)
    return select(per_task.c.task_id, split.label("split")).subquery()


def _filtered(session: Session, project: Project, run: Consolidation | None, show: str, threshold: float):
    """The `low` or `disagree` filter as one query of `(task_id, confidence, split)`, least sure first:
    by confidence (none last), then the most disagreement, then task id."""
    kind = get_kind(project.kind)
    splits = disagreement_sql(session, kind, project.id)
    split = func.coalesce(splits.c.split, 0.0)
    if run is not None:
        confidence = ConsolidationResult.confidence
        stmt = select(Task.id, confidence, split).outerjoin(ConsolidationResult, (
            ConsolidationResult.task_id == Task.id) & (ConsolidationResult.consolidation_id == run.id))
    else:
        confidence = cast(null(), Float)
        stmt = select(Task.id, confidence, split)
    stmt = stmt.outerjoin(splits, splits.c.task_id == Task.id).where(Task.project_id == project.id)
    if show == "low":
        stmt = stmt.where(confidence.is_not(None), confidence < threshold)
    else:
        stmt = stmt.where(split > 0)
    return stmt.order_by(func.coalesce(confidence, 2.0), split.desc(), Task.id)


def results_page(session: Session, project: Project, run: Consolidation | None, *, show: str = "all",
                 threshold: float = quality.LOW_CONFIDENCE, page: int = 1, page_size: int = 50) -> ResultsPage:
    """One page of the results tab, paginated in SQL: every task (or the corrected ones) in task-id order;
    the low-confidence or disagreeing tasks, least sure first."""
    if show not in RESULT_FILTERS:
        raise ValueError(f"show must be one of {RESULT_FILTERS}")
    tasks_of_project = select(Task).where(Task.project_id == project.id)
    if show in ("all", "overridden"):
        if show == "overridden":
            if run is None:
                return ResultsPage([], 0, page, 1)
            tasks_of_project = tasks_of_project.join(ConsolidationResult, ConsolidationResult.task_id == Task.id).where(
                ConsolidationResult.consolidation_id == run.id, ConsolidationResult.overridden.is_(True))
        total = session.scalar(select(func.count()).select_from(tasks_of_project.subquery())) or 0
        tasks = list(session.scalars(tasks_of_project.order_by(Task.id).limit(page_size)
                                     .offset((page - 1) * page_size)))
    else:
        matching = _filtered(session, project, run, show, threshold)
        total = session.scalar(select(func.count()).select_from(matching.order_by(None).subquery())) or 0
        shown = list(session.scalars(matching.with_only_columns(Task.id).limit(page_size)
                                     .offset((page - 1) * page_size)))
        by_id = {t.id: t for t in session.scalars(select(Task).where(Task.id.in_(shown)))} if shown else {}
        tasks = [by_id[t] for t in shown]
    return ResultsPage(_rows(session, project, run, tasks), int(total), page, max(1, math.ceil(total / page_size)))


def posted_answer(project: Project, task: Task, values: FormValues) -> dict:
    """The answer an author's form describes (the kind's `answer_form`), checked by the kind's schema as a
    worker's answer is (`validate_answer`): 422 with the kind's message when it does not fit the task."""
    kind = get_kind(project.kind)
    if kind.answer_form is None:
        raise Invalid(f"{project.kind} has no answer form: correct its result as JSON")
    try:
        raw = answer_from_form(kind.answer_form(task.payload, None), values)
    except AnswerInvalid as exc:
        raise Invalid([{"loc": ["form", *([exc.field] if exc.field else [])], "msg": exc.message,
                        "type": "answer_invalid"}]) from None
    return validate_answer(project.kind, task.payload, raw)


def correct_result(session: Session, project: Project, task: Task, values: FormValues, *, note: str | None,
                   by: str) -> dict:
    """An author's correction from the kind's form: the record fields its answer replaces
    (`TaskKind.correction_fields`), stored as the latest run's `override` of the task."""
    run = consolidate.latest(session, project.id)
    record = results_store.get(session, run.id, task.id) if run else None
    if run is None or record is None:
        raise Conflict("this task has no consolidated result to correct: run a consolidation first")
    kind = get_kind(project.kind)
    if kind.correction_fields is None:
        raise Invalid(f"{project.kind} says no record fields an answer corrects: correct its result as JSON")
    answer = posted_answer(project, task, values)
    override = kind.correction_fields(answer, task.payload, results_store.without_override(record))
    results_store.set_override(session, run.id, task.id, override, note=note, by=by, fresh=True)
    session.commit()
    return override


def answer_forms(project: Project, task: Task, record: dict | None, gold: dict | None) -> dict[str, Any]:
    """The task page's two forms of the kind: the correction (prefilled from the corrected result) and the
    gold answer (prefilled from the gold, else from the result)."""
    kind = get_kind(project.kind)
    if kind.answer_form is None:
        return {"correction_form": None, "gold_form": None}
    effective = {**record, **(record.get("override") or {})} if record else None
    as_answer = kind.result_as_answer(effective, task.payload) if effective and kind.result_as_answer else None
    return {"correction_form": kind.answer_form(task.payload, as_answer) if record else None,
            "gold_form": kind.answer_form(task.payload, gold or as_answer)}


def task_review(session: Session, project: Project, task: Task) -> dict[str, Any]:
    """A task as the task page shows it: its answers, the latest run's record, gold and the scene."""
    kind = get_kind(project.kind)
    run = consolidate.latest(session, project.id)
    record = results_store.get(session, run.id, task.id) if run else None
    answers = task_answers(session, project.id, [task.id]).get(task.id, [])
    for a in answers:
        a["summary"] = kind.answer_summary(a["answer"].answer, task.payload)
        a["seconds"] = answer_seconds(a["answer"])
    gold = session.get(GoldAnswer, task.id)
    return {"run": run, "result": record, "answers": answers, "gold": gold,
            "gold_summary": kind.answer_summary(gold.answer, task.payload) if gold else None,
            "summary": kind.result_summary(record, task.payload), "confidence": kind.confidence(record),
            "scene": kind.scene(task.payload, [a["answer"].answer for a in answers if a["counts_as_vote"]], record),
            "override_hint": kind.override_hint}
