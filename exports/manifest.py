"""`manifest.json`: what an export holds and how it was made, with a sha256 per file.

Version 2: `{manifest_version, format, format_version, created_at, source, project_ids,
consolidation: {method, params}, counts, files: {name: sha256}}` and, where the caller knows them,
the provenance fields (`software`, `stages`, `workers`, `answers`, `gold`, `licenses`, `warnings`;
docs/formats.md, "manifest.json"). `created_at` comes from the caller, so that the dataset files
(whose hashes are listed) stay byte-identical across runs; only the manifest carries a time.
"""
from __future__ import annotations

import datetime as dt
import json
import shutil
import zipfile
from pathlib import Path
from typing import Any, Iterable

from exports._io import sha256_file, write_json

MANIFEST = "manifest.json"
MANIFEST_VERSION = 2
PROVENANCE_FIELDS = ("software", "stages", "workers", "answers", "gold", "licenses", "warnings")
COPY_BLOCK = 1 << 20
#: 2.0: the releases' file names, ids, joint order and flags (docs/formats.md); CMDP adds dinfo.mat.
FORMAT_VERSIONS: dict[str, str] = {
    "cocoa": "2.0", "lsp_relative": "2.0", "co_lsp": "2.0", "cmdp": "2.0", "votes": "1.0", "coco_keypoints": "2.0",
}


def write_manifest(
    directory: str | Path,
    *,
    format: str,
    created_at: str | dt.datetime,
    source: Any = None,
    project_ids: Iterable[Any] = (),
    method: str | None = None,
    params: dict | None = None,
    counts: dict | None = None,
    format_version: str | None = None,
    provenance: dict | None = None,
) -> dict:
    """Hash every file under `directory` (but the manifest) and write `manifest.json`; returns it.
    `provenance` holds any of `PROVENANCE_FIELDS` (no other key: a typo would pass unseen)."""
    provenance = provenance or {}
    unknown = set(provenance) - set(PROVENANCE_FIELDS)
    if unknown:
        raise ValueError(f"unknown provenance fields {sorted(unknown)}; known: {list(PROVENANCE_FIELDS)}")
    directory = Path(directory)
    if format_version is None:
        if format not in FORMAT_VERSIONS:
            raise ValueError(f"unknown format {format!r}: pass format_version")
        format_version = FORMAT_VERSIONS[format]
    files = {
        p.relative_to(directory).as_posix(): sha256_file(p)
        for p in sorted(directory.rglob("*"))
        if p.is_file() and p.relative_to(directory).as_posix() != MANIFEST
    }
    manifest = {
        "manifest_version": MANIFEST_VERSION,
        "format": format,
        "format_version": format_version,
        "created_at": created_at.isoformat() if isinstance(created_at, dt.datetime) else str(created_at),
        "source": source,
        "project_ids": sorted(project_ids, key=lambda p: (isinstance(p, str), p)),
        "consolidation": {"method": method, "params": dict(params or {})},
        "counts": dict(counts or {}),
        "files": files,
        **{k: provenance[k] for k in PROVENANCE_FIELDS if k in provenance},
    }
    json.dumps(manifest, allow_nan=False)  # refuse NaN/unserialisable params before writing
    write_json(directory / MANIFEST, manifest)
    return manifest


def read_manifest(directory: str | Path) -> dict:
    return json.loads((Path(directory) / MANIFEST).read_text(encoding="utf-8"))


def verify_manifest(directory: str | Path) -> list[str]:
    """Names of files whose content no longer matches the manifest (or that are missing)."""
    directory = Path(directory)
    manifest = read_manifest(directory)
    return [
        name for name, digest in sorted(manifest["files"].items())
        if not (directory / name).is_file() or sha256_file(directory / name) != digest
    ]


def zip_export(directory: str | Path, zip_path: str | Path) -> Path:
    """Zip an export directory reproducibly (sorted names, fixed timestamps)."""
    directory, zip_path = Path(directory), Path(zip_path)
    with zipfile.ZipFile(zip_path, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for p in sorted(directory.rglob("*")):
            if p.is_file() and p.resolve() != zip_path.resolve():
                info = zipfile.ZipInfo(p.relative_to(directory).as_posix(), date_time=(1980, 1, 1, 0, 0, 0))
                info.compress_type = zipfile.ZIP_DEFLATED
                info.external_attr = 0o644 << 16
                # What `writestr(info, p.read_bytes())` writes, in blocks: the size is known up front
                # so the local header (zip64 or not) is the same.
                info.file_size = p.stat().st_size
                with open(p, "rb") as src, zf.open(info, "w") as dst:
                    shutil.copyfileobj(src, dst, COPY_BLOCK)
    return zip_path
