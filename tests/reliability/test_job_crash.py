"""kill -9 of a real `crowdset serve` in the middle of an export, a consolidation and a stage transition, on
SQLite and PostgreSQL. The process stops at a named point of the job (app/jobs/faults.py) and is killed
there; after a restart each job finishes, or ends `failed` with its reason, and nothing half-written is
ever served."""
from __future__ import annotations

import hashlib
import io
import time
import zipfile
from pathlib import Path

import httpx
import pytest
import sqlalchemy as sa
from reliability.harness import create_depth_project, migrate_and_token

pytestmark = pytest.mark.slow


def fault_env(tmp_path: Path, point: str | None, **extra) -> dict:
    env = {"CROWDSET_JOB_LEASE_SECONDS": "1.5", "CROWDSET_JOB_POLL_SECONDS": "0.2",
           "CROWDSET_JOB_KICK_GRACE": "0", "CROWDSET_SOURCES_ROOT": str(tmp_path / "sources")}
    if point:
        env.update(CROWDSET_FAULT_POINTS=point, CROWDSET_FAULT_DIR=str(tmp_path / "faults"),
                   CROWDSET_FAULT_SECONDS="120")
        (tmp_path / "faults").mkdir(exist_ok=True)
    return {**env, **extra}


def wait_for(predicate, timeout: float = 60, what: str = "condition"):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}")


def answer_all(client: httpx.Client, pid: int, answer_of, limit: int = 10_000) -> int:
    n = 0
    for i in range(limit):
        r = client.post(f"/api/v1/projects/{pid}/assignments", json={"worker_id": f"crash{i}"})
        if r.status_code == 204:
            return n
        assert r.status_code == 201, r.text
        body = r.json()
        # Each worker's first lease in an `open` project opens its session: the answer sends its token.
        a = client.post(f"/api/v1/assignments/{body['assignment_id']}/answer",
                        json={"submit_token": body["submit_token"], "answer": answer_of(i)},
                        headers={"Authorization": f"Bearer {body['worker_token']}"})
        assert a.status_code == 200, a.text
        n += 1
    if limit < 10_000:
        return n
    raise AssertionError("the project never ran out of tasks")


def finished(admin: httpx.Client, path: str):
    body = admin.get(path).json()
    return body if body["status"] in ("done", "failed") else None


def test_kill9_during_an_export_then_restart_finishes_it(database_url, servers, tmp_path):
    token = migrate_and_token(database_url)
    server = servers(database_url, env=fault_env(tmp_path, "export.files_written"))
    admin = httpx.Client(base_url=server.url, headers={"Authorization": f"Bearer {token}"}, timeout=30)
    pid = create_depth_project(admin, n_tasks=30, redundancy=2)
    answer_all(admin, pid, lambda i: {"closer": i % 2})
    run = admin.post(f"/api/v1/projects/{pid}/consolidations", json={"method": "mv"}).json()
    assert wait_for(lambda: finished(admin, f"/api/v1/projects/{pid}/consolidations/{run['id']}"),
                    what="the consolidation")["status"] == "done"
    export = admin.post(f"/api/v1/projects/{pid}/exports", json={"consolidation_id": run["id"]}).json()
    wait_for(lambda: (tmp_path / "faults" / "export.files_written").exists(), what="the export's fault point")
    out = tmp_path / "exports" / f"project-{pid}" / "lsp_relative-v1"
    assert out.with_name(out.name + ".partial").is_dir() and not out.exists()
    assert admin.get(export["file_url"]).status_code == 409  # mid-export: nothing is served
    server.kill9()
    admin.close()

    server = servers(database_url, env=fault_env(tmp_path, None))
    admin = httpx.Client(base_url=server.url, headers={"Authorization": f"Bearer {token}"}, timeout=30)
    got = wait_for(lambda: finished(admin, f"/api/v1/exports/{export['id']}"), what="the export after restart")
    assert got["status"] == "done", got
    job = admin.get(f"/api/v1/jobs/{got['job_id']}").json()
    assert job["status"] == "done" and job["attempts"] == 2
    r = admin.get(export["file_url"])
    assert r.status_code == 200
    archive = zipfile.ZipFile(io.BytesIO(r.content))
    assert archive.testzip() is None
    for name, digest in got["manifest"]["files"].items():
        assert hashlib.sha256(archive.read(name)).hexdigest() == digest
    assert not out.with_name(out.name + ".partial").exists()
    admin.close()


