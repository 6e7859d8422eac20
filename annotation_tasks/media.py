"""How a build names the images it shows: by the digest of their bytes, never by the source's file name,
which may carry the answer (CMDP's `s001_d090.jpg` is the distance). The simulator recognises a task's
image by the same name, so it is written once, here."""
from __future__ import annotations

import hashlib
import re
from pathlib import Path

_SUFFIX = re.compile(r"\.[a-z0-9]{1,5}")


def stored_name(digest_hex: str, source_name: str) -> str:
    """The name of an image whose bytes have SHA-256 `digest_hex`, keeping a plain suffix for its type."""
    suffix = Path(source_name).suffix.lower()
    return digest_hex[:32] + (suffix if _SUFFIX.fullmatch(suffix) else "")


def stored_name_of(path: Path) -> str:
    """`stored_name` of a file on disk."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(1 << 20):
            digest.update(block)
    return stored_name(digest.hexdigest(), path.name)
