from __future__ import annotations

import pytest


@pytest.fixture
def builder(sqlite_service, tmp_path):
    sqlite_service.settings.sources_root = tmp_path / "sources"
    return sqlite_service
