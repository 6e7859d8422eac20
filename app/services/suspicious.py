"""Sybil and collusion signals of a project, for an admin to look at (nothing here blocks anyone): worker
ids whose sessions share an address or a user agent, and pairs of workers who agree far more often than
the project's workers do, at a speed no careful person keeps up. Blocking them (`POST /workers/{id}/block`)
takes their answers out of consolidation; a run's `exclude_suspicious` leaves them out of that run only
(app/services/consolidate/exclusion.py)."""
from __future__ import annotations

import json
import statistics
from collections import defaultdict
from itertools import combinations

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.models import Answer, Project, Worker, WorkerSession
from app.security import escaped_id
from app.services.errors import NotFound


def suspicious(session: Session, project_id: int, *, min_shared: int = 5, fast_seconds: float = 3.0,
               margin: float = 0.3, max_pairs: int = 200) -> dict:
    if session.get(Project, project_id) is None:
        raise NotFound(f"project {project_id} not found")
    names = {wid: (source, eid) for wid, source, eid in session.execute(
        select(Worker.id, Worker.source, Worker.external_id).join(WorkerSession, WorkerSession.worker_id == Worker.id)
        .where(WorkerSession.project_id == project_id))}

    def who(wid: int) -> dict:
        source, eid = names.get(wid, ("?", "?"))
        return {"id": wid, "worker_id": eid, "shown_as": escaped_id(eid), "source": source}

    groups: dict[str, dict[str, set[int]]] = {"address": defaultdict(set), "user_agent": defaultdict(set)}
    for wid, ip, agent in session.execute(select(WorkerSession.worker_id, WorkerSession.client_ip,
                                                 WorkerSession.user_agent)
                                          .where(WorkerSession.project_id == project_id)):
        if ip:
            groups["address"][ip].add(wid)
        if agent:
            groups["user_agent"][agent].add(wid)
    shared = {kind: [{"value": value, "workers": [who(w) for w in sorted(ws)]}
                     for value, ws in sorted(found.items(), key=lambda kv: -len(kv[1])) if len(ws) > 1]
              for kind, found in groups.items()}

    # Each worker's answers by task, with the seconds each took.
    by_task: dict[int, dict[int, str]] = defaultdict(dict)
    seconds: dict[int, list[float]] = defaultdict(list)
    for task_id, wid, answer, started, submitted, active_ms in session.execute(
            select(Answer.task_id, Answer.worker_id, Answer.answer, Answer.started_at, Answer.submitted_at,
                   Answer.active_ms).where(Answer.project_id == project_id)):
        by_task[task_id][wid] = json.dumps(answer, sort_keys=True)
        seconds[wid].append(active_ms / 1000 if active_ms is not None else (submitted - started).total_seconds())
    agree: dict[tuple[int, int], list[int]] = defaultdict(lambda: [0, 0])  # pair -> [agreed, shared]
    for answers in by_task.values():
        for a, b in combinations(sorted(answers), 2):
            counts = agree[(a, b)]
            counts[0] += answers[a] == answers[b]
            counts[1] += 1
    total_agreed = sum(c[0] for c in agree.values())
    total_shared = sum(c[1] for c in agree.values())
    baseline = total_agreed / total_shared if total_shared else 0.0
    pairs = []
    for (a, b), (agreed, n) in agree.items():
        if n < min_shared:
            continue
        rate = agreed / n
        speed = max(statistics.median(seconds[a]), statistics.median(seconds[b]))
        if rate >= min(1.0, baseline + margin) and speed < fast_seconds:
            pairs.append({"workers": [who(a), who(b)], "shared_tasks": n, "agreement": round(rate, 3),
                          "median_seconds": round(speed, 2)})
    pairs.sort(key=lambda p: (-p["agreement"], -p["shared_tasks"]))
    flagged = sorted({w["id"] for kind in shared.values() for g in kind for w in g["workers"]} |
                     {w["id"] for p in pairs for w in p["workers"]})
    return {"project_id": project_id, "shared_address": shared["address"], "shared_user_agent": shared["user_agent"],
            "fast_agreeing_pairs": pairs[:max_pairs], "baseline_agreement": round(baseline, 3),
            "worker_ids": flagged}
