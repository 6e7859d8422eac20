"""`crowdset backup --out FILE` and `crowdset restore FILE`: a consistent copy of the whole database; and
backups as jobs (`POST /api/v1/backups`, `crowdset backup --queue`), written into `backups_root`.

SQLite: sqlite3's online backup API, so a backup taken while the server runs is a consistent
snapshot (WAL readers never block writers) and never a torn copy of the file. PostgreSQL: the
documented `pg_dump --format=custom` / `pg_restore` path, with the SQLAlchemy URL turned into a
libpq URL and the password passed in PGPASSWORD rather than on the command line.
"""
from __future__ import annotations

import glob
import hashlib
import json
import os
import shutil
import sqlite3
import subprocess
import sys
from pathlib import Path

from sqlalchemy.engine import URL, make_url

from app.services.errors import Conflict, NotFound, ServiceError
from app.statuses import RunStatus

SQLITE_MAGIC = b"SQLite format 3\x00"
PG_CUSTOM_MAGIC = b"PGDMP"


class BackupError(RuntimeError):
    """A backup or restore that cannot go ahead; the message says why and what to do."""


def _url(database_url: str | None) -> URL:
    from app.settings import Settings

    return make_url(database_url or Settings().database_url)


def _sqlite_path(url: URL) -> Path:
    if not url.database or url.database == ":memory:":
        raise BackupError("an in-memory SQLite database cannot be backed up or restored")
    return Path(url.database)


def libpq_url(url: URL) -> tuple[str, dict[str, str]]:
    """A `postgresql://` URL for pg_dump/pg_restore without the password, and the env that carries it."""
    env: dict[str, str] = {}
    if url.password:
        env["PGPASSWORD"] = str(url.password)
    # URL.set(password=None) means "leave it": build the URL afresh without one.
    plain = URL.create("postgresql", username=url.username, host=url.host, port=url.port, database=url.database,
                       query=url.query)
    return plain.render_as_string(hide_password=False), env


def find_pg_binary(name: str, pg_bin: str | None = None) -> str:
    """`--pg-bin`, then $CROWDSET_PG_BIN, then PATH, then the newest /usr/lib/postgresql/*/bin."""
    for directory in (pg_bin, os.environ.get("CROWDSET_PG_BIN")):
        if directory:
            candidate = Path(directory) / name
            if candidate.is_file() and os.access(candidate, os.X_OK):
                return str(candidate)
            raise BackupError(f"{name} not found in {directory}")
    found = shutil.which(name)
    if found:
        return found
    versions = sorted(glob.glob(f"/usr/lib/postgresql/*/bin/{name}"),
                      key=lambda p: int(Path(p).parts[-3]) if Path(p).parts[-3].isdigit() else 0)
    if versions:
        return versions[-1]
    raise BackupError(f"{name} not found: install the PostgreSQL client tools or pass --pg-bin DIR")


def _run_pg(argv: list[str], env: dict[str, str]) -> None:
    result = subprocess.run(argv, env={**os.environ, **env}, capture_output=True, text=True)
    if result.returncode != 0:
        raise BackupError(f"{Path(argv[0]).name} failed (exit {result.returncode}): {result.stderr.strip()}")


def _sqlite_has_tables(path: Path) -> bool:
    if not path.exists() or path.stat().st_size == 0:
        return False
    with sqlite3.connect(path) as conn:
        return conn.execute("SELECT count(*) FROM sqlite_master WHERE type = 'table'").fetchone()[0] > 0


