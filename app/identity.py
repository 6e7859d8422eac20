"""Worker credentials at the HTTP edge: which session a request presents, where it comes from, and the
claims of first contact (our `worker_id`, an invitation, Prolific's and MTurk's link parameters).

A page carries its session in an HttpOnly cookie of its project (`cs_w<project id>`); an API client sends
`Authorization: Bearer csw_...`. A request that rides on the cookie must be JSON and same-origin: a
cross-site form or image can neither send JSON nor pass the Origin check, so it cannot act for a worker.
"""
from __future__ import annotations

import ipaddress
from functools import lru_cache
from http.cookies import CookieError, SimpleCookie

from app.security import WORKER_TOKEN_PREFIX, hash_token, normalise_worker_id, read_invite
from app.services.errors import Forbidden, Invalid
from app.worker_core.requests import SessionClaim

COOKIE_PREFIX = "cs_w"


def cookie_name(project_id: int) -> str:
    return f"{COOKIE_PREFIX}{project_id}"


def _headers(scope) -> dict[bytes, bytes]:
    return {k.lower(): v for k, v in scope.get("headers") or ()}


def _bearer(headers: dict[bytes, bytes]) -> str | None:
    value = headers.get(b"authorization", b"").decode("latin-1").strip()
    scheme, _, token = value.partition(" ")
    token = token.strip()
    if scheme.lower() == "bearer" and token.startswith(WORKER_TOKEN_PREFIX):
        return token
    return None


def _cookies(headers: dict[bytes, bytes]) -> dict[str, str]:
    raw = headers.get(b"cookie")
    if not raw:
        return {}
    jar = SimpleCookie()
    try:
        jar.load(raw.decode("latin-1"))
    except CookieError:
        return {}
    return {k: m.value for k, m in jar.items() if k.startswith(COOKIE_PREFIX)}


def is_json(scope) -> bool:
    return _headers(scope).get(b"content-type", b"").split(b";")[0].strip().lower() == b"application/json"


def same_origin_json(scope) -> bool:
    return _same_origin(scope, _headers(scope))


def _same_origin(scope, headers: dict[bytes, bytes]) -> bool:
    """A cookie-borne POST must be JSON (no cross-site form can send it without a preflight we never
    grant) and, when the browser names its origin, from our own."""
    content_type = headers.get(b"content-type", b"").split(b";")[0].strip().lower()
    if content_type != b"application/json":
        return False
    origin = headers.get(b"origin")
    if origin is None:
        return True
    host = headers.get(b"host", b"")
    return origin.split(b"://", 1)[-1] == host


def credentials(scope, project_id: int | None) -> tuple[str, ...]:
    """The digests of the worker tokens a request presents: its bearer token, else its session cookies
    (the project's own when the route names a project). Empty: none."""
    headers = _headers(scope)
    token = _bearer(headers)
    if token is not None:
        return (hash_token(token),)
    cookies = _cookies(headers)
    if project_id is not None:
        cookies = {k: v for k, v in cookies.items() if k == cookie_name(project_id)}
    tokens = [v for v in cookies.values() if v.startswith(WORKER_TOKEN_PREFIX)]
    if not tokens:
        return ()
    if not _same_origin(scope, headers):
        raise Forbidden("a worker session cookie is accepted only on same-origin JSON requests")
    return tuple(hash_token(t) for t in tokens[:8])


@lru_cache(maxsize=64)
def _networks(trusted: tuple[str, ...]):
    return tuple(ipaddress.ip_network(t, strict=False) for t in trusted)


def _trusted(address: str, networks) -> bool:
    try:
        ip = ipaddress.ip_address(address)
    except ValueError:
        return False
    return any(ip in n for n in networks)


def _trusted_peer(scope, trusted_proxies) -> tuple[str | None, tuple | None]:
    """The peer's address, and the trusted networks when the peer is in one of them (else None): only
    then are its X-Forwarded-* headers believed."""
    client = scope.get("client")
    peer = client[0] if client else None
    if not trusted_proxies or peer is None:
        return peer, None
    networks = _networks(tuple(trusted_proxies))
    return peer, networks if _trusted(peer, networks) else None


def client_address(scope, trusted_proxies) -> str | None:
    """The client's address: the peer's, or, when the peer is one of `trusted_proxies`, the nearest
    address in X-Forwarded-For that is not a trusted proxy (a client can prepend anything; it cannot
    remove what our proxies appended)."""
    peer, networks = _trusted_peer(scope, trusted_proxies)
    if networks is None:
        return peer
    forwarded = _headers(scope).get(b"x-forwarded-for", b"").decode("latin-1")
    for hop in reversed([h.strip() for h in forwarded.split(",") if h.strip()]):
        if not _trusted(hop, networks):
            return hop[:64]
    return peer


def came_over_https(scope, trusted_proxies) -> bool:
    """The request reached us over HTTPS: its own scheme, or, from a trusted proxy, the scheme that proxy
    says in `X-Forwarded-Proto` (the last value: the one our nearest proxy set)."""
    if scope.get("scheme") == "https":
        return True
    if _trusted_peer(scope, trusted_proxies)[1] is None:
        return False
    proto = _headers(scope).get(b"x-forwarded-proto", b"").decode("latin-1")
    return proto.rsplit(",", 1)[-1].strip().lower() == "https"


def secure_cookies(scope, settings) -> bool:
    """Whether cookies go out `Secure`: the setting when given, else whether this request came over HTTPS."""
    if settings.secure_cookies is not None:
        return bool(settings.secure_cookies)
    return came_over_https(scope, settings.trusted_proxies)


def user_agent(scope) -> str | None:
    value = _headers(scope).get(b"user-agent")
    return value.decode("latin-1")[:300] if value else None


def _id(value, name: str) -> str:
    try:
        return normalise_worker_id(str(value), name)
    except ValueError as exc:
        raise Invalid([{"loc": ["body", name], "msg": str(exc), "type": "worker_id_invalid"}]) from None


def _optional(value, name: str) -> str | None:
    return None if value in (None, "") else _id(value, name)


def claim_from(fields: dict, signing_key: str, project_id: int, now, client_ip: str | None,
               agent: str | None) -> SessionClaim:
    """A first contact's claim from the fields a client sent (the lease body's `worker_id`, the session
    body, or the page's query): which identity mode it uses follows from the fields."""
    base = {"client_ip": client_ip, "user_agent": agent}
    if fields.get("invite"):
        try:
            worker = read_invite(signing_key, str(fields["invite"]), project_id, now)
        except ValueError as exc:
            raise Forbidden(str(exc)) from None
        return SessionClaim("invite", worker, **base)
    if fields.get("PROLIFIC_PID") is not None:
        return SessionClaim("prolific", _id(fields["PROLIFIC_PID"], "PROLIFIC_PID"),
                            platform_study=_optional(fields.get("STUDY_ID"), "STUDY_ID"),
                            platform_session=_optional(fields.get("SESSION_ID"), "SESSION_ID"), **base)
    if fields.get("workerId") is not None:
        return SessionClaim("mturk", _id(fields["workerId"], "workerId"),
                            platform_study=_optional(fields.get("hitId"), "hitId"),
                            platform_session=_optional(fields.get("assignmentId"), "assignmentId"), **base)
    if fields.get("worker_id") is not None:
        return SessionClaim("open", _id(fields["worker_id"], "worker_id"), **base)
    raise Invalid([{"loc": ["body"], "msg": "say who you are: worker_id, invite, PROLIFIC_PID (with STUDY_ID and "
                    "SESSION_ID) or workerId (with assignmentId and hitId)", "type": "missing"}])
