"""Request ids on every response and log record, JSON logs, and Prometheus metrics by route template."""
from __future__ import annotations

import io
import json
import logging

from app.observability import JsonFormatter, RequestIdFilter, request_id_var


def test_every_response_carries_a_request_id_and_a_sane_given_one_is_kept(sqlite_service):
    svc = sqlite_service
    made = svc.admin.get("/api/v1/projects")
    assert len(made.headers["x-request-id"]) == 16
    kept = svc.admin.get("/api/v1/projects", headers={"X-Request-ID": "trace-42.a"})
    assert kept.headers["x-request-id"] == "trace-42.a"
    odd = svc.admin.get("/api/v1/projects", headers={"X-Request-ID": "x" * 65})  # not echoed: a new one
    assert odd.headers["x-request-id"] != "x" * 65 and len(odd.headers["x-request-id"]) == 16
    lease = svc.anon.post("/api/v1/projects/999/assignments", json={"worker_id": "w"})  # the fast path too
    assert len(lease.headers["x-request-id"]) == 16


def test_metrics_need_the_admin_token_and_count_by_route_template(sqlite_service):
    svc = sqlite_service
    pid = svc.admin.post("/api/v1/projects", json={"name": "p", "kind": "pairwise_depth", "redundancy": 1}).json()["id"]
    svc.admin.post(f"/api/v1/projects/{pid}/tasks", json={"tasks": [{"payload": {
        "image": {"url": "/media/x.jpg", "width": 10, "height": 10},
        "keypoints": [{"name": "a", "x": 1, "y": 1}, {"name": "b", "x": 5, "y": 5}]}}]})
    svc.anon.post(f"/api/v1/projects/{pid}/assignments", json={"worker_id": "w1"})
    assert svc.anon.get("/metrics").status_code == 401
    text = svc.admin.get("/metrics").text
    assert 'crowdset_http_request_seconds_count{method="POST",route="/api/v1/projects/{id}/assignments"' in text
    assert f"/api/v1/projects/{pid}/" not in text  # ids never become label values
    assert 'route="/api/v1/projects"' in text and "crowdset_jobs_queued" in text


def test_json_log_lines_carry_the_request_id_and_extra_fields():
    out = io.StringIO()
    handler = logging.StreamHandler(out)
    handler.addFilter(RequestIdFilter())
    handler.setFormatter(JsonFormatter())
    log = logging.getLogger("crowdset.test.json")
    log.addHandler(handler)
    log.setLevel(logging.INFO)
    token = request_id_var.set("abc123")
    try:
        log.info("job %s done", 7, extra={"job_id": 7})
    finally:
        request_id_var.reset(token)
        log.removeHandler(handler)
    line = json.loads(out.getvalue())
    assert line["message"] == "job 7 done" and line["request_id"] == "abc123" and line["job_id"] == 7
    assert line["level"] == "info" and line["logger"] == "crowdset.test.json" and line["time"].endswith("Z")
