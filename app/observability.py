"""Request ids, structured logs and Prometheus metrics.

Every HTTP request gets an id: the caller's `X-Request-ID` when it is a sane token, else a new one. It is
returned in the response's `X-Request-ID`, is on every log record made while the request runs
(`request_id`), and is on the request's own log line. `log_format="json"` turns every record into one
JSON object a line (what log shippers take); the default stays readable text.

`/metrics` (admin token) serves the Prometheus text format: request latency by route template and
status (so leases and answers are the worker routes' counts), jobs by kind and outcome with their
durations, the job queue by status, and the database pool. Counters live in each process: with
`crowdset serve --workers N`, scrape each process or run one per container.
"""
from __future__ import annotations

import bisect
import contextvars
import itertools
import json
import logging
import os
import re
import time
from typing import Any

from prometheus_client import CollectorRegistry, Counter, Histogram, generate_latest
from prometheus_client.core import GaugeMetricFamily, HistogramMetricFamily
from starlette.types import ASGIApp, Message, Receive, Scope, Send

REQUEST_ID_HEADER = b"x-request-id"
_SANE_ID = re.compile(r"[A-Za-z0-9._:-]{1,64}")
request_id_var: contextvars.ContextVar[str | None] = contextvars.ContextVar("crowdset_request_id", default=None)
access_log = logging.getLogger("crowdset.access")

REGISTRY = CollectorRegistry(auto_describe=True)
JOB_SECONDS = Histogram("crowdset_job_seconds", "Background jobs run by this process, by kind and outcome",
                        ("kind", "outcome"), registry=REGISTRY,
                        buckets=(.01, .05, .1, .5, 1, 5, 10, 30, 60, 300, 900, 3600))
JOBS_TOTAL = Counter("crowdset_jobs", "Background jobs run by this process, by kind and outcome",
                     ("kind", "outcome"), registry=REGISTRY)


_PROCESS_PREFIX = os.urandom(4).hex()
_SEQUENCE = itertools.count(1)


def new_request_id() -> str:
    """Unique across processes (a random prefix per process) and cheap (a counter): 16 hex digits."""
    return f"{_PROCESS_PREFIX}{next(_SEQUENCE) & 0xFFFFFFFF:08x}"


class LatencyTable:
    """A Prometheus histogram kept as plain counts per label set, exported at scrape time.

    prometheus_client's `Histogram.labels(...).observe()` takes locks: 13 µs a call in a loop on this (loaded,
    2-core) machine, against 1 µs for this dict look-up and bisect. It is called on the event loop only, so
    it needs no lock."""

    def __init__(self, name: str, documentation: str, labels: tuple[str, ...], buckets: tuple[float, ...]):
        self.name, self.documentation, self.labels, self.bounds = name, documentation, labels, buckets
        self.series: dict[tuple[str, ...], list] = {}

    def observe(self, key: tuple[str, ...], seconds: float) -> None:
        series = self.series.get(key)
        if series is None:
            series = self.series[key] = [[0] * (len(self.bounds) + 1), 0.0]
        series[0][bisect.bisect_left(self.bounds, seconds)] += 1
        series[1] += seconds

    def collect(self):
        family = HistogramMetricFamily(self.name, self.documentation, labels=self.labels)
        for key, (counts, total) in list(self.series.items()):
            cumulative, buckets = 0, []
            for bound, n in zip((*map(str, self.bounds), "+Inf"), counts, strict=True):
                cumulative += n
                buckets.append((bound, cumulative))
            family.add_metric(list(key), buckets, total)
        yield family


REQUEST_SECONDS = LatencyTable("crowdset_http_request_seconds", "HTTP requests by route template, method and status",
                               ("route", "method", "status"),
                               (.001, .0025, .005, .01, .025, .05, .1, .25, .5, 1, 2.5, 5, 10))
REGISTRY.register(REQUEST_SECONDS)


def _route_of(scope: Scope) -> str:
    """The route template (`/api/v1/assignments/{assignment_id}/answer`), never the raw path: ids in
    label values would make a series per task."""
    route = scope.get("route")
    path = getattr(route, "path", None)
    if path:
        return path
    fast = scope.get("crowdset.route")
    return fast if fast else "unmatched"


