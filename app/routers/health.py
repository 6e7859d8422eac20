from __future__ import annotations

from fastapi import APIRouter, HTTPException
from sqlalchemy import text

from app.deps import ReadSessionDep

router = APIRouter(tags=["health"])


@router.get("/healthz")
def healthz(session: ReadSessionDep) -> dict[str, str]:
    try:
        session.execute(text("SELECT 1"))
    except Exception as exc:  # the one place where any database failure means "not healthy"
        raise HTTPException(503, f"database unavailable: {type(exc).__name__}") from None
    return {"status": "ok"}
