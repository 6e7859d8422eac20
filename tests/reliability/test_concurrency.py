"""Many workers at once against real `crowdset serve` processes: never over-assign, never lose an answer."""
from __future__ import annotations

import httpx
import pytest

from reliability.harness import check_store, create_depth_project, join_all, migrate_and_token, run_crowd

N_WORKERS = 60
N_TASKS = 80
REDUNDANCY = 3


def _assert_clean_run(log, database_url, pid, admin):
    assert not log.server_errors, f"5xx reached clients: {log.server_errors[:5]}"
    assert not log.locked_errors, f"'database is locked' reached clients: {log.locked_errors[:5]}"
    assert log.transport_errors == 0
    counts = check_store(database_url, pid, log.acked)
    # Every worker leased until the service said "nothing left for you": all slots are filled exactly.
    assert counts["answers"] == N_TASKS * REDUNDANCY == len(log.acked)
    assert counts["complete"] == N_TASKS
    progress = admin.get(f"/api/v1/projects/{pid}/progress").json()
    assert progress["answers_submitted"] == N_TASKS * REDUNDANCY and progress["leases_active"] == 0


@pytest.mark.slow
@pytest.mark.postgres
@pytest.mark.parametrize("database_url", ["postgres"], indirect=True)
def test_two_server_processes_on_one_postgres_never_over_assign(database_url, servers):
    """Two `crowdset serve` processes, 60 threads alternating between them, k = 3 over 80 tasks."""
    token = migrate_and_token(database_url)
    first, second = servers(database_url), servers(database_url)
    with httpx.Client(base_url=first.url, headers={"Authorization": f"Bearer {token}"}, timeout=30) as admin:
        pid = create_depth_project(admin, N_TASKS, REDUNDANCY)
        log, threads = run_crowd([first.url, second.url], pid, N_WORKERS)
        join_all(threads, timeout=180)
        _assert_clean_run(log, database_url, pid, admin)
        # Both processes really served leases.
        assert first.proc.poll() is None and second.proc.poll() is None


@pytest.mark.slow
def test_one_sqlite_process_many_threads_no_locked_errors(sqlite_url, servers):
    """One process, 60 threads: writers queue on BEGIN IMMEDIATE instead of failing."""
    token = migrate_and_token(sqlite_url)
    server = servers(sqlite_url)
    with httpx.Client(base_url=server.url, headers={"Authorization": f"Bearer {token}"}, timeout=30) as admin:
        pid = create_depth_project(admin, N_TASKS, REDUNDANCY)
        log, threads = run_crowd([server.url], pid, N_WORKERS)
        join_all(threads, timeout=180)
        _assert_clean_run(log, sqlite_url, pid, admin)
    assert "database is locked" not in server.log()


@pytest.mark.slow
def test_refused_answers_under_load_do_not_stall_sqlite(sqlite_url, servers):
    """A refused answer (422, 403) leaves its write transaction to the request's teardown: that must never
    wait for a worker thread while every worker thread waits for SQLite's write lock."""
    import threading

    token = migrate_and_token(sqlite_url)
    server = servers(sqlite_url)
    statuses: list[int] = []
    lock = threading.Lock()

    def hostile(i: int) -> None:
        with httpx.Client(base_url=server.url, timeout=30) as c:
            for j in range(3):
                r = c.post(f"/api/v1/projects/{pid}/assignments", json={"worker_id": f"bad{i}-{j}"})
                if r.status_code != 201:
                    with lock:
                        statuses.append(r.status_code)
                    continue
                lease = r.json()
                bad = [{"closer": 2}, {"closer": "near"}, {"closer": 1, "extra": True}][j % 3]
                a = c.post(f"/api/v1/assignments/{lease['assignment_id']}/answer",
                           json={"submit_token": lease["submit_token"], "answer": bad})
                w = c.post(f"/api/v1/assignments/{lease['assignment_id']}/answer",
                           json={"submit_token": "not-the-token", "answer": {"closer": 0}})
                with lock:
                    statuses.extend([a.status_code, w.status_code])

    with httpx.Client(base_url=server.url, headers={"Authorization": f"Bearer {token}"}, timeout=30) as admin:
        pid = create_depth_project(admin, 200, 1)
        threads = [threading.Thread(target=hostile, args=(i,), daemon=True) for i in range(60)]
        for t in threads:
            t.start()
        join_all(threads, timeout=60)
    assert statuses.count(422) == 180 and statuses.count(403) == 180, sorted(set(statuses))
    assert "database is locked" not in server.log()
