"""Answering: a worker's answer to the task they leased is checked, stored and counted; a return gives the
lease back.

Two paths, one set of rules: `answer_in` takes one answer at a time and handles everything; `answer_many`
(PostgreSQL) stores a batch's common answers with two statements for all of them. `answer_obstacles` says
why an answer cannot take the common path, for both. What the layer above does around an answer (adaptive
redundancy, the gold check, a build's next stage) is called through `hooks.HOOKS`.

`answer_in` does its work inside a transaction someone else opened and commits (the group commit runs many
of them per transaction); `submit_answer` is the same work in a Session's own transaction, for scripts.
"""
from __future__ import annotations

import hmac
import json
from dataclasses import dataclass
from datetime import datetime
from enum import StrEnum
from typing import Any

from pydantic import ValidationError
from sqlalchemy.orm import Session

from annotation_tasks import AnswerInvalid, get_kind, pacing
from annotation_tasks.review import vote_key
from app.models import Assignment, WorkerSession
from app.security import token_matches
from app.services.errors import Conflict, Forbidden, Invalid, NotFound, ServiceError, Unauthorized
from app.statuses import AssignmentStatus, TaskStatus
from app.worker_core import leasing
from app.worker_core.hooks import HOOKS
from app.worker_core.requests import AnswerRequest, LeaseRequest, NextLease, NextStatus, SubmitResult
from app.worker_core.sessions import CREDENTIAL_REQUIRED
from app.worker_core.worker_sql import MIN_BATCH, Dialect, RetryLater, WorkerTx, in_session

ANSWER_ALONE = object()  # `answer_many` did not store this answer: run it through `answer_in`
ANSWERED = (AssignmentStatus.SUBMITTED, AssignmentStatus.APPROVED, AssignmentStatus.REJECTED)

__all__ = ["ANSWER_ALONE", "MIN_BATCH", "AnswerRequest", "SubmitResult", "answer_in", "answer_many",
           "answer_obstacles", "submit_answer", "validate_answer"]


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
    """Who may answer or return an assignment: the session that leased it (401 without a credential, 403
    with another's), holding its submit token (403). `credential_hash`: the digest of the worker token
    presented, or of each (a browser's session cookies)."""
    hashes = (credential_hash,) if isinstance(credential_hash, str) else tuple(credential_hash or ())
    if not hashes:
        raise Unauthorized(CREDENTIAL_REQUIRED)
    if session_hash is None or not any(hmac.compare_digest(h, session_hash) for h in hashes):
        raise Forbidden("this assignment belongs to another worker session")
    if not submit_token or not token_matches(submit_token, token_hash):
        raise Forbidden("submit_token does not belong to this assignment")


@dataclass(frozen=True)
class AnswerContext:
    """What an answer needs to know of its assignment, worker, task and project (an `answer_context` row)."""
    assignment_id: str
    status: str
    token_hash: str
    task_id: int
    worker_id: int
    project_id: int
    leased_at: Any  # as stored: passed back into the answer row
    expires_at: datetime
    blocked: bool
    flagged: bool
    payload: dict
    task_status: str
    required: int
    answers_count: int
    is_gold: bool
    kind: str
    adaptive: bool
    build_id: int | None
    worker: tuple[str, str]  # (source, external id)
    session_hash: str | None

    @classmethod
    def of(cls, row, dialect: Dialect) -> AnswerContext:
        (aid, status, token_hash, task_id, worker_id, project_id, leased_at, expires_at, blocked, flagged,
         payload, task_status, required, answers_count, is_gold, kind, adaptive, build_id, worker_source,
         worker_external_id, session_hash) = row
        return cls(aid, status, token_hash, task_id, worker_id, project_id, leased_at, dialect.read_when(expires_at),
                   blocked, flagged, dialect.read_json(payload), task_status, required, answers_count, is_gold, kind,
                   bool(dialect.read_json(adaptive)), build_id, (worker_source, worker_external_id), session_hash)


class AnswerObstacle(StrEnum):
    """Why an answer cannot take the common path (store it, count it); `answer_in` handles each."""
    ANSWERED = "the assignment was answered already: a resend, or a 409"
    RETURNED = "the assignment was returned: a 409"
    BLOCKED = "the worker is blocked: a 403"
    EXPIRED = "the lease expired: the answer keeps its slot only if nobody took it"
    NEWLY_TOO_FAST = "answered faster than the project's minimum by a worker not yet flagged: flags them"
    GOLD = "a gold task: its worker's gold check is queued as a job (inline: run on the ORM)"
    ADAPTIVE_COMPLETION = ("it reaches the required answers under adaptive redundancy: the refit job decides "
                           "(inline: the crowd model, on the ORM)")


