"""The risk_first lease order with machine votes, under a real crowd: the same invariants as the old order."""
from __future__ import annotations

import json
from collections import Counter

import httpx
import pytest
from reliability.harness import check_store, depth_payload, join_all, migrate_and_token, run_crowd

N_TASKS = 30
N_WORKERS = 24


@pytest.mark.slow
def test_risk_first_with_machine_votes_never_leases_twice_and_keeps_counts_exact(database_url, servers):
    """An adaptive project (1..3 votes a task) ordered risk-first, a predictor's votes on every other task;
    24 threads lease and answer until nothing is left (PostgreSQL: two server processes)."""
    token = migrate_and_token(database_url)
    urls = [servers(database_url).url]
    if database_url.startswith("postgresql"):
        urls.append(servers(database_url).url)
    with httpx.Client(base_url=urls[0], headers={"Authorization": f"Bearer {token}"}, timeout=30) as admin:
        r = admin.post("/api/v1/projects", json={
            "name": "risk", "kind": "pairwise_depth", "identity": "open",
            "adaptive": {"min_votes": 1, "max_votes": 3, "min_risk": 0.02},
            "config": {"lease_order": "risk_first", "lease_floor": 1}})
        assert r.status_code == 201, r.text
        pid = r.json()["id"]
        r = admin.post(f"/api/v1/projects/{pid}/tasks",
                       json={"tasks": [{"external_id": f"t{i}", "payload": depth_payload(i)} for i in range(N_TASKS)]})
        assert r.status_code == 201, r.text
        data = "\n".join(json.dumps({"task": f"t{i}", "answer": {"closer": i % 2}, "score": 0.5 + (i % 5) / 10})
                         for i in range(0, N_TASKS, 2))
        r = admin.post(f"/api/v1/projects/{pid}/predictions", json={"predictor": "depth", "data": data})
        assert r.status_code == 201, r.text
        log, threads = run_crowd(urls, pid, N_WORKERS)
        join_all(threads, timeout=240)
        assert not log.server_errors, f"5xx reached clients: {log.server_errors[:5]}"
        assert not log.locked_errors and log.transport_errors == 0
        counts = check_store(database_url, pid, log.acked)  # no task twice to a worker, counts exact
        assert counts["tasks"] == N_TASKS and counts["complete"] == N_TASKS
        per_task = Counter(a["task_id"] for a in log.acked.values())
        assert len(per_task) == N_TASKS and set(per_task.values()) <= {1, 2, 3}
        progress = admin.get(f"/api/v1/projects/{pid}/progress").json()
        assert progress["answers_submitted"] == len(log.acked) and progress["leases_active"] == 0
        machine = [json.loads(line) for line in admin.get(f"/api/v1/projects/{pid}/predictions").text.splitlines()]
        assert len(machine) == N_TASKS // 2  # machine votes took no slot and stayed apart
