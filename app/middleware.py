"""ASGI middleware: request body limits (size, JSON nesting, encoding), security headers, and the worker
routes' fast path."""
from __future__ import annotations

import json
import math
import re
from typing import Any, Awaitable, Callable, Sequence
from urllib.parse import parse_qsl

from opentelemetry import trace  # FastAPI's dependency, loaded with it
from pydantic_core import to_json
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app import http_errors

CROWD_PLATFORMS = "https://www.mturk.com https://workersandbox.mturk.com https://app.prolific.com"


def json_depth_exceeds(body: bytes, limit: int) -> bool:
    """True when brackets nest deeper than limit (strings are skipped), without parsing."""
    if body.count(b"[") + body.count(b"{") <= limit:
        return False  # the common case, decided at C speed
    depth = 0
    in_string = False
    escaped = False
    for byte in body:
        if in_string:
            if escaped:
                escaped = False
            elif byte == 0x5C:
                escaped = True
            elif byte == 0x22:
                in_string = False
        elif byte == 0x22:
            in_string = True
        elif byte in (0x5B, 0x7B):
            depth += 1
            if depth > limit:
                return True
        elif byte in (0x5D, 0x7D):
            depth -= 1
    return False


# NUL and lone surrogates can only be written as \u escapes inside strings; NaN and Infinity are bare
# words outside strings, and a float overflows to infinity only with a 3-digit exponent or hundreds of
# digits. A body with no backslash and none of those outside its strings needs no parse.
_STRING = re.compile(rb'"[^"]*"')
_MAYBE_PROBLEM = re.compile(rb"NaN|Infinity|[eE][+-]?[0-9]{3}|[0-9]{300}")


def json_value_problem(body: bytes) -> str | None:
    """Why a JSON body cannot be stored as-is, or None: NaN/Infinity, NUL characters, lone surrogates.

    Python's parser accepts all three, but they are not JSON text PostgreSQL can store (jsonb and text
    refuse NUL and NaN, UTF-8 has no surrogates), and SQLite stores NaN that no response can encode.
    Invalid JSON passes through: the app reports its own parse error. The body is valid UTF-8 (checked
    before).
    """
    if b"\\" not in body and _MAYBE_PROBLEM.search(_STRING.sub(b'""', body)) is None:
        return None  # the common case, decided by two regular expressions
    return parsed_value_problem(body)


def parsed_value_problem(body: bytes) -> str | None:
    """`json_value_problem` by parsing the body and walking every value."""
    problems: list[str] = []

    def constant(name: str) -> None:
        problems.append(f"{name} is not a JSON number")
        return None

    try:
        value = json.loads(body, parse_constant=constant)
    except (ValueError, RecursionError):
        return None
    if problems:
        return problems[0]
    stack = [value]
    while stack:
        item = stack.pop()
        if isinstance(item, dict):
            stack.extend(item.keys())
            stack.extend(item.values())
        elif isinstance(item, list):
            stack.extend(item)
        elif isinstance(item, float) and not math.isfinite(item):
            return f"{item} is not a finite JSON number"
        elif isinstance(item, str):
            if "\x00" in item:
                return "JSON strings must not contain NUL (\\u0000) characters"
            try:
                item.encode("utf-8")
            except UnicodeEncodeError:
                return "JSON strings must not contain unpaired surrogates (\\ud800-\\udfff)"
    return None


def body_problem(body: bytes, content_type: bytes, max_depth: int) -> tuple[int, str | None]:
    """(status, why) a request body is refused, or (200, None): the checks of every content type.

    Form fields are decoded as the app decodes them and refused with NUL; any other body must be UTF-8
    and, when it is JSON, pass the JSON checks (nesting, NaN, NUL, lone surrogates)."""
    if content_type == b"application/x-www-form-urlencoded":
        try:
            fields = parse_qsl(body.decode("utf-8"), keep_blank_values=True, encoding="utf-8", errors="strict")
        except UnicodeDecodeError:
            return 400, "form fields are not valid UTF-8"
        if any("\x00" in key or "\x00" in value for key, value in fields):
            return 422, "form fields must not contain NUL (%00) characters"
        return 200, None
    try:
        body.decode("utf-8")
    except UnicodeDecodeError:
        return 400, "request body is not valid UTF-8"
    if content_type.startswith(b"multipart/"):
        return (422, "form fields must not contain NUL characters") if b"\x00" in body else (200, None)
    if b"\x00" in body:
        return 422, "request body must not contain NUL characters"
    if json_depth_exceeds(body, max_depth):
        return 422, f"JSON nested deeper than {max_depth} levels"
    problem = json_value_problem(body)
    return (422, problem) if problem else (200, None)


async def _send_json(send: Send, status: int, detail: str) -> None:
    body = json.dumps({"detail": detail}).encode()
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]})
    await send({"type": "http.response.body", "body": body})


