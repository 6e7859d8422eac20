"""Leasing, answering and returning: the part of a crowd service that must never over-assign.

Invariant: for every task, `active leases + counted answers <= required_answers`, and a worker holds at
most one assignment per task. PostgreSQL: candidate task rows are locked with FOR UPDATE SKIP LOCKED and
the slot count is re-read after the lock (a fresh READ COMMITTED snapshot); SQLite: every write
transaction is BEGIN IMMEDIATE (see app/db.py), so the whole lease runs alone.

`lease_in` and `answer_in` do their work inside a transaction someone else opened and commits (the
worker routes' group commit in app/dispatch.py runs many of them per transaction); `lease_next` and
`submit_answer` are the same work in a Session's own transaction, for the pages and scripts.
"""
from __future__ import annotations

import functools
import hmac
import json
import random
import re
import time
from dataclasses import dataclass
from datetime import datetime, timedelta, timezone
from typing import Any

from pydantic import ValidationError
from sqlalchemy import Connection, func, select
from sqlalchemy.orm import Session

from annotation_tasks import AnswerInvalid, get_kind
from app.models import Assignment, Project, Task, Worker, WorkerSession
from app.security import hash_token, new_assignment_id, new_submit_token, new_worker_token, token_matches
from app.services import lease_policy
from app.services.errors import Conflict, Forbidden, Invalid, NotFound, ServiceError, TooMany, Unauthorized

COUNTED = ("submitted", "approved")
# One candidate a round: on PostgreSQL every row the query returns stays locked until the batch commits,
# and seven spare locked tasks per lease made other batches' answers wait for them.
CANDIDATES_PER_ROUND = 1
MAX_SKIPPED = 64
MAX_LEASE_ROUNDS = 200


@dataclass
class Lease:
    assignment_id: str
    submit_token: str
    expires_at: datetime
    task_id: int
    kind: str
    payload_json: str  # the stored JSON text, passed through to the response without a parse
    project_id: int
    external_id: str | None = None

    @property
    def payload(self) -> dict[str, Any]:
        return json.loads(self.payload_json)


@dataclass
class SubmitResult:
    status: str
    receipt: str
    task_complete: bool
    duplicate: bool = False
    project_id: int | None = None
    build_id: int | None = None
    worker: tuple[str, str] | None = None  # (source, external id) of the worker who answered
    credential_hash: str | None = None  # the session that answered (its next lease is that session's)


class RetryLater(Exception):
    """Every free slot is locked by other transactions in flight: lease again once they commit."""


class NeedsThread(Exception):
    """The operation needs the ORM (adaptive redundancy, gold, a build's next stage), which a
    transaction run on the event loop does not offer: run it again on a database thread."""


# ------------------------------------------------------------------------ the hot path's SQL -------
# The two hot paths run as fixed SQL on the DBAPI cursor of the transaction's connection: at thousands
# of requests per second SQLAlchemy's per-statement machinery (about 0.1 ms) costs more than SQLite's
# own work, and the ORM far more. The text is written once for both databases; `WorkerTx` adapts
# parameter style, row locks, JSON and datetimes to what SQLAlchemy's column types store.
# A task's slots as every lease counts them, written once: its active leases (with `t` the task), and
# its active leases plus counted answers (the recount after the lock, of the task id and time given).
_ACTIVE_LEASES = ("(SELECT count(*) FROM assignments l WHERE l.task_id = t.id AND l.status = 'leased' "
                  "AND l.expires_at > :now)")


def _used_slots(task_id: str, now: str) -> str:
    return (f"(SELECT count(*) FROM assignments u WHERE u.task_id = {task_id} AND (u.status IN ('submitted', "
            f"'approved') OR (u.status = 'leased' AND u.expires_at > {now})))")


# What an answer needs to know of its assignment, worker, task and project.
_ANSWER_CONTEXT = (
    "SELECT a.id, a.status, a.submit_token_hash, a.task_id, a.worker_id, a.project_id, a.leased_at, "
    "a.expires_at, w.blocked, w.flagged, t.payload, t.status, t.required_answers, t.answers_count, "
    "t.is_gold, p.kind, p.adaptive, p.build_id, w.source, w.external_id, s.token_hash "
    "FROM assignments a JOIN workers w ON w.id = a.worker_id "
    "JOIN tasks t ON t.id = a.task_id JOIN projects p ON p.id = a.project_id "
    "LEFT JOIN worker_sessions s ON s.id = a.session_id")

# What a lease needs to know of its project and of the session presented (`LEASE_CONTEXT` columns).
_LEASE_CONTEXT = ("p.kind, p.lease_seconds, p.status, p.config, s.worker_id, w.blocked, s.id, s.project_id, "
                  "s.address_lease_cap, s.client_ip")
_SESSION_OF = "LEFT JOIN worker_sessions s ON s.token_hash = {th} LEFT JOIN workers w ON w.id = s.worker_id"

