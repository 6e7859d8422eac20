"""`crowdset backup --out FILE` and `crowdset restore FILE`: a consistent copy of the whole database.

SQLite: sqlite3's online backup API, so a backup taken while the server runs is a consistent
snapshot (WAL readers never block writers) and never a torn copy of the file. PostgreSQL: the
documented `pg_dump --format=custom` / `pg_restore` path, with the SQLAlchemy URL turned into a
libpq URL and the password passed in PGPASSWORD rather than on the command line.
"""
from __future__ import annotations

import glob
import os
import shutil
import sqlite3
import subprocess
import sys
from pathlib import Path

from sqlalchemy.engine import URL, make_url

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


def cmd_backup(args) -> int:
    try:
        out = backup(args.database_url, Path(args.out), pg_bin=args.pg_bin)
    except BackupError as exc:
        print(f"crowdset backup: {exc}", file=sys.stderr)
        return 1
    print(f"backup written to {out} ({out.stat().st_size} bytes)")
    return 0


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
    p.add_argument("--out", required=True, help="backup file to write (SQLite file or pg_dump archive)")
    p.add_argument("--pg-bin", help=help_bin)
    p.set_defaults(func=cmd_backup)
    p = subparsers.add_parser("restore", help="restore a backup written by `crowdset backup`",
                              epilog=example("crowdset restore var/backups/crowdset-2026-12-01.db --force"))
    p.add_argument("file", help="backup file")
    p.add_argument("--database-url", help=help_url)
    p.add_argument("--force", action="store_true", help="replace the contents of a database that is not empty")
    p.add_argument("--pg-bin", help=help_bin)
    p.set_defaults(func=cmd_restore)
