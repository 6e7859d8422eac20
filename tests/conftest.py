"""Shared fixtures: databases (SQLite and a throw-away PostgreSQL), the app, a live server."""
from __future__ import annotations

import os
import shutil
import threading
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

import httpx
import hypothesis
import pytest
import sqlalchemy as sa

from app.clock import Clock
from app.migrate import upgrade_to_head
from app.services import worker_hooks
from app.settings import Settings

# What the app registers at startup, for the tests that answer through the core without an app.
worker_hooks.install()

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
SHARED_DATA = SHARED / "data"
TEST_OUTPUT = REPO / "test-output"

_PG_TEMPLATE_READY = False

# `make test-fast` runs the property tests with few examples: a quick loop while changing code, never a
# replacement for `make test` (which runs each test's own `max_examples`).
FAST_PROFILE = os.environ.get("HYPOTHESIS_PROFILE") == "fast"
FAST_EXAMPLES = 8
hypothesis.settings.register_profile("fast", max_examples=FAST_EXAMPLES, deadline=None)
if FAST_PROFILE:
    hypothesis.settings.load_profile("fast")


def pytest_collection_modifyitems(config, items):
    """Every test that drives Chromium is marked `browser` (so `-m "not browser"` leaves them all out);
    under the fast profile, the tests that set their own `max_examples` are capped too."""
    for item in items:
        if "browser" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.browser)
    if not FAST_PROFILE:
        return
    for item in items:
        test = getattr(item, "obj", None)
        own = getattr(test, "_hypothesis_internal_use_settings", None)
        if own is not None and own.max_examples > FAST_EXAMPLES:
            test._hypothesis_internal_use_settings = hypothesis.settings(own, max_examples=FAST_EXAMPLES)


def postgres_base_url() -> str:
    url = os.environ.get("CROWDSET_TEST_POSTGRES_URL")
    if not url:
        pytest.fail("CROWDSET_TEST_POSTGRES_URL is not set: run the suite with `make test`, which starts a "
                    "throw-away PostgreSQL (scripts/with-postgres.sh)")
    return url


def redis_test_url() -> str:
    url = os.environ.get("CROWDSET_TEST_REDIS_URL")
    if not url:
        pytest.fail("CROWDSET_TEST_REDIS_URL is not set: run the suite with `make test`, which starts a "
                    "throw-away Redis (scripts/with-redis.sh)")
    return url


@pytest.fixture(scope="session")
def redis_url() -> str:
    """The throw-away Redis server of scripts/with-redis.sh."""
    return redis_test_url()


def _pg_admin_engine(base: str) -> sa.Engine:
    return sa.create_engine(sa.engine.make_url(base).set(database="postgres"), isolation_level="AUTOCOMMIT",
                            poolclass=sa.pool.NullPool)


def new_postgres_database() -> str:
    """A fresh, migrated database cloned from a template migrated once per session."""
    global _PG_TEMPLATE_READY
    base = postgres_base_url()
    # One template per pytest-xdist worker (`make test-fast` runs two): a worker re-creates its own.
    template = f"crowdset_template_{os.environ.get('PYTEST_XDIST_WORKER', 'main')}"
    admin = _pg_admin_engine(base)
    with admin.connect() as conn:
        if not _PG_TEMPLATE_READY:
            conn.exec_driver_sql(f"DROP DATABASE IF EXISTS {template}")
            conn.exec_driver_sql(f"CREATE DATABASE {template}")
            upgrade_to_head(str(sa.engine.make_url(base).set(database=template).render_as_string(False)))
            _PG_TEMPLATE_READY = True
        name = f"t_{uuid.uuid4().hex[:12]}"
        conn.exec_driver_sql(f"CREATE DATABASE {name} TEMPLATE {template}")
    admin.dispose()
    return sa.engine.make_url(base).set(database=name).render_as_string(hide_password=False)


def drop_postgres_database(url: str) -> None:
    name = sa.engine.make_url(url).database
    admin = _pg_admin_engine(postgres_base_url())
    with admin.connect() as conn:
        conn.exec_driver_sql(f"DROP DATABASE IF EXISTS {name} WITH (FORCE)")
    admin.dispose()


