"""Leasing: a worker session gets the next task of a project, and the part of a crowd service that must
never over-assign.

Invariant: for every task, `active leases + counted answers <= required_answers`, and a worker holds at
most one assignment per task. PostgreSQL: candidate task rows are locked with FOR UPDATE SKIP LOCKED and
the slot count is re-read after the lock (a fresh READ COMMITTED snapshot); SQLite: every write
transaction is BEGIN IMMEDIATE (see app/db.py), so the whole lease runs alone.

Two paths, one set of rules: `lease_in` takes one request at a time and handles everything; `lease_many`
(PostgreSQL) places a batch's common requests with a few statements for all of them. `lease_obstacles`
says why a request cannot take the common path, for both.
"""
from __future__ import annotations

import random
from dataclasses import dataclass
from datetime import datetime, timedelta
from enum import StrEnum
from typing import Any

from sqlalchemy.orm import Session

from app.security import hash_token, new_assignment_id, new_submit_token
from app.services.errors import Conflict, Forbidden, NotFound, ServiceError, TooMany, Unauthorized
from app.statuses import ProjectStatus
from app.worker_core import lease_order, practice
from app.worker_core.requests import Lease, LeaseRequest
from app.worker_core.sessions import CREDENTIAL_REQUIRED
from app.worker_core.worker_sql import (
    CANDIDATES_PER_ROUND,
    LEASE_CONTEXT_WIDTH,
    MIN_BATCH,
    Dialect,
    RetryLater,
    WorkerTx,
    candidates_sql,
    in_session,
)

MAX_SKIPPED = 64
PLACE_ROUNDS = 3  # reads of the lease order a batch makes, each without the tasks others held in the last
LEASE_ALONE = object()  # `lease_many` did not place this request: lease it with `lease_in`

__all__ = ["LEASE_ALONE", "MIN_BATCH", "Lease", "LeaseRequest", "lease_in", "lease_many", "lease_next",
           "lease_obstacles"]


@dataclass(frozen=True)
class LeaseContext:
    """What a lease needs to know of its project and of the session presented (the `LEASE_CONTEXT_COLUMNS`
    of a row), and whether that session's worker holds a live lease of the project."""
    kind: str | None  # None: no such project
    lease_seconds: int
    status: str
    config: dict[str, Any]
    worker_id: int | None
    blocked: bool
    session_id: int | None
    session_project: int | None
    address_cap: int | None
    client_ip: str | None
    holds_lease: bool
    person_id: int | None = None  # the person an admin linked this identity to (app/services/persons.py)

    @classmethod
    def of(cls, row, dialect: Dialect, holds_lease: bool) -> LeaseContext:
        (kind, lease_seconds, status, config, worker_id, blocked, session_id, session_project, cap, ip,
         person_id) = row[:LEASE_CONTEXT_WIDTH]
        return cls(kind, lease_seconds, status, dialect.read_json(config) or {}, worker_id, blocked, session_id,
                   session_project, cap, ip, holds_lease, person_id)

    @property
    def gold_rate(self) -> float:
        return float(self.config.get("gold_rate", 0) or 0)


class LeaseObstacle(StrEnum):
    """Why a lease request cannot take the common path; `lease_in` handles each."""
    NOT_ACTIVE = "the project is not active: nothing to lease"
    HOLDS_LEASE = "the worker holds a live lease of the project: it is resumed under a new token"
    CAPPED = "a per-worker task cap or a per-address lease cap applies: counted first"
    MIXES_GOLD = "the project mixes in gold tasks: gold first or last, by chance"
    OWN_ORDER = "the project has a lease order of its own (config.lease_order, worker_core/lease_order.py)"
    LINKED = ("the identity is linked to others of one person: their tasks are left out and counted against "
              "max_tasks_per_worker too")
    QUALIFICATION = ("the project leases only to workers who passed its practice round "
                     "(config.qualification_min_correct, worker_core/practice.py): their score is read first")


