"""Consolidation runs: the project's counted votes → consolidation/ models → per-task results.

Votes that count: submitted or approved answers of workers who are not blocked (a blocked worker's
answers stay in the database and in `votes.jsonl`, but never move a label).
"""
from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime
from typing import Any, Callable

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

import consolidation as cons
from annotation_tasks import get_kind
from app.models import Answer, Assignment, Consolidation, Project, Task, Worker
from app.services.errors import Invalid, NotFound


@dataclass
class Votes:
    task_ids: list[int]
    workers: list[str]
    answers: list[dict]


def counted_votes(session: Session, project_id: int) -> Votes:
    rows = session.execute(
        select(Answer.task_id, Worker.source, Worker.external_id, Answer.answer)
        .join(Worker, Worker.id == Answer.worker_id)
        .join(Assignment, Assignment.id == Answer.assignment_id)
        .where(Answer.project_id == project_id, Assignment.status.in_(("submitted", "approved")),
               Worker.blocked.is_(False))
        .order_by(Answer.id)
    ).all()
    return Votes([r[0] for r in rows], [f"{r[1]}:{r[2]}" for r in rows], [r[3] for r in rows])


# What one answer votes, for the kinds whose answer is a single label.
LABEL_OF: dict[str, Callable[[dict], Any]] = {
    "pairwise_depth": lambda a: int(a["closer"]),
}


def _labels(kind: str, answers: list[dict]) -> list:
    try:
        extract = LABEL_OF[kind]
    except KeyError:
        raise Invalid(f"task kind {kind!r} has no single-label answer for this method") from None
    return [extract(a) for a in answers]


def _label_results(model, extra: Callable[[int], dict] | None = None) -> dict[int, dict]:
    out = {}
    for i, task in enumerate(np.asarray(model.tasks_).tolist()):
        label = model.labels_[i]
        label = label.item() if hasattr(label, "item") else label
        rec: dict[str, Any] = {"label": label}
        proba = getattr(model, "proba_", None)
        if proba is not None:
            row = np.asarray(proba[i], dtype=float)
            rec["confidence"] = float(row.max()) if row.ndim else float(max(row, 1 - row))
            if row.ndim and row.size == 2:
                rec["prob"] = float(row[1])
        if extra:
            rec.update(extra(i))
        out[int(task)] = rec
    return out


def _skills(model) -> dict[str, Any]:
    skills = getattr(model, "skills_", None)
    if skills is None:
        return {}
    return {str(w): (None if s is None or (isinstance(s, float) and np.isnan(s)) else float(s))
            for w, s in zip(np.asarray(model.workers_).tolist(), np.asarray(skills, dtype=float).tolist())}


def _binary_online(kind: str, votes: Votes, params: dict) -> tuple[dict, dict]:
    model = cons.OnlineBinary(**params).fit(votes.task_ids, votes.workers, _labels(kind, votes.answers))
    n_votes = np.bincount(np.unique(votes.task_ids, return_inverse=True)[1])

    def extra(i: int) -> dict:
        prob = float(model.prob_[i])
        label = int(model.labels_[i])
        return {"prob": prob, "risk": prob * (1 - label) + (1 - prob) * label, "n_votes": int(n_votes[i])}

    skills = {str(w): {"tpr": float(a), "tnr": float(b)}
              for w, a, b in zip(np.asarray(model.workers_).tolist(), model.tpr_, model.tnr_)}
    return _label_results(model, extra), skills


def _label_model(factory):
    def run(kind: str, votes: Votes, params: dict) -> tuple[dict, dict]:
        labels = _labels(kind, votes.answers)
        model = factory(**params).fit(votes.task_ids, votes.workers, labels)
        results = _label_results(model)
        for rec in results.values():
            if rec.get("prob") is not None:
                lab = rec["label"]
                rec["risk"] = rec["prob"] * (1 - lab) + (1 - rec["prob"]) * lab if lab in (0, 1) else None
        return results, _skills(model)
    return run