def test_kill9_during_a_consolidation_ends_it_failed_with_its_reason(database_url, servers, tmp_path):
    """Killed after its results were written but before they committed, with one attempt allowed: after the
    restart the run is `failed` with why, no result row of it exists, and exporting it is refused (409)."""
    token = migrate_and_token(database_url)
    server = servers(database_url, env=fault_env(tmp_path, "consolidate.before_commit"))
    admin = httpx.Client(base_url=server.url, headers={"Authorization": f"Bearer {token}"}, timeout=30)
    pid = create_depth_project(admin, n_tasks=20, redundancy=1)
    answer_all(admin, pid, lambda i: {"closer": i % 2})
    run = admin.post(f"/api/v1/projects/{pid}/consolidations", json={"method": "mv"}).json()
    wait_for(lambda: (tmp_path / "faults" / "consolidate.before_commit").exists(), what="the fault point")
    server.kill9()
    admin.close()

    server = servers(database_url, env=fault_env(tmp_path, None, CROWDSET_JOB_MAX_ATTEMPTS="1"))
    admin = httpx.Client(base_url=server.url, headers={"Authorization": f"Bearer {token}"}, timeout=30)
    got = wait_for(lambda: finished(admin, f"/api/v1/projects/{pid}/consolidations/{run['id']}"),
                   what="the consolidation after restart")
    assert got["status"] == "failed" and "died or lost its lease" in got["error"], got
    assert got["results"] == {}
    engine = sa.create_engine(database_url)
    with engine.connect() as conn:
        assert conn.execute(sa.text("SELECT count(*) FROM consolidation_results WHERE consolidation_id = :c"),
                            {"c": run["id"]}).scalar() == 0
    engine.dispose()
    r = admin.post(f"/api/v1/projects/{pid}/exports", json={"consolidation_id": run["id"]})
    assert r.status_code == 409 and "failed" in r.json()["detail"]
    # A new run on the restarted server finishes.
    again = admin.post(f"/api/v1/projects/{pid}/consolidations", json={"method": "mv"}).json()
    assert wait_for(lambda: finished(admin, f"/api/v1/projects/{pid}/consolidations/{again['id']}"),
                    what="a new run")["status"] == "done"
    admin.close()


def test_kill9_during_a_stage_transition_then_restart_advances_once(database_url, servers, tmp_path):
    from simulator.scenes import write_scenes

    write_scenes(tmp_path / "sources" / "scenes", 2, seed=5)
    token = migrate_and_token(database_url)
    server = servers(database_url, env=fault_env(tmp_path, "advance.before_commit"))
    admin = httpx.Client(base_url=server.url, headers={"Authorization": f"Bearer {token}"}, timeout=30)
    r = admin.post("/api/v1/builds", json={"recipe": "coco-a", "source": "scenes/annotations/instances.json",
                                           "images": "scenes/images", "params": {"votes": 1}})
    assert r.status_code == 201, r.text
    build = r.json()
    stage1 = build["stages"][0]["project_id"]
    # A crowd of simulated workers: the stage takes any worker id (the server's default is `invite`).
    r = admin.patch(f"/api/v1/projects/{stage1}", json={"identity": "open"})
    assert r.status_code == 200, r.text
    # Exactly as many answers as tasks (1 vote each): no request after the last one, which would wait for
    # the SQLite write lock that the transition, stopped before its commit, holds.
    total = build["stages"][0]["progress"]["tasks_total"]
    assert answer_all(admin, stage1, lambda i: {"interactions": [], "occluded": False}, limit=total) == total
    # The last answer was acknowledged at once: the transition runs after its commit, as a job.
    wait_for(lambda: (tmp_path / "faults" / "advance.before_commit").exists(), what="the transition's fault point")
    server.kill9()
    admin.close()

    server = servers(database_url, env=fault_env(tmp_path, None))
    admin = httpx.Client(base_url=server.url, headers={"Authorization": f"Bearer {token}"}, timeout=30)

    def advanced():
        jobs = admin.get("/api/v1/jobs", params={"kind": "advance"}).json()
        return jobs if jobs and all(j["status"] == "done" for j in jobs) else None

    jobs = wait_for(advanced, what="the transition after restart")
    assert [j["attempts"] for j in jobs] == [2]
    got = admin.get(f"/api/v1/builds/{build['id']}").json()
    assert got["stage_index"] == 1 and len(got["stages"]) == 2
    engine = sa.create_engine(database_url)
    with engine.connect() as conn:  # once: one consolidation of stage 1, one stage-2 project
        assert conn.execute(sa.text("SELECT count(*) FROM consolidations WHERE project_id = :p"),
                            {"p": stage1}).scalar() == 1
        assert conn.execute(sa.text("SELECT count(*) FROM projects WHERE build_id = :b"),
                            {"b": build["id"]}).scalar() == 2
    engine.dispose()
    admin.close()