def too_fast(active_ms: int | None, min_seconds_on_task: float | None, kind: str) -> bool:
    """Sooner than the threshold in force (annotation_tasks/pacing.py): the server's setting, or the
    kind's own when it is None."""
    if active_ms is None:
        return False
    limit = pacing.min_seconds_on_task(kind, min_seconds_on_task)
    return bool(limit and active_ms < limit * 1000)


def answer_obstacles(ctx: AnswerContext, request: AnswerRequest, count: int) -> frozenset[AnswerObstacle]:
    """Why this answer cannot take the common path: the one place of these rules, for `answer_in` and
    `answer_many` alike. `count`: the task's answers with this one. Raises what the request gets when it
    may not answer this assignment at all (`answer_rule`: 401, 403). Empty: the common path (the answer's
    own validity is checked apart, by `validate_answer`)."""
    answer_rule(request.credential_hash, ctx.session_hash, request.submit_token, ctx.token_hash)
    obstacles = set()
    if ctx.status in ANSWERED:
        obstacles.add(AnswerObstacle.ANSWERED)
    elif ctx.status == AssignmentStatus.RETURNED:
        obstacles.add(AnswerObstacle.RETURNED)
    if ctx.blocked:
        obstacles.add(AnswerObstacle.BLOCKED)
    if ctx.status == AssignmentStatus.EXPIRED or ctx.expires_at <= request.now:
        obstacles.add(AnswerObstacle.EXPIRED)
    if too_fast(request.active_ms, request.min_seconds_on_task, ctx.kind) and not ctx.flagged:
        obstacles.add(AnswerObstacle.NEWLY_TOO_FAST)
    if ctx.is_gold:
        obstacles.add(AnswerObstacle.GOLD)
    if count >= ctx.required and ctx.adaptive:
        obstacles.add(AnswerObstacle.ADAPTIVE_COMPLETION)
    return frozenset(obstacles)


def answer_in(tx: WorkerTx, request: AnswerRequest) -> SubmitResult:
    """Store the answer of the session whose token hashes to `request.credential_hash`, in `tx`. A
    ServiceError raised after a write means: keep that write. The receipt is the caller's to sign
    (`receipt_for`)."""
    if len(request.assignment_id) > 64:
        raise NotFound("assignment not found")
    # PostgreSQL: the assignment and its task are locked, so a second submission of it sees it answered.
    row = tx.first("answer_context", {"aid": request.assignment_id})
    if row is None:
        if tx.postgres and tx.first("assignment_exists", {"aid": request.assignment_id}) is not None:
            raise RetryLater()  # another transaction holds it or its task
        raise NotFound(f"assignment {request.assignment_id} not found")
    ctx = AnswerContext.of(row, tx.dialect)
    aid, task_id, worker_id, project_id, required = (ctx.assignment_id, ctx.task_id, ctx.worker_id,
                                                     ctx.project_id, ctx.required)
    answers_count = ctx.answers_count + 1
    obstacles = answer_obstacles(ctx, request, answers_count)
    if AnswerObstacle.ANSWERED in obstacles:
        stored = tx.first("stored_answer", {"aid": aid})
        if stored is not None and request.client_submission_id and stored[0] == request.client_submission_id:
            return SubmitResult(AssignmentStatus.SUBMITTED, "", stored[1] == TaskStatus.COMPLETE, duplicate=True,
                                project_id=project_id, worker=ctx.worker, credential_hash=ctx.session_hash)
        raise Conflict("this assignment was already answered")
    if AnswerObstacle.RETURNED in obstacles:
        raise Conflict("this assignment was returned; lease a new task")
    if AnswerObstacle.BLOCKED in obstacles:
        raise Forbidden("this worker is blocked from this service")

    stored_answer = validate_answer(ctx.kind, ctx.payload, request.answer)

    now = request.now
    if AnswerObstacle.EXPIRED in obstacles:
        # A late answer keeps its slot only if nobody took the slot meanwhile.
        if (ctx.task_status != TaskStatus.OPEN
                or leasing.used_slots(tx, task_id, now, exclude_assignment=aid) + 1 > required):
            tx.run("expire", {"aid": aid})
            raise Conflict("the lease expired and its slot was given to another worker")

    flagged_fast = too_fast(request.active_ms, request.min_seconds_on_task, ctx.kind)
    if AnswerObstacle.NEWLY_TOO_FAST in obstacles:
        limit = pacing.min_seconds_on_task(ctx.kind, request.min_seconds_on_task)
        tx.run("flag_worker", {"wid": worker_id, "yes": True,
                               "reason": f"answered in {request.active_ms} ms (minimum {limit:g} s)"})
    params = {"aid": aid, "pid": project_id, "tid": task_id, "wid": worker_id, "answer": json.dumps(stored_answer),
              "csid": request.client_submission_id, "started": ctx.leased_at, "now": tx.dialect.when(now),
              "active_ms": request.active_ms, "flagged_fast": flagged_fast, "count": answers_count,
              "vote_key": vote_key(stored_answer)}
    awaiting = AnswerObstacle.ADAPTIVE_COMPLETION in obstacles and not HOOKS.inline
    if AnswerObstacle.ADAPTIVE_COMPLETION not in obstacles or awaiting:
        # Awaiting: the task stays open with no free slot (its answers reach what it requires), so no lease
        # takes it until the refit job decides it (app/services/refits.py).
        params["status"], params["required"] = ((TaskStatus.OPEN, required) if awaiting
                                                else _fixed_next_state(answers_count, required))
        if tx.postgres:
            # The task's next state is known before the write: the three writes as one statement (one round trip).
            tx.run("record_answer", params)
        else:
            tx.run("insert_answer", params)
            tx.run("mark_submitted", params)
            tx.run("count_answer", params)
    else:
        tx.run("insert_answer", params)
        tx.run("mark_submitted", params)
        # Adaptive redundancy asks the crowd model, which reads the answers, this one included.
        session = tx.session()
        params["status"], params["required"] = HOOKS.completion_rule()(session, project_id, task_id, answers_count,
                                                                       required)
        tx.settle()
        tx.run("count_answer", params)
    gold = AnswerObstacle.GOLD in obstacles
    if gold and HOOKS.inline:
        session = tx.session()
        HOOKS.gold_check()(session, project_id, worker_id)
        tx.settle()
    return SubmitResult.stored(params["status"] == TaskStatus.COMPLETE, project_id=project_id,
                               build_id=ctx.build_id, worker=ctx.worker, credential_hash=ctx.session_hash,
                               awaiting_decision=awaiting, gold_worker_id=worker_id if gold and not HOOKS.inline
                               else None)


