"""Backups as jobs: requested through the API or the CLI, written atomically (the file under a temporary
name then renamed, its manifest with the sha256 last), served only whole (410 once gone or changed), and
written again from scratch after a crash, on SQLite and PostgreSQL."""
from __future__ import annotations

import argparse
import hashlib
import json
from pathlib import Path

import pytest
from reliability.test_backup import _populate, _snapshot
from support import settle_jobs

from app import backup
from app.jobs import faults


class _Killed(BaseException):
    """The process dies at a fault point: nothing after it runs, what it wrote stays on disk."""


def _backup_done(svc) -> dict:
    r = svc.admin.post("/api/v1/backups")
    assert r.status_code == 201, r.text
    settle_jobs(svc.app)
    body = svc.admin.get(f"/api/v1/backups/{r.json()['id']}").json()
    assert body["status"] == "done", body
    return body


@pytest.mark.slow  # a backup and a restore through the database's tools
def test_a_backup_job_writes_file_then_manifest_and_restores_row_for_row(database_url, make_service, tmp_path):
    svc = make_service(database_url, backups_root=tmp_path / "backups")
    _populate(svc)
    body = _backup_done(svc)
    manifest = body["manifest"]
    root = tmp_path / "backups"
    written = root / manifest["file"]
    assert json.loads((root / f"backup-{body['id']}.manifest.json").read_text()) == manifest
    assert manifest["sha256"] == hashlib.sha256(written.read_bytes()).hexdigest()
    assert manifest["bytes"] == written.stat().st_size and not list(root.glob("*.partial"))
    download = svc.admin.get(body["file_url"])
    assert download.status_code == 200 and hashlib.sha256(download.content).hexdigest() == manifest["sha256"]

    job = svc.admin.get(f"/api/v1/jobs/{body['job_id']}").json()
    assert (job["kind"], job["status"]) == ("backup", "done")
    original = _snapshot(database_url)
    if database_url.startswith("postgresql"):
        from conftest import new_postgres_database

        target = new_postgres_database()
    else:
        target = f"sqlite:///{tmp_path / 'restored.db'}"
    backup.restore(target, written, force=True)
    restored = _snapshot(target)
    # The backup was taken while the job that wrote it ran: its own row and job differ, nothing else.
    for table in ("backups", "jobs"):
        original.pop(table), restored.pop(table)
    assert restored == original


def test_a_backup_killed_before_its_manifest_is_never_served_and_its_rerun_starts_over(make_service, tmp_path,
                                                                                     monkeypatch):
    svc = make_service(backups_root=tmp_path / "backups", job_worker=False)
    _populate(svc)
    real_point = faults.point

    def die_after_the_file(name: str) -> None:
        if name == "backup.file_written":
            raise _Killed()
        real_point(name)

    monkeypatch.setattr(faults, "point", die_after_the_file)
    body = svc.admin.post("/api/v1/backups").json()
    with pytest.raises(_Killed):
        settle_jobs(svc.app)
    root = tmp_path / "backups"
    assert (root / f"backup-{body['id']}.sqlite").is_file()
    assert not (root / f"backup-{body['id']}.manifest.json").exists()
    got = svc.admin.get(body["file_url"])
    assert got.status_code == 409 and "once it is done" in got.json()["detail"]

    monkeypatch.setattr(faults, "point", real_point)
    settle_jobs(svc.app)  # the job runs again: the earlier attempt's file is written afresh, then the manifest
    done = svc.admin.get(f"/api/v1/backups/{body['id']}").json()
    assert done["status"] == "done" and done["manifest"]["sha256"] == hashlib.sha256(
        (root / done["manifest"]["file"]).read_bytes()).hexdigest()
    assert svc.admin.get(done["file_url"]).status_code == 200

    (root / done["manifest"]["file"]).write_bytes(b"torn")
    changed = svc.admin.get(done["file_url"])
    assert changed.status_code == 410 and "changed" in changed.json()["detail"]
    (root / done["manifest"]["file"]).unlink()
    gone = svc.admin.get(done["file_url"])
    assert gone.status_code == 410 and "gone" in gone.json()["detail"]
    assert svc.admin.get("/api/v1/backups/999").status_code == 404


def test_crowdset_backup_queue_wait_runs_the_job_and_prints_the_file(make_service, tmp_path, capsys):
    svc = make_service(job_worker=False)
    _populate(svc)
    url = svc.settings.database_url
    args = argparse.Namespace(queue=True, wait=True, out=None, pg_bin=None, database_url=url,
                              backups_root=str(tmp_path / "cli-backups"))
    assert backup.cmd_backup(args) == 0
    out = capsys.readouterr().out
    assert "queued (job" in out and "backup written to" in out
    path = Path(out.split("backup written to ")[1].split(" (")[0])
    assert path.is_file() and path.parent == tmp_path / "cli-backups"
    queued = argparse.Namespace(**{**vars(args), "wait": False})
    assert backup.cmd_backup(queued) == 0  # queued only: a worker writes it
    assert "queued (job" in capsys.readouterr().out
    assert [b["status"] for b in svc.admin.get("/api/v1/backups").json()] == ["pending", "done"]
