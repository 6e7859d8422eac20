"""What every console tab shares: the session dependencies, page rendering, redirects."""
from __future__ import annotations

import json
from typing import Annotated, Any

from fastapi import APIRouter, Depends, Request
from fastapi.responses import HTMLResponse, RedirectResponse

from app import console_auth as auth
from app import identity
from app.templating import templates

PAGE_SIZE = 50

#: Every tab's routes, under /admin (each tab module adds its own).
router = APIRouter(prefix="/admin", include_in_schema=False)


def _session_or_login(request: Request) -> auth.ConsoleSession:
    found = auth.current_session(request)
    if found is None:
        raise auth.login_redirect(request)
    return found


ConsoleDep = Annotated[auth.ConsoleSession, Depends(_session_or_login)]


async def _checked_post(request: Request, console: ConsoleDep) -> auth.ConsoleSession:
    form = await request.form()
    auth.check_csrf(console, form.get(auth.CSRF_FIELD))
    return console


PostDep = Annotated[auth.ConsoleSession, Depends(_checked_post)]


async def _posted_values(request: Request) -> dict[str, list[str]]:
    """Every posted field as a list of its values (checkboxes and selects that repeat a name)."""
    form = await request.form()
    return {key: [v for v in form.getlist(key) if isinstance(v, str)] for key in form.keys()}


FormValuesDep = Annotated[dict[str, list[str]], Depends(_posted_values)]


def secure(request: Request) -> bool:
    return identity.secure_cookies(request.scope, request.app.state.settings)


def page(request: Request, console: auth.ConsoleSession | None, name: str, status_code: int = 200,
         **context: Any) -> HTMLResponse:
    context.update(console=console, csrf_field=auth.CSRF_FIELD,
                   csrf_token=console.csrf_token if console else None, path=request.url.path)
    return templates.TemplateResponse(request, f"admin/{name}", context, status_code=status_code)


def wants_page(request: Request) -> bool:
    """A console request from a browser: its errors are a page with the message, not JSON."""
    return auth.is_console_path(request.url.path) and "text/html" in request.headers.get("accept", "")


ERROR_HEADINGS = {401: "Log in first", 403: "Not allowed", 404: "Not found", 409: "That cannot be done now",
                  422: "That was not accepted"}


def _messages(detail: Any) -> list[str]:
    if isinstance(detail, list):
        out = []
        for item in detail:
            if isinstance(item, dict):
                where = [str(p) for p in item.get("loc", ()) if p not in ("body", "form", "answer")]
                out.append(f"{'.'.join(where)}: {item.get('msg', '')}" if where else str(item.get("msg", "")))
            else:
                out.append(str(item))
        return out
    return [str(detail)]


def error_page(request: Request, status_code: int, detail: Any, headers: dict[str, str] | None) -> HTMLResponse:
    """A console error as a page: what was refused, in the domain's words, and a way back."""
    try:
        console = auth.current_session(request)
    except Exception:  # the page must render whatever failed (a database down is no reason for a 500)
        console = None
    referer = request.headers.get("referer", "")
    path = referer.split("://", 1)[-1].partition("/")[2] if "://" in referer else ""
    response = page(request, console, "error.html", status_code=status_code, code=status_code,
                    messages=_messages(detail),
                    heading=ERROR_HEADINGS.get(status_code, "Something went wrong"),
                    back=auth.safe_next("/" + path if path else None))
    for key, value in (headers or {}).items():
        response.headers[key] = value
    return response


def back(url: str) -> RedirectResponse:
    return RedirectResponse(url, status_code=303)


def to_json(value: Any) -> str:
    return json.dumps(value, indent=2, sort_keys=True, ensure_ascii=False)


def skill_text(skill: Any) -> str:
    if skill is None:
        return "–"
    if isinstance(skill, dict):
        return ", ".join(f"{k} {v:.2f}" if isinstance(v, (int, float)) else f"{k} {v}"
                         for k, v in sorted(skill.items()))
    if isinstance(skill, (int, float)):
        return f"{skill:.2f}"
    return str(skill)
