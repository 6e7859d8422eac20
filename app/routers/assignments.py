"""Worker routes (lease, answer, return) and the admin review of assignments and workers."""
from __future__ import annotations

import re

from fastapi import APIRouter, Request, Response
from fastapi.exceptions import RequestValidationError
from pydantic import ValidationError
from pydantic_core import to_json
from starlette.types import ASGIApp, Receive, Scope, Send

from app import http_errors
from app.deps import AdminDep, SessionDep
from app.schemas import AnswerIn, AnswerOut, BlockIn, LeaseOut, LeaseRequest, ReturnIn, StatusOut, WorkerOut
from app.services import projects as project_svc
from app.services import scheduling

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


async def _lease(state, project_id: int, raw: bytes, client_ip: str | None) -> tuple[int, bytes]:
    body = _parse(raw, LeaseRequest)
    state.rate_limiter.check(client_ip, body.worker_id)
    leased = await state.dispatcher.call(scheduling.lease_in, project_id, body.source, body.worker_id,
                                         state.clock())
    if leased is None:
        return 204, b""
    return 201, _lease_json(leased)


def _lease_json(leased: scheduling.Lease) -> bytes:
    """A `LeaseOut` as JSON, the task's stored payload text passed through without a parse."""
    head = to_json({"assignment_id": leased.assignment_id, "submit_token": leased.submit_token,
                    "expires_at": leased.expires_at})
    task = b'"task":{"id":%d,"kind":%b,"payload":%b,"external_id":%b}}' % (
        leased.task_id, to_json(leased.kind), leased.payload_json.encode(), to_json(leased.external_id))
    return head[:-1] + b"," + task


async def _answer(state, assignment_id: str, raw: bytes, client_ip: str | None) -> tuple[int, bytes]:
    body = _parse(raw, AnswerIn)
    state.rate_limiter.check(client_ip, assignment_id)
    operation = scheduling.answer_and_lease_next if body.lease_next else scheduling.answer_and_advance
    outcome = await state.dispatcher.call(operation, assignment_id, body.submit_token, body.answer,
                                          body.client_submission_id, body.active_ms, state.clock(),
                                          state.settings.min_seconds_on_task)
    result, following = outcome if body.lease_next else (outcome, None)
    content = to_json({"status": "submitted", "receipt": result.receipt, "task_complete": result.task_complete,
                       "duplicate": result.duplicate})
    if following is None:
        return 200, content
    lease = _lease_json(following.lease) if following.lease is not None else b"null"
    return 200, content[:-1] + b',"next_status":%b,"next":%b}' % (to_json(following.status), lease)


def _client_ip(scope) -> str | None:
    client = scope.get("client")
    return client[0] if client else None


def _json(status: int, content: bytes) -> Response:
    return Response(content or None, status_code=status, media_type="application/json" if content else None)


# These two FastAPI routes document the worker API and serve what the fast path below leaves to them.
@router.post("/projects/{project_id}/assignments", status_code=201, response_model=LeaseOut,
             openapi_extra=_json_body(LeaseRequest),
             responses={204: {"description": "nothing is left for this worker"},
                        403: {"description": "the worker is blocked"},
                        422: {"description": "invalid body"}}, tags=["worker"])
async def lease(project_id: int, request: Request) -> Response:
    return _json(*await _lease(request.app.state, project_id, await request.body(), _client_ip(request.scope)))


@router.post("/assignments/{assignment_id}/answer", response_model=AnswerOut, tags=["worker"],
             openapi_extra=_json_body(AnswerIn),
             responses={403: {"description": "wrong submit token or blocked worker"},
                        409: {"description": "lease expired and slot taken, or already answered"},
                        422: {"description": "the answer does not fit the task"}})
async def answer(assignment_id: str, request: Request) -> Response:
    return _json(*await _answer(request.app.state, assignment_id, await request.body(), _client_ip(request.scope)))


_FAST_ROUTES = (
    (re.compile(r"/api/v1/projects/([0-9]{1,18})/assignments"), lambda m: int(m.group(1)), _lease),
    (re.compile(r"/api/v1/assignments/([^/]{1,64})/answer"), lambda m: m.group(1), _answer),
)


class WorkerFastPath:
    """ASGI middleware that serves lease and answer (nearly all of the traffic) without FastAPI's routing
    and dependency solving, which cost more per request than the work. Same handlers, bodies, statuses
    and error shapes as the routes above; anything it does not match goes on to them."""

    def __init__(self, app: ASGIApp):
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http" and scope["method"] == "POST":
            for pattern, path_value, handler in _FAST_ROUTES:
                match = pattern.fullmatch(scope["path"])
                if match is not None:
                    await self._serve(scope, receive, send, handler, path_value(match))
                    return
        await self.app(scope, receive, send)

    async def _serve(self, scope, receive, send, handler, path_value) -> None:
        chunks = []
        while True:
            message = await receive()
            if message["type"] == "http.disconnect":
                return
            chunks.append(message.get("body", b""))
            if not message.get("more_body", False):
                break
        headers: list[tuple[bytes, bytes]] = []
        try:
            status, content = await handler(scope["app"].state, path_value, b"".join(chunks), _client_ip(scope))
        except Exception as exc:
            rendered = http_errors.render(exc)
            if rendered is None:
                raise  # a bug: ServerErrorMiddleware answers 500
            status, detail, extra = rendered
            content = to_json({"detail": detail})
            headers.extend((k.lower().encode(), v.encode()) for k, v in extra.items())
        if content:
            headers += [(b"content-type", b"application/json"), (b"content-length", b"%d" % len(content))]
        await send({"type": "http.response.start", "status": status, "headers": headers})
        await send({"type": "http.response.body", "body": content})


@router.post("/assignments/{assignment_id}/return", response_model=StatusOut, tags=["worker"])
def return_assignment(assignment_id: str, body: ReturnIn, session: SessionDep) -> StatusOut:
    scheduling.return_assignment(session, assignment_id, body.submit_token)
    return StatusOut(status="returned")


@router.post("/assignments/{assignment_id}/approve", response_model=StatusOut, tags=["admin: review"])
def approve(assignment_id: str, session: SessionDep, _: AdminDep) -> StatusOut:
    return StatusOut(status=scheduling.review_assignment(session, assignment_id, "approve").status)


@router.post("/assignments/{assignment_id}/reject", response_model=StatusOut, tags=["admin: review"])
def reject(assignment_id: str, session: SessionDep, _: AdminDep) -> StatusOut:
    return StatusOut(status=scheduling.review_assignment(session, assignment_id, "reject").status)


def _worker_out(w) -> WorkerOut:
    return WorkerOut(id=w.id, worker_id=w.external_id, source=w.source, blocked=w.blocked, flagged=w.flagged)


@router.post("/workers/{worker_id}/block", response_model=WorkerOut, tags=["admin: review"])
def block(worker_id: int, session: SessionDep, _: AdminDep, body: BlockIn | None = None) -> WorkerOut:
    return _worker_out(project_svc.set_worker_blocked(session, worker_id, True, body.reason if body else None))


@router.post("/workers/{worker_id}/unblock", response_model=WorkerOut, tags=["admin: review"])
def unblock(worker_id: int, session: SessionDep, _: AdminDep) -> WorkerOut:
    return _worker_out(project_svc.set_worker_blocked(session, worker_id, False))