_SQL = {
    "project_and_session": (
        f"SELECT {_LEASE_CONTEXT} FROM projects p {_SESSION_OF.format(th=':th')} WHERE p.id = :pid"),
    # PostgreSQL: the same and the lease the worker holds, in one round trip (SQLite has no LATERAL).
    "project_session_held": (
        f"SELECT {_LEASE_CONTEXT}, h.id, h.task_id, h.expires_at, CAST(ht.payload AS TEXT), ht.external_id, "
        f"h.session_id FROM projects p {_SESSION_OF.format(th=':th')} "
        "LEFT JOIN LATERAL (SELECT a.id, a.task_id, a.expires_at, a.session_id FROM assignments a "
        "WHERE a.project_id = p.id AND a.worker_id = s.worker_id AND a.status = 'leased' AND a.expires_at > :now "
        "ORDER BY a.leased_at LIMIT 1) h ON TRUE LEFT JOIN tasks ht ON ht.id = h.task_id WHERE p.id = :pid"),
    # The counts behind the caps, read only when a cap applies (`lease_rule` says when).
    "worker_tasks": (
        "SELECT count(*) FROM assignments WHERE worker_id = :wid AND project_id = :pid AND (status IN "
        "('submitted', 'approved') OR (status = 'leased' AND expires_at > :now))"),
    "address_leases": (
        "SELECT count(*) FROM worker_sessions s JOIN assignments a ON a.worker_id = s.worker_id "
        "AND a.project_id = s.project_id AND a.session_id = s.id WHERE s.project_id = :pid AND s.client_ip = :ip "
        "AND a.status = 'leased' AND a.expires_at > :now"),
    # First contact (`open_session_in`).
    "project_identity": "SELECT identity, config FROM projects WHERE id = :pid",
    "session_of_worker": "SELECT id FROM worker_sessions WHERE project_id = :pid AND worker_id = :wid",
    "address_sessions": "SELECT count(*) FROM worker_sessions WHERE project_id = :pid AND client_ip = :ip",
    "cap_address": "UPDATE worker_sessions SET address_lease_cap = :cap WHERE project_id = :pid AND client_ip = :ip",
    "insert_session": (
        "INSERT INTO worker_sessions (project_id, worker_id, token_hash, client_ip, user_agent, platform_study, "
        "platform_session, address_lease_cap, created_at) VALUES (:pid, :wid, :th, :ip, :ua, :study, :psession, "
        ":cap, :now) ON CONFLICT (project_id, worker_id) DO NOTHING"),
    "worker": "SELECT id, blocked, flagged FROM workers WHERE source = :source AND external_id = :eid",
    "insert_worker": (
        "INSERT INTO workers (source, external_id, blocked, flagged, skill, created_at) "
        "VALUES (:source, :eid, :no, :no, {json:skill}, :now) ON CONFLICT (source, external_id) DO NOTHING"),
    "held_lease": (
        "SELECT a.id, a.task_id, a.expires_at, CAST(t.payload AS TEXT), t.external_id, a.session_id "
        "FROM assignments a JOIN tasks t ON t.id = a.task_id "
        "WHERE a.project_id = :pid AND a.worker_id = :wid AND a.status = 'leased' AND a.expires_at > :now "
        "ORDER BY a.leased_at LIMIT 1"),
    "new_token": "UPDATE assignments SET submit_token_hash = :token_hash WHERE id = :aid",
    "used_slots": (
        "SELECT count(*) FROM assignments WHERE task_id = :tid AND (status IN ('submitted', 'approved') "
        "OR (status = 'leased' AND expires_at > :now)){exclude}"),
    "insert_assignment": (
        "INSERT INTO assignments (id, project_id, task_id, worker_id, session_id, status, submit_token_hash, "
        "leased_at, expires_at) VALUES (:aid, :pid, :tid, :wid, :sid, 'leased', :token_hash, :now, :expires) "
        "ON CONFLICT (task_id, worker_id) DO NOTHING"),
    # PostgreSQL: the slot count read again after the task row is locked, in the insert itself.
    "insert_assignment_if_room": (
        "INSERT INTO assignments (id, project_id, task_id, worker_id, session_id, status, submit_token_hash, "
        "leased_at, expires_at) SELECT :aid, :pid, :tid, :wid, :sid, 'leased', :token_hash, :now, :expires "
        f"WHERE {_used_slots(':tid', ':now')} < :required ON CONFLICT (task_id, worker_id) DO NOTHING"),
    # PostgreSQL: SKIP LOCKED, and the caller retries after its batch commits: a batch never waits for a
    # row lock while it holds others, so two processes' batches cannot deadlock on each other's tasks.
    "answer_context": f"{_ANSWER_CONTEXT} WHERE a.id = :aid{{lock:OF a, t SKIP LOCKED}}",
    # PostgreSQL, `answer_many`: the contexts of a batch's answers, each row locked or left out.
    "many_answer_contexts": f"{_ANSWER_CONTEXT} WHERE a.id = ANY(CAST(:aids AS TEXT[])) FOR UPDATE OF a, t SKIP LOCKED",
    "assignment_exists": "SELECT 1 FROM assignments WHERE id = :aid",
    "stored_answer": (
        "SELECT an.client_submission_id, t.status FROM answers an JOIN tasks t ON t.id = an.task_id "
        "WHERE an.assignment_id = :aid"),
    "expire": "UPDATE assignments SET status = 'expired' WHERE id = :aid",
    "insert_answer": (
        "INSERT INTO answers (assignment_id, project_id, task_id, worker_id, answer, client_submission_id, "
        "started_at, submitted_at, active_ms, flagged_fast) VALUES (:aid, :pid, :tid, :wid, {json:answer}, "
        ":csid, :started, :now, :active_ms, :flagged_fast)"),
    "mark_submitted": "UPDATE assignments SET status = 'submitted', submitted_at = :now WHERE id = :aid",
    "flag_worker": "UPDATE workers SET flagged = :yes, flag_reason = :reason WHERE id = :wid",
    "count_answer": (
        "UPDATE tasks SET answers_count = :count, status = :status, required_answers = :required WHERE id = :tid"),
    # PostgreSQL only (SQLite has no writes in WITH): insert_answer, mark_submitted and count_answer at once.
    "record_answer": (
        "WITH stored AS (INSERT INTO answers (assignment_id, project_id, task_id, worker_id, answer, "
        "client_submission_id, started_at, submitted_at, active_ms, flagged_fast) VALUES (:aid, :pid, :tid, :wid, "
        "{json:answer}, :csid, :started, :now, :active_ms, :flagged_fast)), "
        "submitted AS (UPDATE assignments SET status = 'submitted', submitted_at = :now WHERE id = :aid) "
        "UPDATE tasks SET answers_count = :count, status = :status, required_answers = :required WHERE id = :tid"),
    # PostgreSQL, `answer_many`: `record_answer` for many answers at once; a task answered more than once in
    # them is updated once, to its last count.
    "record_answers": (
        "WITH v AS (SELECT * FROM unnest(CAST(:aids AS TEXT[]), CAST(:pids AS BIGINT[]), CAST(:tids AS BIGINT[]), "
        "CAST(:wids AS BIGINT[]), CAST(:answers AS JSONB[]), CAST(:csids AS TEXT[]), CAST(:starts AS TIMESTAMP[]), "
        "CAST(:nows AS TIMESTAMP[]), CAST(:active AS INTEGER[]), CAST(:fast AS BOOLEAN[])) "
        "AS v(aid, pid, tid, wid, answer, csid, started, now, active_ms, flagged_fast)), "
        "stored AS (INSERT INTO answers (assignment_id, project_id, task_id, worker_id, answer, client_submission_id, "
        "started_at, submitted_at, active_ms, flagged_fast) SELECT aid, pid, tid, wid, answer, csid, started, now, "
        "active_ms, flagged_fast FROM v), "
        "submitted AS (UPDATE assignments a SET status = 'submitted', submitted_at = v.now FROM v WHERE a.id = v.aid) "
        "UPDATE tasks t SET answers_count = c.count, status = c.status FROM unnest(CAST(:task_ids AS BIGINT[]), "
        "CAST(:counts AS INTEGER[]), CAST(:statuses AS TEXT[])) AS c(tid, count, status) WHERE t.id = c.tid"),
    # PostgreSQL, `lease_many`: each request's project, worker and whether it holds a lease, in one statement.
    "many_project_worker_held": (
        f"SELECT {_LEASE_CONTEXT}, h.id FROM unnest("
        "CAST(:pids AS BIGINT[]), CAST(:hashes AS TEXT[]), CAST(:nows AS TIMESTAMP[])) "
        "WITH ORDINALITY AS q(pid, th, now, i) "
        f"LEFT JOIN projects p ON p.id = q.pid {_SESSION_OF.format(th='q.th')} "
        "LEFT JOIN LATERAL (SELECT a.id FROM assignments a WHERE a.project_id = p.id AND a.worker_id = s.worker_id "
        "AND a.status = 'leased' AND a.expires_at > q.now LIMIT 1) h ON TRUE ORDER BY q.i"),
    # The lease order's first tasks with a free slot, not locked: how many slots are used and which of
    # the batch's workers already hold or did each one.
    "many_candidates": (
        f"SELECT t.id, t.required_answers, CAST(t.payload AS TEXT), t.external_id, t.answers_count + {_ACTIVE_LEASES}, "
        "ARRAY(SELECT m.worker_id FROM assignments m WHERE m.task_id = t.id "
        "AND m.worker_id = ANY(CAST(:wids AS BIGINT[]))) "
        f"FROM tasks t WHERE t.project_id = :pid AND t.status = 'open' AND t.answers_count + {_ACTIVE_LEASES} "
        "< t.required_answers AND t.id <> ALL(CAST(:skip AS BIGINT[])) ORDER BY t.answers_count DESC, t.id "
        "LIMIT :limit"),
    "lock_tasks": "SELECT id FROM tasks WHERE id = ANY(CAST(:ids AS BIGINT[])) FOR UPDATE SKIP LOCKED",
    # Every lease of the batch in one insert. The slot count is read after the task rows were locked (a
    # statement of its own, so a fresh snapshot), plus `k`, the leases of that task earlier in this insert,
    # which its own snapshot does not show.
    "insert_assignments_if_room": (
        "INSERT INTO assignments (id, project_id, task_id, worker_id, session_id, status, submit_token_hash, "
        "leased_at, expires_at) SELECT v.aid, v.pid, v.tid, v.wid, v.sid, 'leased', v.token_hash, v.now, v.expires "
        "FROM unnest(CAST(:aids AS TEXT[]), CAST(:pids AS BIGINT[]), CAST(:tids AS BIGINT[]), "
        "CAST(:wids AS BIGINT[]), CAST(:sids AS BIGINT[]), CAST(:token_hashes AS TEXT[]), CAST(:nows AS TIMESTAMP[]), "
        "CAST(:expires AS TIMESTAMP[]), CAST(:ks AS INTEGER[]), CAST(:required AS INTEGER[])) "
        "AS v(aid, pid, tid, wid, sid, token_hash, now, expires, k, required) "
        f"WHERE {_used_slots('v.tid', 'v.now')} + v.k < v.required ON CONFLICT (task_id, worker_id) DO NOTHING "
        "RETURNING id"),
}


