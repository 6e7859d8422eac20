"""Fixtures of the reliability tests: helpers exposed as fixtures (test modules cannot import conftest)."""
from __future__ import annotations

import pytest


@pytest.fixture
def servers(tmp_path):
    """Start `crowdset serve` processes on free ports; all are stopped at the end of the test."""
    from reliability.harness import ServerProcess

    started: list[ServerProcess] = []

    def start(database_url: str, env: dict | None = None, port: int | None = None) -> ServerProcess:
        import socket

        if port is None:
            with socket.socket() as s:
                s.bind(("127.0.0.1", 0))
                port = s.getsockname()[1]
        server = ServerProcess(database_url, port, tmp_path, env=env).start()
        started.append(server)
        return server

    yield start
    for server in started:
        server.stop()


@pytest.fixture
def make_service(tmp_path, sqlite_template):
    """An in-process app on a fresh SQLite database with settings overrides, and its admin/anon clients."""
    from types import SimpleNamespace

    from conftest import migrated_sqlite_url
    from fastapi.testclient import TestClient
    from support import with_credentials

    from app.clock import Clock
    from app.main import create_app
    from app.settings import Settings
    from app.tokens import create_token

    made = []

    def make(database_url: str | None = None, **overrides):
        root = tmp_path / f"svc{len(made)}"
        (root / "media").mkdir(parents=True)
        url = database_url or migrated_sqlite_url(sqlite_template, root / "crowdset.db")
        clock = Clock()
        overrides.setdefault("default_identity", "open")  # the server's default (invite): test_identity.py
        settings = Settings(database_url=url, media_root=root / "media", exports_root=root / "exports",
                            secure_cookies=False, **overrides)
        app = create_app(settings, clock=clock)
        with app.state.sessionmaker() as session:
            token = create_token(session, "reliability", clock())
        client = with_credentials(TestClient)
        anon = client(app, raise_server_exceptions=False)
        admin = client(app, headers={"Authorization": f"Bearer {token}"}, raise_server_exceptions=False)
        anon.__enter__()
        admin.__enter__()
        svc = SimpleNamespace(app=app, admin=admin, anon=anon, clock=clock, token=token, settings=settings,
                              url=url, media_root=root / "media")
        made.append(svc)
        return svc

    yield make
    for svc in made:
        svc.admin.__exit__(None, None, None)
        svc.anon.__exit__(None, None, None)
        svc.app.state.engine.dispose()