@pytest.fixture(scope="session")
def sqlite_template(tmp_path_factory) -> Path:
    """A SQLite database migrated once per session: a test's migrated database is a copy of it (a
    migration costs ~0.2 s of CPU, a copy ~1 ms; the migrations themselves are tested from empty
    databases). Migrated in WAL mode with nothing left in a WAL file, so the one file is the database."""
    path = tmp_path_factory.mktemp("sqlite-template") / "crowdset.db"
    upgrade_to_head(f"sqlite:///{path}")
    assert not path.with_name(path.name + "-wal").exists()
    return path


def migrated_sqlite_url(template: Path, path: Path) -> str:
    shutil.copyfile(template, path)
    return f"sqlite:///{path}"


# The PostgreSQL run of a test that also runs on SQLite: `make test` runs it, `make test-fast` leaves it out
# (the tests of PostgreSQL's own paths, marked `postgres` alone, run in both).
ON_POSTGRES_TOO = pytest.param("postgres", marks=[pytest.mark.postgres, pytest.mark.postgres_twin])


@pytest.fixture(params=["sqlite", ON_POSTGRES_TOO])
def database_url(request, tmp_path, sqlite_template):
    """A migrated, empty database of each kind."""
    if request.param == "sqlite":
        yield migrated_sqlite_url(sqlite_template, tmp_path / "crowdset.db")
    else:
        url = new_postgres_database()
        yield url
        drop_postgres_database(url)


@pytest.fixture
def twin_postgres_engines():
    """Engines on two migrated, empty PostgreSQL databases: seeded alike, one runs a batch path and the
    other the one-at-a-time path it must equal."""
    from app.db import make_engine

    urls = [new_postgres_database(), new_postgres_database()]
    engines = [make_engine(url) for url in urls]
    yield engines
    for engine, url in zip(engines, urls):
        engine.dispose()
        drop_postgres_database(url)


@pytest.fixture(params=["sqlite", ON_POSTGRES_TOO])
def empty_database_url(request, tmp_path):
    """An empty database (no migration run) of each kind, for migration tests."""
    if request.param == "sqlite":
        yield f"sqlite:///{tmp_path / 'old.db'}"
        return
    base = postgres_base_url()
    name = f"m_{uuid.uuid4().hex[:12]}"
    admin = _pg_admin_engine(base)
    with admin.connect() as conn:
        conn.exec_driver_sql(f"CREATE DATABASE {name}")
    admin.dispose()
    url = sa.engine.make_url(base).set(database=name).render_as_string(hide_password=False)
    yield url
    drop_postgres_database(url)


@pytest.fixture
def sqlite_url(tmp_path, sqlite_template):
    return migrated_sqlite_url(sqlite_template, tmp_path / "crowdset.db")


def make_settings(database_url: str, tmp_path: Path, **overrides) -> Settings:
    media = tmp_path / "media"
    media.mkdir(exist_ok=True)
    exports = tmp_path / "exports"
    exports.mkdir(exist_ok=True)
    # Tests create `open` projects unless they say otherwise (the server's default is `invite`, tested in
    # tests/reliability/test_identity.py).
    overrides.setdefault("default_identity", "open")
    # Tests answer at machine speed: the per-kind too-fast rule and page dwell are off unless a test turns
    # them on (tests/reliability/test_pacing.py, tests/browser/test_keyboard_rules.py).
    overrides.setdefault("min_seconds_on_task", 0.0)
    return Settings(database_url=database_url, media_root=media, exports_root=exports, secure_cookies=False,
                    **overrides)


def create_admin_token(app) -> str:
    from app.tokens import create_token

    with app.state.sessionmaker() as session:
        return create_token(session, f"test-{uuid.uuid4().hex[:6]}", app.state.clock())


@dataclass
class Service:
    """The app under test with an admin client and a controllable clock."""

    app: object
    admin: httpx.Client
    anon: httpx.Client
    clock: Clock
    token: str
    settings: Settings
    url: str = "http://testserver"

    @property
    def media_root(self) -> Path:
        return Path(self.settings.media_root)


@pytest.fixture
def service(database_url, tmp_path):
    """The app on each database, driven in-process (no socket)."""
    yield from _service(database_url, tmp_path)


@pytest.fixture
def sqlite_service(sqlite_url, tmp_path):
    yield from _service(sqlite_url, tmp_path)


def _service(url, tmp_path, **overrides):
    from fastapi.testclient import TestClient
    from support import with_credentials

    from app.main import create_app

    clock = Clock()
    app = create_app(make_settings(url, tmp_path, **overrides), clock=clock)
    token = create_admin_token(app)
    client = with_credentials(TestClient)
    with client(app) as anon, client(app, headers={"Authorization": f"Bearer {token}"}) as admin:
        yield Service(app=app, admin=admin, anon=anon, clock=clock, token=token, settings=app.state.settings)
    app.state.engine.dispose()