def _interactions_kofn(kind: str, votes: Votes, params: dict) -> tuple[dict, dict]:
    k = int(params.get("k", 3))
    objects = cons.SetKofN(k=k).fit(votes.task_ids, votes.workers,
                                    [a.get("interactions", []) for a in votes.answers])
    flags = cons.KofN(k=k).fit(votes.task_ids, votes.workers, [bool(a.get("occluded")) for a in votes.answers])
    results = {}
    for i, task in enumerate(np.asarray(objects.tasks_).tolist()):
        n = int(objects.n_votes_[i])
        results[int(task)] = {
            "object_ids": [int(x) for x in objects.labels_[i]],
            "votes": {str(key): int(c) for key, c in sorted(objects.counts_[i].items())},
            "levels": {str(a): [int(x) for x in ids] for a, ids in objects.levels_[i].items()},
            "occluded": bool(flags.labels_[i]),
            "occluded_votes": int(flags.n_positive_[i]),
            "n_votes": n,
            "k": k,
        }
    return results, _skills(objects)


def _actions_agreement(kind: str, votes: Votes, params: dict) -> tuple[dict, dict]:
    k = int(params.get("k", 2))
    actions = cons.MultiLabelAgreement(k=k).fit(
        votes.task_ids, votes.workers, [a.get("visual_actions", []) for a in votes.answers])
    adverbs = cons.MultiLabelAgreement(k=k).fit(
        votes.task_ids, votes.workers, [a.get("adverbs", []) for a in votes.answers])
    adverb_index = {t: i for i, t in enumerate(np.asarray(adverbs.tasks_).tolist())}
    results = {}
    for i, task in enumerate(np.asarray(actions.tasks_).tolist()):
        j = adverb_index[task]
        results[int(task)] = {
            "n_votes": int(actions.n_votes_[i]),
            "action_votes": {str(key): int(c) for key, c in sorted(actions.counts_[i].items())},
            "adverb_votes": {str(key): int(c) for key, c in sorted(adverbs.counts_[j].items())},
            # The ids at the chosen agreement level k (default: 2 of 3); the export keeps every level.
            "visual_actions": [int(x) for x in actions.labels_[i]],
            "adverbs": [int(x) for x in adverbs.labels_[j]],
            "k": k,
        }
    return results, _skills(actions)


def _circular(kind: str, votes: Votes, params: dict) -> tuple[dict, dict]:
    model = cons.CircularMean(**params).fit(votes.task_ids, votes.workers,
                                            [float(a["angle_deg"]) for a in votes.answers])
    results = {int(t): {"angle_avg": float(model.labels_[i]), "angle_dev": float(model.std_[i]),
                        "n_votes": int(model.n_votes_[i])}
               for i, t in enumerate(np.asarray(model.tasks_).tolist())}
    return results, _skills(model)


def _ranking(factory):
    def run(kind: str, votes: Votes, params: dict) -> tuple[dict, dict]:
        model = factory(**params).fit(votes.task_ids, votes.workers, [a["order"] for a in votes.answers])
        results = {int(t): {"consensus_order": [str(x) for x in model.labels_[i]],
                            "position_agreement": [float(x) for x in model.position_agreement_[i]],
                            "n_workers": int(model.n_workers_[i])}
                   for i, t in enumerate(np.asarray(model.tasks_).tolist())}
        return results, _skills(model)
    return run


def _part_clicks(kind: str, votes: Votes, params: dict) -> tuple[dict, dict]:
    from consolidation.part_clicks import part_clicks_results

    results, model = part_clicks_results(votes.task_ids, votes.workers, votes.answers, **params)
    return {int(t): r for t, r in results.items()}, _skills(model)


METHODS: dict[str, dict[str, Callable[[str, Votes, dict], tuple[dict, dict]]]] = {
    "binary": {"online": _binary_online, "mv": _label_model(cons.MajorityVote), "ds": _label_model(cons.DawidSkene),
               "ds1": _label_model(cons.OneCoinDawidSkene)},
    "set": {"kofn": _interactions_kofn},
    "multilabel": {"agreement_levels": _actions_agreement},
    "angle": {"circular": _circular},
    "ranking": {"kemeny": _ranking(cons.KemenyRanking), "borda": _ranking(cons.BordaRanking)},
    "keypoints": {"part_clicks": _part_clicks},
}


