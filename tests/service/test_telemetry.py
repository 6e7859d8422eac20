"""OpenTelemetry tracing (`telemetry=true`): a span per request named by its route template, the worker
fast path's included, with the request's SQL statements as its children, and one per job run; nothing of
it loaded when off."""
from __future__ import annotations

import json
import os
import re
import subprocess
import sys

from conftest import create_admin_token, make_settings
from fastapi.testclient import TestClient
from support import REPO, depth_payload

from app.main import create_app


def test_a_request_makes_a_span_named_by_its_route_template(sqlite_url, tmp_path):
    from opentelemetry.sdk.trace import TracerProvider
    from opentelemetry.sdk.trace.export import SimpleSpanProcessor
    from opentelemetry.sdk.trace.export.in_memory_span_exporter import InMemorySpanExporter
    from opentelemetry.trace import SpanKind

    exporter = InMemorySpanExporter()
    provider = TracerProvider()
    provider.add_span_processor(SimpleSpanProcessor(exporter))
    app = create_app(make_settings(sqlite_url, tmp_path, telemetry=True), tracer_provider=provider)
    token = create_admin_token(app)
    with TestClient(app, headers={"Authorization": f"Bearer {token}"}) as client:
        pid = client.post("/api/v1/projects", json={"name": "traced", "kind": "pairwise_depth"}).json()["id"]
        client.post(f"/api/v1/projects/{pid}/tasks", json={"tasks": [{"payload": depth_payload(0)}]})
        exporter.clear()
        caller = "4bf92f3577b34da6a3ce929d0e0e4736"
        assert client.get(f"/api/v1/projects/{pid}",
                          headers={"traceparent": f"00-{caller}-00f067aa0ba902b7-01"}).status_code == 200
        lease = client.post(f"/api/v1/projects/{pid}/assignments", json={"worker_id": "w1"})
        assert lease.status_code == 201
        got = lease.json()
        assert client.post(f"/api/v1/assignments/{got['assignment_id']}/answer",
                           headers={"Authorization": f"Bearer {got['worker_token']}"},
                           json={"submit_token": got["submit_token"], "answer": {"closer": 1}}).status_code == 200
        job_id = client.post(f"/api/v1/projects/{pid}/consolidations", json={}).json()["job_id"]
        assert client.get(f"/api/v1/jobs/{job_id}").json()["status"] == "done"  # run by this request's process
    app.state.engine.dispose()

    spans = exporter.get_finished_spans()
    requests = {s.name: s for s in spans if s.kind == SpanKind.SERVER}
    read = requests["GET /api/v1/projects/{project_id}"]
    assert read.attributes["http.route"] == "/api/v1/projects/{project_id}"
    assert read.attributes["url.path"] == f"/api/v1/projects/{pid}"  # the id only in the path, never the name
    assert read.attributes["http.response.status_code"] == 200
    assert f"{read.context.trace_id:032x}" == caller  # the caller's trace, continued
    lease = requests["POST /api/v1/projects/{id}/assignments"]  # the fast path, the route of /metrics
    assert lease.attributes["http.route"] == "/api/v1/projects/{id}/assignments"
    assert lease.attributes["http.response.status_code"] == 201
    # The read's SQL statements are spans of its trace, below it.
    statements = [s for s in spans if s.kind == SpanKind.CLIENT and s.context.trace_id == read.context.trace_id]
    assert statements and all(s.attributes.get("db.system.name", s.attributes.get("db.system")) == "sqlite"
                              for s in statements)
    assert all(s.parent is not None for s in statements)
    # The consolidation job's run is a span of its own, its statements below it.
    (job,) = [s for s in spans if s.name.startswith("job ")]
    assert job.attributes["crowdset.job.id"] == job_id and job.status.is_ok
    assert any(s.kind == SpanKind.CLIENT and s.parent is not None and s.parent.span_id == job.context.span_id
               for s in spans)


def test_off_by_default_and_nothing_of_it_imported(sqlite_url, tmp_path, monkeypatch):
    """The SDK, the exporter and the instrumentation load only through app/telemetry.py, which only a
    telemetry-on app imports."""
    monkeypatch.delitem(sys.modules, "app.telemetry", raising=False)
    app = create_app(make_settings(sqlite_url, tmp_path))
    app.state.engine.dispose()
    assert "app.telemetry" not in sys.modules
    loaders = [path.relative_to(REPO).as_posix() for package in ("app", "consolidation", "exports", "annotation_tasks")
               for path in (REPO / package).rglob("*.py")
               if re.search(r"^\s*(from|import) opentelemetry\.(sdk|exporter|instrumentation)", path.read_text(), re.M)]
    assert loaders == ["app/telemetry.py"]


def test_the_process_provider_follows_the_standard_variables():
    """What `crowdset serve` and `crowdset worker` install: OTEL_TRACES_EXPORTER=console prints spans,
    OTEL_SERVICE_NAME names the service, an exporter we do not send to is refused with the choices."""
    code = ("from app.telemetry import process_tracer_provider\n"
            "provider = process_tracer_provider()\n"
            "with provider.get_tracer('t').start_as_current_span('hello'):\n    pass\n"
            "provider.shutdown()\n")
    env = {**os.environ, "PYTHONPATH": str(REPO), "OTEL_TRACES_EXPORTER": "console", "OTEL_SERVICE_NAME": "lab-a"}
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    span = json.loads(out.stdout)
    assert span["name"] == "hello" and span["resource"]["attributes"]["service.name"] == "lab-a"
    assert span["resource"]["attributes"]["service.version"]
    env["OTEL_TRACES_EXPORTER"] = "zipkin"
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode != 0 and "otlp, console or none" in out.stderr
