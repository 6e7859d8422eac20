"""The worker core's SQL: fixed statements, the small template language that writes them for SQLite or
PostgreSQL, and `WorkerTx`, the open transaction leasing and answering run in.

Why fixed SQL on the DBAPI cursor: at thousands of requests per second SQLAlchemy's per-statement
machinery (about 0.1 ms) costs more than SQLite's own work, and the ORM far more. The text is written
once for both databases; `Dialect.sql` turns it into one database's text (cached):

- `:name` is a parameter (`%(name)s` for psycopg);
- `{json:name}` a JSON parameter (`CAST(:name AS JSONB)` on PostgreSQL);
- `{lock:OF a, t SKIP LOCKED}` a row lock on PostgreSQL, nothing on SQLite (whose write transaction
  runs alone); `{skip_locked}` is `FOR UPDATE SKIP LOCKED` on PostgreSQL;
- `{exclude}` the optional extra condition a caller passes (`WorkerTx.run(name, params, exclude)`).

`Dialect.when`/`read_when`/`read_json` convert values as SQLAlchemy's column types store them.
"""
from __future__ import annotations

import functools
import json
import re
import time
from datetime import datetime, timezone

from sqlalchemy import Connection
from sqlalchemy.orm import Session

from app.services.errors import Conflict, ServiceError
from app.statuses import AssignmentStatus as A
from app.statuses import TaskStatus as T
from app.worker_core import lease_order

# One candidate a round: on PostgreSQL every row the query returns stays locked until the batch commits,
# and seven spare locked tasks per lease made other batches' answers wait for them.
CANDIDATES_PER_ROUND = 1
MIN_BATCH = 4  # fewer requests than this go one at a time: a few are cheaper through the single path
MAX_LEASE_ROUNDS = 200  # RetryLater rounds of an operation run in a session's own transaction


class RetryLater(Exception):
    """Every free slot is locked by other transactions in flight: lease again once they commit."""


class NeedsThread(Exception):
    """The operation needs the ORM (adaptive redundancy, gold, a build's next stage), which a
    transaction run on the event loop does not offer: run it again on a database thread."""


# A task's slots as every lease counts them, written once: its active leases (with `t` the task), and
# its active leases plus counted answers (the recount after the lock, of the task id and time given).
ACTIVE_LEASES = (f"(SELECT count(*) FROM assignments l WHERE l.task_id = t.id AND l.status = '{A.LEASED}' "
                  "AND l.expires_at > :now)")


def used_slots_sql(task_id: str, now: str) -> str:
    return (f"(SELECT count(*) FROM assignments u WHERE u.task_id = {task_id} AND (u.status IN ('{A.SUBMITTED}', "
            f"'{A.APPROVED}') OR (u.status = '{A.LEASED}' AND u.expires_at > {now})))")


# What an answer needs to know of its assignment, worker, task and project.
_ANSWER_CONTEXT = (
    "SELECT a.id, a.status, a.submit_token_hash, a.task_id, a.worker_id, a.project_id, a.leased_at, "
    "a.expires_at, w.blocked, w.flagged, t.payload, t.status, t.required_answers, t.answers_count, "
    "t.is_gold, p.kind, p.adaptive, p.build_id, w.source, w.external_id, s.token_hash "
    "FROM assignments a JOIN workers w ON w.id = a.worker_id "
    "JOIN tasks t ON t.id = a.task_id JOIN projects p ON p.id = a.project_id "
    "LEFT JOIN worker_sessions s ON s.id = a.session_id")

# What a lease needs to know of its project and of the session presented (`LEASE_CONTEXT` columns).
LEASE_CONTEXT_COLUMNS = ("p.kind, p.lease_seconds, p.status, p.config, s.worker_id, w.blocked, s.id, s.project_id, "
                  "s.address_lease_cap, s.client_ip, w.person_id")