# PostgreSQL: the statements over a batch's arrays are planned at each run, never from a prepared plan.
# psycopg prepares a statement on its fifth run, and PostgreSQL keeps that plan until the table's statistics
# change: planned while a young database's tables were small, the read of a batch's answer contexts kept a
# sequential scan of `assignments` (its cost growing with every lease: 4-10 ms a batch after a few thousand
# pairs, against 0.5 ms through the primary key). Planned each time, the plan sees the array's length and
# the tables' current size; the planning costs ~0.1 ms a batch, not a statement an answer.
_PLANNED_EACH_TIME = frozenset({"many_answer_contexts", "record_answers", "many_project_worker_held",
                                "many_candidates", "lock_tasks", "insert_assignments_if_room"})


@functools.lru_cache(maxsize=None)  # the text of a lease's query, built once per ordering and skip count
def _candidates_sql(orders_key: str, n_skip: int) -> str:
    skip = (" AND t.id NOT IN (" + ", ".join(f":s{i}" for i in range(n_skip)) + ")") if n_skip else ""
    return (
        "SELECT t.id, t.required_answers, CAST(t.payload AS TEXT), t.external_id FROM tasks t "
        "WHERE t.project_id = :pid AND t.status = 'open' "
        "AND NOT EXISTS (SELECT 1 FROM assignments m WHERE m.task_id = t.id AND m.worker_id = :wid) "
        f"AND t.answers_count + {_ACTIVE_LEASES} < t.required_answers"
        f"{skip} ORDER BY {lease_policy.order_by(orders_key)} LIMIT {CANDIDATES_PER_ROUND}{{skip_locked}}")


class _Dialect:
    """The SQL above as one database wants it, and its values as SQLAlchemy's column types store them."""

    def __init__(self, postgres: bool):
        self.postgres = postgres
        self._cache: dict[tuple[str, str], str] = {}
        self._param = re.compile(r":(\w+)")
        self._json = re.compile(r"\{json:(\w+)\}")
        self._lock = re.compile(r"\{lock:([^}]*)\}")

    def sql(self, template: str, exclude: str = "") -> str:
        key = (template, exclude)
        text = self._cache.get(key)
        if text is None:
            text = template.replace("{exclude}", exclude)
            text = text.replace("{skip_locked}", " FOR UPDATE SKIP LOCKED" if self.postgres else "")
            text = self._lock.sub((lambda m: f" FOR UPDATE {m.group(1)}".rstrip()) if self.postgres else "", text)
            text = self._json.sub(r"CAST(:\1 AS JSONB)" if self.postgres else r":\1", text)
            if self.postgres:
                text = self._param.sub(r"%(\1)s", text)
            self._cache[key] = text
        return text

    def when(self, value: datetime):
        """A UTC column value: naive UTC; on SQLite the text SQLAlchemy's DateTime writes and compares."""
        naive = value.astimezone(timezone.utc).replace(tzinfo=None)
        return naive if self.postgres else naive.isoformat(sep=" ", timespec="microseconds")

    def read_when(self, value) -> datetime:
        if isinstance(value, str):
            value = datetime.fromisoformat(value)
        return value.replace(tzinfo=timezone.utc)

    def read_json(self, value):
        """JSON column → Python: psycopg decodes JSONB itself, SQLite gives the text."""
        return json.loads(value) if isinstance(value, str) else value


_DIALECTS = {False: _Dialect(False), True: _Dialect(True)}


