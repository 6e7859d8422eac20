"""Annotator pages: `GET /annotate/{project_id}` renders the task page; it never leases or writes.

The page's script then opens (or resumes) the worker's session with a POST to `/annotate/{id}/session`,
which sets an HttpOnly cookie, and leases and answers over the JSON API with that cookie, so a worker
never waits for a full page load between tasks. Who the worker claims to be comes from the URL: our own
`worker_id`, an invitation, or the parameters Mechanical Turk and Prolific add to an external link; the
claim is checked at that first POST, and from then on the session, not the URL, says who the worker is.
A cross-site `<img>` or form therefore cannot lease, and cannot touch a worker's open page.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal
from urllib.parse import urlsplit

from fastapi import APIRouter, Request
from fastapi.responses import HTMLResponse, JSONResponse
from pydantic import Field
from sqlalchemy import func, select

import annotation_tasks
from annotation_tasks import pacing
from app import identity
from app.deps import AdminDep, ClockDep, ReadSessionDep, SessionDep
from app.models import Assignment, Project, Task, TaskProblem, Worker, WorkerSession
from app.schemas import Body, SessionIn, SessionOut
from app.security import hash_token, normalise_worker_id, participant_code
from app.services import errors
from app.services import practice as practice_svc
from app.statuses import fills_a_slot
from app.templating import templates
from app.worker_core import answering
from app.worker_core import practice as practice_rules
from app.worker_core.sessions import IDENTITY_SOURCES, WRONG_MODE, open_session

router = APIRouter()

MTURK_HOSTS = ("https://www.mturk.com", "https://workersandbox.mturk.com")
PROLIFIC_HOST = "https://app.prolific.com"
MTURK_PREVIEW_ID = "ASSIGNMENT_ID_NOT_AVAILABLE"
REDIRECT_SECONDS = 3

# Scripts and styles only from our own static files; framing only by us and the two platforms;
# forms may post only to us and to MTurk's externalSubmit.
CONTENT_SECURITY_POLICY = "; ".join(
    [
        "default-src 'self'",
        "script-src 'self'",
        "style-src 'self'",
        "img-src 'self' data: https:",
        "connect-src 'self'",
        "font-src 'self'",
        "object-src 'none'",
        "base-uri 'none'",
        "form-action 'self' " + " ".join(MTURK_HOSTS),
        "frame-ancestors 'self' " + " ".join(MTURK_HOSTS) + " " + PROLIFIC_HOST,
    ]
)
PAGE_HEADERS = {
    "Content-Security-Policy": CONTENT_SECURITY_POLICY,
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "same-origin",
    "Cache-Control": "no-store",
}



class PageError(Exception):
    """A request the page cannot serve; rendered as a short message with its status."""

    def __init__(self, status_code: int, heading: str, text: str):
        super().__init__(text)
        self.status_code = status_code
        self.heading = heading
        self.text = text


@dataclass(frozen=True)
class Visitor:
    """Who opened the page, and through which platform."""

    source: str  # "local", "mturk", "prolific" or "invite"
    external_id: str | None  # None in an MTurk preview and for an invitation (its token says who)
    preview: bool = False
    claim: dict | None = None  # the fields of the first contact, as the session POST takes them
    mturk_assignment_id: str | None = None
    mturk_hit_id: str | None = None
    mturk_submit_to: str | None = None


def _checked_id(value: str | None, name: str) -> str:
    if value is None or not value.strip():
        raise PageError(400, "Missing worker id",
                        f"This link has no {name}; open the task from the link you were given.")
    try:
        return normalise_worker_id(value, name)
    except ValueError as exc:
        raise PageError(422, "Invalid worker id", f"The {name} in this link is not valid: {exc}.") from exc


def mturk_submit_origin(turk_submit_to: str) -> str:
    """The MTurk origin to post the HIT to; anything but the two MTurk hosts is refused."""
    parts = urlsplit(turk_submit_to.strip())
    origin = f"{parts.scheme}://{parts.netloc}".lower()
    if (
        origin not in MTURK_HOSTS
        or parts.path not in ("", "/")
        or parts.query
        or parts.fragment
        or parts.username
        or parts.port
    ):
        raise PageError(400, "Invalid MTurk link", "turkSubmitTo must be https://www.mturk.com or https://workersandbox.mturk.com.")
    return origin


def identify(params: dict[str, str]) -> Visitor:
    """Read the worker's identity from the query string of a local, MTurk or Prolific link."""
    if any(k in params for k in ("assignmentId", "hitId", "turkSubmitTo", "workerId")):
        assignment_id = (params.get("assignmentId") or "").strip()
        submit_to = params.get("turkSubmitTo")
        origin = mturk_submit_origin(submit_to) if submit_to else None
        hit_id = params.get("hitId")
        if assignment_id == MTURK_PREVIEW_ID:
            return Visitor(source="mturk", external_id=None, preview=True, mturk_assignment_id=assignment_id,
                           mturk_hit_id=hit_id, mturk_submit_to=origin)
        worker = _checked_id(params.get("workerId"), "workerId")
        assignment_id = _checked_id(assignment_id or None, "assignmentId")
        if origin is None:
            raise PageError(400, "Invalid MTurk link", "This MTurk link has no turkSubmitTo.")
        hit_id = _checked_id(hit_id, "hitId") if hit_id else None
        return Visitor(source="mturk", external_id=worker, mturk_assignment_id=assignment_id,
                       mturk_hit_id=hit_id, mturk_submit_to=origin,
                       claim={"workerId": worker, "assignmentId": assignment_id, "hitId": hit_id})
    if "PROLIFIC_PID" in params:
        pid = _checked_id(params.get("PROLIFIC_PID"), "PROLIFIC_PID")
        study = _checked_id(params.get("STUDY_ID"), "STUDY_ID") if params.get("STUDY_ID") else None
        session = _checked_id(params.get("SESSION_ID"), "SESSION_ID") if params.get("SESSION_ID") else None
        return Visitor(source="prolific", external_id=pid,
                       claim={"PROLIFIC_PID": pid, "STUDY_ID": study, "SESSION_ID": session})
    if params.get("invite"):
        return Visitor(source="invite", external_id=None, claim={"invite": params["invite"][:400]})
    worker = _checked_id(params.get("worker_id"), "worker_id")
    return Visitor(source="local", external_id=worker, claim={"worker_id": worker})