def _fixed_next_state(answers_count: int, required: int) -> tuple[str, int]:
    """(status, required answers) of a task with a fixed number of required answers."""
    return (TaskStatus.OPEN if answers_count < required else TaskStatus.COMPLETE), required


def answer_many(tx: WorkerTx, requests: list[AnswerRequest]) -> list[SubmitResult | object]:
    """PostgreSQL: store many answers with two statements for all of them (their contexts read and locked
    in one, their writes in one), where `answer_in` takes two an answer. Only the common case is stored
    here: an answer with no `answer_obstacles` and a valid answer, answered once in the batch, and no
    earlier answer of its task in the batch left alone. A task's answers in the batch count up from its
    stored count, in the batch's order. Everything else comes back as ANSWER_ALONE, for the caller to run
    through `answer_in` afterwards (which has the rules and the errors for all of it, and then sees these
    answers stored); so do batches of fewer than MIN_BATCH answers."""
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
        ctx = AnswerContext.of(row, tx.dialect)
        count = counted.get(ctx.task_id, (ctx.answers_count, ""))[0] + 1
        stored_answer = None
        if ctx.assignment_id not in seen and ctx.task_id not in alone and _common(ctx, request, count):
            try:
                stored_answer = validate_answer(ctx.kind, ctx.payload, request.answer)
            except Invalid:
                pass
        seen.add(ctx.assignment_id)
        if stored_answer is None:
            # So that each task's answers count up in the requests' order, as `answer_in` one after the
            # other counts them (which answer completes the task is in its reply).
            alone.add(ctx.task_id)
            continue
        new_status, _ = _fixed_next_state(count, ctx.required)
        counted[ctx.task_id] = (count, new_status)
        result = SubmitResult.stored(new_status == TaskStatus.COMPLETE, project_id=ctx.project_id,
                                     build_id=ctx.build_id, worker=ctx.worker, credential_hash=ctx.session_hash)
        answers.append((i, (ctx.assignment_id, ctx.project_id, ctx.task_id, ctx.worker_id, json.dumps(stored_answer),
                            request.client_submission_id, ctx.leased_at, tx.dialect.when(request.now),
                            request.active_ms, too_fast(request.active_ms, request.min_seconds_on_task, ctx.kind),
                            vote_key(stored_answer)),
                        result))
    if not answers:
        return out
    columns = [list(column) for column in zip(*(values for _, values, _ in answers))]
    params = dict(zip(("aids", "pids", "tids", "wids", "answers", "csids", "starts", "nows", "active", "fast",
                       "vote_keys"),
                      columns))
    params.update(task_ids=list(counted), counts=[c for c, _ in counted.values()],
                  statuses=[s for _, s in counted.values()])
    tx.run("record_answers", params)
    for i, _, result in answers:
        out[i] = result
    return out


