"""A consolidation can leave out the workers the sybil and collusion signals flag (issue 26, item 6), or
workers an admin names: a planted sybil group that outvotes the honest crowd stops deciding the labels,
and the run and every export of it say who was left out and why. Through the HTTP API, on SQLite and
PostgreSQL."""
from __future__ import annotations

import json
import time
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from support import make_project

from app.models import Export

SYBIL_ADDRESS = "203.0.113.70"
N_TASKS = 6


def _client(svc, ip: str) -> TestClient:
    return TestClient(svc.app, client=(ip, 40000), raise_server_exceptions=False)


def _planted_sybils(svc) -> tuple[int, dict[str, int]]:
    """A 6 tasks × 5 project: three sock puppets on one address answer 1 to everything at once, two
    honest workers on their own addresses answer 0 with care. Majority vote: the puppets win."""
    pid = make_project(svc, n_tasks=N_TASKS, redundancy=5, identity="open")
    crowd = [("sock1", SYBIL_ADDRESS, 1, 400), ("sock2", SYBIL_ADDRESS, 1, 400), ("sock3", SYBIL_ADDRESS, 1, 400),
             ("honest1", "198.51.100.11", 0, 6000), ("honest2", "198.51.100.12", 0, 7000)]
    for name, ip, closer, active_ms in crowd:
        with _client(svc, ip) as c:
            token = c.post(f"/api/v1/projects/{pid}/sessions", json={"worker_id": name},
                           headers={"user-agent": "Firefox/140"}).json()["worker_token"]
            auth = {"Authorization": f"Bearer {token}"}
            for _ in range(N_TASKS):
                lease = c.post(f"/api/v1/projects/{pid}/assignments", json={}, headers=auth)
                assert lease.status_code == 201, lease.text
                body = lease.json()
                r = c.post(f"/api/v1/assignments/{body['assignment_id']}/answer", headers=auth,
                           json={"submit_token": body["submit_token"], "answer": {"closer": closer},
                                 "active_ms": active_ms})
                assert r.status_code == 200, r.text
    ids = {w["worker_id"]: w["id"] for w in svc.admin.get(f"/api/v1/projects/{pid}/workers").json()}
    return pid, ids


def _consolidate(svc, pid: int, method: str, **params) -> dict:
    r = svc.admin.post(f"/api/v1/projects/{pid}/consolidations", json={"method": method, "params": params})
    assert r.status_code == 201, r.text
    for _ in range(2000):
        run = svc.admin.get(f"/api/v1/projects/{pid}/consolidations/{r.json()['id']}").json()
        if run["status"] in ("done", "failed"):
            break
        time.sleep(0.02)
    assert run["status"] == "done", run.get("error")
    return run


def _labels(run: dict) -> set:
    return {record["label"] for record in run["results"].values()}


@pytest.mark.parametrize("method", ["mv", "ds", "wawa"])  # per-task ranges, spilled EM, one whole fit
def test_excluding_suspicious_workers_lets_the_honest_label_win(service, method):
    pid, ids = _planted_sybils(service)
    plain = _consolidate(service, pid, method)
    assert _labels(plain) == {1} and len(plain["results"]) == N_TASKS  # the puppets decide every task
    assert "excluded_workers" not in plain and "excluded" not in plain["params"]

    run = _consolidate(service, pid, method, exclude_suspicious=True)
    assert _labels(run) == {0} and len(run["results"]) == N_TASKS
    assert run["excluded_workers"] == 3
    record = run["params"]["excluded"]
    assert run["params"]["exclude_suspicious"] is True
    assert record["signals"] == ["shared_address", "fast_agreeing_pairs"]
    assert record["count"] == 3 and record["votes"] == 3 * N_TASKS
    assert [w["id"] for w in record["workers"]] == sorted(ids[f"sock{i}"] for i in (1, 2, 3))
    assert all(w["worker"].endswith(f"sock{i}") and w["why"] == ["fast_agreeing_pairs", "shared_address"]
               for i, w in zip((1, 2, 3), record["workers"]))
    if method != "mv":  # the models' skills are of the workers that voted
        assert all("sock" not in name for name in run["worker_skills"])