def _safe_http_url(value: Any) -> str | None:
    if not isinstance(value, str):
        return None
    parts = urlsplit(value.strip())
    if parts.scheme not in ("http", "https") or not parts.netloc:
        return None
    return value.strip()


# ---- rendering ----

def _message(request: Request, error: PageError) -> HTMLResponse:
    return templates.TemplateResponse(
        request,
        "annotate/message.html",
        {"heading": error.heading, "text": error.text, "status_code": error.status_code},
        status_code=error.status_code,
        headers=PAGE_HEADERS,
    )


def _sample_payload(session: Any, project_id: int) -> dict[str, Any] | None:
    """An MTurk preview shows the first task read-only, without leasing it."""
    return session.scalars(
        select(Task.payload).where(Task.project_id == project_id).order_by(Task.id).limit(1)
    ).first()


_MODE_OF_SOURCE = {"local": "open", "invite": "invite", "prolific": "prolific", "mturk": "mturk"}


@router.get("/annotate/{project_id}", response_class=HTMLResponse, include_in_schema=True, tags=["annotate"])
def annotate_page(project_id: int, request: Request, session: ReadSessionDep) -> HTMLResponse:
    """The task page. It reads and never writes: its script opens the worker's session (a POST) and leases."""
    try:
        visitor = identify(dict(request.query_params))
        project = session.get(Project, project_id)
        if project is None:
            raise PageError(404, "Project not found", "There is no project at this address.")
        try:
            kind = annotation_tasks.get_kind(project.kind)
        except KeyError:
            raise PageError(404, "Unknown task kind",
                            "This project uses a task kind that this server cannot show.") from None
        lease = None
        if visitor.preview:
            lease = _preview_lease(project, _sample_payload(session, project_id))
        else:
            if _MODE_OF_SOURCE[visitor.source] != project.identity:
                raise PageError(403, "Wrong link",
                                WRONG_MODE.get(project.identity, "This link does not fit this project."))
            if visitor.external_id is not None and _blocked(session, visitor):
                raise PageError(403, "No tasks for you", "Your account cannot take tasks in this project.")
    except PageError as error:
        return _message(request, error)
    return _render(request, project, kind, visitor, lease)