class RequestContextMiddleware:
    """The outermost layer: the request id, its response header, the latency metric and the access line."""

    def __init__(self, app: ASGIApp):
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        request_id = None
        for name, value in scope["headers"]:
            if name == REQUEST_ID_HEADER:
                text = value.decode("latin-1")
                request_id = text if _SANE_ID.fullmatch(text) else None
                break
        if request_id is None:
            request_id = new_request_id()
        token = request_id_var.set(request_id)
        started = time.perf_counter()
        status = 500
        header = (REQUEST_ID_HEADER, request_id.encode())

        async def send_with_id(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
                message["headers"] = [*message.get("headers", ()), header]
            await send(message)

        try:
            await self.app(scope, receive, send_with_id)
        finally:
            elapsed = time.perf_counter() - started
            route = _route_of(scope)
            REQUEST_SECONDS.observe((route, scope["method"], str(status)), elapsed)
            if access_log.isEnabledFor(logging.INFO):
                access_log.info("%s %s %s %.1f ms", scope["method"], route, status, elapsed * 1000,
                                extra={"method": scope["method"], "route": route, "status": status,
                                       "duration_ms": round(elapsed * 1000, 3)})
            request_id_var.reset(token)


class RequestIdFilter(logging.Filter):
    """Puts the running request's id on every record (None outside a request)."""

    def filter(self, record: logging.LogRecord) -> bool:
        if not hasattr(record, "request_id"):
            record.request_id = request_id_var.get()
        return True


_STANDARD = frozenset(logging.LogRecord("", 0, "", 0, "", (), None).__dict__) | {"message", "asctime"}


class JsonFormatter(logging.Formatter):
    """One JSON object a line: time, level, logger, message, the request id and any `extra=` fields."""

    def format(self, record: logging.LogRecord) -> str:
        out: dict[str, Any] = {
            "time": self.formatTime(record, "%Y-%m-%dT%H:%M:%S") + f".{int(record.msecs):03d}Z",
            "level": record.levelname.lower(), "logger": record.name, "message": record.getMessage(),
            "request_id": getattr(record, "request_id", None),
        }
        out.update({k: v for k, v in record.__dict__.items() if k not in _STANDARD and k not in out})
        if record.exc_info:
            out["exception"] = self.formatException(record.exc_info)
        return json.dumps(out, default=str, ensure_ascii=False)


def configure_logging(log_format: str, level: str = "info") -> None:
    """The root logger's one handler (stderr), in `text` or `json`, with request ids on every record."""
    handler = logging.StreamHandler()
    handler.addFilter(RequestIdFilter())
    if log_format == "json":
        formatter: logging.Formatter = JsonFormatter()
        formatter.converter = time.gmtime
    else:
        formatter = logging.Formatter("%(asctime)s %(name)s %(levelname)s [%(request_id)s] %(message)s")
    handler.setFormatter(formatter)
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(level.upper())
    for name in ("uvicorn", "uvicorn.error", "uvicorn.access"):  # one format for everything
        logging.getLogger(name).handlers[:] = []
        logging.getLogger(name).propagate = True


def job_finished(kind: str, outcome: str, seconds: float) -> None:
    JOB_SECONDS.labels(kind, outcome).observe(seconds)
    JOBS_TOTAL.labels(kind, outcome).inc()


class DatabaseCollector:
    """Read at scrape time: the job queue by status and the connection pool of this process."""

    def __init__(self, engine, make_session):
        self.engine, self.make_session = engine, make_session

    def collect(self):
        from sqlalchemy import func, select

        from app.models import Job

        queue = GaugeMetricFamily("crowdset_jobs_queued", "Jobs in the queue by status", labels=("status",))
        try:
            with self.make_session() as session:
                for status, n in session.execute(select(Job.status, func.count(Job.id)).group_by(Job.status)):
                    queue.add_metric((str(status),), n)
        except Exception:  # noqa: BLE001 - a scrape must not fail because the database is briefly away
            pass
        yield queue
        pool = self.engine.pool
        checked_out = getattr(pool, "checkedout", None)
        if callable(checked_out):
            gauge = GaugeMetricFamily("crowdset_db_pool_checked_out", "Database connections in use")
            gauge.add_metric((), checked_out())
            yield gauge


def metrics_text(app_state) -> bytes:
    """The process's metrics and its database's, in the Prometheus text format."""
    from app.db import read_only_bind

    registry = CollectorRegistry()
    registry.register(_Forward(REGISTRY))
    registry.register(DatabaseCollector(app_state.engine, lambda: app_state.sessionmaker(
        bind=read_only_bind(app_state.engine))))
    return generate_latest(registry)


class _Forward:
    def __init__(self, registry: CollectorRegistry):
        self.registry = registry

    def collect(self):
        yield from self.registry.collect()
