"""A build's stage transition consolidates on a read-only snapshot, then writes in one short transaction:
while its fit computes, the rest of the service writes (on SQLite the write lock is free)."""
from __future__ import annotations

import threading

from builds_support import answer_all, sources_root
from support import depth_payload, settle_jobs

from app.models import Build
from app.services import consolidate


def test_an_answer_to_another_project_goes_through_while_a_transition_computes(service, tmp_path, monkeypatch):
    from simulator.people import write_pose_set

    service.settings.sources_root = tmp_path / "sources"
    write_pose_set(sources_root(service) / "poses", 3, seed=5)
    build = service.admin.post("/api/v1/builds", json={"recipe": "lsp-orientation",
                                                       "source": "poses/keypoints.json"}).json()
    stage = build["stages"][0]["project_id"]
    other = service.admin.post("/api/v1/projects", json={"name": "other", "kind": "pairwise_depth",
                                                         "redundancy": 1}).json()["id"]
    service.admin.post(f"/api/v1/projects/{other}/tasks", json={"tasks": [{"payload": depth_payload(0)}]})

    computing, release = threading.Event(), threading.Event()
    waited: list[bool] = []
    real_fit = consolidate.fit_results

    def fit_held_open(*args, **kwargs):
        """The transition's fit, held open until the test has written elsewhere (or 20 s went by)."""
        computing.set()
        waited.append(release.wait(20))
        return real_fit(*args, **kwargs)

    monkeypatch.setattr(consolidate, "fit_results", fit_held_open)
    answer_all(service, stage, lambda w, task: {"angle_deg": 10.0 * w}, workers=3)  # the last queues it
    assert computing.wait(20), "the stage transition never started its fit"

    lease = service.anon.post(f"/api/v1/projects/{other}/assignments", json={"worker_id": "elsewhere"})
    assert lease.status_code == 201, lease.text
    answered = service.anon.post(f"/api/v1/assignments/{lease.json()['assignment_id']}/answer",
                                 json={"submit_token": lease.json()["submit_token"], "answer": {"closer": 1}})
    assert answered.status_code == 200, answered.text
    with service.app.state.sessionmaker() as session:  # the transition has not written yet
        assert session.get(Build, build["id"]).status == "running"
        session.commit()
    release.set()
    settle_jobs(service.app)
    assert waited == [True]  # the answer did not wait for the fit: the fit waited for the answer
    with service.app.state.sessionmaker() as session:
        assert session.get(Build, build["id"]).status == "consolidated"
