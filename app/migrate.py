"""Alembic from code: `crowdset migrate`, and the check that refuses a database not at head."""
from __future__ import annotations

import fcntl
from functools import lru_cache
from pathlib import Path

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import Connection, Engine, create_engine, make_url, text
from sqlalchemy.pool import NullPool

import migrations

MIGRATIONS_DIR = Path(migrations.__file__).resolve().parent


class SchemaNotAtHead(RuntimeError):
    pass


def alembic_config(database_url: str) -> Config:
    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS_DIR))
    cfg.set_main_option("sqlalchemy.url", database_url.replace("%", "%%"))
    return cfg


# pg_advisory_lock's key for `crowdset migrate` ("crow"): any number no other lock of ours uses.
MIGRATION_LOCK_KEY = 0x63726F77


def upgrade_to_head(database_url: str) -> str:
    """Replicas that start together migrate one at a time: the first upgrades, the others wait for it and
    then find the schema at head (two concurrent upgrades of an empty PostgreSQL database otherwise both
    create the same tables, and one fails)."""
    cfg = alembic_config(database_url)
    url = make_url(database_url)
    if url.get_backend_name() == "postgresql":
        engine = create_engine(url, poolclass=NullPool)
        try:
            with engine.connect() as conn:
                conn.execute(text("SELECT pg_advisory_lock(:key)"), {"key": MIGRATION_LOCK_KEY})
                conn.commit()  # the session-level lock outlives this transaction; alembic runs its own
                try:
                    cfg.attributes["connection"] = conn
                    command.upgrade(cfg, "head")
                    conn.commit()
                finally:
                    conn.execute(text("SELECT pg_advisory_unlock(:key)"), {"key": MIGRATION_LOCK_KEY})
                    conn.commit()
        finally:
            engine.dispose()
    elif url.get_backend_name() == "sqlite" and url.database not in (None, "", ":memory:"):
        lock_path = Path(f"{url.database}.migrate-lock")
        lock_path.parent.mkdir(parents=True, exist_ok=True)
        with open(lock_path, "a") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes
            command.upgrade(cfg, "head")
    else:
        command.upgrade(cfg, "head")
    return head_revision(database_url)


def head_revision(database_url: str = "sqlite://") -> str:
    """The newest migration's revision (the scripts' location does not depend on the URL)."""
    return _script_head()


@lru_cache(maxsize=1)
def _script_head() -> str:
    # Read once per process: reading the scripts compiles every migration file (~40 ms), which every
    # app start and every readiness probe would pay again for the same answer.
    return ScriptDirectory.from_config(alembic_config("sqlite://")).get_current_head()


def current_revision(bind: Engine | Connection) -> str | None:
    if isinstance(bind, Connection):
        return MigrationContext.configure(bind).get_current_revision()
    with bind.connect() as conn:
        return MigrationContext.configure(conn).get_current_revision()


def check_schema_at_head(engine: Engine) -> None:
    head = head_revision()
    current = current_revision(engine)
    if current != head:
        raise SchemaNotAtHead(
            f"the database schema is at revision {current or 'none (empty database)'}, "
            f"this crowdset needs {head}: run `crowdset migrate` first"
        )