class WorkerTx:
    """An open transaction for lease and answer work: the DBAPI cursor for the hot path, a Session for
    the rare paths that need the ORM (adaptive redundancy, gold checks, a build's next stage)."""

    def __init__(self, connection: Connection, session: Session | None = None, *, orm: bool = True):
        self.connection = connection
        self.orm = orm
        self.postgres = connection.dialect.name == "postgresql"
        self.dialect = _DIALECTS[self.postgres]
        self.cursor = connection.connection.driver_connection.cursor()
        self._session = session
        self._owns_session = session is None

    def run(self, name: str, params: dict, exclude: str = ""):
        sql = self.dialect.sql(_SQL[name], exclude)
        if name in _PLANNED_EACH_TIME:
            self.cursor.execute(sql, params, prepare=False)  # psycopg only; SQLite never runs these
        else:
            self.cursor.execute(sql, params)
        return self.cursor

    def first(self, name: str, params: dict):
        return self.run(name, params).fetchone()

    def session(self) -> Session:
        """An ORM session on this transaction. Call `settle()` when done with it."""
        if not self.orm:
            raise NeedsThread()
        if self._session is None:
            # Its commit releases a savepoint; it never commits the transaction itself.
            self._session = Session(bind=self.connection, join_transaction_mode="create_savepoint",
                                    expire_on_commit=False)
        else:
            # The raw statements since its last use are not in its identity map.
            self._session.flush()
            self._session.expire_all()
        return self._session

    def settle(self) -> None:
        """Write the ORM's changes into the transaction (an own session: release its savepoint, so that
        closing it later cannot roll back what ran after it)."""
        if self._session is None:
            return
        if self._owns_session:
            self._session.commit()
        else:
            self._session.flush()

    def close(self) -> None:
        if self._owns_session and self._session is not None:
            self._session.close()


# ------------------------------------------------------------------------ worker sessions ----------
IDENTITY_SOURCES = {"open": "local", "invite": "invite", "prolific": "prolific", "mturk": "mturk"}


@dataclass(frozen=True)
class SessionClaim:
    """Who a client says it is at first contact, already normalised and (invitations) verified by the web
    layer: the identity mode it came through, the platform's ids, and where it came from."""
    mode: str  # "open", "invite", "prolific" or "mturk"
    external_id: str
    platform_study: str | None = None  # Prolific STUDY_ID, MTurk hitId
    platform_session: str | None = None  # Prolific SESSION_ID, MTurk assignmentId
    client_ip: str | None = None
    user_agent: str | None = None


@dataclass
class SessionOpened:
    worker_token: str
    token_hash: str
    worker_id: int
    external_id: str


def open_session_in(tx: WorkerTx, project_id: int, claim: SessionClaim, now: datetime,
                    address_lease_cap: int = 0) -> SessionOpened:
    """First contact: a worker session of this project for the claimed worker, in `tx`.

    The claim must come through the project's identity mode (a Prolific claim for the project's own study);
    the worker is found or created; a worker who has a session in this project already is refused with
    409, so nobody else takes over their lease, their token or their budget by naming them. When more
    sessions of the project than `address_lease_cap` come from one address, all of them get that cap on
    their active leases (counted at each lease from then on)."""
    project = tx.first("project_identity", {"pid": project_id})
    if project is None:
        raise NotFound(f"project {project_id} not found")
    identity, config = project[0], tx.dialect.read_json(project[1]) or {}
    if claim.mode != identity:
        raise Forbidden(_WRONG_MODE.get(identity, "this project does not take workers this way"))
    if identity == "prolific":
        study = str(config.get("prolific_study_id") or "")
        if not study:
            raise Forbidden("this project has no prolific_study_id configured: an admin must set it")
        if claim.platform_study != study:
            raise Forbidden("this link's STUDY_ID is not this project's study")
        if not claim.platform_session:
            raise Invalid("a Prolific link must carry SESSION_ID")
    if identity == "mturk" and not (claim.platform_session and claim.platform_study):
        raise Invalid("an MTurk link must carry assignmentId and hitId")
    source = IDENTITY_SOURCES[identity]
    worker_id, blocked, _ = _worker_of(tx, source, claim.external_id, now)
    if blocked:
        raise Forbidden(f"worker {claim.external_id!r} is blocked from this service")
    taken = Conflict(f"worker id {claim.external_id!r} already has a session in this project: continue where "
                     "it started (the same browser, or the client that holds its worker token)")
    if tx.first("session_of_worker", {"pid": project_id, "wid": worker_id}) is not None:
        raise taken
    cap = None
    if address_lease_cap and claim.client_ip:
        if tx.first("address_sessions", {"pid": project_id, "ip": claim.client_ip})[0] + 1 > address_lease_cap:
            cap = address_lease_cap
            tx.run("cap_address", {"pid": project_id, "ip": claim.client_ip, "cap": cap})
    token = new_worker_token()
    token_hash = hash_token(token)
    tx.run("insert_session", {"pid": project_id, "wid": worker_id, "th": token_hash, "ip": claim.client_ip,
                              "ua": (claim.user_agent or "")[:300] or None, "study": claim.platform_study,
                              "psession": claim.platform_session, "cap": cap, "now": tx.dialect.when(now)})
    if tx.cursor.rowcount == 0:
        raise taken  # another process opened it at the same moment
    return SessionOpened(token, token_hash, worker_id, claim.external_id)


_WRONG_MODE = {
    "invite": "this project takes workers by invitation link only: open the link you were sent",
    "prolific": "this project takes workers from its Prolific study only: open it from Prolific",
    "mturk": "this project takes workers from Mechanical Turk only: open it from the HIT",
    "open": "this project takes a worker_id, not a platform link",
}


def _worker_of(tx: WorkerTx, source: str, external_id: str, now: datetime):
    """(id, blocked, flagged) of a worker, created when seen for the first time."""
    params = {"source": source, "eid": external_id}
    found = tx.first("worker", params)
    if found is not None:
        return found
    tx.run("insert_worker", {**params, "no": False, "skill": "{}", "now": tx.dialect.when(now)})
    return tx.first("worker", params)


# ------------------------------------------------------------------------ leasing ------------------
def used_slots(tx: WorkerTx, task_id: int, now: datetime, exclude_assignment: str | None = None) -> int:
    """Active leases plus counted answers of a task, read fresh."""
    params = {"tid": task_id, "now": tx.dialect.when(now)}
    exclude = ""
    if exclude_assignment is not None:
        params["exclude"] = exclude_assignment
        exclude = " AND id <> :exclude"
    return tx.run("used_slots", params, exclude).fetchone()[0]


LEASE_COMMON = "common"  # `lease_rule`: nothing stands in the way of the common path
LEASE_COUNTED = "counted"  # `lease_rule`: a cap applies; `lease_in` counts it
CREDENTIAL_REQUIRED = ("a worker credential is required: open a worker session (POST "
                       "/api/v1/projects/{project_id}/sessions, or the task page) and send its worker token as "
                       "`Authorization: Bearer <worker_token>`")


