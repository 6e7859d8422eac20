"""Images for the task pages, from the media root only."""
from __future__ import annotations

import mimetypes
from pathlib import Path

from fastapi import APIRouter, HTTPException
from fastapi.responses import FileResponse

from app.deps import SettingsDep

router = APIRouter(tags=["media"])

ALLOWED_SUFFIXES = {".jpg", ".jpeg", ".png", ".gif", ".webp", ".bmp"}


def resolve_media_path(root: Path, relative: str) -> Path | None:
    """The file under root that `relative` names, or None if it is absent or escapes the root."""
    if not relative or "\x00" in relative or relative.startswith(("/", "\\")) or "\\" in relative:
        return None
    parts = Path(relative).parts
    if any(p in ("..", ".") or p.startswith("~") for p in parts):
        return None
    root = root.resolve()
    try:
        candidate = (root / relative).resolve(strict=True)
    except (OSError, RuntimeError):
        return None
    if not candidate.is_relative_to(root) or not candidate.is_file():
        return None
    return candidate


@router.get("/media/{path:path}", include_in_schema=True)
def media(path: str, settings: SettingsDep) -> FileResponse:
    found = resolve_media_path(Path(settings.media_root), path)
    if found is None or found.suffix.lower() not in ALLOWED_SUFFIXES:
        raise HTTPException(404, "no such media file")
    media_type = mimetypes.guess_type(found.name)[0] or "application/octet-stream"
    return FileResponse(found, media_type=media_type, headers={"Cache-Control": "private, max-age=3600"})
