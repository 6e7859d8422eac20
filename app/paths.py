"""Paths given by clients (media, build sources) resolve under their root or not at all."""
from __future__ import annotations

from pathlib import Path


def resolve_under(root: Path, relative: str, *, directories: bool = False) -> Path | None:
    """The existing file (or folder, if allowed) under root that `relative` names; None if absent or escaping."""
    if not relative or "\x00" in relative or relative.startswith(("/", "\\")) or "\\" in relative:
        return None
    if any(p in ("..", ".") or p.startswith("~") for p in Path(relative).parts):
        return None
    root = Path(root).resolve()
    try:
        candidate = (root / relative).resolve(strict=True)
    except (OSError, RuntimeError):
        return None
    if not candidate.is_relative_to(root):  # a symlink pointing out of the root
        return None
    if candidate.is_file() or (directories and candidate.is_dir()):
        return candidate
    return None
