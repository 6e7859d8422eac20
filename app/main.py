"""The FastAPI application: wiring only (routers, middleware, error mapping, state)."""
from __future__ import annotations

from contextlib import asynccontextmanager
from typing import Callable

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.staticfiles import StaticFiles
from sqlalchemy import Engine
from sqlalchemy.exc import DataError

from app.clock import Clock
from app.db import make_engine, make_sessionmaker
from app.middleware import BodyLimitMiddleware, SecurityHeadersMiddleware
from app.migrate import check_schema_at_head
from app.ratelimit import RateLimiter
from app.services.errors import ServiceError
from app.settings import Settings
from app.templating import STATIC_DIR

API_DESCRIPTION = """Crowdsourcing annotation service and dataset builder.

Admin routes need `Authorization: Bearer <token>` (create one with `crowdset token create`).
Worker routes need the `submit_token` that leasing returns."""


def create_app(settings: Settings | None = None, *, clock: Callable | None = None,
               engine: Engine | None = None) -> FastAPI:
    settings = settings or Settings()
    engine = engine or make_engine(settings.database_url)
    if settings.check_schema:
        # Refuse early and clearly: serving an old schema would fail later with obscure 500s.
        check_schema_at_head(engine)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        yield
        engine.dispose()

    app = FastAPI(title="crowdset", version="1", description=API_DESCRIPTION, lifespan=lifespan)
    app.state.settings = settings
    app.state.engine = engine
    app.state.sessionmaker = make_sessionmaker(engine)
    app.state.clock = clock or Clock()
    app.state.rate_limiter = RateLimiter(settings.rate_limit_per_minute)
    # Threads for the worker routes' database work. More threads than the database can use at once only
    # queue on its locks and the GIL; the waiting requests stay cheap coroutines instead.
    from anyio import CapacityLimiter

    app.state.db_limiter = CapacityLimiter(settings.db_threads)
    from app.console_auth import read_console_token

    # The console's session cookie also authorises the JSON API (writes need its CSRF header).
    app.state.console_token_reader = read_console_token

    @app.exception_handler(ServiceError)
    async def service_error(_: Request, exc: ServiceError) -> JSONResponse:
        return JSONResponse({"detail": exc.detail}, status_code=exc.status_code)

    @app.exception_handler(OverflowError)
    @app.exception_handler(DataError)
    async def out_of_range(_: Request, exc: Exception) -> JSONResponse:
        # A number (an id in the path, a cursor) beyond what the column stores: 64 bits on SQLite,
        # 32 on PostgreSQL. Nothing can match it, and it is the client's value, not our bug.
        return JSONResponse({"detail": "a value in the request is out of the range the database stores"},
                            status_code=422)

    @app.exception_handler(RequestValidationError)
    async def validation_error(_: Request, exc: RequestValidationError) -> JSONResponse:
        errors = [{"loc": list(e.get("loc", ())), "msg": e.get("msg", ""), "type": e.get("type", "")}
                  for e in exc.errors()]
        return JSONResponse({"detail": errors}, status_code=422)

    from app.routers import annotate, assignments, builds, console, consolidations, health, media, projects

    for module in (health, projects, assignments, consolidations, builds, media, annotate, console):
        app.include_router(module.router)
    app.mount("/static", StaticFiles(directory=str(STATIC_DIR)), name="static")

    app.add_middleware(BodyLimitMiddleware, max_bytes=settings.max_body_bytes, max_depth=settings.max_json_depth)
    app.add_middleware(SecurityHeadersMiddleware)
    return app