def lease_obstacles(project_id: int, ctx: LeaseContext) -> frozenset[LeaseObstacle]:
    """Why this request cannot take the common path (the first task of the lease order with a free slot
    that the worker has not had): the one place of these rules, for `lease_in` and `lease_many` alike.
    Raises what the request gets (no such project: 404; no or unknown credential: 401; a session of
    another project or a blocked worker: 403). Empty: the common path."""
    if ctx.kind is None:
        raise NotFound(f"project {project_id} not found")
    if ctx.session_id is None:
        raise Unauthorized(CREDENTIAL_REQUIRED)
    if ctx.session_project != project_id:
        raise Forbidden("this worker session belongs to another project")
    if ctx.blocked:
        raise Forbidden("this worker is blocked from this service")
    if ctx.status != ProjectStatus.ACTIVE:
        return frozenset({LeaseObstacle.NOT_ACTIVE})
    obstacles = set()
    if ctx.holds_lease:
        obstacles.add(LeaseObstacle.HOLDS_LEASE)
    if ctx.address_cap is not None or ctx.config.get("max_tasks_per_worker"):
        obstacles.add(LeaseObstacle.CAPPED)
    if ctx.gold_rate > 0:
        obstacles.add(LeaseObstacle.MIXES_GOLD)
    if not lease_order.is_default(ctx.config):
        obstacles.add(LeaseObstacle.OWN_ORDER)
    if ctx.person_id is not None:
        obstacles.add(LeaseObstacle.LINKED)
    if practice.qualifies(ctx.config):
        obstacles.add(LeaseObstacle.QUALIFICATION)
    return frozenset(obstacles)


def used_slots(tx: WorkerTx, task_id: int, now: datetime, exclude_assignment: str | None = None) -> int:
    """Active leases plus counted answers of a task, read fresh."""
    params = {"tid": task_id, "now": tx.dialect.when(now)}
    exclude = ""
    if exclude_assignment is not None:
        params["exclude"] = exclude_assignment
        exclude = " AND id <> :exclude"
    return tx.run("used_slots", params, exclude).fetchone()[0]


def _within_caps(tx: WorkerTx, project_id: int, ctx: LeaseContext, now_db) -> bool:
    """`lease_in`'s counts for CAPPED: False when the worker reached the project's task cap (nothing more
    for them); raises TooMany when the address holds its cap of active leases."""
    cap = ctx.config.get("max_tasks_per_worker")
    if cap:
        done = (tx.first("worker_tasks", {"wid": ctx.worker_id, "pid": project_id, "now": now_db}) if ctx.person_id
                is None else tx.first("person_tasks", {"person": ctx.person_id, "pid": project_id, "now": now_db}))
        if done[0] >= int(cap):
            return False
    if ctx.address_cap is not None and tx.first("address_leases", {"pid": project_id, "ip": ctx.client_ip,
                                                                    "now": now_db})[0] >= ctx.address_cap:
        raise TooMany(f"this address holds {ctx.address_cap} active leases of this project already: answer or "
                      "return one first")
    return True


