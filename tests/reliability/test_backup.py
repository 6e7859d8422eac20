"""`crowdset backup` / `crowdset restore`: a restored database equals the original, row for row."""
from __future__ import annotations

import os
import threading

import pytest
import sqlalchemy as sa
from reliability.harness import check_store, cli, run_cli
from reliability.kinds import VALID


def _populate(svc) -> int:
    payload, good = VALID["pairwise_depth"]
    pid = svc.admin.post("/api/v1/projects", json={"name": "backup ✓ <b>", "kind": "pairwise_depth",
                                                   "redundancy": 2, "config": {"nested": {"k": [1, 2]}}}).json()["id"]
    svc.admin.post(f"/api/v1/projects/{pid}/tasks", json={"tasks": [{"external_id": f"t{i}", "payload": payload}
                                                                   for i in range(10)]})
    for w in range(6):
        lease = svc.anon.post(f"/api/v1/projects/{pid}/assignments", json={"worker_id": f"w{w}"}).json()
        svc.anon.post(f"/api/v1/assignments/{lease['assignment_id']}/answer",
                      json={"submit_token": lease["submit_token"], "answer": good, "active_ms": 1200 + w})
    svc.anon.post(f"/api/v1/projects/{pid}/assignments", json={"worker_id": "holder"})
    return pid


def _snapshot(url: str) -> dict[str, list[tuple]]:
    from app.models import Base

    engine = sa.create_engine(url, poolclass=sa.pool.NullPool)
    try:
        with engine.connect() as conn:
            out = {"alembic_version": conn.execute(sa.text("SELECT version_num FROM alembic_version")).all()}
            for table in Base.metadata.sorted_tables:
                out[table.name] = [tuple(r) for r in conn.execute(
                    sa.select(table).order_by(*table.primary_key.columns))]
    finally:
        engine.dispose()
    return out


def _pg_bin() -> list[str]:
    return ["--pg-bin", os.environ.get("CROWDSET_TEST_PGBIN", "/usr/lib/postgresql/15/bin")]


def test_backup_and_restore_round_trip(database_url, make_service, tmp_path):
    svc = make_service(database_url)
    _populate(svc)
    original = _snapshot(database_url)
    assert len(original["answers"]) == 6 and len(original["assignments"]) == 7
    out = tmp_path / "backups" / "crowdset.bak"
    is_pg = database_url.startswith("postgresql")
    extra = _pg_bin() if is_pg else []
    cli("backup", "--database-url", database_url, "--out", str(out), *extra)
    assert out.is_file() and not out.with_name(out.name + ".partial").exists()

    if is_pg:
        from conftest import new_postgres_database

        target = new_postgres_database()  # migrated, so not empty: restore must be forced
    else:
        target = f"sqlite:///{tmp_path / 'restored' / 'crowdset.db'}"
    if is_pg:
        refused = cli_fails("restore", str(out), "--database-url", target, *extra)
        assert "--force" in refused
        cli("restore", str(out), "--database-url", target, "--force", *extra)
    else:
        cli("restore", str(out), "--database-url", target)
    assert _snapshot(target) == original


def cli_fails(*args: str) -> str:
    result = run_cli(*args)
    assert result.returncode != 0, result.stdout
    return result.stderr


def test_sqlite_backup_during_writes_is_a_consistent_snapshot(make_service, tmp_path):
    from app.backup import backup, restore

    svc = make_service()
    payload, good = VALID["pairwise_depth"]
    pid = svc.admin.post("/api/v1/projects", json={"name": "live", "kind": "pairwise_depth",
                                                   "redundancy": 3}).json()["id"]
    svc.admin.post(f"/api/v1/projects/{pid}/tasks", json={"tasks": [{"payload": payload} for _ in range(40)]})
    stop = threading.Event()

    def write(w: int) -> None:
        n = 0
        while not stop.is_set():
            lease = svc.anon.post(f"/api/v1/projects/{pid}/assignments", json={"worker_id": f"w{w}-{n}"})
            n += 1
            if lease.status_code != 201:
                return
            body = lease.json()
            svc.anon.post(f"/api/v1/assignments/{body['assignment_id']}/answer",
                          json={"submit_token": body["submit_token"], "answer": good})

    writers = [threading.Thread(target=write, args=(i,), daemon=True) for i in range(4)]
    for t in writers:
        t.start()
    copies = []
    for i in range(3):
        copies.append(backup(svc.url, tmp_path / f"live{i}.db"))
    stop.set()
    for t in writers:
        t.join(30)
    for i, copy in enumerate(copies):
        target = f"sqlite:///{tmp_path / f'restored{i}.db'}"
        restore(target, copy)
        engine = sa.create_engine(target, poolclass=sa.pool.NullPool)
        with engine.connect() as conn:
            assert conn.exec_driver_sql("PRAGMA integrity_check").scalar() == "ok"
        engine.dispose()
        check_store(target, pid, {})  # counters, answers and assignments agree in every snapshot


def test_restore_refuses_what_it_cannot_restore(tmp_path, sqlite_url):
    from app.backup import BackupError, restore

    bogus = tmp_path / "not-a-backup"
    bogus.write_bytes(b"PGDMP\x01\x0e")
    with pytest.raises(BackupError, match="not a SQLite backup"):
        restore(f"sqlite:///{tmp_path / 'x.db'}", bogus)
    with pytest.raises(BackupError, match="does not exist"):
        restore(f"sqlite:///{tmp_path / 'x.db'}", tmp_path / "missing")
    sqlite_bak = tmp_path / "b.db"
    from app.backup import backup

    backup(sqlite_url, sqlite_bak)
    with pytest.raises(BackupError, match="--force"):
        restore(sqlite_url, sqlite_bak)  # the target holds a database already
    with pytest.raises(BackupError, match="pg_dump"):
        restore("postgresql+psycopg://nobody@127.0.0.1:1/x", sqlite_bak)


def test_libpq_url_keeps_the_password_off_the_command_line():
    from sqlalchemy.engine import make_url

    from app.backup import libpq_url

    url, env = libpq_url(make_url("postgresql+psycopg://ann:s3cr%40t@db.example:5433/crowd?sslmode=require"))
    assert url == "postgresql://ann@db.example:5433/crowd?sslmode=require"
    assert env == {"PGPASSWORD": "s3cr@t"}