def lease_rule(project_id: int, context, dialect: "_Dialect"):
    """Whether a lease request may take the common path: the one place of these rules, for `lease_in` and
    `lease_many` alike. `context` starts with the `_LEASE_CONTEXT` columns. Raises what the request gets
    (no or unknown credential: 401; a session of another project or a blocked worker: 403); returns None
    when the project is not active (nothing to lease), LEASE_COUNTED when a cap applies (a per-worker task
    cap, or an address shared by more sessions than its lease cap: `lease_in` counts them), else
    LEASE_COMMON."""
    _, _, status, config, _, blocked, session_id, session_project, address_cap, _ = context[:10]
    if session_id is None:
        raise Unauthorized(CREDENTIAL_REQUIRED)
    if session_project != project_id:
        raise Forbidden("this worker session belongs to another project")
    if blocked:
        raise Forbidden("this worker is blocked from this service")
    if status != "active":
        return None
    if address_cap is not None or (dialect.read_json(config) or {}).get("max_tasks_per_worker"):
        return LEASE_COUNTED
    return LEASE_COMMON


def _within_caps(tx: WorkerTx, project_id: int, context, now_db) -> bool:
    """`lease_in`'s counts for LEASE_COUNTED: False when the worker reached the project's task cap (nothing
    more for them); raises TooMany when the address holds its cap of active leases."""
    _, _, _, config, worker_id, _, _, _, address_cap, client_ip = context[:10]
    cap = (tx.dialect.read_json(config) or {}).get("max_tasks_per_worker")
    if cap and tx.first("worker_tasks", {"wid": worker_id, "pid": project_id, "now": now_db})[0] >= int(cap):
        return False
    if address_cap is not None and tx.first("address_leases", {"pid": project_id, "ip": client_ip,
                                                                "now": now_db})[0] >= address_cap:
        raise TooMany(f"this address holds {address_cap} active leases of this project already: answer or "
                      "return one first")
    return True


def lease_in(tx: WorkerTx, project_id: int, credential_hash: str | None, now: datetime,
             rng: random.Random | None = None) -> Lease | None:
    """Lease the next task of a project to the worker of the session whose token hashes to
    `credential_hash`, in `tx`, or None when nothing is left for them.

    Raises RetryLater when every free slot is locked by transactions in flight (PostgreSQL only)."""
    when = tx.dialect.when
    now_db = when(now)
    params = {"pid": project_id, "th": credential_hash or "", "now": now_db}
    found = tx.first("project_session_held" if tx.postgres else "project_and_session", params)
    if found is None:
        raise NotFound(f"project {project_id} not found")
    rule = lease_rule(project_id, found, tx.dialect)
    if rule is None:
        return None
    kind, lease_seconds, _, config, worker_id, _, session_id = found[:7]

    # A worker who reloads the page resumes the lease they hold instead of taking a second slot; only the
    # session that took it may (a lease from before sessions, or another's, is not handed over).
    if tx.postgres:
        held = found[10:] if found[10] is not None else None
    else:
        held = tx.first("held_lease", {"pid": project_id, "wid": worker_id, "now": now_db})
    if held is not None:
        assignment_id, task_id, expires_at, payload_json, task_external_id, held_session = held
        if held_session != session_id:
            raise Conflict("this worker's lease belongs to another session")
        token = new_submit_token()
        tx.run("new_token", {"aid": assignment_id, "token_hash": hash_token(token)})
        return Lease(assignment_id, token, tx.dialect.read_when(expires_at), task_id, kind, payload_json,
                     project_id, task_external_id)
    if rule is LEASE_COUNTED and not _within_caps(tx, project_id, found, now_db):
        return None

    gold_rate = float((tx.dialect.read_json(config) or {}).get("gold_rate", 0) or 0)
    prefer_gold = gold_rate > 0 and (rng or random).random() < gold_rate
    orders_key = lease_policy.orders_key(tx.dialect.read_json(config),
                                         "gold_first" if prefer_gold else "gold_last" if gold_rate > 0 else "plain")
    # On SQLite the whole lease runs alone (BEGIN IMMEDIATE): the candidate query is already exact. On
    # PostgreSQL the locked rows are counted again with a fresh snapshot.
    recount = tx.postgres
    expires_at = now + timedelta(seconds=lease_seconds)
    skip: list[int] = []
    while True:
        params = {"pid": project_id, "wid": worker_id, "now": now_db, **{f"s{i}": s for i, s in enumerate(skip)}}
        template = _candidates_sql(orders_key, len(skip))
        tx.cursor.execute(tx.dialect.sql(template), params)
        rows = tx.cursor.fetchall()
        for task_id, required, payload_json, task_external_id in rows:
            token = new_submit_token()
            assignment_id = new_assignment_id(now)
            tx.run("insert_assignment_if_room" if recount else "insert_assignment",
                   {"aid": assignment_id, "pid": project_id, "tid": task_id, "wid": worker_id, "sid": session_id,
                    "token_hash": hash_token(token), "now": now_db, "expires": when(expires_at), "required": required})
            if tx.cursor.rowcount == 0:
                if recount and used_slots(tx, task_id, now) >= required:
                    skip.append(task_id)  # its last slot went to a transaction that committed meanwhile
                    continue
                # The same worker leased this task from another process at the same moment (PostgreSQL
                # waited for that transaction): start over, which finds and resumes that lease.
                return lease_in(tx, project_id, credential_hash, now, rng)
            return Lease(assignment_id, token, expires_at, task_id, kind, payload_json, project_id,
                         task_external_id)
        if len(rows) == CANDIDATES_PER_ROUND and len(skip) < MAX_SKIPPED:
            continue  # every candidate of this round was full; look further
        if not tx.postgres:
            return None
        # Nothing unlocked is left. Tasks locked by other leases in flight may still have a slot once those
        # commit: only answer "nothing left" when no eligible task exists at all.
        tx.cursor.execute(tx.dialect.sql(template).replace(" FOR UPDATE SKIP LOCKED", ""), params)
        if tx.cursor.fetchone() is None:
            return None
        raise RetryLater()


@dataclass(frozen=True)
class LeaseRequest:
    """One worker session asking for its next task of a project, as `lease_in` takes it."""
    project_id: int
    credential_hash: str | None
    now: datetime


LEASE_ALONE = object()  # `lease_many` did not place this request: lease it with `lease_in`
MIN_BATCH = 4  # fewer leases than this go one at a time: a few are cheaper through `lease_in`'s own query
PLACE_ROUNDS = 3  # reads of the lease order a batch makes, each without the tasks others held in the last


