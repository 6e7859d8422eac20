"""Admin console sessions: a login form trades the admin token for an http-only cookie.

The cookie holds `<nonce>.<admin token>`: nothing is kept on the server, so any app process can read
it, and revoking the token (`crowdset token revoke`) ends every session made with it. The CSRF token
of a session is an HMAC of its nonce keyed by the admin token: unique per login, unforgeable without
the token, and checked on every POST the console accepts.
"""
from __future__ import annotations

import hashlib
import hmac
import secrets
from dataclasses import dataclass
from urllib.parse import quote

from fastapi import HTTPException, Request
from fastapi.responses import Response
from sqlalchemy import select

from app.db import read_only_bind
from app.models import AdminToken
from app.security import hash_token

SESSION_COOKIE = "crowdset_console"
LOGIN_CSRF_COOKIE = "crowdset_login_csrf"
CSRF_FIELD = "csrf_token"
CSRF_HEADER = "x-csrf-token"
SESSION_MAX_AGE_S = 12 * 3600
CONSOLE_PREFIX = "/admin"
SAFE_METHODS = ("GET", "HEAD", "OPTIONS")


@dataclass(frozen=True)
class ConsoleSession:
    admin_id: int
    admin_name: str
    nonce: str
    token: str

    @property
    def csrf_token(self) -> str:
        return csrf_for(self.token, self.nonce)


def csrf_for(token: str, nonce: str) -> str:
    return hmac.new(token.encode("utf-8", "surrogatepass"), f"console-csrf:{nonce}".encode(),
                    hashlib.sha256).hexdigest()


def _parse_cookie(value: str | None) -> tuple[str, str] | None:
    if not value or "." not in value or len(value) > 512:
        return None
    nonce, _, token = value.partition(".")
    if not nonce or not token:
        return None
    return nonce, token


def find_admin(request: Request, token: str) -> AdminToken | None:
    """The live (not revoked) admin token row for a raw token, or None."""
    engine = request.app.state.engine
    with request.app.state.sessionmaker(bind=read_only_bind(engine)) as session:
        admin = session.scalars(select(AdminToken).where(AdminToken.token_hash == hash_token(token))).first()
        if admin is None or admin.revoked_at is not None:
            return None
        session.expunge(admin)
        return admin


def current_session(request: Request) -> ConsoleSession | None:
    parsed = _parse_cookie(request.cookies.get(SESSION_COOKIE))
    if parsed is None:
        return None
    nonce, token = parsed
    admin = find_admin(request, token)
    if admin is None:
        return None
    return ConsoleSession(admin_id=admin.id, admin_name=admin.name, nonce=nonce, token=token)


def read_console_token(request: Request) -> str | None:
    """For `app.state.console_token_reader`: the admin token of a console session, for the JSON API.

    Outside the console, a cookie authenticates only safe methods or requests that also carry the
    session's CSRF token in `X-CSRF-Token`, so a forged cross-site POST gains nothing from it.
    """
    parsed = _parse_cookie(request.cookies.get(SESSION_COOKIE))
    if parsed is None:
        return None
    nonce, token = parsed
    if request.method in SAFE_METHODS or is_console_path(request.url.path):
        return token
    sent = request.headers.get(CSRF_HEADER, "")
    return token if sent and hmac.compare_digest(sent, csrf_for(token, nonce)) else None


def is_console_path(path: str) -> bool:
    return path == CONSOLE_PREFIX or path.startswith(CONSOLE_PREFIX + "/")


def start_session(response: Response, token: str, secure: bool) -> str:
    """Set the session cookie on a response; returns the new session's nonce."""
    nonce = secrets.token_urlsafe(16)
    response.set_cookie(SESSION_COOKIE, f"{nonce}.{token}", max_age=SESSION_MAX_AGE_S, path="/",
                        secure=secure, httponly=True, samesite="strict")
    response.delete_cookie(LOGIN_CSRF_COOKIE, path=CONSOLE_PREFIX, secure=secure, httponly=True,
                           samesite="strict")
    return nonce


def end_session(response: Response, secure: bool) -> None:
    response.delete_cookie(SESSION_COOKIE, path="/", secure=secure, httponly=True, samesite="strict")


def login_csrf_value(request: Request) -> str:
    """Double-submit token of the login form (there is no session yet to bind it to)."""
    value = request.cookies.get(LOGIN_CSRF_COOKIE)
    if not value or len(value) > 100:
        value = secrets.token_urlsafe(24)
    return value


def set_login_csrf(response: Response, value: str, secure: bool) -> None:
    response.set_cookie(LOGIN_CSRF_COOKIE, value, max_age=3600, path=CONSOLE_PREFIX, secure=secure,
                        httponly=True, samesite="strict")


def check_login_csrf(request: Request, sent: str | None) -> None:
    expected = request.cookies.get(LOGIN_CSRF_COOKIE)
    if not sent or not expected or not hmac.compare_digest(sent, expected):
        raise HTTPException(403, "the login form expired or was not sent from this console; reload it")


def check_csrf(session: ConsoleSession, sent: str | None) -> None:
    if not sent or not hmac.compare_digest(sent, session.csrf_token):
        raise HTTPException(403, "missing or wrong CSRF token: reload the page and try again")


def login_redirect(request: Request) -> HTTPException:
    """A 303 to the login page that comes back here afterwards."""
    target = request.url.path + (f"?{request.url.query}" if request.url.query else "")
    return HTTPException(303, "log in first", headers={"Location": f"{CONSOLE_PREFIX}/login?next={quote(target)}"})


def safe_next(value: str | None) -> str:
    """Only a console path may follow a login (no open redirect)."""
    if value and value.startswith(CONSOLE_PREFIX + "/") and not value.startswith("//") and "\\" not in value:
        return value
    return CONSOLE_PREFIX + "/"