LEASE_CONTEXT_WIDTH = LEASE_CONTEXT_COLUMNS.count(",") + 1  # where the columns after them start in a row
_SESSION_OF = "LEFT JOIN worker_sessions s ON s.token_hash = {th} LEFT JOIN workers w ON w.id = s.worker_id"

SQL = {
    "project_and_session": (
        f"SELECT {LEASE_CONTEXT_COLUMNS} FROM projects p {_SESSION_OF.format(th=':th')} WHERE p.id = :pid"),
    # PostgreSQL: the same and the lease the worker holds, in one round trip (SQLite has no LATERAL).
    "project_session_held": (
        f"SELECT {LEASE_CONTEXT_COLUMNS}, h.id, h.task_id, h.expires_at, CAST(ht.payload AS TEXT), ht.external_id, "
        f"h.session_id FROM projects p {_SESSION_OF.format(th=':th')} "
        "LEFT JOIN LATERAL (SELECT a.id, a.task_id, a.expires_at, a.session_id FROM assignments a "
        f"WHERE a.project_id = p.id AND a.worker_id = s.worker_id AND a.status = '{A.LEASED}' AND a.expires_at > :now "
        "ORDER BY a.leased_at LIMIT 1) h ON TRUE LEFT JOIN tasks ht ON ht.id = h.task_id WHERE p.id = :pid"),
    # The counts behind the caps, read only when a cap applies (`lease_rule` says when).
    "worker_tasks": (
        "SELECT count(*) FROM assignments WHERE worker_id = :wid AND project_id = :pid AND (status IN "
        f"('{A.SUBMITTED}', '{A.APPROVED}') OR (status = '{A.LEASED}' AND expires_at > :now))"),
    # A linked identity (app/services/persons.py): the person's tasks in the project, through every identity.
    "person_tasks": (
        "SELECT count(*) FROM assignments a JOIN workers w ON w.id = a.worker_id WHERE w.person_id = :person "
        f"AND a.project_id = :pid AND (a.status IN ('{A.SUBMITTED}', '{A.APPROVED}') OR (a.status = '{A.LEASED}' "
        "AND a.expires_at > :now))"),
    "address_leases": (
        "SELECT count(*) FROM worker_sessions s JOIN assignments a ON a.worker_id = s.worker_id "
        "AND a.project_id = s.project_id AND a.session_id = s.id WHERE s.project_id = :pid AND s.client_ip = :ip "
        f"AND a.status = '{A.LEASED}' AND a.expires_at > :now"),
    # A worker's first practice answers, read only where the project sets a qualification (`QUALIFICATION`).
    "practice_results": "SELECT item_key, correct FROM practice_answers WHERE project_id = :pid AND worker_id = :wid",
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
        f"WHERE a.project_id = :pid AND a.worker_id = :wid AND a.status = '{A.LEASED}' AND a.expires_at > :now "
        "ORDER BY a.leased_at LIMIT 1"),
    "new_token": "UPDATE assignments SET submit_token_hash = :token_hash WHERE id = :aid",
    # Nothing to lease, but a task waits for its adaptive decision (the refit job, app/services/refits.py):
    # it may get one more slot in a moment. "Nothing left" (204) is only said once no decision is pending.
    "awaiting_decision": (
        f"SELECT 1 FROM tasks t WHERE t.project_id = :pid AND t.status = '{T.OPEN}' "
        "AND t.answers_count >= t.required_answers LIMIT 1"),
    "used_slots": (
        f"SELECT count(*) FROM assignments WHERE task_id = :tid AND (status IN ('{A.SUBMITTED}', '{A.APPROVED}') "
        f"OR (status = '{A.LEASED}' AND expires_at > :now)){{exclude}}"),
    "insert_assignment": (
        "INSERT INTO assignments (id, project_id, task_id, worker_id, session_id, status, submit_token_hash, "
        f"leased_at, expires_at) VALUES (:aid, :pid, :tid, :wid, :sid, '{A.LEASED}', :token_hash, :now, :expires) "
        "ON CONFLICT (task_id, worker_id) DO NOTHING"),
    # PostgreSQL: the slot count read again after the task row is locked, in the insert itself.
    "insert_assignment_if_room": (
        "INSERT INTO assignments (id, project_id, task_id, worker_id, session_id, status, submit_token_hash, "
        f"leased_at, expires_at) SELECT :aid, :pid, :tid, :wid, :sid, '{A.LEASED}', :token_hash, :now, :expires "
        f"WHERE {used_slots_sql(':tid', ':now')} < :required ON CONFLICT (task_id, worker_id) DO NOTHING"),
    # PostgreSQL, a linked identity: `insert_assignment_if_room`, and none of the person's identities had the
    # task (read after the lock, as the slots are: two identities of one person leasing at once).
    "insert_assignment_if_room_person": (
        "INSERT INTO assignments (id, project_id, task_id, worker_id, session_id, status, submit_token_hash, "
        f"leased_at, expires_at) SELECT :aid, :pid, :tid, :wid, :sid, '{A.LEASED}', :token_hash, :now, :expires "
        f"WHERE {used_slots_sql(':tid', ':now')} < :required AND NOT EXISTS (SELECT 1 FROM assignments m "
        "JOIN workers mw ON mw.id = m.worker_id WHERE m.task_id = :tid AND mw.person_id = :person) "
        "ON CONFLICT (task_id, worker_id) DO NOTHING"),
    "person_had_task": (
        "SELECT 1 FROM assignments m JOIN workers mw ON mw.id = m.worker_id WHERE m.task_id = :tid "
        "AND mw.person_id = :person LIMIT 1"),
    # PostgreSQL: SKIP LOCKED, and the caller retries after its batch commits: a batch never waits for a
    # row lock while it holds others, so two processes' batches cannot deadlock on each other's tasks.
    "answer_context": f"{_ANSWER_CONTEXT} WHERE a.id = :aid{{lock:OF a, t SKIP LOCKED}}",
    # PostgreSQL, `answer_many`: the contexts of a batch's answers, each row locked or left out.
    "many_answer_contexts": f"{_ANSWER_CONTEXT} WHERE a.id = ANY(CAST(:aids AS TEXT[])) FOR UPDATE OF a, t SKIP LOCKED",
    "assignment_exists": "SELECT 1 FROM assignments WHERE id = :aid",
    "stored_answer": (
        "SELECT an.client_submission_id, t.status FROM answers an JOIN tasks t ON t.id = an.task_id "
        "WHERE an.assignment_id = :aid"),
    "expire": f"UPDATE assignments SET status = '{A.EXPIRED}' WHERE id = :aid",
    "insert_answer": (
        "INSERT INTO answers (assignment_id, project_id, task_id, worker_id, answer, client_submission_id, "
        "started_at, submitted_at, active_ms, flagged_fast, vote_key) VALUES (:aid, :pid, :tid, :wid, {json:answer}, "
        ":csid, :started, :now, :active_ms, :flagged_fast, :vote_key)"),
    "mark_submitted": f"UPDATE assignments SET status = '{A.SUBMITTED}', submitted_at = :now WHERE id = :aid",
    "flag_worker": "UPDATE workers SET flagged = :yes, flag_reason = :reason WHERE id = :wid",
    "count_answer": (
        "UPDATE tasks SET answers_count = :count, status = :status, required_answers = :required WHERE id = :tid"),
    # PostgreSQL only (SQLite has no writes in WITH): insert_answer, mark_submitted and count_answer at once.
    "record_answer": (
        "WITH stored AS (INSERT INTO answers (assignment_id, project_id, task_id, worker_id, answer, "
        "client_submission_id, started_at, submitted_at, active_ms, flagged_fast, vote_key) VALUES (:aid, :pid, "
        ":tid, :wid, {json:answer}, :csid, :started, :now, :active_ms, :flagged_fast, :vote_key)), "
        f"submitted AS (UPDATE assignments SET status = '{A.SUBMITTED}', submitted_at = :now WHERE id = :aid) "
        "UPDATE tasks SET answers_count = :count, status = :status, required_answers = :required WHERE id = :tid"),
    # PostgreSQL, `answer_many`: `record_answer` for many answers at once; a task answered more than once in
    # them is updated once, to its last count.
    "record_answers": (
        "WITH v AS (SELECT * FROM unnest(CAST(:aids AS TEXT[]), CAST(:pids AS BIGINT[]), CAST(:tids AS BIGINT[]), "
        "CAST(:wids AS BIGINT[]), CAST(:answers AS JSONB[]), CAST(:csids AS TEXT[]), CAST(:starts AS TIMESTAMP[]), "
        "CAST(:nows AS TIMESTAMP[]), CAST(:active AS INTEGER[]), CAST(:fast AS BOOLEAN[]), "
        "CAST(:vote_keys AS TEXT[])) AS v(aid, pid, tid, wid, answer, csid, started, now, active_ms, flagged_fast, "
        "vote_key)), "
        "stored AS (INSERT INTO answers (assignment_id, project_id, task_id, worker_id, answer, client_submission_id, "
        "started_at, submitted_at, active_ms, flagged_fast, vote_key) SELECT aid, pid, tid, wid, answer, csid, "
        "started, now, active_ms, flagged_fast, vote_key FROM v), "
        f"submitted AS (UPDATE assignments a SET status = '{A.SUBMITTED}', submitted_at = v.now FROM v "
        "WHERE a.id = v.aid) "
        "UPDATE tasks t SET answers_count = c.count, status = c.status FROM unnest(CAST(:task_ids AS BIGINT[]), "
        "CAST(:counts AS INTEGER[]), CAST(:statuses AS TEXT[])) AS c(tid, count, status) WHERE t.id = c.tid"),
    # PostgreSQL, `lease_many`: each request's project, worker and whether it holds a lease, in one statement.
    "many_project_worker_held": (
        f"SELECT {LEASE_CONTEXT_COLUMNS}, h.id FROM unnest("
        "CAST(:pids AS BIGINT[]), CAST(:hashes AS TEXT[]), CAST(:nows AS TIMESTAMP[])) "
        "WITH ORDINALITY AS q(pid, th, now, i) "
        f"LEFT JOIN projects p ON p.id = q.pid {_SESSION_OF.format(th='q.th')} "
        "LEFT JOIN LATERAL (SELECT a.id FROM assignments a WHERE a.project_id = p.id AND a.worker_id = s.worker_id "
        f"AND a.status = '{A.LEASED}' AND a.expires_at > q.now LIMIT 1) h ON TRUE ORDER BY q.i"),
    # The lease order's first tasks with a free slot, not locked: how many slots are used and which of
    # the batch's workers already hold or did each one.
    "many_candidates": (
        f"SELECT t.id, t.required_answers, CAST(t.payload AS TEXT), t.external_id, t.answers_count + {ACTIVE_LEASES}, "
        "ARRAY(SELECT m.worker_id FROM assignments m WHERE m.task_id = t.id "
        "AND m.worker_id = ANY(CAST(:wids AS BIGINT[]))) "
        f"FROM tasks t WHERE t.project_id = :pid AND t.status = '{T.OPEN}' AND t.answers_count + {ACTIVE_LEASES} "
        "< t.required_answers AND t.id <> ALL(CAST(:skip AS BIGINT[])) ORDER BY t.answers_count DESC, t.id "
        "LIMIT :limit"),
    "lock_tasks": "SELECT id FROM tasks WHERE id = ANY(CAST(:ids AS BIGINT[])) FOR UPDATE SKIP LOCKED",
    # Every lease of the batch in one insert. The slot count is read after the task rows were locked (a
    # statement of its own, so a fresh snapshot), plus `k`, the leases of that task earlier in this insert,
    # which its own snapshot does not show.
    "insert_assignments_if_room": (
        "INSERT INTO assignments (id, project_id, task_id, worker_id, session_id, status, submit_token_hash, "
        f"leased_at, expires_at) SELECT v.aid, v.pid, v.tid, v.wid, v.sid, '{A.LEASED}', v.token_hash, v.now, "
        "v.expires "
        "FROM unnest(CAST(:aids AS TEXT[]), CAST(:pids AS BIGINT[]), CAST(:tids AS BIGINT[]), "
        "CAST(:wids AS BIGINT[]), CAST(:sids AS BIGINT[]), CAST(:token_hashes AS TEXT[]), CAST(:nows AS TIMESTAMP[]), "
        "CAST(:expires AS TIMESTAMP[]), CAST(:ks AS INTEGER[]), CAST(:required AS INTEGER[])) "
        "AS v(aid, pid, tid, wid, sid, token_hash, now, expires, k, required) "
        f"WHERE {used_slots_sql('v.tid', 'v.now')} + v.k < v.required ON CONFLICT (task_id, worker_id) DO NOTHING "
        "RETURNING id"),
}