def backup(database_url: str | None, out: Path, pg_bin: str | None = None) -> Path:
    url = _url(database_url)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".partial")
    tmp.unlink(missing_ok=True)
    if url.get_backend_name() == "sqlite":
        source_path = _sqlite_path(url)
        if not source_path.exists():
            raise BackupError(f"database file {source_path} does not exist")
        source = sqlite3.connect(source_path.resolve().as_uri() + "?mode=ro", uri=True)
        target = sqlite3.connect(tmp)
        try:
            source.backup(target)
        finally:
            target.close()
            source.close()
    elif url.get_backend_name() == "postgresql":
        libpq, env = libpq_url(url)
        _run_pg([find_pg_binary("pg_dump", pg_bin), "--format=custom", "--no-owner", "--no-privileges",
                 f"--file={tmp}", libpq], env)
    else:
        raise BackupError(f"backups of {url.get_backend_name()} databases are not supported")
    # Only a complete backup ever carries the requested name.
    os.replace(tmp, out)
    return out


def restore(database_url: str | None, backup_file: Path, force: bool = False, pg_bin: str | None = None) -> None:
    url = _url(database_url)
    backup_file = Path(backup_file)
    if not backup_file.is_file():
        raise BackupError(f"backup file {backup_file} does not exist")
    with open(backup_file, "rb") as fh:
        magic = fh.read(16)
    if url.get_backend_name() == "sqlite":
        if not magic.startswith(SQLITE_MAGIC):
            raise BackupError(f"{backup_file} is not a SQLite backup (a PostgreSQL dump restores only "
                              "into a PostgreSQL database)")
        target_path = _sqlite_path(url)
        if _sqlite_has_tables(target_path) and not force:
            raise BackupError(f"{target_path} already holds a database: pass --force to replace its contents")
        target_path.parent.mkdir(parents=True, exist_ok=True)
        source = sqlite3.connect(backup_file.resolve().as_uri() + "?mode=ro", uri=True)
        target = sqlite3.connect(target_path, timeout=60)
        try:
            # The backup API replaces the target page by page under its write lock: open readers of the
            # target see either the old or the new database, never a mix.
            source.backup(target)
        finally:
            target.close()
            source.close()
    elif url.get_backend_name() == "postgresql":
        if not magic.startswith(PG_CUSTOM_MAGIC):
            raise BackupError(f"{backup_file} is not a pg_dump custom-format archive")
        libpq, env = libpq_url(url)
        if not force and _postgres_has_tables(url):
            raise BackupError("the target PostgreSQL database already holds tables: pass --force to replace them")
        _run_pg([find_pg_binary("pg_restore", pg_bin), "--clean", "--if-exists", "--no-owner", "--no-privileges",
                 "--single-transaction", "--exit-on-error", f"--dbname={libpq}", str(backup_file)], env)
    else:
        raise BackupError(f"restores into {url.get_backend_name()} databases are not supported")


def _postgres_has_tables(url: URL) -> bool:
    from sqlalchemy import create_engine, inspect, pool

    engine = create_engine(url, poolclass=pool.NullPool)
    try:
        return bool(inspect(engine).get_table_names())
    finally:
        engine.dispose()


# -- backups as jobs --------------------------------------------------------------------------------------
#
# A backup requested through the API or `crowdset backup --queue` is a row of `backups` and a job (the
# row and the job commit together). The job writes `<backups_root>/backup-<id>.<ext>` under a temporary
# name (`.partial`, fsynced, renamed: `backup` above), then its manifest `backup-<id>.manifest.json`
# (size and sha256 of the file; itself written under a temporary name and renamed) last, then marks the
# row `done`. Run again after a crash, it removes what an earlier attempt left and starts over. A download
# checks the file against the manifest: gone or changed, it answers 410, never a torn file.

MANIFEST_SUFFIX = ".manifest.json"


class Gone(ServiceError):
    status_code = 410


def job_key(backup_id: int) -> str:
    return f"backup:{backup_id}"


def request_backup(session, now, *, job_delay: float = 0.0):
    """The backup's row and its job, committed together."""
    from app import jobs
    from app.models import Backup

    row = Backup(status=RunStatus.PENDING, manifest={}, created_at=now)
    session.add(row)
    session.flush()
    jobs.enqueue(session, "backup", job_key(row.id), {"backup_id": row.id}, delay=job_delay)
    session.commit()
    return row


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _replace_atomically(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".partial")
    with open(tmp, "w", encoding="utf-8") as fh:
        fh.write(text)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    _fsync_dir(path.parent)