def methods_for(kind_name: str) -> dict[str, Callable]:
    return METHODS.get(get_kind(kind_name).answer_type, {})


def compute(session: Session, project: Project, method: str | None, params: dict | None) -> tuple[str, dict, dict]:
    """(method, per-task results, per-worker skills) of a project's counted votes; no writes."""
    available = methods_for(project.kind)
    method = method or get_kind(project.kind).default_method
    if method not in available:
        raise Invalid([{"loc": ["body", "method"], "msg": f"method {method!r} does not apply to kind "
                        f"{project.kind!r}; choose one of {sorted(available)}", "type": "value_error"}])
    votes = counted_votes(session, project.id)
    if not votes.task_ids:
        return method, {}, {}
    params = dict(params or {})
    if method == "part_clicks" and project.adaptive:
        # "finished" in the results must mean what stopped the leasing: the project's own policy.
        for key in ("min_risk", "min_votes", "max_votes"):
            if key in project.adaptive:
                params.setdefault(key, project.adaptive[key])
    try:
        results, skills = available[method](project.kind, votes, params)
    except TypeError as exc:
        raise Invalid([{"loc": ["body", "params"], "msg": f"bad parameters for {method}: {exc}",
                        "type": "value_error"}]) from None
    return method, results, skills


def start(session: Session, project: Project, method: str | None, params: dict | None, now: datetime) -> Consolidation:
    method = method or get_kind(project.kind).default_method
    if method not in methods_for(project.kind):
        compute(session, project, method, params)  # raises the 422 with the choices
    run = Consolidation(project_id=project.id, method=method, params=dict(params or {}), status="pending",
                        results={}, worker_skills={}, created_at=now)
    session.add(run)
    session.commit()
    return run


def execute(make_session, consolidation_id: int, now: Callable[[], datetime]) -> None:
    """Background part of a run: compute and store, or record the error."""
    with make_session() as session:
        run = session.get(Consolidation, consolidation_id)
        project = session.get(Project, run.project_id)
        run.status = "running"
        session.commit()
        try:
            _, results, skills = compute(session, project, run.method, run.params)
        except Exception as exc:  # stored on the run so that the admin sees why it failed
            run.status = "failed"
            run.error = f"{type(exc).__name__}: {exc}"
            session.commit()
            return
        run.results = {str(k): v for k, v in results.items()}
        run.worker_skills = skills
        run.status = "done"
        run.finished_at = now()
        _store_worker_skills(session, project.id, skills)
        session.commit()


def _store_worker_skills(session: Session, project_id: int, skills: dict) -> None:
    if not skills:
        return
    for worker in session.scalars(select(Worker).join(Answer, Answer.worker_id == Worker.id)
                                  .where(Answer.project_id == project_id).distinct()):
        key = f"{worker.source}:{worker.external_id}"
        if key in skills:
            worker.skill = {**(worker.skill or {}), str(project_id): skills[key]}


def run_now(session: Session, project: Project, method: str | None = None, params: dict | None = None,
            now: datetime | None = None) -> Consolidation:
    """Start and finish a run in this session (builds advance with it)."""
    from app.clock import utcnow

    now = now or utcnow()
    method, results, skills = compute(session, project, method, params)
    run = Consolidation(project_id=project.id, method=method, params=dict(params or {}), status="done",
                        results={str(k): v for k, v in results.items()}, worker_skills=skills, created_at=now,
                        finished_at=now)
    session.add(run)
    _store_worker_skills(session, project.id, skills)
    session.flush()
    return run


def get(session: Session, project_id: int, consolidation_id: int) -> Consolidation:
    run = session.get(Consolidation, consolidation_id)
    if run is None or run.project_id != project_id:
        raise NotFound(f"consolidation {consolidation_id} not found in project {project_id}")
    return run


def latest(session: Session, project_id: int) -> Consolidation | None:
    return session.scalars(select(Consolidation).where(Consolidation.project_id == project_id,
                                                       Consolidation.status == "done")
                           .order_by(Consolidation.id.desc()).limit(1)).first()


def task_payloads(session: Session, project_id: int) -> dict[int, Task]:
    return {t.id: t for t in session.scalars(select(Task).where(Task.project_id == project_id))}
