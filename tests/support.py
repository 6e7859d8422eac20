"""Helpers shared by test modules (importable because tests/ is on the pytest pythonpath)."""
from __future__ import annotations

from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"


# A valid pairwise_depth payload for service tests.
def depth_payload(i: int = 0) -> dict:
    return {
        "image": {"url": f"/media/im{i:04d}.png", "width": 100, "height": 200},
        "keypoints": [[10.0, 20.0], [30.0, 40.0], [50.0, 60.0]],
        "keypoint_names": ["nose", "left_wrist", "right_wrist"],
        "pair": [1, 2],
    }


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# Worker-route helpers for a `pairwise_depth` project, over the service fixture's clients.
def make_project(svc, n_tasks=5, redundancy=3, **extra) -> int:
    r = svc.admin.post("/api/v1/projects", json={"name": "depth", "kind": "pairwise_depth",
                                                 "redundancy": redundancy, **extra})
    assert r.status_code == 201, r.text
    pid = r.json()["id"]
    r = svc.admin.post(f"/api/v1/projects/{pid}/tasks",
                       json={"tasks": [{"external_id": f"t{i}", "payload": depth_payload(i)} for i in range(n_tasks)]})
    assert r.status_code == 201, r.text
    return pid


def lease(svc, pid, worker):
    return svc.anon.post(f"/api/v1/projects/{pid}/assignments", json={"worker_id": worker})


def answer(svc, lease_body, closer=1, csid=None, token=None):
    body = {"submit_token": token or lease_body["submit_token"], "answer": {"closer": closer}}
    if csid:
        body["client_submission_id"] = csid
    return svc.anon.post(f"/api/v1/assignments/{lease_body['assignment_id']}/answer", json=body)


def insert_project_and_workers(conn, *, kind: str, redundancy: int, n_workers: int, created_at, name: str = "p") -> None:
    """Project 1 (active, fixed redundancy) and workers 1..n_workers ("local", "w0"...), inserted in bulk
    with Core: the start of a database seeded for a test without going through the service."""
    from sqlalchemy import insert

    from app.models import Project, Worker

    conn.execute(insert(Project).values(id=1, name=name, kind=kind, redundancy=redundancy, lease_seconds=900,
                                        adaptive=None, instructions="", config={}, status="active",
                                        created_at=created_at))
    conn.execute(insert(Worker), [dict(id=w + 1, source="local", external_id=f"w{w}", blocked=False, flagged=False,
                                       skill={}, created_at=created_at) for w in range(n_workers)])