def lease_in(tx: WorkerTx, request: LeaseRequest) -> Lease | None:
    """Lease the next task of a project to the worker of the session whose token hashes to
    `request.credential_hash`, in `tx`, or None when nothing is left for them.

    Raises RetryLater when every free slot is locked by transactions in flight (PostgreSQL only)."""
    project_id, now = request.project_id, request.now
    when = tx.dialect.when
    now_db = when(now)
    params = {"pid": project_id, "th": request.credential_hash or "", "now": now_db}
    found = tx.first("project_session_held" if tx.postgres else "project_and_session", params)
    if found is None:
        raise NotFound(f"project {project_id} not found")
    # A worker who reloads the page resumes the lease they hold instead of taking a second slot (PostgreSQL
    # reads it with the context, in one round trip: SQLite has no LATERAL).
    if tx.postgres:
        held = found[LEASE_CONTEXT_WIDTH:] if found[LEASE_CONTEXT_WIDTH] is not None else None
    elif found[4] is not None:
        held = tx.first("held_lease", {"pid": project_id, "wid": found[4], "now": now_db})
    else:
        held = None
    ctx = LeaseContext.of(found, tx.dialect, held is not None)
    obstacles = lease_obstacles(project_id, ctx)
    if LeaseObstacle.NOT_ACTIVE in obstacles:
        return None
    kind, worker_id, session_id = ctx.kind, ctx.worker_id, ctx.session_id
    assert kind is not None  # lease_obstacles raised otherwise
    if LeaseObstacle.QUALIFICATION in obstacles:
        stored = {key: bool(correct) for key, correct in
                  tx.run("practice_results", {"pid": project_id, "wid": worker_id}).fetchall()}
        practice.refuse_unqualified(project_id, ctx.config, stored)

    if held is not None:
        # Only the session that took it may resume it (a lease from before sessions, or another's, is not
        # handed over).
        assignment_id, task_id, expires_at, payload_json, task_external_id, held_session = held
        if held_session != session_id:
            raise Conflict("this worker's lease belongs to another session")
        token = new_submit_token()
        tx.run("new_token", {"aid": assignment_id, "token_hash": hash_token(token)})
        return Lease(assignment_id, token, tx.dialect.read_when(expires_at), task_id, kind, payload_json,
                     project_id, task_external_id)
    if LeaseObstacle.CAPPED in obstacles and not _within_caps(tx, project_id, ctx, now_db):
        return None

    gold_rate = ctx.gold_rate
    prefer_gold = gold_rate > 0 and (request.rng or random).random() < gold_rate
    orders_key = lease_order.orders_key(ctx.config,
                                         "gold_first" if prefer_gold else "gold_last" if gold_rate > 0 else "plain")
    # On SQLite the whole lease runs alone (BEGIN IMMEDIATE): the candidate query is already exact. On
    # PostgreSQL the locked rows are counted again with a fresh snapshot.
    recount = tx.postgres
    # One vote per task per person: a linked identity leaves out the tasks of all the person's identities
    # (on PostgreSQL read again after the lock, in the insert).
    person = ctx.person_id if LeaseObstacle.LINKED in obstacles else None
    insert = ("insert_assignment" if not recount else "insert_assignment_if_room" if person is None
              else "insert_assignment_if_room_person")
    expires_at = now + timedelta(seconds=ctx.lease_seconds)
    skip: list[int] = []
    while True:
        params = {"pid": project_id, "wid": worker_id, "now": now_db, **{f"s{i}": s for i, s in enumerate(skip)}}
        if person is not None:
            params["person"] = person
        template = candidates_sql(orders_key, len(skip), person is not None)
        tx.cursor.execute(tx.dialect.sql(template), params)
        rows = tx.cursor.fetchall()
        for task_id, required, payload_json, task_external_id in rows:
            token = new_submit_token()
            assignment_id = new_assignment_id(now)
            values = {"aid": assignment_id, "pid": project_id, "tid": task_id, "wid": worker_id, "sid": session_id,
                      "token_hash": hash_token(token), "now": now_db, "expires": when(expires_at), "required": required}
            if insert == "insert_assignment_if_room_person":
                values["person"] = person
            tx.run(insert, values)
            if tx.cursor.rowcount == 0:
                if recount and (used_slots(tx, task_id, now) >= required or (
                        person is not None and tx.first("person_had_task", {"tid": task_id, "person": person}))):
                    skip.append(task_id)  # its last slot, or the person's vote, went to a transaction meanwhile
                    continue
                # The same worker leased this task from another process at the same moment (PostgreSQL
                # waited for that transaction): start over, which finds and resumes that lease.
                return lease_in(tx, request)
            return Lease(assignment_id, token, expires_at, task_id, kind, payload_json, project_id,
                         task_external_id)
        if len(rows) == CANDIDATES_PER_ROUND and len(skip) < MAX_SKIPPED:
            continue  # every candidate of this round was full; look further
        if tx.first("awaiting_decision", {"pid": project_id}) is not None:
            raise RetryLater()  # a task the refit job is about to decide may open a slot: not "nothing left"
        if not tx.postgres:
            return None
        # Nothing unlocked is left. Tasks locked by other leases in flight may still have a slot once those
        # commit: only answer "nothing left" when no eligible task exists at all.
        tx.cursor.execute(tx.dialect.sql(template).replace(" FOR UPDATE SKIP LOCKED", ""), params)
        if tx.cursor.fetchone() is None:
            return None
        raise RetryLater()


def lease_many(tx: WorkerTx, requests: list[LeaseRequest]) -> list[Lease | object]:
    """PostgreSQL: the next lease of each request with a few statements for all of them (one read of every
    project and worker, then per project a read of the lease order and a lock of the tasks chosen, again
    without the tasks other transactions hold, and one insert), where `lease_in` takes three statements a
    request. The tasks are chosen in the requests' order as `lease_in` one after the other would: the
    first task of the lease order with a free slot that the worker has not had. Anything but that common
    case comes back as LEASE_ALONE (a request with any `lease_obstacles` or an error, the same worker twice,
    a task filled meanwhile, no candidate left, fewer than MIN_BATCH requests), for the caller to run
    through `lease_in` afterwards, in order: it has the rules for all of them."""
    out: list[Lease | object] = [LEASE_ALONE] * len(requests)
    if not tx.postgres or len(requests) < MIN_BATCH:
        return out
    when = tx.dialect.when
    rows = tx.run("many_project_worker_held", {
        "pids": [r.project_id for r in requests], "hashes": [r.credential_hash or "" for r in requests],
        "nows": [when(r.now) for r in requests]}).fetchall()
    by_project: dict[int, list[tuple[int, str, int, int]]] = {}  # project -> (request index, kind, lease s, worker)
    sessions: dict[int, int] = {}  # request index -> its session
    seen_workers: set[tuple[int, int]] = set()
    for i, (request, row) in enumerate(zip(requests, rows)):
        ctx = LeaseContext.of(row, tx.dialect, holds_lease=row[LEASE_CONTEXT_WIDTH] is not None)
        if request.rng is not None or not _common(request.project_id, ctx):
            continue
        if (request.project_id, ctx.worker_id) in seen_workers:
            continue  # the same worker twice: the second resumes the first's lease, through `lease_in`
        assert ctx.kind is not None and ctx.worker_id is not None and ctx.session_id is not None
        seen_workers.add((request.project_id, ctx.worker_id))
        sessions[i] = ctx.session_id
        by_project.setdefault(request.project_id, []).append((i, ctx.kind, ctx.lease_seconds, ctx.worker_id))
    for project_id, wanted in by_project.items():
        _place_leases(tx, project_id, wanted, requests, out, sessions)
    return out


