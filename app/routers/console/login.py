"""The console's login and logout: the form trades the admin token for a session cookie."""
from __future__ import annotations

from typing import Annotated

from fastapi import Form, Request
from fastapi.responses import HTMLResponse, Response

from app import console_auth as auth
from app.routers.console.common import PostDep, back, page, router, secure


def _login_page(request: Request, next: str | None, error: str | None, status_code: int = 200) -> HTMLResponse:
    token = auth.login_csrf_value(request)
    response = page(request, None, "login.html", status_code=status_code, next=auth.safe_next(next), error=error,
                    login_csrf=token)
    auth.set_login_csrf(response, token, secure(request))
    return response


@router.get("/login", response_class=HTMLResponse)
def login_form(request: Request, next: str | None = None) -> HTMLResponse:
    return _login_page(request, next, None)


@router.post("/login", response_class=HTMLResponse)
def login(request: Request, token: Annotated[str, Form(max_length=500)] = "",
          csrf_token: Annotated[str, Form(max_length=200)] = "",
          next: Annotated[str, Form(max_length=2000)] = "") -> Response:
    auth.check_login_csrf(request, csrf_token)
    token = token.strip()
    if not token or auth.find_admin(request, token) is None:
        return _login_page(request, next, "That is not a valid admin token (or it was revoked).", status_code=401)
    response = back(auth.safe_next(next))
    auth.start_session(response, token, secure(request))
    return response


@router.post("/logout")
def logout(request: Request, console: PostDep) -> Response:
    response = back("/admin/login")
    auth.end_session(response, secure(request))
    return response