def _fsync_dir(directory: Path) -> None:
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def backup_paths(backups_root: Path, backup_id: int, backend: str) -> tuple[Path, Path]:
    """(the backup file, its manifest)."""
    name = f"backup-{backup_id}.{'sqlite' if backend == 'sqlite' else 'pgdump'}"
    return Path(backups_root) / name, Path(backups_root) / f"backup-{backup_id}{MANIFEST_SUFFIX}"


def execute(make_session, backup_id: int, backups_root: Path, now, pg_bin: str | None = None) -> None:
    """The job's work, idempotent: a `done` backup is left alone; otherwise what an earlier attempt left is
    removed and the backup written again: the file, then its manifest, then the row `done`."""
    from app.jobs import faults
    from app.models import Backup
    from app.services.exporting import claim_root

    with make_session() as session:
        row = session.get(Backup, backup_id)
        if row is None or row.status in (RunStatus.DONE, RunStatus.FAILED):
            session.commit()
            return
        url = session.get_bind().engine.url
        root = claim_root(session, Path(backups_root))  # one database per root, as for exports
        row.status, row.error = RunStatus.RUNNING, None
        session.commit()
    target, manifest_path = backup_paths(root, backup_id, url.get_backend_name())
    for leftover in (manifest_path, target, target.with_name(target.name + ".partial")):
        leftover.unlink(missing_ok=True)
    backup(url.render_as_string(hide_password=False), target, pg_bin=pg_bin)
    with open(target, "rb") as fh:
        os.fsync(fh.fileno())
    _fsync_dir(root)
    faults.point("backup.file_written")
    manifest = {"file": target.name, "bytes": target.stat().st_size, "sha256": _sha256(target),
                "database": url.get_backend_name(), "backup_id": backup_id}
    _replace_atomically(manifest_path, json.dumps(manifest, indent=2, sort_keys=True) + "\n")
    with make_session() as session:
        row = session.get(Backup, backup_id)
        row.status, row.path, row.manifest, row.finished_at = RunStatus.DONE, str(target), manifest, now()
        session.commit()


def mark_failed(session, backup_id: int, reason: str) -> None:
    from app.models import Backup

    row = session.get(Backup, backup_id)
    if row is not None and row.status != RunStatus.DONE:
        row.status, row.error = RunStatus.FAILED, reason


def mark_retrying(session, backup_id: int, reason: str) -> None:
    from app.models import Backup

    row = session.get(Backup, backup_id)
    if row is not None and row.status != RunStatus.DONE:
        row.status, row.error = RunStatus.PENDING, reason


def get_backup(session, backup_id: int):
    from app.models import Backup

    row = session.get(Backup, backup_id)
    if row is None:
        raise NotFound(f"backup {backup_id} not found")
    return row


def checked_file(row) -> Path:
    """The file to send, checked against its manifest (there, and the size it was written with); 409 while
    it is being written, 410 when it is gone or changed."""
    if row.status != RunStatus.DONE or not row.path:
        raise Conflict(f"backup {row.id} is {row.status}; the file is there once it is done")
    path = Path(row.path)
    manifest_path = path.with_name(f"backup-{row.id}{MANIFEST_SUFFIX}")
    missing = [p.name for p in (path, manifest_path) if not p.is_file()]
    if missing:
        raise Gone(f"the files of backup {row.id} are gone from {path.parent} (missing: {', '.join(missing)}); "
                   "request a new backup")
    if path.stat().st_size != row.manifest.get("bytes"):
        raise Gone(f"the file of backup {row.id} changed since it was written; request a new backup")
    return path


