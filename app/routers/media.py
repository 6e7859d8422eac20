"""Images for the task pages, from the media root only."""
from __future__ import annotations

import mimetypes
from pathlib import Path

from fastapi import APIRouter, HTTPException
from fastapi.responses import FileResponse

from app.deps import SettingsDep
from app.paths import resolve_under

router = APIRouter(tags=["media"])

ALLOWED_SUFFIXES = {".jpg", ".jpeg", ".png", ".gif", ".webp", ".bmp"}


@router.get("/media/{path:path}", include_in_schema=True)
def media(path: str, settings: SettingsDep) -> FileResponse:
    found = resolve_under(Path(settings.media_root), path)
    if found is None or found.suffix.lower() not in ALLOWED_SUFFIXES:
        raise HTTPException(404, "no such media file")
    media_type = mimetypes.guess_type(found.name)[0] or "application/octet-stream"
    return FileResponse(found, media_type=media_type, headers={"Cache-Control": "private, max-age=3600"})
