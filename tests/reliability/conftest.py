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