def _preview_lease(project: Project, payload: dict | None) -> dict | None:
    """A stand-in lease of a task shown read-only: no assignment, no token, nothing leased."""
    return None if payload is None else {
        "assignment_id": None, "submit_token": None, "expires_at": None,
        "task": {"id": None, "kind": project.kind, "payload": payload},
    }


def preview_page(request: Request, project: Project, payload: dict | None, banner: str) -> HTMLResponse:
    """The task page as a worker sees it, showing `payload` read-only (the console's preview): it leases
    nothing and cannot submit."""
    kind = annotation_tasks.get_kind(project.kind)
    return _render(request, project, kind, Visitor(source="local", external_id=None, preview=True),
                   _preview_lease(project, payload), preview_banner=banner)


def _render(request: Request, project: Project, kind: annotation_tasks.TaskKind, visitor: Visitor, lease: dict | None,
            preview_banner: str | None = None) -> HTMLResponse:
    mturk = None
    if visitor.source == "mturk" and not visitor.preview:
        mturk = {
            "assignment_id": visitor.mturk_assignment_id,
            "hit_id": visitor.mturk_hit_id,
            "submit_url": f"{visitor.mturk_submit_to}/mturk/externalSubmit",
        }
    config = project.config or {}
    page_data = {
        "project": {"id": project.id, "name": project.name, "kind": project.kind},
        "min_seconds_on_task": pacing.min_seconds_on_task(project.kind,
                                                          request.app.state.settings.min_seconds_on_task),
        "progress": {"max_tasks": _cap(config)},
        "problem_url": f"/annotate/{project.id}/problem",
        "practice": _practice_for_page(project),
        "worker": {"id": visitor.external_id, "source": visitor.source},
        "claim": visitor.claim,
        "session_url": f"/annotate/{project.id}/session",
        "done_url": f"/annotate/{project.id}/done",
        "preview": visitor.preview,
        "mturk": mturk,
        "lease": lease,
    }
    context = {
        "title": kind.title,
        "kind_name": kind.name,
        "kind_instructions": kind.instructions,
        "project_instructions": ("" if (project.instructions or "").strip() == kind.instructions.strip()
                                 else project.instructions),
        "project_name": project.name,
        "preview": visitor.preview,
        "preview_banner": preview_banner,
        "page_data": page_data,
        **(kind.page_context() if kind.page_context is not None else {}),
    }
    return templates.TemplateResponse(request, kind.template, context, headers=PAGE_HEADERS)


def _cap(config: dict) -> int | None:
    try:
        cap = int(config.get("max_tasks_per_worker") or 0)
    except (TypeError, ValueError):
        return None
    return cap if cap > 0 else None


def _submitted(session, project_id: int, worker_id: int) -> int:
    return int(session.scalar(select(func.count()).select_from(Assignment).where(
        Assignment.project_id == project_id, Assignment.worker_id == worker_id,
        Assignment.status.in_(("submitted", "approved")))) or 0)


def _blocked(session, visitor: Visitor) -> bool:
    return bool(session.scalars(select(Worker.blocked).where(Worker.source == visitor.source,
                                                             Worker.external_id == visitor.external_id)).first())


def _session_of(session, request: Request, project_id: int) -> WorkerSession | None:
    """The worker session this browser's cookie holds for the project, if the service issued it."""
    token = request.cookies.get(identity.cookie_name(project_id))
    if not token:
        return None
    found = session.scalars(select(WorkerSession).where(WorkerSession.token_hash == hash_token(token))).first()
    return found if found is not None and found.project_id == project_id else None


@router.post("/annotate/{project_id}/session", tags=["annotate"], response_model=SessionOut,
             responses={403: {"description": "the link does not fit the project, or the worker is blocked"},
                        409: {"description": "that worker has a session in another browser"},
                        422: {"description": "an id with control, format or bidi characters"}})
