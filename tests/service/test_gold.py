"""Gold tasks: mixed into a worker's stream, accuracy per worker, automatic block, k-of-n against gold."""
from __future__ import annotations

from support import depth_payload, settle_jobs


def interactions_payload(i: int) -> dict:
    return {"image": {"url": f"/media/im{i}.jpg", "width": 100, "height": 100},
            "subject": {"ann_id": 1000 + i, "bbox": [0, 0, 50, 50]},
            "candidates": [{"ann_id": 1, "category": "ball", "bbox": [60, 60, 10, 10]},
                           {"ann_id": 2, "category": "dog", "bbox": [10, 60, 20, 20]}]}


def test_worker_below_gold_threshold_is_blocked_and_excluded(service):
    pid = service.admin.post("/api/v1/projects", json={
        "name": "g", "kind": "pairwise_depth", "redundancy": 2,
        "config": {"gold_rate": 1.0, "gold_min_accuracy": 0.7, "gold_min_answers": 3}}).json()["id"]
    tasks = [{"payload": depth_payload(i), "gold": {"closer": 1}} for i in range(4)]
    tasks += [{"payload": depth_payload(10 + i)} for i in range(4)]
    service.admin.post(f"/api/v1/projects/{pid}/tasks", json={"tasks": tasks})
    seen_gold = []
    for _ in range(3):
        lease = service.anon.post(f"/api/v1/projects/{pid}/assignments", json={"worker_id": "liar"}).json()
        task = next(t for t in service.admin.get(f"/api/v1/projects/{pid}/tasks").json()["tasks"]
                    if t["id"] == lease["task"]["id"])
        seen_gold.append(task["is_gold"])
        r = service.anon.post(f"/api/v1/assignments/{lease['assignment_id']}/answer",
                              json={"submit_token": lease["submit_token"], "answer": {"closer": 0}})
        assert r.status_code == 200
    assert all(seen_gold)  # gold_rate 1: gold tasks come first
    settle_jobs(service.app)  # the gold check is a job after the answer
    assert service.anon.post(f"/api/v1/projects/{pid}/assignments", json={"worker_id": "liar"}).status_code == 403
    stats = {w["worker_id"]: w for w in service.admin.get(f"/api/v1/projects/{pid}/workers").json()}
    assert stats["liar"]["blocked"] and stats["liar"]["gold_accuracy"] == 0.0
    # An honest worker's vote decides the consolidation; the blocked worker's stay stored but do not count.
    lease = service.anon.post(f"/api/v1/projects/{pid}/assignments", json={"worker_id": "honest"}).json()
    service.anon.post(f"/api/v1/assignments/{lease['assignment_id']}/answer",
                      json={"submit_token": lease["submit_token"], "answer": {"closer": 1}})
    run = service.admin.post(f"/api/v1/projects/{pid}/consolidations", json={"method": "mv"}).json()
    result = service.admin.get(f"/api/v1/projects/{pid}/consolidations/{run['id']}").json()
    assert result["status"] == "done"
    assert str(lease["task"]["id"]) in result["results"]
    assert all(rec["label"] == 1 for rec in result["results"].values())
    assert len(service.admin.get(f"/api/v1/projects/{pid}/answers").text.splitlines()) == 4


def test_kofn_precision_recall_against_gold(service):
    pid = service.admin.post("/api/v1/projects", json={"name": "i", "kind": "coco_a_interactions",
                                                       "redundancy": 5}).json()["id"]
    service.admin.post(f"/api/v1/projects/{pid}/tasks", json={"tasks": [
        {"payload": interactions_payload(i), "gold": {"occluded": False, "interactions": [1]}} for i in range(3)]})
    for w in range(5):
        for _ in range(3):
            lease = service.anon.post(f"/api/v1/projects/{pid}/assignments", json={"worker_id": f"w{w}"}).json()
            # Workers 0-2 click the ball, worker 3 the ball and the dog, worker 4 the dog only.
            clicked = [1] if w < 3 else [1, 2] if w == 3 else [2]
            service.anon.post(f"/api/v1/assignments/{lease['assignment_id']}/answer",
                              json={"submit_token": lease["submit_token"],
                                    "answer": {"occluded": False, "interactions": clicked}})
    rows = {r["k"]: r for r in service.admin.get(f"/api/v1/projects/{pid}/quality/kofn").json()}
    assert rows[1]["recall"] == 1.0 and rows[1]["precision"] == 0.5  # k=1 keeps the dog too
    assert rows[3]["precision"] == 1.0 and rows[3]["recall"] == 1.0
    assert rows[5]["recall"] == 0.0
