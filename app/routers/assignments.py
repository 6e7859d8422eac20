"""Worker routes (lease, answer, return) and the admin review of assignments and workers.

Lease and answer are served by `app.middleware.WorkerFastPath` with the handlers of `FAST_ROUTES`."""
from __future__ import annotations

import re

from fastapi import APIRouter, Request, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.exceptions import RequestValidationError
from pydantic import ValidationError
from pydantic_core import to_json

from app import identity
from app.deps import AdminDep, ClockDep, ReadSessionDep, SessionDep
from app.schemas import (
    AnswerIn,
    AnswerOut,
    BlockIn,
    InviteOut,
    InvitesIn,
    InvitesOut,
    LeaseOut,
    LeaseRequest,
    LinkIn,
    PersonOut,
    ReturnIn,
    SessionIn,
    SessionOut,
    StatusOut,
    WorkerOut,
)
from app.security import receipt_for
from app.services import persons, reconcile
from app.services import projects as project_svc
from app.services import suspicious as suspicious_svc
from app.services.errors import Forbidden, Invalid, Unauthorized
from app.services.invites import issue_invites
from app.worker_core import answering, review, sessions
from app.worker_core import requests as core

router = APIRouter(prefix="/api/v1")


def _json_body(model) -> dict:
    """The request body of a route that parses its own body, for the OpenAPI document."""
    schema = model.model_json_schema()
    assert "$defs" not in schema, "nested models need components, not an inline schema"
    return {"requestBody": {"required": True, "content": {"application/json": {"schema": schema}}}}


def _parse(raw: bytes, model):
    """The body through the model's JSON parser: the same checks and 422s as a FastAPI body parameter,
    without its per-request dict round trip."""
    try:
        return model.model_validate_json(raw)
    except ValidationError as exc:
        raise RequestValidationError([{**e, "loc": ("body", *e["loc"])}
                                      for e in exc.errors(include_url=False, include_context=False)]) from None


async def _lease(state, project_id: int, raw: bytes, scope) -> tuple[int, bytes, list]:
    body = _parse(raw, LeaseRequest)
    client_ip = identity.client_address(scope, state.settings.trusted_proxies)
    hashes = identity.credentials(scope, project_id)
    opened = None
    if not hashes:
        if body.worker_id is None:
            raise Unauthorized(sessions.CREDENTIAL_REQUIRED)
        if not identity.is_json(scope):  # a cross-site form cannot send JSON: it cannot open a session
            raise Forbidden("first contact takes a JSON body (Content-Type: application/json)")
        # First contact of an API client: the claim opens a session (409 if that worker has one already).
        opened = await open_session(state, project_id, {"worker_id": body.worker_id}, scope, client_ip)
        hashes = (opened.token_hash,)
    await state.rate_limiter.check_async(client_ip, hashes[0])
    leased = await state.dispatcher.submit(core.LeaseRequest(project_id, hashes[0], state.clock()))
    headers = [(b"x-worker-token", opened.worker_token.encode())] if opened else []
    if leased is None:
        return 204, b"", headers
    return 201, _lease_json(leased, opened.worker_token if opened else None), headers


async def open_session(state, project_id: int, fields: dict, scope, client_ip: str | None):
    """First contact through the group commit: the claim checked, a worker session opened."""
    now = state.clock()
    claim = identity.claim_from(fields, state.signing_key, project_id, now, client_ip, identity.user_agent(scope))
    await state.rate_limiter.check_session_async(client_ip)
    return await state.dispatcher.submit(core.SessionRequest(project_id, claim, now,
                                                        state.settings.max_active_leases_per_address))


def _lease_json(leased: core.Lease, worker_token: str | None = None) -> bytes:
    """A `LeaseOut` as JSON, the task's stored payload text passed through without a parse."""
    fields = {"assignment_id": leased.assignment_id, "submit_token": leased.submit_token,
              "expires_at": leased.expires_at}
    if worker_token is not None:
        fields["worker_token"] = worker_token
    head = to_json(fields)
    # Not the task's external_id: an admin chooses it (often from the source's file names), so it may carry
    # the answer; it stays in the admin API and the exports.
    task = b'"task":{"id":%d,"kind":%b,"payload":%b}}' % (
        leased.task_id, to_json(leased.kind), leased.payload_json.encode())
    return head[:-1] + b"," + task