def page_session(project_id: int, body: SessionIn, request: Request, session: SessionDep,
                 clock: ClockDep) -> JSONResponse:
    """The task page's first contact: opens the worker's session and sets its HttpOnly cookie, or resumes the
    one this browser already holds for the same worker (no new token, no new session)."""
    if not identity.same_origin_json(request.scope):
        raise errors.Forbidden("this route takes same-origin JSON only")
    state = request.app.state
    client_ip = identity.client_address(request.scope, state.settings.trusted_proxies)
    now = clock()
    claim = identity.claim_from(body.model_dump(exclude_none=True), state.signing_key, project_id, now, client_ip,
                                identity.user_agent(request.scope))
    held = _session_of(session, request, project_id)
    if held is not None:
        worker = session.get(Worker, held.worker_id)
        if (worker is not None and worker.external_id == claim.external_id
                and worker.source == IDENTITY_SOURCES.get(claim.mode)):
            submitted = _submitted(session, project_id, worker.id)
            session.commit()
            return JSONResponse({**SessionOut(worker_id=worker.external_id, project_id=project_id, resumed=True)
                                 .model_dump(), **_progress(session, project_id, submitted)}, headers=PAGE_HEADERS)
    state.rate_limiter.check_session(client_ip)
    opened = open_session(session, project_id, claim, now, state.settings.max_active_leases_per_address)
    project = session.get(Project, project_id)
    response = JSONResponse({**SessionOut(worker_id=opened.external_id, project_id=project_id).model_dump(),
                             "submitted": 0, "max_tasks": _cap((project.config if project else None) or {})},
                            status_code=201, headers=PAGE_HEADERS)
    secure = identity.secure_cookies(request.scope, state.settings)
    framed = project is not None and project.identity == "mturk" and secure  # SameSite=None needs Secure
    response.set_cookie(identity.cookie_name(project_id), opened.worker_token, max_age=14 * 24 * 3600, path="/",
                        httponly=True, secure=secure, samesite="none" if framed else "strict")
    return response


def _progress(session, project_id: int, submitted: int) -> dict[str, Any]:
    """What the page's "k of n" shows: this worker's answers, and the project's cap on them."""
    project = session.get(Project, project_id)
    return {"submitted": submitted, "max_tasks": _cap((project.config if project else None) or {})}


# ---- the practice round: items with known answers, shown before real tasks, with feedback ----
# The rules: app/worker_core/practice.py; the stored first answers and the score: app/services/practice.py.

def _practice_for_page(project: Project) -> dict[str, Any] | None:
    """The practice payloads (never their answers: the server gives an item's answer once it is answered)."""
    config = project.config or {}
    items = practice_rules.items(config)
    if not items:
        return None
    return {"payloads": [i["payload"] for i in items], "min_correct": practice_rules.min_correct(config, len(items)),
            "check_url": f"/annotate/{project.id}/practice"}


class PracticeIn(Body):
    item: int = Field(ge=0, lt=practice_rules.MAX_ITEMS, description="the practice item answered (0-based)")
    answer: dict[str, Any] = Field(description="the worker's answer to it, as a task of the project takes it")


_PRACTICE_ERRORS: dict[int | str, dict[str, Any]] = {
    401: {"description": "no worker session (the page's cookie or a bearer worker token)"},
    403: {"description": "a cross-site request"}}


@router.get("/annotate/{project_id}/practice", tags=["annotate"], responses=_PRACTICE_ERRORS)
def practice_state(project_id: int, request: Request, session: ReadSessionDep) -> JSONResponse:
    """The worker's practice round so far: feedback on the items they answered (no other item's answer)
    and their score against the project's `qualification_min_correct`."""
    held = practice_svc.worker_session(session, identity.credentials(request.scope, project_id), project_id)
    return JSONResponse(practice_svc.state(session, project_id, held), headers=PAGE_HEADERS)


@router.post("/annotate/{project_id}/practice", tags=["annotate"],
             responses={**_PRACTICE_ERRORS, 404: {"description": "no such practice item"},
                        422: {"description": "the answer does not fit the item"}})
def check_practice(project_id: int, body: PracticeIn, request: Request, session: SessionDep,
                   clock: ClockDep) -> JSONResponse:
    """Answer one practice item: the first answer to an item is stored and counts (sending it again changes
    nothing: `first` is then false); the reply says whether it was right, with the expected answer and its
    explanation, and the score so far. Where the project sets `qualification_min_correct`, real tasks are
    leased only to a worker whose first answers reach it; one who answered every item below it is flagged."""
    if not identity.same_origin_json(request.scope):
        raise errors.Forbidden("this route takes same-origin JSON only")
    held = practice_svc.worker_session(session, identity.credentials(request.scope, project_id), project_id)
    return JSONResponse(practice_svc.answer(session, project_id, held, body.item, body.answer, clock()),
                        headers=PAGE_HEADERS)


