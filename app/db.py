"""Engine and sessions. SQLite gets WAL and BEGIN IMMEDIATE so writers queue instead of failing."""
from __future__ import annotations

import threading
from pathlib import Path

from sqlalchemy import Engine, create_engine, event
from sqlalchemy.engine import make_url
from sqlalchemy.orm import Session, sessionmaker

SQLITE_BUSY_TIMEOUT_MS = 60_000
_WRITE_LOCK_KEY = "crowdset_write_lock"


def make_engine(database_url: str, **kwargs) -> Engine:
    url = make_url(database_url)
    if url.get_backend_name() == "sqlite":
        if url.database and url.database != ":memory:":
            Path(url.database).parent.mkdir(parents=True, exist_ok=True)
        engine = create_engine(
            url,
            connect_args={"check_same_thread": False, "timeout": SQLITE_BUSY_TIMEOUT_MS / 1000},
            pool_size=kwargs.pop("pool_size", 20),
            max_overflow=kwargs.pop("max_overflow", 20),
            **kwargs,
        )
        _configure_sqlite(engine)
        return engine
    return create_engine(
        url,
        pool_size=kwargs.pop("pool_size", 10),
        max_overflow=kwargs.pop("max_overflow", 20),
        pool_pre_ping=True,
        **kwargs,
    )


def _configure_sqlite(engine: Engine) -> None:
    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_conn, _record):
        # Let SQLAlchemy's "begin" event issue BEGIN itself (pysqlite's implicit BEGIN is DEFERRED,
        # and a deferred transaction that later writes fails at once with "database is locked").
        dbapi_conn.isolation_level = None
        cursor = dbapi_conn.cursor()
        cursor.execute("PRAGMA journal_mode=WAL")
        cursor.execute("PRAGMA synchronous=NORMAL")
        cursor.execute("PRAGMA foreign_keys=ON")
        cursor.execute(f"PRAGMA busy_timeout={SQLITE_BUSY_TIMEOUT_MS}")
        cursor.close()

    # Within one process, writers queue on a lock instead of in SQLite's busy handler: the handler sleeps
    # in growing steps and wakes late, which turned a few ms of waiting into seconds of tail latency.
    # Between processes the busy timeout still arbitrates. The lock is released as COMMIT/ROLLBACK is
    # issued, so a next writer waits at most one first busy-handler step for it to finish.
    write_lock = threading.Lock()

    def release(info: dict) -> None:
        if info.pop(_WRITE_LOCK_KEY, False):
            write_lock.release()

    @event.listens_for(engine, "begin")
    def _on_begin(conn):
        mode = conn.get_execution_options().get("sqlite_begin", "IMMEDIATE")
        info = conn.connection.info
        if mode == "IMMEDIATE" and not info.get(_WRITE_LOCK_KEY):
            if not write_lock.acquire(timeout=SQLITE_BUSY_TIMEOUT_MS / 1000):
                raise TimeoutError("the database is busy: no write slot within the busy timeout")
            info[_WRITE_LOCK_KEY] = True
        try:
            conn.exec_driver_sql(f"BEGIN {mode}")
        except BaseException:
            release(info)
            raise

    @event.listens_for(engine, "commit")
    def _on_commit(conn):
        release(conn.connection.info)

    @event.listens_for(engine, "rollback")
    def _on_rollback(conn):
        release(conn.connection.info)

    @event.listens_for(engine.pool, "checkin")
    def _on_checkin(_dbapi_conn, record):
        release(record.info)  # a connection given back mid-transaction must not keep the lock


def is_sqlite(engine: Engine) -> bool:
    return engine.dialect.name == "sqlite"


def make_sessionmaker(engine: Engine) -> sessionmaker[Session]:
    return sessionmaker(bind=engine, expire_on_commit=False)


def read_only_bind(engine: Engine) -> Engine:
    """A bind for read-only work: on SQLite a deferred transaction, so readers never queue behind writers."""
    if is_sqlite(engine):
        return engine.execution_options(sqlite_begin="DEFERRED")
    return engine