def lease_many(tx: WorkerTx, requests: list[LeaseRequest]) -> list[Lease | object]:
    """PostgreSQL: the next lease of each request with a few statements for all of them (one read of every
    project and worker, then per project a read of the lease order and a lock of the tasks chosen, again
    without the tasks other transactions hold, and one insert), where `lease_in` takes three statements a
    request. The tasks are chosen in the requests' order as `lease_in` one after the other would: the
    first task of the lease order with a free slot that the worker has not had. Anything but that common
    case comes back as LEASE_ALONE (anything `lease_rule` does not pass as LEASE_COMMON, a worker who holds a
    lease, a project that mixes in gold, a task filled meanwhile, no candidate left, fewer than MIN_BATCH
    requests), for the caller to run through `lease_in` afterwards, in order: it has the rules for all of
    them."""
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
        kind, lease_seconds, status, config, worker_id, _, session_id = row[:7]
        held = row[10]
        if (kind is None or held is not None or not _common(request.project_id, row, tx.dialect)
                or float((tx.dialect.read_json(config) or {}).get("gold_rate", 0) or 0) > 0
                or not lease_policy.is_default(tx.dialect.read_json(config))  # risk_first: `lease_in`'s order
                or (request.project_id, worker_id) in seen_workers):  # the same worker twice: the second resumes
            continue
        seen_workers.add((request.project_id, worker_id))
        sessions[i] = session_id
        by_project.setdefault(request.project_id, []).append((i, kind, lease_seconds, worker_id))
    for project_id, wanted in by_project.items():
        _place_leases(tx, project_id, wanted, requests, out, sessions)
    return out


def _common(project_id: int, context, dialect: "_Dialect") -> bool:
    """`lease_rule` passes this request as LEASE_COMMON (what it raises or returns otherwise, `lease_in` will)."""
    try:
        return lease_rule(project_id, context, dialect) is LEASE_COMMON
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


def in_session(session: Session, operation, *args):
    """`operation(tx, *args)` in the session's own transaction, with the dispatcher's rules: committed
    also when it raises a ServiceError (what it wrote before is kept), run again a few ms later while it
    raises RetryLater."""
    for attempt in range(MAX_LEASE_ROUNDS):
        try:
            result = operation(WorkerTx(session.connection(), session), *args)
        except RetryLater:
            session.commit()
            time.sleep(min(0.002 * (attempt + 1), 0.05))
            continue
        except ServiceError:
            session.commit()
            raise
        session.commit()
        return result
    raise Conflict("the service is busy: try again")


def lease_next(session: Session, project_id: int, credential_hash: str | None, now: datetime,
               rng: random.Random | None = None) -> Lease | None:
    """`lease_in` in the session's own transaction (for the pages and scripts)."""
    return in_session(session, lease_in, project_id, credential_hash, now, rng)


def open_session(session: Session, project_id: int, claim: SessionClaim, now: datetime,
                 address_lease_cap: int = 0) -> SessionOpened:
    """`open_session_in` in the session's own transaction (for the pages and scripts)."""
    return in_session(session, open_session_in, project_id, claim, now, address_lease_cap)


# ------------------------------------------------------------------------ answering ----------------
def validate_answer(kind_name: str, payload: dict, answer: Any) -> dict:
    """The answer as stored: parsed by the kind's schema and checked against the payload."""
    kind = get_kind(kind_name)
    try:
        parsed = kind.parse_answer(payload, answer)
    except ValidationError as exc:
        raise Invalid([
            {"loc": ["body", "answer", *err["loc"]], "msg": err["msg"], "type": err["type"]}
            for err in exc.errors(include_url=False, include_context=False, include_input=False)
        ]) from None
    except AnswerInvalid as exc:
        loc = ["body", "answer"] + ([exc.field] if exc.field else [])
        raise Invalid([{"loc": loc, "msg": exc.message, "type": "answer_invalid"}]) from None
    return parsed.model_dump(mode="json")


def answer_rule(credential_hash: str | tuple[str, ...] | None, session_hash: str | None, submit_token: str | None,
                token_hash: str) -> None:
    """Who may answer an assignment, the one place of this rule for `answer_in` and `answer_many`: the
    session that leased it (401 without a credential, 403 with another's), holding its submit token (403).
    `credential_hash`: the digest of the worker token presented, or of each (a browser's session cookies)."""
    hashes = (credential_hash,) if isinstance(credential_hash, str) else tuple(credential_hash or ())
    if not hashes:
        raise Unauthorized(CREDENTIAL_REQUIRED)
    if session_hash is None or not any(hmac.compare_digest(h, session_hash) for h in hashes):
        raise Forbidden("this assignment belongs to another worker session")
    if not submit_token or not token_matches(submit_token, token_hash):
        raise Forbidden("submit_token does not belong to this assignment")