def _common(ctx: AnswerContext, request: AnswerRequest, count: int) -> bool:
    """No `answer_obstacles` (what they raise or return otherwise, `answer_in` will)."""
    try:
        return not answer_obstacles(ctx, request, count)
    except ServiceError:
        return False


# ------------------------------------------------------------------------ after the answer ---------
def after_answer(tx: WorkerTx, result: SubmitResult) -> SubmitResult:
    """The registered `after_answer` hooks, in the answer's transaction (a build's next stage is queued as a
    job there: one small insert, so the job commits with the answer or not at all)."""
    if not result.duplicate:
        for hook in HOOKS.after_answer:
            hook(tx, result)
    return result


def answer_and_advance(tx: WorkerTx, request: AnswerRequest) -> SubmitResult:
    """`answer_in`, then `after_answer`: what an answer does, in `tx`."""
    return after_answer(tx, answer_in(tx, request))


def next_request(result: SubmitResult, now: datetime) -> LeaseRequest:
    """The lease an answer that asked for the worker's next task wants."""
    assert result.project_id is not None
    return LeaseRequest(result.project_id, result.credential_hash, now)


def lease_after_answer(tx: WorkerTx, result: SubmitResult, now: datetime) -> NextLease:
    """The lease part of `answer_and_lease_next`, after its answer."""
    try:
        lease = leasing.lease_in(tx, next_request(result, now))
    except (RetryLater, ServiceError):
        # Not raised: a RetryLater would run the answer again, and the answer is already written.
        return NextLease(NextStatus.RETRY)
    return next_lease(lease)


def next_lease(lease) -> NextLease:
    return NextLease(NextStatus.LEASED, lease) if lease is not None else NextLease(NextStatus.NOTHING_LEFT)


def answer_and_lease_next(tx: WorkerTx, request: AnswerRequest) -> tuple[SubmitResult, NextLease]:
    """`answer_and_advance`, then the same worker's next lease in the same project, in `tx`: one round trip
    per task for an annotator instead of two. The answer stands whatever the lease part gives; an error
    of the answer (403, 409, 422) is raised as without the lease, and no lease is taken."""
    result = answer_and_advance(tx, request)
    return result, lease_after_answer(tx, result, request.now)


def answer_request(tx: WorkerTx, request: AnswerRequest):
    """The answer route's operation: `answer_and_lease_next` when the request asks for the next task, else
    `answer_and_advance`."""
    return answer_and_lease_next(tx, request) if request.lease_next else answer_and_advance(tx, request)


def submit_answer(session: Session, assignment_id: str, submit_token: str, answer: Any,
                  client_submission_id: str | None, active_ms: int | None, now: datetime,
                  min_seconds_on_task: float | None = 0.0, credential_hash: str | tuple[str, ...] | None = None
                  ) -> SubmitResult:
    """`answer_and_advance` in the session's own transaction (for scripts and tests)."""
    return in_session(session, answer_and_advance, AnswerRequest(
        assignment_id, submit_token, answer, client_submission_id, active_ms, now, min_seconds_on_task,
        credential_hash))


# ------------------------------------------------------------------------ returning ----------------
def return_assignment(session: Session, assignment_id: str, submit_token: str,
                      credential_hash: str | tuple[str, ...] | None = None) -> None:
    """Give a lease back (its slot is free at once), by the session that holds it, with its submit token."""
    if len(assignment_id) > 64:
        raise NotFound("assignment not found")
    assignment = session.get(Assignment, assignment_id)
    if assignment is None:
        raise NotFound(f"assignment {assignment_id} not found")
    holder = session.get(WorkerSession, assignment.session_id) if assignment.session_id is not None else None
    answer_rule(credential_hash, holder.token_hash if holder else None, submit_token, assignment.submit_token_hash)
    if assignment.status != AssignmentStatus.LEASED:
        raise Conflict(f"assignment is {assignment.status}; only a leased assignment can be returned")
    assignment.status = AssignmentStatus.RETURNED
    session.commit()
