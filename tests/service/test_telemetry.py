"""OpenTelemetry tracing (`telemetry=true`): a span per request named by its route template, the worker
fast path's included, with the request's SQL statements as its children; nothing of it loaded when off."""
from __future__ import annotations

import re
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
        assert client.post(f"/api/v1/projects/{pid}/assignments", json={"worker_id": "w1"}).status_code == 201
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
