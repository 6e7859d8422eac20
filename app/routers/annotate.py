"""Annotator pages: `GET /annotate/{project_id}` leases the next task for a worker and renders it.

The page is server-rendered once; its script then answers and leases the next task over the JSON
API, so a worker never waits for a full page load between tasks. Who the worker is comes from the
URL: our own `worker_id`, or the parameters Mechanical Turk and Prolific add to an external link.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from functools import lru_cache
from typing import Any
from urllib.parse import urlsplit

from fastapi import APIRouter, Request
from fastapi.responses import HTMLResponse
from sqlalchemy import select

import annotation_tasks
from annotation_tasks import vvn
from app.deps import ClockDep, SessionDep
from app.models import Project, Task
from app.services import errors
from app.services.scheduling import lease_next
from app.templating import templates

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

# Worker ids as platforms issue them (MTurk A1B2..., Prolific hex, e-mail-like local ids).
_EXTERNAL_ID = re.compile(r"^[\w.@:+\-]{1,200}$")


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

    source: str  # "local", "mturk" or "prolific"
    external_id: str | None  # None only in an MTurk preview
    preview: bool = False
    mturk_assignment_id: str | None = None
    mturk_hit_id: str | None = None
    mturk_submit_to: str | None = None


def _checked_id(value: str | None, name: str) -> str:
    if value is None or not value.strip():
        raise PageError(400, "Missing worker id", f"This link has no {name}; open the task from the link you were given.")
    value = value.strip()
    if not _EXTERNAL_ID.match(value):
        raise PageError(400, "Invalid worker id", f"The {name} in this link is not valid.")
    return value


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
        return Visitor(source="mturk", external_id=worker, mturk_assignment_id=assignment_id,
                       mturk_hit_id=hit_id, mturk_submit_to=origin)
    if "PROLIFIC_PID" in params:
        return Visitor(source="prolific", external_id=_checked_id(params.get("PROLIFIC_PID"), "PROLIFIC_PID"))
    return Visitor(source="local", external_id=_checked_id(params.get("worker_id"), "worker_id"))


def _safe_http_url(value: Any) -> str | None:
    if not isinstance(value, str):
        return None
    parts = urlsplit(value.strip())
    if parts.scheme not in ("http", "https") or not parts.netloc:
        return None
    return value.strip()


# ---- Visual VerbNet for the actions page ----

VVN_CATEGORY_LABELS = {
    "posture": "Posture", "solo": "Solo actions", "communication": "Communication", "perception": "Perception",
    "contact": "Contact", "social": "Social", "objects": "With objects", "nutrition": "Nutrition",
}


def _label(name: str) -> str:
    return name.replace("_", " ")


@lru_cache(maxsize=1)
def visual_verbnet() -> dict[str, Any]:
    """Actions in their 8 groups and adverbs by kind, with the groups each setting may use."""
    groups = [
        {
            "category": category,
            "label": VVN_CATEGORY_LABELS.get(category, category.title()),
            "actions": [{"id": a.id, "name": a.name, "label": _label(a.name)} for a in members],
        }
        for category, members in vvn.action_groups()
    ]
    adverbs: dict[str, list[dict[str, Any]]] = {c: [] for c in vvn.ADVERB_CATEGORIES}
    for adverb in vvn.adverbs():
        adverbs.setdefault(adverb.category, []).append({"id": adverb.id, "name": adverb.name, "label": _label(adverb.name)})
    return {
        "groups": groups,
        "adverbs": adverbs,
        "solo_categories": sorted(vvn.SUBJECT_ALONE_CATEGORIES),
        "pair_categories": sorted(vvn.PAIR_CATEGORIES),
    }


def _kind_context(kind_name: str) -> dict[str, Any]:
    if kind_name == "coco_a_actions":
        return {"vvn": visual_verbnet()}
    return {}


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


@router.get("/annotate/{project_id}", response_class=HTMLResponse, include_in_schema=True, tags=["annotate"])
def annotate_page(project_id: int, request: Request, session: SessionDep, clock: ClockDep) -> HTMLResponse:
    """The task page: leases the next task for the worker named in the URL and renders its kind."""
    try:
        visitor = identify(dict(request.query_params))
        project = session.get(Project, project_id)
        if project is None:
            raise PageError(404, "Project not found", "There is no project at this address.")
        try:
            kind = annotation_tasks.get_kind(project.kind)
        except KeyError:
            raise PageError(404, "Unknown task kind", "This project uses a task kind that this server cannot show.")
        config = project.config or {}
        if visitor.preview:
            payload = _sample_payload(session, project_id)
            lease = None if payload is None else {
                "assignment_id": None, "submit_token": None, "expires_at": None,
                "task": {"id": None, "kind": project.kind, "payload": payload},
            }
        else:
            try:
                leased = lease_next(session, project_id, visitor.source, visitor.external_id, clock())
            except errors.NotFound:
                raise PageError(404, "Project not found", "There is no project at this address.")
            except errors.Forbidden:
                raise PageError(403, "No tasks for you", "Your account cannot take tasks in this project.")
            if leased is None:
                return templates.TemplateResponse(
                    request,
                    "annotate/done.html",
                    {
                        "project_name": project.name,
                        "completion_code": config.get("completion_code") if not visitor.mturk_assignment_id else None,
                        "completion_url": None if visitor.mturk_assignment_id else _safe_http_url(config.get("completion_url")),
                        "redirect_seconds": REDIRECT_SECONDS,
                        "mturk": visitor.source == "mturk",
                    },
                    headers=PAGE_HEADERS,
                )
            lease = {
                "assignment_id": leased.assignment_id,
                "submit_token": leased.submit_token,
                "expires_at": leased.expires_at.isoformat(),
                "task": {"id": leased.task_id, "kind": leased.kind, "payload": leased.payload},
            }
    except PageError as error:
        return _message(request, error)

    mturk = None
    if visitor.source == "mturk" and not visitor.preview:
        mturk = {
            "assignment_id": visitor.mturk_assignment_id,
            "hit_id": visitor.mturk_hit_id,
            "submit_url": f"{visitor.mturk_submit_to}/mturk/externalSubmit",
        }
    page_data = {
        "project": {"id": project.id, "name": project.name, "kind": project.kind},
        "worker": {"id": visitor.external_id, "source": visitor.source},
        "preview": visitor.preview,
        "mturk": mturk,
        "lease": lease,
    }
    context = {
        "title": kind.title,
        "kind_name": kind.name,
        "kind_instructions": kind.instructions,
        "project_instructions": "" if (project.instructions or "").strip() == kind.instructions.strip() else project.instructions,
        "project_name": project.name,
        "preview": visitor.preview,
        "page_data": page_data,
        **_kind_context(kind.name),
    }
    return templates.TemplateResponse(request, kind.template, context, headers=PAGE_HEADERS)
