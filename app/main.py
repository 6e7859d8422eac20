"""The FastAPI application: wiring only (routers, middleware, error mapping, state)."""
from __future__ import annotations

import functools
import gc
import secrets
import sqlite3
from contextlib import asynccontextmanager
from typing import Callable

from fastapi import FastAPI, Request
from fastapi.exception_handlers import http_exception_handler
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from fastapi.staticfiles import StaticFiles
from sqlalchemy import Engine, text
from sqlalchemy.exc import DataError, OperationalError, SQLAlchemyError
from starlette.exceptions import HTTPException as StarletteHTTPException

from app import http_errors
from app.clock import Clock
from app.db import make_engine, make_sessionmaker
from app.middleware import BodyLimitMiddleware, SecurityHeadersMiddleware, WorkerFastPath
from app.migrate import check_schema_at_head
from app.observability import RequestContextMiddleware, configure_logging
from app.ratelimit import RateLimiter
from app.services import worker_hooks
from app.services.errors import ServiceError
from app.settings import Settings
from app.templating import STATIC_DIR
from app.worker_core.group_commit import WorkerDispatcher

API_DESCRIPTION = """Crowdsourcing annotation service and dataset builder.

Admin routes need `Authorization: Bearer <token>` (create one with `crowdset token create`).
Worker routes need a worker credential (`Authorization: Bearer csw_...` from first contact, or the task
page's session cookie) and the `submit_token` that leasing returns."""


def signing_key(settings: Settings, engine: Engine) -> str:
    """The key of invitation links and MTurk receipts: the configured one, else the one the migration
    stored (shared by every process on the database); a database without it (no schema check, an old
    schema) gets a key of this process only."""
    if settings.secret_key:
        return settings.secret_key
    try:
        with engine.connect() as conn:
            row = conn.execute(text("SELECT value FROM service_secrets WHERE name = 'signing_key'")).first()
    except SQLAlchemyError:
        row = None
    return row[0] if row else secrets.token_urlsafe(48)


def create_app(settings: Settings | None = None, *, clock: Callable | None = None,
               engine: Engine | None = None, tracer_provider=None) -> FastAPI:
    """`tracer_provider`: where spans go when `telemetry` is on (default: the process's OTLP exporter)."""
    settings = settings or Settings()
    engine = engine or make_engine(settings.database_url)
    if settings.check_schema:
        # Refuse early and clearly: serving an old schema would fail later with obscure 500s.
        check_schema_at_head(engine)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        if settings.freeze_gc:
            # The ~200,000 objects of the loaded app never become garbage; left to the collector, every
            # full collection walks them all (100-300 ms on a small VM, a stall of every request in
            # flight). Frozen, a full collection sees only what requests created.
            gc.collect()
            gc.freeze()
        app.state.dispatcher.start()
        if app.state.job_runner is not None:
            app.state.job_runner.start()
        yield
        if app.state.job_runner is not None:
            app.state.job_runner.close()
        app.state.dispatcher.close()
        engine.dispose()

    # FastAPI's native OpenTelemetry looks up the global providers on every request; off unless asked for.
    telemetry: dict = {"tracing": False, "metrics": False, "logs": False}
    if settings.telemetry:
        from app import telemetry as tracing

        telemetry = tracing.enable(engine, tracer_provider)
    if settings.configure_logging:
        configure_logging(settings.log_format)
    app = FastAPI(title="crowdset", version="1", description=API_DESCRIPTION, lifespan=lifespan,
                  telemetry=telemetry)  # type: ignore[arg-type]
    app.state.settings = settings
    app.state.engine = engine
    app.state.sessionmaker = make_sessionmaker(engine)
    # Projects created through this app's sessions (the API's, a build's stages) take this identity mode.
    app.state.sessionmaker.configure(info={"default_identity": settings.default_identity})
    app.state.clock = clock or Clock()
    app.state.rate_limiter = RateLimiter(settings.rate_limit_per_minute,
                                         address_per_minute=settings.address_rate_limit_per_minute,
                                         sessions_per_minute=settings.address_sessions_per_minute,
                                         storage=settings.rate_limit_storage)
    app.state.signing_key = signing_key(settings, engine)
    # The worker routes' database work: many leases and answers per transaction, with the services'
    # after-answer work registered (here and in the database process).
    setup = functools.partial(worker_hooks.install, inline=settings.after_answer_inline)
    setup()
    app.state.dispatcher = WorkerDispatcher(engine, max_batch=settings.dispatch_batch,
                                            threads=settings.dispatch_threads or None,
                                            process=settings.dispatch_process, child_setup=setup)
    app.state.job_runner = None
    if settings.job_worker:
        from app.jobs import JobRunner

        app.state.job_runner = JobRunner(app.state.sessionmaker, settings, clock=app.state.clock,
                                         tracer_provider=telemetry.get("tracer_provider"))
    from app.console_auth import read_console_token

    # The console's session cookie also authorises the JSON API (writes need its CSRF header).
    app.state.console_token_reader = read_console_token

    @app.exception_handler(OperationalError)
    @app.exception_handler(sqlite3.OperationalError)
    @app.exception_handler(TimeoutError)
    @app.exception_handler(OSError)
    async def unavailable(_: Request, exc: Exception) -> JSONResponse:
        rendered = http_errors.render_unavailable(exc)
        if rendered is None:
            raise exc
        status, detail, headers = rendered
        return JSONResponse({"detail": detail}, status_code=status, headers=headers)

    from app.routers.console import common as console_pages  # a browser's console errors are pages

    @app.exception_handler(ServiceError)
    @app.exception_handler(OverflowError)
    @app.exception_handler(DataError)
    @app.exception_handler(RequestValidationError)
    async def client_error(request: Request, exc: Exception) -> Response:
        status, detail, headers = http_errors.render(exc)
        if console_pages.wants_page(request):
            return console_pages.error_page(request, status, detail, headers)
        return JSONResponse({"detail": detail}, status_code=status, headers=headers or None)

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException) -> Response:
        if exc.status_code >= 400 and console_pages.wants_page(request):
            return console_pages.error_page(request, exc.status_code, exc.detail, exc.headers)
        return await http_exception_handler(request, exc)

    from app.routers import (
        annotate,
        assignments,
        backups,
        builds,
        console,
        consolidations,
        health,
        jobs,
        media,
        predictions,
        projects,
    )

    # The worker routes first: routes are matched in order, and they carry nearly all of the traffic.
    for module in (assignments, health, projects, predictions, consolidations, builds, jobs, backups, media,
                   annotate, console):
        app.include_router(module.router)
    app.include_router(console.front_door)  # `/` and `/console` lead to `/admin`
    app.mount("/static", StaticFiles(directory=str(STATIC_DIR)), name="static")

    # inside the body limit and the security headers
    app.add_middleware(WorkerFastPath, routes=assignments.FAST_ROUTES)
    app.add_middleware(BodyLimitMiddleware, max_bytes=settings.max_body_bytes, max_depth=settings.max_json_depth)
    app.add_middleware(SecurityHeadersMiddleware)
    app.add_middleware(RequestContextMiddleware)  # outermost: every response has its X-Request-ID
    return app