def answer_in(tx: WorkerTx, assignment_id: str, submit_token: str, answer: Any, client_submission_id: str | None,
              active_ms: int | None, now: datetime, min_seconds_on_task: float = 0.0,
              credential_hash: str | None = None) -> SubmitResult:
    """Store the answer of the session whose token hashes to `credential_hash`, in `tx`. A ServiceError
    raised after a write means: keep that write. The receipt is the caller's to sign (`receipt_for`)."""
    if len(assignment_id) > 64:
        raise NotFound("assignment not found")
    # PostgreSQL: the assignment and its task are locked, so a second submission of it sees it answered.
    row = tx.first("answer_context", {"aid": assignment_id})
    if row is None:
        if tx.postgres and tx.first("assignment_exists", {"aid": assignment_id}) is not None:
            raise RetryLater()  # another transaction holds it or its task
        raise NotFound(f"assignment {assignment_id} not found")
    (aid, status, token_hash, task_id, worker_id, project_id, leased_at, expires_at, blocked, flagged,
     payload, task_status, required, answers_count, is_gold, kind, adaptive, build_id, worker_source,
     worker_external_id, session_hash) = row
    worker = (worker_source, worker_external_id)
    answer_rule(credential_hash, session_hash, submit_token, token_hash)
    receipt = ""
    if status in ("submitted", "approved", "rejected"):
        stored = tx.first("stored_answer", {"aid": aid})
        if stored is not None and client_submission_id and stored[0] == client_submission_id:
            return SubmitResult("submitted", receipt, stored[1] == "complete", duplicate=True, project_id=project_id,
                                worker=worker, credential_hash=session_hash)
        raise Conflict("this assignment was already answered")
    if status == "returned":
        raise Conflict("this assignment was returned; lease a new task")
    if blocked:
        raise Forbidden("this worker is blocked from this service")

    stored_answer = validate_answer(kind, tx.dialect.read_json(payload), answer)

    if status == "expired" or tx.dialect.read_when(expires_at) <= now:
        # A late answer keeps its slot only if nobody took the slot meanwhile.
        if task_status != "open" or used_slots(tx, task_id, now, exclude_assignment=aid) + 1 > required:
            tx.run("expire", {"aid": aid})
            raise Conflict("the lease expired and its slot was given to another worker")

    flagged_fast = _too_fast(active_ms, min_seconds_on_task)
    if flagged_fast and not flagged:
        tx.run("flag_worker", {"wid": worker_id, "yes": True,
                               "reason": f"answered in {active_ms} ms (minimum {min_seconds_on_task:g} s)"})
    answers_count += 1
    adaptive = bool(tx.dialect.read_json(adaptive))
    params = {"aid": aid, "pid": project_id, "tid": task_id, "wid": worker_id, "answer": json.dumps(stored_answer),
              "csid": client_submission_id, "started": leased_at, "now": tx.dialect.when(now),
              "active_ms": active_ms, "flagged_fast": flagged_fast, "count": answers_count}
    if tx.postgres and (answers_count < required or not adaptive):
        # The task's next state is known before the write: the three writes as one statement (one round trip).
        params["status"], params["required"] = _next_state(tx, project_id, task_id, answers_count, required, adaptive)
        tx.run("record_answer", params)
    else:
        tx.run("insert_answer", params)
        tx.run("mark_submitted", params)
        # Adaptive redundancy asks the crowd model, which reads the answers, this one included.
        params["status"], params["required"] = _next_state(tx, project_id, task_id, answers_count, required, adaptive)
        tx.run("count_answer", params)
    new_status = params["status"]
    if is_gold:
        from app.services import gold  # late import: it depends on consolidation

        session = tx.session()
        gold.enforce_gold_threshold(session, session.get(Project, project_id), session.get(Worker, worker_id))
        tx.settle()
    return SubmitResult("submitted", receipt, new_status == "complete", project_id=project_id, build_id=build_id,
                        worker=worker, credential_hash=session_hash)


def _too_fast(active_ms: int | None, min_seconds_on_task: float) -> bool:
    return bool(min_seconds_on_task and active_ms is not None and active_ms < min_seconds_on_task * 1000)


@dataclass(frozen=True)
class AnswerRequest:
    """One answer as `answer_in` takes it."""
    assignment_id: str
    submit_token: str
    answer: Any
    client_submission_id: str | None
    active_ms: int | None
    now: datetime
    min_seconds_on_task: float = 0.0
    credential_hash: str | None = None


ANSWER_ALONE = object()  # `answer_many` did not store this answer: run it through `answer_in`


def answer_many(tx: WorkerTx, requests: list[AnswerRequest]) -> list[SubmitResult | object]:
    """PostgreSQL: store many answers with two statements for all of them (their contexts read and locked
    in one, their writes in one), where `answer_in` takes two an answer. Only the common case is stored
    here: a live lease, answered once in the batch with its token and a valid answer, by a worker neither
    blocked nor newly too fast, of a task that is not gold and that this answer does not complete under
    adaptive redundancy, and no earlier answer of that task in the batch left alone. A task's answers in
    the batch count up from its stored count, in the batch's order. Everything else comes back as
    ANSWER_ALONE, for the caller to run through `answer_in` afterwards (which has the rules and the errors
    for all of it, and then sees these answers stored); so do batches of fewer than MIN_BATCH answers."""
    out: list[SubmitResult | object] = [ANSWER_ALONE] * len(requests)
    if not tx.postgres or len(requests) < MIN_BATCH:
        return out
    ids = [r.assignment_id for r in requests if len(r.assignment_id) <= 64]
    contexts = {row[0]: row for row in tx.run("many_answer_contexts", {"aids": ids}).fetchall()}
    seen: set[str] = set()
    alone: set[int] = set()  # tasks with an answer left to `answer_in`: their later answers go there too
    counted: dict[int, tuple[int, str]] = {}  # task -> (its count after this batch's answers, its status)
    answers = []  # (request index, the answer's row, the result)
    for i, request in enumerate(requests):
        row = contexts.get(request.assignment_id)
        if row is None:
            continue  # not found, or locked by another transaction: `answer_in` says which
        (aid, status, token_hash, task_id, worker_id, project_id, leased_at, expires_at, blocked, flagged,
         payload, _, required, answers_count, is_gold, kind, adaptive, build_id, worker_source,
         worker_external_id, session_hash) = row
        flagged_fast = _too_fast(request.active_ms, request.min_seconds_on_task)
        count = counted.get(task_id, (answers_count, ""))[0] + 1
        stored_answer = None
        if not (aid in seen or task_id in alone or status != "leased" or blocked or is_gold
                or not _may_answer(request, session_hash, token_hash)
                or tx.dialect.read_when(expires_at) <= request.now or (flagged_fast and not flagged)
                or (count >= required and tx.dialect.read_json(adaptive))):
            try:
                stored_answer = validate_answer(kind, tx.dialect.read_json(payload), request.answer)
            except Invalid:
                pass
        seen.add(aid)
        if stored_answer is None:
            # So that each task's answers count up in the requests' order, as `answer_in` one after the
            # other counts them (which answer completes the task is in its reply).
            alone.add(task_id)
            continue
        new_status = "open" if count < required else "complete"
        counted[task_id] = (count, new_status)
        result = SubmitResult("submitted", "", new_status == "complete", project_id=project_id, build_id=build_id,
                              worker=(worker_source, worker_external_id), credential_hash=session_hash)
        answers.append((i, (aid, project_id, task_id, worker_id, json.dumps(stored_answer),
                            request.client_submission_id, leased_at, tx.dialect.when(request.now), request.active_ms,
                            flagged_fast), result))
    if not answers:
        return out
    columns = [list(column) for column in zip(*(values for _, values, _ in answers))]
    params = dict(zip(("aids", "pids", "tids", "wids", "answers", "csids", "starts", "nows", "active", "fast"),
                      columns))
    params.update(task_ids=list(counted), counts=[c for c, _ in counted.values()],
                  statuses=[s for _, s in counted.values()])
    tx.run("record_answers", params)
    for i, _, result in answers:
        out[i] = result
    return out


def _may_answer(request: AnswerRequest, session_hash: str | None, token_hash: str) -> bool:
    try:
        answer_rule(request.credential_hash, session_hash, request.submit_token, token_hash)
    except ServiceError:
        return False
    return True