class BodyLimitMiddleware:
    """Reads at most max_bytes of a body; rejects deep JSON and non-UTF-8 JSON before the app sees it."""

    def __init__(self, app: ASGIApp, max_bytes: int, max_depth: int):
        self.app = app
        self.max_bytes = max_bytes
        self.max_depth = max_depth

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        query = scope.get("query_string") or b""
        if query and (b"\x00" in query or b"%00" in query):  # a worker id, a cursor: never stored with NUL
            await _send_json(send, 422, "query parameters must not contain NUL (%00) characters")
            return
        if scope["method"] in ("GET", "HEAD", "OPTIONS", "DELETE"):
            await self.app(scope, receive, send)
            return
        headers = dict(scope.get("headers") or [])
        declared = headers.get(b"content-length")
        if declared is not None:
            try:
                if int(declared) > self.max_bytes:
                    await _send_json(send, 413, f"request body larger than {self.max_bytes} bytes")
                    return
            except ValueError:
                await _send_json(send, 400, "invalid Content-Length")
                return
        chunks: list[bytes] = []
        size = 0
        more = True
        while more:
            message = await receive()
            if message["type"] == "http.disconnect":
                return
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > self.max_bytes:
                await _send_json(send, 413, f"request body larger than {self.max_bytes} bytes")
                return
            chunks.append(chunk)
            more = message.get("more_body", False)
        body = b"".join(chunks)
        content_type = headers.get(b"content-type", b"").split(b";")[0].strip().lower()
        if body:
            # Whatever the declared type: the worker routes parse any body as JSON, so a NUL sent as
            # text/plain reached the database (stored by SQLite, a 500 on PostgreSQL).
            status, problem = body_problem(body, content_type, self.max_depth)
            if problem:
                await _send_json(send, status, problem)
                return
        sent = False

        async def replay() -> Message:
            nonlocal sent
            if not sent:
                sent = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        await self.app(scope, replay, send)


def _security_headers(annotate: bool, docs: bool, no_store: bool) -> tuple[tuple[bytes, bytes], ...]:
    ancestors = f"'self' {CROWD_PLATFORMS}" if annotate else "'none'"
    extra = {
        b"x-content-type-options": b"nosniff",
        b"referrer-policy": b"same-origin",
        b"content-security-policy": (
            "default-src 'self'; img-src 'self' data: https:; style-src 'self'; script-src 'self'; "
            f"object-src 'none'; base-uri 'none'; form-action 'self' https://www.mturk.com "
            f"https://workersandbox.mturk.com https://app.prolific.com; frame-ancestors {ancestors}"
        ).encode(),
    }
    if docs:
        # The interactive API docs load their own inline bootstrap script.
        extra[b"content-security-policy"] = (
            b"default-src 'self' 'unsafe-inline' https://cdn.jsdelivr.net; img-src 'self' data: https:; "
            b"frame-ancestors 'none'")
    if not annotate:
        extra[b"x-frame-options"] = b"DENY"
    if no_store:
        extra[b"cache-control"] = b"no-store"
    return tuple(extra.items())


# Built once per kind of path, not per response.
_HEADERS = {(a, d, n): _security_headers(a, d, n) for a in (False, True) for d in (False, True)
            for n in (False, True)}


class SecurityHeadersMiddleware:
    """CSP, nosniff, framing only by the crowd platforms on task pages, no caching of API answers."""

    def __init__(self, app: ASGIApp):
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        path: str = scope.get("path", "")
        extra = _HEADERS[(path.startswith("/annotate"), path.startswith(("/docs", "/redoc")),
                          path.startswith(("/api/", "/admin")))]

        async def send_with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = list(message.get("headers", []))
                names = {k.lower() for k, _ in headers}
                headers.extend(item for item in extra if item[0] not in names)
                message["headers"] = headers
            await send(message)

        await self.app(scope, receive, send_with_headers)


# A fast route: (path pattern, the path's value from its match, handler(app state, value, body, scope) ->
# (status, JSON body, headers)).
FastRoute = tuple[re.Pattern[str], Callable[[re.Match[str]], Any],
                  Callable[[Any, Any, bytes, Scope], Awaitable[tuple[int, bytes, list]]]]


def _name_span(template: str) -> None:
    span = trace.get_current_span()
    if span.is_recording():
        span.set_attribute("http.route", template)
        span.update_name(f"POST {template}")


class WorkerFastPath:
    """Serves the worker routes' lease and answer (nearly all of the traffic) without FastAPI's routing and
    dependency solving, which cost more per request than the work. `routes` (app/routers/assignments.py,
    `FAST_ROUTES`) are the same handlers as its FastAPI routes, with the same bodies, statuses and error
    shapes; anything they do not match goes on to the app."""

    def __init__(self, app: ASGIApp, routes: Sequence[FastRoute]):
        self.app = app
        self.routes = tuple(routes)
        # the route's template for metrics and logs (app/observability.py): the pattern with `{id}` per group
        self.templates = tuple(re.sub(r"\([^)]*\)", "{id}", pattern.pattern) for pattern, _, _ in self.routes)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http" and scope["method"] == "POST":
            for (pattern, path_value, handler), template in zip(self.routes, self.templates, strict=True):
                match = pattern.fullmatch(scope["path"])
                if match is not None:
                    scope["crowdset.route"] = template
                    if "fastapi.telemetry" in scope:  # tracing on (app/telemetry.py): the span's route, as
                        _name_span(template)          # FastAPI's routing would have named it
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
        try:
            status, content, headers = await handler(scope["app"].state, path_value, b"".join(chunks), scope)
        except Exception as exc:
            rendered = http_errors.render(exc)
            if rendered is None:
                raise  # a bug: ServerErrorMiddleware answers 500
            status, detail, extra = rendered
            content = to_json({"detail": detail})
            headers = []
            headers.extend((k.lower().encode(), v.encode()) for k, v in extra.items())
        if content:
            headers += [(b"content-type", b"application/json"), (b"content-length", b"%d" % len(content))]
        await send({"type": "http.response.start", "status": status, "headers": headers})
        await send({"type": "http.response.body", "body": content})
