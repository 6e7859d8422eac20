"""The admin console: server-rendered pages over the same services as the JSON API, one module a tab.

Every page needs a console session (the login form trades the admin token for a cookie, see
app/console_auth.py); without one it redirects to the login page. Every POST checks the session's
CSRF token. Long work (consolidation, export) runs as in the API: started here, finished in the
background, with its status on the page. The queries behind the pages are in
app/services/console_views.py; what a task kind shows (summaries, scenes, confidence) is its own
(`annotation_tasks.TaskKind`).
"""
from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import RedirectResponse

from app.routers.console import exports, login, overview, quality, results, workers  # noqa: F401 (their routes)
from app.routers.console.common import router

#: `/` and `/console` lead to the console (app/main.py includes it beside `router`).
front_door = APIRouter(include_in_schema=False)


@front_door.get("/")
@front_door.get("/console")
def to_the_console() -> RedirectResponse:
    """The service's front door is the console (the worker pages are linked per project)."""
    return RedirectResponse("/admin", status_code=307)


__all__ = ["front_door", "router"]
