"""OpenTelemetry tracing, on with `telemetry=true` (docs/operations.md).

Imported only then: the SDK, the OTLP exporter and the SQLAlchemy instrumentation cost ~130 ms of CPU in
imports that the default path never pays. A span per request comes from FastAPI's own OpenTelemetry
support (named `METHOD /route/{template}`; the worker fast path names its spans the same way,
app/middleware.py); a span per job run (`job consolidate`, app/jobs); a span per SQL statement from
opentelemetry-instrumentation-sqlalchemy, on the app's engine. Spans go to the OTLP/HTTP endpoint of the
standard variables (`OTEL_EXPORTER_OTLP_ENDPOINT`, `OTEL_EXPORTER_OTLP_TRACES_ENDPOINT`,
`OTEL_EXPORTER_OTLP_HEADERS`, ...); `OTEL_TRACES_EXPORTER=console` prints them instead, `none` drops
them; `OTEL_SERVICE_NAME` names the service (default `crowdset`).
"""
from __future__ import annotations

import os
import threading
from typing import Any

from sqlalchemy import Engine

_lock = threading.Lock()
_process_provider: Any = None


def process_tracer_provider():
    """This process's provider, made once (`crowdset serve` creates the app twice in one process) and
    installed as the global one, so that spans of other libraries join the same traces."""
    global _process_provider
    with _lock:
        if _process_provider is None:
            from opentelemetry import trace
            from opentelemetry.sdk.resources import Resource
            from opentelemetry.sdk.trace import TracerProvider
            from opentelemetry.sdk.trace.export import BatchSpanProcessor, ConsoleSpanExporter

            from app.services.provenance import crowdset_version

            resource = Resource.create({"service.name": os.environ.get("OTEL_SERVICE_NAME") or "crowdset",
                                        "service.version": crowdset_version()})
            provider = TracerProvider(resource=resource)
            exporter = (os.environ.get("OTEL_TRACES_EXPORTER") or "otlp").strip().lower()
            if exporter == "otlp":
                from opentelemetry.exporter.otlp.proto.http.trace_exporter import OTLPSpanExporter

                provider.add_span_processor(BatchSpanProcessor(OTLPSpanExporter()))
            elif exporter == "console":
                provider.add_span_processor(BatchSpanProcessor(ConsoleSpanExporter()))
            elif exporter != "none":
                raise ValueError(f"OTEL_TRACES_EXPORTER={exporter!r}: crowdset sends otlp, console or none")
            trace.set_tracer_provider(provider)
            _process_provider = provider
        return _process_provider


_traced_engine: Any = None


def trace_engine(engine: Engine, provider) -> None:
    """A span per SQL statement of `engine`. One engine a process is traced, the latest (a second app of
    the same process, as a test makes, takes the tracing over)."""
    global _traced_engine
    from opentelemetry.instrumentation.sqlalchemy import SQLAlchemyInstrumentor

    instrumentor = SQLAlchemyInstrumentor()
    with _lock:
        if _traced_engine is engine and instrumentor.is_instrumented_by_opentelemetry:
            return
        if instrumentor.is_instrumented_by_opentelemetry:
            instrumentor.uninstrument()
        instrumentor.instrument(engine=engine, tracer_provider=provider)
        _traced_engine = engine


def job_tracer(engine: Engine, tracer_provider=None):
    """The tracer of a job runner's spans (`job <kind>`), its engine's statements traced below them: what
    `crowdset worker` reports (in a serving process the app has done both already)."""
    provider = tracer_provider if tracer_provider is not None else process_tracer_provider()
    trace_engine(engine, provider)
    return provider.get_tracer("crowdset.jobs")


def enable(engine: Engine, tracer_provider=None) -> dict:
    """Trace the app being created: its engine's statements now, its requests through the FastAPI
    `telemetry` config returned."""
    provider = tracer_provider if tracer_provider is not None else process_tracer_provider()
    trace_engine(engine, provider)
    # Tracing only: /metrics (Prometheus) already counts requests, and our logs carry the request id.
    return {"tracer_provider": provider, "tracing": True, "metrics": False, "logs": False, "auto_configure": False}