def test_kill9_during_a_gold_check_then_restart_blocks_the_worker_once(database_url, servers, tmp_path):
    """The gold job is killed after it decided to block the worker, before its commit: the answer stood, the
    worker is not blocked yet; after the restart the job runs again (attempt 2) and blocks them, once."""
    from reliability.harness import depth_payload

    token = migrate_and_token(database_url)
    server = servers(database_url, env=fault_env(tmp_path, "gold.before_commit"))
    admin = httpx.Client(base_url=server.url, headers={"Authorization": f"Bearer {token}"}, timeout=30)
    r = admin.post("/api/v1/projects", json={
        "name": "gold", "kind": "pairwise_depth", "redundancy": 1, "identity": "open",
        "config": {"gold_rate": 1.0, "gold_min_accuracy": 0.6, "gold_min_answers": 1}})
    pid = r.json()["id"]
    r = admin.post(f"/api/v1/projects/{pid}/tasks", json={"tasks": [
        {"external_id": f"g{i}", "payload": depth_payload(i), "gold": {"closer": 1}} for i in range(3)]})
    assert r.status_code == 201, r.text
    lease = admin.post(f"/api/v1/projects/{pid}/assignments", json={"worker_id": "liar"}).json()
    answered = admin.post(f"/api/v1/assignments/{lease['assignment_id']}/answer",
                          json={"submit_token": lease["submit_token"], "answer": {"closer": 0}},
                          headers={"Authorization": f"Bearer {lease['worker_token']}"})
    assert answered.status_code == 200, answered.text  # the answer does not wait for the gold check
    wait_for(lambda: (tmp_path / "faults" / "gold.before_commit").exists(), what="the gold job's fault point")
    server.kill9()
    admin.close()
    engine = sa.create_engine(database_url)
    blocked_sql = sa.text("SELECT blocked, blocked_reason FROM workers WHERE external_id = 'liar'")
    try:
        with engine.connect() as conn:
            assert conn.execute(blocked_sql).one() == (False, None)

        server = servers(database_url, env=fault_env(tmp_path, None))
        admin = httpx.Client(base_url=server.url, headers={"Authorization": f"Bearer {token}"}, timeout=30)

        def checked():
            jobs = admin.get("/api/v1/jobs", params={"kind": "gold"}).json()
            return jobs if jobs and all(j["status"] == "done" for j in jobs) else None

        jobs = wait_for(checked, what="the gold check after restart")
        assert [j["attempts"] for j in jobs] == [2]
        with engine.connect() as conn:
            blocked, reason = conn.execute(blocked_sql).one()
        assert blocked and reason.startswith("gold accuracy 0/1")
        refused = admin.post(f"/api/v1/projects/{pid}/assignments", json={},
                             headers={"Authorization": f"Bearer {lease['worker_token']}"})
        assert refused.status_code == 403
        admin.close()
    finally:
        engine.dispose()