def _common(project_id: int, ctx: LeaseContext) -> bool:
    """No `lease_obstacles` (what they raise or return otherwise, `lease_in` will)."""
    try:
        return not lease_obstacles(project_id, ctx)
    except ServiceError:
        return False


def _place_leases(tx: WorkerTx, project_id: int, wanted: list[tuple[int, str, int, int]],
                  requests: list[LeaseRequest], out: list, sessions: dict[int, int]) -> None:
    """Choose, lock and insert one project's leases. A task another transaction holds is left out and its
    requests choose again from the lease order without it, up to PLACE_ROUNDS times (concurrent batches
    go for the same first tasks); one insert at the end."""
    when = tx.dialect.when
    earliest = min(requests[i].now for i, *_ in wanted)  # the most leases still active: the fewest free slots
    taken: dict[int, int] = {}  # task -> leases placed on it in this batch
    ours: set[int] = set()  # tasks this transaction has locked
    held: set[int] = set()  # tasks another transaction holds
    placed = []  # (request index, kind, lease seconds, worker, candidate row, leases of its task before it)
    pending = wanted
    for _ in range(PLACE_ROUNDS):
        candidates = tx.run("many_candidates", {
            "pid": project_id, "now": when(earliest), "wids": [w for *_, w in pending], "skip": sorted(held),
            "limit": 2 * len(pending) + 2}).fetchall()  # spares, for the workers who did the first ones
        chosen = []
        for i, kind, lease_seconds, worker_id in pending:
            for row in candidates:
                task_id, required, _, _, used, had = row
                if used + taken.get(task_id, 0) < required and worker_id not in had:
                    chosen.append((i, kind, lease_seconds, worker_id, row, taken.get(task_id, 0)))
                    taken[task_id] = taken.get(task_id, 0) + 1
                    break
        new = {c[4][0] for c in chosen} - ours
        if new:
            got = {row[0] for row in tx.run("lock_tasks", {"ids": sorted(new)}).fetchall()}
            ours |= got
            held |= new - got
            for task_id in new - got:
                del taken[task_id]  # all of its placements go, so the counts of the others stay right
        placed += [c for c in chosen if c[4][0] in ours]
        pending = [c[:4] for c in chosen if c[4][0] not in ours]
        if not pending:
            break
    if not placed:
        return
    leases = []
    for i, kind, lease_seconds, worker_id, row, k in placed:
        now = requests[i].now
        task_id, required, payload_json, task_external_id, _, _ = row
        lease = Lease(new_assignment_id(now), new_submit_token(), now + timedelta(seconds=lease_seconds), task_id,
                      kind, payload_json, project_id, task_external_id)
        leases.append((i, k, lease, worker_id, required))
    stored = {r[0] for r in tx.run("insert_assignments_if_room", {
        "aids": [lease.assignment_id for _, _, lease, _, _ in leases],
        "pids": [project_id] * len(leases),
        "tids": [lease.task_id for _, _, lease, _, _ in leases],
        "wids": [w for *_, w, _ in leases],
        "sids": [sessions[i] for i, *_ in leases],
        "token_hashes": [hash_token(lease.submit_token) for _, _, lease, _, _ in leases],
        "nows": [when(requests[i].now) for i, *_ in leases],
        "expires": [when(lease.expires_at) for _, _, lease, _, _ in leases],
        "ks": [k for _, k, *_ in leases],
        "required": [required for *_, required in leases]}).fetchall()}
    for i, _, lease, _, _ in leases:
        if lease.assignment_id in stored:
            out[i] = lease


def lease_next(session: Session, project_id: int, credential_hash: str | None, now: datetime,
               rng: random.Random | None = None) -> Lease | None:
    """`lease_in` in the session's own transaction (for the pages and scripts)."""
    return in_session(session, lease_in, LeaseRequest(project_id, credential_hash, now, rng))