from support import free_port, with_credentials  # noqa: E402  (shared with test modules)


@dataclass
class LiveServer(Service):
    server: object = None
    thread: threading.Thread | None = None


@pytest.fixture
def live_server(sqlite_url, tmp_path):
    """The real app served by uvicorn on a loopback port (for browsers and HTTP clients)."""
    import uvicorn

    from app.main import create_app

    clock = Clock()
    app = create_app(make_settings(sqlite_url, tmp_path), clock=clock)
    token = create_admin_token(app)
    port = free_port()
    config = uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning", access_log=False)
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 20
    while not server.started:
        if time.monotonic() > deadline or not thread.is_alive():
            raise RuntimeError("live server did not start")
        time.sleep(0.02)
    client = with_credentials(httpx.Client)
    admin = client(base_url=url, headers={"Authorization": f"Bearer {token}"}, timeout=30)
    anon = client(base_url=url, timeout=30)
    yield LiveServer(app=app, admin=admin, anon=anon, clock=clock, token=token, settings=app.state.settings,
                     url=url, server=server, thread=thread)
    admin.close()
    anon.close()
    server.should_exit = True
    thread.join(timeout=10)
    app.state.engine.dispose()


CHROMIUM = "/usr/bin/chromium"


@pytest.fixture(scope="session")
def browser():
    """Debian's Chromium under Playwright, one for the whole session (never a downloaded browser)."""
    from playwright.sync_api import sync_playwright

    if not Path(CHROMIUM).exists():
        pytest.fail(f"{CHROMIUM} is missing: apt-get install -y chromium chromium-driver (make test does this)")
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM,
                                    args=["--no-sandbox", "--disable-background-networking"])
        yield browser
        browser.close()


@dataclass(frozen=True)
class PageEvent:
    """Something a page reported: an uncaught error, a console error, an HTTP error or a failed request."""

    kind: str  # "pageerror", "console", "response" or "requestfailed"
    text: str
    url: str = ""
    status: int = 0
    method: str = ""


@pytest.fixture
def page_event_fails():
    """Which page events fail a test. The default: uncaught errors and CSP violations (browser tests make
    requests fail on purpose); a folder's conftest or a module overrides it with its own rule."""
    return lambda event: event.kind == "pageerror" or (event.kind == "console" and "CSP" in event.text)


def _new_page(browser, fails, **context_options):
    context = browser.new_context(**context_options)
    page = context.new_page()
    errors: list[str] = []
    network: list[str] = []  # every HTTP error and failed request, for diagnosis

    def record(event: PageEvent) -> None:
        if event.kind in ("response", "requestfailed"):
            network.append(f"{event.kind}: {event.status or ''} {event.url} {event.text}".strip())
        if fails(event):
            errors.append(f"{event.kind}: {event.text} {event.url}".strip())

    page.on("pageerror", lambda exc: record(PageEvent("pageerror", str(exc))))
    page.on("console", lambda msg: record(PageEvent("console", msg.text)) if msg.type == "error" else None)
    page.on("response", lambda r: record(PageEvent("response", f"HTTP {r.status}", url=r.url, status=r.status,
                                                   method=r.request.method)) if r.status >= 400 else None)
    page.on("requestfailed", lambda r: record(PageEvent("requestfailed", r.failure or "", url=r.url,
                                                        method=r.method)))
    page.js_errors = errors
    page.network_log = network
    return context, page, errors


@pytest.fixture
def page(browser, page_event_fails):
    """A fresh 1280×800 Chromium page; the test fails if the page reported an event `page_event_fails` counts."""
    context, page, errors = _new_page(browser, page_event_fails, viewport={"width": 1280, "height": 800})
    yield page
    context.close()
    assert not errors, f"errors in the page: {errors}"


@pytest.fixture
def phone_page(browser, page_event_fails):
    """A 390×844 touch page, as a phone shows it."""
    context, page, errors = _new_page(browser, page_event_fails, viewport={"width": 390, "height": 844},
                                      is_mobile=True, has_touch=True, device_scale_factor=2)
    yield page
    context.close()
    assert not errors, f"errors in the page: {errors}"
