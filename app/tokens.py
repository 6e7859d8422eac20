"""Admin tokens: created and revoked from the command line, stored hashed."""
from __future__ import annotations

from datetime import datetime

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.models import AdminToken
from app.security import hash_token, new_admin_token


def create_token(session: Session, name: str, now: datetime) -> str:
    if session.scalars(select(AdminToken).where(AdminToken.name == name)).first() is not None:
        raise ValueError(f"a token named {name!r} exists already; revoke it or choose another name")
    token = new_admin_token()
    session.add(AdminToken(name=name, token_hash=hash_token(token), created_at=now))
    session.commit()
    return token


def revoke_token(session: Session, name: str, now: datetime) -> bool:
    admin = session.scalars(select(AdminToken).where(AdminToken.name == name)).first()
    if admin is None:
        return False
    if admin.revoked_at is None:
        admin.revoked_at = now
    # Free the name for a new token while the revoked row remains as a record.
    admin.name = f"{name} (revoked {now.isoformat()})"
    session.commit()
    return True
