"""Worker pseudonyms: what exports call a worker instead of its Prolific PID or MTurk WorkerId.

A pseudonym is an HMAC-SHA256 of the worker's platform and id under a key of the deployment (kept in
`service_secrets`, so every process and every export agrees), cut to 80 bits: a reader of an export
cannot recover or look up the platform id, and one worker keeps one name across exports, so a
researcher can still follow a worker from one release to the next. It is made at the worker's first
export and stored, so rotating other secrets never renames anyone.
"""
from __future__ import annotations

import hashlib
import hmac
import secrets
from typing import Iterable

from sqlalchemy import select, update
from sqlalchemy.orm import Session

from app.models import Answer, ServiceSecret, Worker

KEY_NAME = "pseudonym_key"
PREFIX = "w"
HEX_DIGITS = 20  # 80 bits: a collision among 10^7 workers has odds below 10^-9


def deployment_key(session: Session) -> bytes:
    """The deployment's pseudonym key, made the first time it is needed (two processes that race agree
    on the one stored first)."""
    stored = session.scalar(select(ServiceSecret.value).where(ServiceSecret.name == KEY_NAME))
    if stored is None:
        dialect = session.get_bind().dialect.name
        if dialect == "postgresql":
            from sqlalchemy.dialects.postgresql import insert
        else:
            from sqlalchemy.dialects.sqlite import insert
        session.execute(insert(ServiceSecret).values(name=KEY_NAME, value=secrets.token_urlsafe(48))
                        .on_conflict_do_nothing(index_elements=["name"]))
        stored = session.scalar(select(ServiceSecret.value).where(ServiceSecret.name == KEY_NAME))
    return stored.encode()


def pseudonym(key: bytes, source: str, external_id: str) -> str:
    """`w` and 20 hex digits; the platform is part of the message, so one id on two platforms is two people."""
    digest = hmac.new(key, f"{source}\x1f{external_id}".encode(), hashlib.sha256).hexdigest()
    return PREFIX + digest[:HEX_DIGITS]


def _answered(project_ids: Iterable[int]):
    return select(Answer.worker_id).where(Answer.project_id.in_(list(project_ids))).distinct()


def assign(session: Session, project_ids: Iterable[int]) -> int:
    """Give a pseudonym to every worker who answered in these projects and has none yet; how many got one."""
    key = deployment_key(session)
    missing = session.execute(select(Worker.id, Worker.source, Worker.external_id)
                              .where(Worker.pseudonym.is_(None), Worker.id.in_(_answered(project_ids)))).all()
    if missing:
        session.execute(update(Worker), [{"id": wid, "pseudonym": pseudonym(key, source, ext)}
                                         for wid, source, ext in missing])
    return len(missing)


def by_worker(session: Session, project_ids: Iterable[int]) -> dict[tuple[str, str], str]:
    """(source, platform id) → pseudonym of the projects' workers (after `assign`)."""
    rows = session.execute(select(Worker.source, Worker.external_id, Worker.pseudonym)
                           .where(Worker.id.in_(_answered(project_ids)))).all()
    return {(source, ext): name for source, ext, name in rows}