def cmd_backup(args) -> int:
    if args.queue:
        return _queue_backup(args)
    if not args.out:
        print("crowdset backup: give --out FILE (a backup written here) or --queue (a backup job)", file=sys.stderr)
        return 2
    try:
        out = backup(args.database_url, Path(args.out), pg_bin=args.pg_bin)
    except BackupError as exc:
        print(f"crowdset backup: {exc}", file=sys.stderr)
        return 1
    print(f"backup written to {out} ({out.stat().st_size} bytes)")
    return 0


def _queue_backup(args) -> int:
    """`--queue`: a backup job in the database; with `--wait`, run here at once and wait for it."""
    from app.clock import utcnow
    from app.db import make_engine, make_sessionmaker
    from app.jobs import JobRunner, wait_for
    from app.models import Backup
    from app.settings import Settings

    overrides = {k: v for k, v in (("database_url", args.database_url), ("backups_root", args.backups_root)) if v}
    settings = Settings(**overrides)
    engine = make_engine(settings.database_url)
    try:
        make_session = make_sessionmaker(engine)
        with make_session() as session:
            row = request_backup(session, utcnow())
            backup_id = row.id
            job_id = session.scalar(_job_id_of(backup_id))
            session.commit()
        print(f"backup {backup_id} queued (job {job_id})", flush=True)
        if not args.wait:
            return 0
        JobRunner(make_session, settings).run_one(job_id)
        job = wait_for(make_session, job_id, timeout=24 * 3600)
        with make_session() as session:
            row = session.get(Backup, backup_id)
            session.commit()
        if row.status != RunStatus.DONE:
            print(f"crowdset backup: backup {backup_id} is {row.status}: {row.error or job.error}", file=sys.stderr)
            return 1
        print(f"backup written to {row.path} ({row.manifest['bytes']} bytes, sha256 {row.manifest['sha256']})")
        return 0
    finally:
        engine.dispose()


def _job_id_of(backup_id: int):
    from sqlalchemy import select

    from app.models import Job

    return select(Job.id).where(Job.dedup_key == job_key(backup_id))


def cmd_restore(args) -> int:
    try:
        restore(args.database_url, Path(args.file), force=args.force, pg_bin=args.pg_bin)
    except BackupError as exc:
        print(f"crowdset restore: {exc}", file=sys.stderr)
        return 1
    print(f"restored {args.file}")
    return 0


def add_commands(subparsers) -> None:
    from app.cli import example

    help_url = "SQLAlchemy URL (default: $CROWDSET_DATABASE_URL or sqlite:///var/crowdset.db)"
    help_bin = "directory of pg_dump/pg_restore (default: $CROWDSET_PG_BIN, PATH, /usr/lib/postgresql/*/bin)"
    p = subparsers.add_parser("backup", help="write a consistent backup of the database (safe while serving)",
                              epilog=example("crowdset backup --out var/backups/crowdset-$(date +%F).db"))
    p.add_argument("--database-url", help=help_url)
    p.add_argument("--out", help="backup file to write here (SQLite file or pg_dump archive)")
    p.add_argument("--pg-bin", help=help_bin)
    p.add_argument("--queue", action="store_true",
                   help="instead: queue a backup job (written into --backups-root by a job worker)")
    p.add_argument("--wait", action="store_true", help="with --queue: run the job here and wait for it")
    p.add_argument("--backups-root", help="with --queue: default $CROWDSET_BACKUPS_ROOT or var/backups")
    p.set_defaults(func=cmd_backup)
    p = subparsers.add_parser("restore", help="restore a backup written by `crowdset backup`",
                              epilog=example("crowdset restore var/backups/crowdset-2026-12-01.db --force"))
    p.add_argument("file", help="backup file")
    p.add_argument("--database-url", help=help_url)
    p.add_argument("--force", action="store_true", help="replace the contents of a database that is not empty")
    p.add_argument("--pg-bin", help=help_bin)
    p.set_defaults(func=cmd_restore)