class ProblemIn(Body):
    assignment_id: str = Field(max_length=64)
    submit_token: str = Field(max_length=200)
    problem: Literal["image_failed", "unanswerable"]
    detail: str | None = Field(None, max_length=2000)


@router.post("/annotate/{project_id}/problem", tags=["annotate"],
             responses={401: {"description": "no worker session"},
                        403: {"description": "another session's assignment, or a cross-site request"},
                        409: {"description": "the assignment is no longer leased"}})
def report_problem(project_id: int, body: ProblemIn, request: Request, session: SessionDep,
                   clock: ClockDep) -> JSONResponse:
    """The page's "report a problem": records why the task cannot be answered and gives the assignment
    back, so its slot goes to another worker (this worker never gets the task again)."""
    if not identity.same_origin_json(request.scope):
        raise errors.Forbidden("this route takes same-origin JSON only")
    assignment = session.get(Assignment, body.assignment_id)
    if assignment is None or assignment.project_id != project_id:
        raise errors.NotFound(f"assignment {body.assignment_id} not found in project {project_id}")
    task_id, worker_id = assignment.task_id, assignment.worker_id
    # Added first so that the return's commit stores both, or neither when the return is refused.
    session.add(TaskProblem(project_id=project_id, task_id=task_id, worker_id=worker_id,
                            assignment_id=body.assignment_id, problem=body.problem,
                            detail=(body.detail or None), created_at=clock()))
    answering.return_assignment(session, body.assignment_id, body.submit_token,
                                identity.credentials(request.scope, project_id))
    return JSONResponse({"status": "returned", "problem": body.problem}, headers=PAGE_HEADERS)


@router.get("/api/v1/projects/{project_id}/problems", tags=["admin"])
def list_problems(project_id: int, session: ReadSessionDep, _: AdminDep) -> list[dict[str, Any]]:
    """Workers' reports of tasks that cannot be answered, newest first, with how many reports each task has."""
    if session.get(Project, project_id) is None:
        raise errors.NotFound(f"project {project_id} not found")
    rows = session.execute(
        select(TaskProblem, Worker.external_id, Task.external_id)
        .join(Worker, Worker.id == TaskProblem.worker_id).join(Task, Task.id == TaskProblem.task_id)
        .where(TaskProblem.project_id == project_id).order_by(TaskProblem.id.desc()).limit(1000)).all()
    per_task: dict[int, int] = {}
    for problem, _w, _t in rows:
        per_task[problem.task_id] = per_task.get(problem.task_id, 0) + 1
    return [{"id": p.id, "task_id": p.task_id, "task_external_id": ext, "worker_id": worker, "problem": p.problem,
             "detail": p.detail, "created_at": p.created_at.isoformat(), "reports_of_task": per_task[p.task_id]}
            for p, worker, ext in rows]


@router.get("/annotate/{project_id}/done", response_class=HTMLResponse, tags=["annotate"])
def done_page(project_id: int, request: Request, session: ReadSessionDep) -> HTMLResponse:
    """Where the page goes when nothing is left: the completion code, only for a worker of this browser's
    session who submitted at least the project's `min_tasks` answers (default 1)."""
    project = session.get(Project, project_id)
    if project is None:
        return _message(request, PageError(404, "Project not found", "There is no project at this address."))
    config = project.config or {}
    held = _session_of(session, request, project_id)
    submitted = 0 if held is None else session.scalar(
        select(func.count()).select_from(Assignment).where(
            Assignment.project_id == project_id, Assignment.worker_id == held.worker_id,
            fills_a_slot(Assignment.status)))
    min_tasks = max(1, int(config.get("min_tasks", 1) or 1))
    earned = submitted >= min_tasks
    mturk = project.identity == "mturk"
    code = None
    if earned and not mturk:
        code = config.get("completion_code")
        if config.get("completion_code_per_participant") and held is not None:
            worker = session.get(Worker, held.worker_id)
            code = participant_code(request.app.state.signing_key, project_id, worker.source, worker.external_id)
    return templates.TemplateResponse(
        request,
        "annotate/done.html",
        {
            "project_name": project.name,
            "earned": earned,
            "submitted": submitted,
            "min_tasks": min_tasks,
            "completion_code": code,
            "completion_url": _safe_http_url(config.get("completion_url")) if earned and not mturk else None,
            "redirect_seconds": REDIRECT_SECONDS,
            "mturk": mturk,
        },
        headers=PAGE_HEADERS,
    )