async def _answer(state, assignment_id: str, raw: bytes, scope) -> tuple[int, bytes, list]:
    body = _parse(raw, AnswerIn)
    client_ip = identity.client_address(scope, state.settings.trusted_proxies)
    hashes = identity.credentials(scope, None)
    if not hashes:
        raise Unauthorized(sessions.CREDENTIAL_REQUIRED)
    await state.rate_limiter.check_async(client_ip, assignment_id)
    outcome = await state.dispatcher.submit(core.AnswerRequest(
        assignment_id, body.submit_token, body.answer, body.client_submission_id, body.active_ms, state.clock(),
        state.settings.min_seconds_on_task, hashes, lease_next=body.lease_next))
    result, following = outcome if body.lease_next else (outcome, None)
    content = to_json({"status": "submitted", "receipt": receipt_for(assignment_id, state.signing_key),
                       "task_complete": result.task_complete, "duplicate": result.duplicate})
    if following is None:
        return 200, content, []
    lease = _lease_json(following.lease) if following.lease is not None else b"null"
    return 200, content[:-1] + b',"next_status":%b,"next":%b}' % (to_json(following.status), lease), []


def _json(status: int, content: bytes, headers: list) -> Response:
    response = Response(content or None, status_code=status, media_type="application/json" if content else None)
    for name, value in headers:
        response.headers[name.decode()] = value.decode()
    return response


# These two FastAPI routes document the worker API and serve what the fast path below leaves to them.
@router.post("/projects/{project_id}/assignments", status_code=201, response_model=LeaseOut,
             openapi_extra=_json_body(LeaseRequest),
             responses={204: {"description": "nothing is left for this worker"},
                        401: {"description": "no worker credential (and no worker_id to open a session with)"},
                        403: {"description": "the worker is blocked, or the session is another project's"},
                        409: {"description": "first contact: that worker has a session in this project already"},
                        429: {"description": "a rate or active-lease limit: see Retry-After"},
                        422: {"description": "invalid body"}}, tags=["worker"])
async def lease(project_id: int, request: Request) -> Response:
    return _json(*await _lease(request.app.state, project_id, await request.body(), request.scope))


@router.post("/assignments/{assignment_id}/answer", response_model=AnswerOut, tags=["worker"],
             openapi_extra=_json_body(AnswerIn),
             responses={401: {"description": "no worker credential"},
                        403: {"description": "another session's assignment, wrong submit token or blocked worker"},
                        409: {"description": "lease expired and slot taken, or already answered"},
                        422: {"description": "the answer does not fit the task"}})
async def answer(assignment_id: str, request: Request) -> Response:
    return _json(*await _answer(request.app.state, assignment_id, await request.body(), request.scope))


# Served by `app.middleware.WorkerFastPath` (app/main.py adds it with these).
FAST_ROUTES = (
    (re.compile(r"/api/v1/projects/([0-9]{1,18})/assignments"), lambda m: int(m.group(1)), _lease),
    (re.compile(r"/api/v1/assignments/([^/]{1,64})/answer"), lambda m: m.group(1), _answer),
)


@router.post("/assignments/{assignment_id}/return", response_model=StatusOut, tags=["worker"])
def return_assignment(assignment_id: str, body: ReturnIn, session: SessionDep, request: Request) -> StatusOut:
    answering.return_assignment(session, assignment_id, body.submit_token, identity.credentials(request.scope, None))
    return StatusOut(status="returned")


@router.post("/projects/{project_id}/sessions", status_code=201, response_model=SessionOut, tags=["worker"],
             responses={403: {"description": "the claim does not fit the project's identity mode, or the worker "
                                             "is blocked"},
                        409: {"description": "that worker has a session in this project already"},
                        422: {"description": "an id with control, format or bidi characters, or none"},
                        429: {"description": "too many new sessions from this address"}})
async def open_worker_session(project_id: int, body: SessionIn, request: Request) -> SessionOut:
    """First contact of an API client: a worker session and its bearer worker token (shown once)."""
    if not identity.is_json(request.scope):
        raise Forbidden("first contact takes a JSON body (Content-Type: application/json)")
    state = request.app.state
    client_ip = identity.client_address(request.scope, state.settings.trusted_proxies)
    opened = await open_session(state, project_id, body.model_dump(exclude_none=True), request.scope, client_ip)
    return SessionOut(worker_token=opened.worker_token, worker_id=opened.external_id, project_id=project_id)


@router.post("/projects/{project_id}/invites", status_code=201, response_model=InvitesOut, tags=["admin: workers"])
def create_invites(project_id: int, body: InvitesIn, session: SessionDep, clock: ClockDep, request: Request,
                   _: AdminDep) -> InvitesOut:
    """Signed, expiring invitation links, one person each, for a project whose identity is `invite`."""
    state = request.app.state
    invites = issue_invites(session, project_id, body.count, state.signing_key, clock(),
                            body.expires_in_seconds or state.settings.invite_seconds)
    return InvitesOut(invites=[InviteOut(worker_id=i.worker_id, url=i.path(project_id), expires_at=i.expires_at)
                               for i in invites])