def _next_state(tx: WorkerTx, project_id: int, task_id: int, answers_count: int, required: int,
                adaptive: bool) -> tuple[str, int]:
    if answers_count < required:
        return "open", required  # the common case: no ORM
    if not adaptive:
        return "complete", required
    from app.services import redundancy  # late import: it depends on consolidation

    session = tx.session()
    state = redundancy.next_state(session, project_id, task_id, answers_count, required, adaptive)
    tx.settle()
    return state


def after_answer(tx: WorkerTx, result: SubmitResult, now: datetime) -> None:
    """The answer that completes a build's stage queues the stage transition as a job (app/jobs), in the
    answer's transaction: one small insert, so the job commits with the answer or not at all, and the
    next stage's consolidation runs after the commit, on a job worker, never inside the group commit."""
    if result.task_complete and not result.duplicate and result.build_id is not None:
        from app import jobs

        jobs.enqueue_advance_in(tx, result.project_id)


def after_stored(tx: WorkerTx, result: SubmitResult, now: datetime) -> SubmitResult:
    """The rest of `answer_and_advance` for an answer `answer_many` stored."""
    after_answer(tx, result, now)
    return result


def answer_and_advance(tx: WorkerTx, assignment_id: str, submit_token: str, answer: Any,
                       client_submission_id: str | None, active_ms: int | None, now: datetime,
                       min_seconds_on_task: float = 0.0, credential_hash: str | None = None) -> SubmitResult:
    """`answer_in`, then `after_answer`: what an answer does, in `tx`."""
    result = answer_in(tx, assignment_id, submit_token, answer, client_submission_id, active_ms, now,
                       min_seconds_on_task, credential_hash)
    after_answer(tx, result, now)
    return result


@dataclass
class NextLease:
    """What an answer that asked for the worker's next task got: `status` is "leased" (with `lease`),
    "nothing_left" (the project has nothing more for them, or is not active) or "retry" (no slot could
    be taken in this transaction: lease with the lease route)."""
    status: str
    lease: Lease | None = None


def answer_and_lease_next(tx: WorkerTx, assignment_id: str, submit_token: str, answer: Any,
                          client_submission_id: str | None, active_ms: int | None, now: datetime,
                          min_seconds_on_task: float = 0.0,
                          credential_hash: str | None = None) -> tuple[SubmitResult, NextLease]:
    """`answer_and_advance`, then the same worker's next lease in the same project, in `tx`: one round trip
    per task for an annotator instead of two. The answer stands whatever the lease part gives; an error
    of the answer (403, 409, 422) is raised as without the lease, and no lease is taken."""
    result = answer_and_advance(tx, assignment_id, submit_token, answer, client_submission_id, active_ms, now,
                                min_seconds_on_task, credential_hash)
    return result, lease_after_answer(tx, result, now)


def next_request(result: SubmitResult, now: datetime) -> LeaseRequest:
    """The lease an answer that asked for the worker's next task wants."""
    return LeaseRequest(result.project_id, result.credential_hash, now)


def lease_after_answer(tx: WorkerTx, result: SubmitResult, now: datetime) -> NextLease:
    """The lease part of `answer_and_lease_next`, after its answer."""
    request = next_request(result, now)
    try:
        lease = lease_in(tx, request.project_id, request.credential_hash, now)
    except (RetryLater, ServiceError):
        # Not raised: a RetryLater would run the answer again, and the answer is already written.
        return NextLease("retry")
    return next_lease(lease)


def next_lease(lease: Lease | None) -> NextLease:
    return NextLease("leased", lease) if lease is not None else NextLease("nothing_left")


def submit_answer(session: Session, assignment_id: str, submit_token: str, answer: Any,
                  client_submission_id: str | None, active_ms: int | None, now: datetime,
                  min_seconds_on_task: float = 0.0, credential_hash: str | None = None) -> SubmitResult:
    """`answer_and_advance` in the session's own transaction (for scripts and tests)."""
    return in_session(session, answer_and_advance, assignment_id, submit_token, answer, client_submission_id,
                      active_ms, now, min_seconds_on_task, credential_hash)


def _is_postgres(session: Session) -> bool:
    return session.get_bind().dialect.name == "postgresql"


def _for_update(stmt, session: Session):
    return stmt.with_for_update() if _is_postgres(session) else stmt


def _load_assignment(session: Session, assignment_id: str, submit_token: str | None,
                     credential_hash: str | None) -> Assignment:
    if len(assignment_id) > 64:
        raise NotFound("assignment not found")
    assignment = session.get(Assignment, assignment_id)
    if assignment is None:
        raise NotFound(f"assignment {assignment_id} not found")
    holder = session.get(WorkerSession, assignment.session_id) if assignment.session_id is not None else None
    answer_rule(credential_hash, holder.token_hash if holder else None, submit_token, assignment.submit_token_hash)
    return assignment


def return_assignment(session: Session, assignment_id: str, submit_token: str,
                      credential_hash: str | None = None) -> None:
    assignment = _load_assignment(session, assignment_id, submit_token, credential_hash)
    if assignment.status != "leased":
        raise Conflict(f"assignment is {assignment.status}; only a leased assignment can be returned")
    assignment.status = "returned"
    session.commit()


def review_assignment(session: Session, assignment_id: str, decision: str,
                      now: datetime | None = None) -> Assignment:
    """Approve or reject a submitted answer; a rejection frees the slot and drops the vote."""
    assignment = session.get(Assignment, assignment_id)
    if assignment is None:
        raise NotFound(f"assignment {assignment_id} not found")
    if assignment.status not in ("submitted", "approved", "rejected"):
        raise Conflict(f"assignment is {assignment.status}; only submitted answers can be reviewed")
    new_status = "approved" if decision == "approve" else "rejected"
    if new_status == assignment.status:
        session.commit()
        return assignment
    task = session.scalars(_for_update(select(Task).where(Task.id == assignment.task_id), session)).one()
    if new_status == "rejected":
        task.answers_count -= 1
        if task.status == "complete" and task.answers_count < task.required_answers:
            task.status = "open"
    elif assignment.status == "rejected":
        # The rejection freed the slot; if another answer or a live lease took it, counting this one again
        # would give the task more votes than it needs.
        from app.clock import utcnow

        leased = session.scalar(select(func.count()).select_from(Assignment).where(
            Assignment.task_id == task.id, Assignment.status == "leased",
            Assignment.expires_at > (now or utcnow())))
        if task.answers_count + leased >= task.required_answers:
            session.rollback()
            raise Conflict("this answer's slot was given to another worker after it was rejected; "
                           "it cannot count again")
        task.answers_count += 1
        if task.answers_count >= task.required_answers and task.status == "open":
            task.status = "complete"
    assignment.status = new_status
    session.commit()
    return assignment
