"""Alembic from code: `crowdset migrate`, and the check that refuses a database not at head."""
from __future__ import annotations

from pathlib import Path

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import Engine

import migrations

MIGRATIONS_DIR = Path(migrations.__file__).resolve().parent


class SchemaNotAtHead(RuntimeError):
    pass


def alembic_config(database_url: str) -> Config:
    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS_DIR))
    cfg.set_main_option("sqlalchemy.url", database_url.replace("%", "%%"))
    return cfg


def upgrade_to_head(database_url: str) -> str:
    cfg = alembic_config(database_url)
    command.upgrade(cfg, "head")
    return head_revision(database_url)


def head_revision(database_url: str = "sqlite://") -> str:
    return ScriptDirectory.from_config(alembic_config(database_url)).get_current_head()


def current_revision(engine: Engine) -> str | None:
    with engine.connect() as conn:
        return MigrationContext.configure(conn).get_current_revision()


def check_schema_at_head(engine: Engine) -> None:
    head = head_revision()
    current = current_revision(engine)
    if current != head:
        raise SchemaNotAtHead(
            f"the database schema is at revision {current or 'none (empty database)'}, "
            f"this crowdset needs {head}: run `crowdset migrate` first"
        )