# PostgreSQL: the statements over a batch's arrays are planned at each run, never from a prepared plan.
# psycopg prepares a statement on its fifth run, and PostgreSQL keeps that plan until the table's statistics
# change: planned while a young database's tables were small, the read of a batch's answer contexts kept a
# sequential scan of `assignments` (its cost growing with every lease: 4-10 ms a batch after a few thousand
# pairs, against 0.5 ms through the primary key). Planned each time, the plan sees the array's length and
# the tables' current size; the planning costs ~0.1 ms a batch, not a statement an answer.
PLANNED_EACH_TIME = frozenset({"many_answer_contexts", "record_answers", "many_project_worker_held",
                                "many_candidates", "lock_tasks", "insert_assignments_if_room"})


# The tasks a worker had are left out: of a linked identity, those of every identity of its person.
_HAD_BY_WORKER = "m.worker_id = :wid"
_HAD_BY_PERSON = "m.worker_id IN (SELECT pw.id FROM workers pw WHERE pw.person_id = :person)"


@functools.lru_cache(maxsize=None)  # the text of a lease's query, built once per ordering and skip count
def candidates_sql(orders_key: str, n_skip: int, by_person: bool = False) -> str:
    skip = (" AND t.id NOT IN (" + ", ".join(f":s{i}" for i in range(n_skip)) + ")") if n_skip else ""
    had = _HAD_BY_PERSON if by_person else _HAD_BY_WORKER
    return (
        "SELECT t.id, t.required_answers, CAST(t.payload AS TEXT), t.external_id FROM tasks t "
        f"WHERE t.project_id = :pid AND t.status = '{T.OPEN}' "
        f"AND NOT EXISTS (SELECT 1 FROM assignments m WHERE m.task_id = t.id AND {had}) "
        f"AND t.answers_count + {ACTIVE_LEASES} < t.required_answers"
        f"{skip} ORDER BY {lease_order.order_by(orders_key)} LIMIT {CANDIDATES_PER_ROUND}{{skip_locked}}")


class Dialect:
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


DIALECTS = {False: Dialect(False), True: Dialect(True)}


class WorkerTx:
    """An open transaction for lease and answer work: the DBAPI cursor for the hot path, a Session for
    the rare paths that need the ORM (adaptive redundancy, gold checks, a build's next stage)."""

    def __init__(self, connection: Connection, session: Session | None = None, *, orm: bool = True):
        self.connection = connection
        self.orm = orm
        self.postgres = connection.dialect.name == "postgresql"
        self.dialect = DIALECTS[self.postgres]
        self.cursor = connection.connection.driver_connection.cursor()
        self._session = session
        self._owns_session = session is None

    def run(self, name: str, params: dict, exclude: str = ""):
        sql = self.dialect.sql(SQL[name], exclude)
        if name in PLANNED_EACH_TIME:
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


def in_session(session: Session, operation, *args):
    """`operation(tx, *args)` in the session's own transaction, with the group commit's rules: committed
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