@router.get("/projects/{project_id}/quality/suspicious", tags=["admin: workers"])
def suspicious_workers(project_id: int, session: ReadSessionDep, _: AdminDep, min_shared: int = 5,
                       fast_seconds: float = 3.0) -> dict:
    """Sybil and collusion signals: worker ids sharing an address or a user agent, and pairs agreeing far
    above the project's agreement at implausible speed. Block a worker to take their answers out of
    consolidation."""
    return suspicious_svc.suspicious(session, project_id, min_shared=max(1, min_shared), fast_seconds=fast_seconds)


@router.post("/projects/{project_id}/submissions/import", tags=["admin: review"],
             openapi_extra={"requestBody": {"required": True, "content": {"text/csv": {"schema": {"type": "string"}}}}})
async def import_platform_submissions(project_id: int, request: Request, _: AdminDep) -> dict:
    """A platform's submission list as CSV (Prolific's submissions export, an MTurk assignment list): the
    answers of rejected, returned or timed-out submissions are rejected (they stop counting), of approved
    ones approved. Rows are matched by Prolific SESSION_ID / MTurk assignmentId, else by participant id."""
    raw = await request.body()
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise Invalid("the submission list is not UTF-8") from None
    with request.app.state.sessionmaker() as session:
        return await run_in_threadpool(reconcile.import_submissions, session, project_id, text)


@router.post("/assignments/{assignment_id}/approve", response_model=StatusOut, tags=["admin: review"])
def approve(assignment_id: str, session: SessionDep, _: AdminDep) -> StatusOut:
    return StatusOut(status=review.review_assignment(session, assignment_id, "approve").status)


@router.post("/assignments/{assignment_id}/reject", response_model=StatusOut, tags=["admin: review"])
def reject(assignment_id: str, session: SessionDep, _: AdminDep) -> StatusOut:
    return StatusOut(status=review.review_assignment(session, assignment_id, "reject").status)


def _worker_out(w) -> WorkerOut:
    return WorkerOut(id=w.id, worker_id=w.external_id, source=w.source, blocked=w.blocked, flagged=w.flagged,
                     person_id=w.person_id)


def _person_out(workers) -> PersonOut:
    return PersonOut(person_id=workers[0].person_id if workers else None, workers=[_worker_out(w) for w in workers])


@router.post("/workers/{worker_id}/link", response_model=PersonOut, tags=["admin: review"],
             responses={404: {"description": "no such worker"},
                        422: {"description": "nothing to link, or a predictor"}})
def link_workers(worker_id: int, body: LinkIn, session: SessionDep, _: AdminDep) -> PersonOut:
    """Link identities of one person: a block, `max_tasks_per_worker` and one vote per task then follow the
    person (a blocked identity blocks them all)."""
    return _person_out(persons.link(session, worker_id, body.worker_ids))


@router.post("/workers/{worker_id}/unlink", response_model=PersonOut, tags=["admin: review"],
             responses={404: {"description": "no such worker"}})
def unlink_worker(worker_id: int, session: SessionDep, _: AdminDep) -> PersonOut:
    """Take an identity out of its person; the identities left of that person come back. Blocks stay."""
    return _person_out(persons.unlink(session, worker_id))


@router.get("/workers/{worker_id}/person", response_model=PersonOut, tags=["admin: review"],
            responses={404: {"description": "no such worker"}})
def worker_person(worker_id: int, session: ReadSessionDep, _: AdminDep) -> PersonOut:
    """Every identity of the worker's person (the worker alone when it is linked to nobody)."""
    return _person_out(persons.identities(session, persons.get_worker(session, worker_id)))


@router.post("/workers/{worker_id}/block", response_model=WorkerOut, tags=["admin: review"])
def block(worker_id: int, session: SessionDep, _: AdminDep, body: BlockIn | None = None) -> WorkerOut:
    return _worker_out(project_svc.set_worker_blocked(session, worker_id, True, body.reason if body else None))


@router.post("/workers/{worker_id}/unblock", response_model=WorkerOut, tags=["admin: review"])
def unblock(worker_id: int, session: SessionDep, _: AdminDep) -> WorkerOut:
    return _worker_out(project_svc.set_worker_blocked(session, worker_id, False))