def test_named_workers_are_left_out_and_one_signal_can_be_chosen(service):
    pid, ids = _planted_sybils(service)
    named = _consolidate(service, pid, "mv", exclude_workers=[ids["sock1"], ids["sock2"]])
    assert _labels(named) == {0}  # 2 honest against the one puppet left
    assert named["excluded_workers"] == 2
    assert {w["why"][0] for w in named["params"]["excluded"]["workers"]} == {"named"}
    # A shared user agent alone is not among the defaults: every worker here sends the same one.
    agents = _consolidate(service, pid, "mv", exclude_suspicious=["shared_user_agent"])
    assert agents["excluded_workers"] == 5 and agents["results"] == {}
    # The record of an earlier run in the params is not an instruction: the options are resolved afresh.
    again = _consolidate(service, pid, "mv", **{**named["params"], "exclude_workers": [ids["honest1"]]})
    assert again["excluded_workers"] == 1 and _labels(again) == {1}


@pytest.mark.parametrize("params, says", [
    ({"exclude_suspicious": ["shared_cookie"]}, "unknown signal"),
    ({"exclude_suspicious": "yes"}, "must be true"),
    ({"exclude_workers": "3"}, "list of worker ids"),
    ({"exclude_workers": [999999]}, "no worker with id"),
])
def test_bad_exclusion_options_are_refused_with_what_is_wrong(service, params, says):
    pid = make_project(service, n_tasks=1, identity="open")
    r = service.admin.post(f"/api/v1/projects/{pid}/consolidations", json={"method": "mv", "params": params})
    assert r.status_code == 422 and says in r.text, r.text


def test_the_export_manifest_says_who_was_left_out_by_pseudonym(service):
    pid, _ = _planted_sybils(service)
    run = _consolidate(service, pid, "mv", exclude_suspicious=True)
    export = export_and_wait_for(service, pid, run["id"])
    manifest = export["manifest"]
    for params in (manifest["consolidation"]["params"], manifest["stages"][0]["consolidation"]["params"]):
        assert params["exclude_suspicious"] is True
        record = params["excluded"]
        assert record["count"] == 3 and record["votes"] == 18
        names = [w["worker"] for w in record["workers"]]
        assert all(name.startswith("w") and "sock" not in name for name in names) and len(set(names)) == 3
        assert all("id" not in w for w in record["workers"])  # no row ids in a release
    # The pseudonyms are those of the votes file: a reader can find the votes left out (all kept there).
    with service.app.state.sessionmaker() as session:
        directory = Path(session.get(Export, export["id"]).path)
    votes = [json.loads(line) for line in (directory / "votes.jsonl").read_text().splitlines()]
    assert len(votes) == 30
    by_worker = {name: sum(v["worker_id"] == name for v in votes) for name in names}
    assert by_worker == {name: N_TASKS for name in names}


def export_and_wait_for(svc, pid: int, consolidation_id: int) -> dict:
    r = svc.admin.post(f"/api/v1/projects/{pid}/exports", json={"consolidation_id": consolidation_id})
    assert r.status_code == 201, r.text
    for _ in range(2000):
        export = svc.admin.get(f"/api/v1/exports/{r.json()['id']}").json()
        if export["status"] in ("done", "failed"):
            break
        time.sleep(0.05)
    assert export["status"] == "done", export.get("error")
    return export


def test_crowdset_consolidate_excludes_from_the_command_line(sqlite_service, capsys):
    from app.cli import main

    svc = sqlite_service
    pid, _ = _planted_sybils(svc)
    url = svc.settings.database_url
    assert main(["consolidate", "--project", str(pid), "--method", "mv", "--exclude-suspicious",
                 "--database-url", url]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["excluded_workers"] == 3 and out["params"]["excluded"]["signals"] == ["shared_address",
                                                                                       "fast_agreeing_pairs"]
    run = svc.admin.get(f"/api/v1/projects/{pid}/consolidations/{out['id']}").json()
    assert _labels(run) == {0}
    assert main(["consolidate", "--project", str(pid), "--exclude-suspicious", "shared_cookie",
                 "--database-url", url]) == 2
    assert "unknown signal" in capsys.readouterr().err
