"""Helpers of the build tests: a scripted crowd over HTTP and export polling."""
from __future__ import annotations

import time
from pathlib import Path


def answer_all(svc, project_id: int, answer_of, workers: int, prefix: str = "w") -> int:
    """Every worker answers until nothing is left; `answer_of(worker_index, task)` scripts the answer."""
    done = 0
    for w in range(workers):
        while True:
            r = svc.anon.post(f"/api/v1/projects/{project_id}/assignments", json={"worker_id": f"{prefix}{w}"})
            if r.status_code == 204:
                break
            assert r.status_code == 201, r.text
            lease = r.json()
            a = svc.anon.post(f"/api/v1/assignments/{lease['assignment_id']}/answer",
                              json={"submit_token": lease["submit_token"], "answer": answer_of(w, lease["task"]),
                                    "client_submission_id": f"{prefix}{w}-{lease['task']['id']}", "active_ms": 2000})
            assert a.status_code == 200, a.text
            done += 1
    return done


def sources_root(svc) -> Path:
    root = Path(svc.settings.sources_root)
    root.mkdir(parents=True, exist_ok=True)
    return root


def export_and_wait(svc, project_id: int, fmt: str | None = None) -> dict:
    r = svc.admin.post(f"/api/v1/projects/{project_id}/exports", json={"format": fmt} if fmt else {})
    assert r.status_code == 201, r.text
    for _ in range(2000):
        export = svc.admin.get(f"/api/v1/exports/{r.json()['id']}").json()
        if export["status"] in ("done", "failed"):
            break
        time.sleep(0.05)
    assert export["status"] == "done", export.get("error")
    return export
