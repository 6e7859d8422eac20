"""The rate limits' storages: in this process (the default) and in Redis, where every process and replica
spends one budget; the two give the same answers, and a failing Redis never fails a request."""
from __future__ import annotations

import logging
import random
import re
import types
import uuid
from contextlib import contextmanager

import pytest
from fastapi.testclient import TestClient
from hypothesis import given, settings
from hypothesis import strategies as st
from support import REPO, free_port, make_project

from app.ratelimit import MemoryWindows, RateLimiter, shared_storage
from app.settings import Settings


def plain_allow(history: dict[str, list[float]], key: str, limit: int, now: float) -> bool:
    """The definition: refused while `limit` accepted requests lie within the last 60 s."""
    recent = [t for t in history.get(key, []) if now - t <= 60]
    if len(recent) >= limit:
        return False
    history.setdefault(key, []).append(now)
    return True


# Whole seconds: Redis keeps times as Lua prints numbers (14 digits), so fractions near the window's
# edge would compare a rounding apart.
requests = st.lists(st.tuples(st.integers(0, 2), st.sampled_from([0, 1, 7, 30, 59, 60, 61, 120])), max_size=60)


@given(limit=st.integers(1, 5), steps=requests)
@settings(max_examples=300, deadline=None)
def test_memory_windows_equal_the_plain_definition(limit, steps):
    now = [1000.0]
    windows = MemoryWindows(clock=lambda: now[0])
    history: dict[str, list[float]] = {}
    for key, step in steps:
        now[0] += step
        assert windows.acquire_entry(f"k{key}", limit, 60) == plain_allow(history, f"k{key}", limit, now[0])


@pytest.mark.redis
@given(limit=st.integers(1, 5), steps=requests)
@settings(max_examples=60, deadline=None)
def test_redis_windows_equal_the_memory_windows(redis_url, limit, steps):
    """`limits`' Redis storage (its Lua moving window) and ours, on the same requests at the same times."""
    import limits.storage.redis

    now = [1000.0]
    windows = MemoryWindows(clock=lambda: now[0])
    redis = shared_storage(redis_url)
    real_time = limits.storage.redis.time
    limits.storage.redis.time = types.SimpleNamespace(time=lambda: now[0])  # type: ignore[assignment]
    try:
        run = uuid.uuid4().hex
        for key, step in steps:
            now[0] += step
            assert redis.acquire_entry(f"{run}:{key}", limit, 60) == windows.acquire_entry(f"k{key}", limit, 60)
    finally:
        limits.storage.redis.time = real_time


def test_idle_keys_are_forgotten():
    now = [0.0]
    windows = MemoryWindows(clock=lambda: now[0])
    for i in range(10_000):
        now[0] += 0.1  # 600 keys a minute: the dict stays near that, not at every key ever seen
        assert windows.acquire_entry(f"a{i}", 1, 60)
    assert len(windows._hits) < 4096 + 1
    assert not windows.acquire_entry("a9999", 1, 60)  # a live key's window was kept


def _address(taken: str = "") -> str:
    """A random client address: the Redis server is shared by the whole run."""
    while (ip := f"203.0.113.{random.randrange(1, 255)}") == taken:
        pass
    return ip


def _lease(app, ip: str, pid: int, worker: str) -> int:
    with TestClient(app, client=(ip, 40000), raise_server_exceptions=False) as c:
        return c.post(f"/api/v1/projects/{pid}/assignments", json={"worker_id": worker}).status_code


@contextmanager
def _two_instances(sqlite_url, tmp_path, **overrides):
    """Two apps on one database, as two replicas are."""
    from conftest import _service

    first, second = _service(sqlite_url, tmp_path, **overrides), _service(sqlite_url, tmp_path, **overrides)
    try:
        yield next(first), next(second)
    finally:
        next(first, None), next(second, None)


@pytest.mark.redis
def test_two_instances_share_one_budget_through_redis(sqlite_url, tmp_path, redis_url):
    with _two_instances(sqlite_url, tmp_path, rate_limit_storage=redis_url, address_rate_limit_per_minute=5) as (a, b):
        pid = make_project(a, n_tasks=20, redundancy=20)
        ip = _address()
        statuses = [_lease(svc.app, ip, pid, f"w{i}") for i, svc in enumerate([a, b, a, b, a, b, a])]
        assert statuses == [201] * 5 + [429, 429]
        assert _lease(b.app, _address(taken=ip), pid, "elsewhere") == 201  # the budget is that address's


def test_in_memory_each_instance_counts_alone(sqlite_url, tmp_path):
    """What Redis is for: in memory, two processes give an address twice the budget."""
    with _two_instances(sqlite_url, tmp_path, address_rate_limit_per_minute=3) as (a, b):
        pid = make_project(a, n_tasks=20, redundancy=20)
        statuses = [_lease(svc.app, "203.0.113.5", pid, f"w{i}") for i, svc in enumerate([a, b] * 4)]
        assert statuses == [201] * 6 + [429, 429]


def test_a_failing_redis_falls_back_to_counting_in_the_process(sqlite_url, tmp_path, caplog):
    from conftest import _service

    down = f"redis://127.0.0.1:{free_port()}/0"  # nothing listens there
    for svc in _service(sqlite_url, tmp_path, rate_limit_storage=down, address_rate_limit_per_minute=3):
        pid = make_project(svc, n_tasks=10, redundancy=10)
        with caplog.at_level(logging.WARNING, logger="crowdset.ratelimit"):
            statuses = [_lease(svc.app, "203.0.113.9", pid, f"w{i}") for i in range(5)]
        assert statuses == [201, 201, 201, 429, 429]
        assert "rate-limit storage failed" in caplog.text


def test_unknown_storages_are_refused_with_the_choices():
    with pytest.raises(ValueError, match="memory:// or a Redis URL"):
        Settings(rate_limit_storage="memcached://127.0.0.1:11211")
    assert Settings().rate_limit_storage == "memory://"
    assert not RateLimiter(5).shared


def test_the_default_path_never_imports_limits():
    """Only a Redis URL loads `limits` and `redis`: no module imports them at its top (app/ratelimit.py
    does inside its shared-storage functions)."""
    loaders = [path.relative_to(REPO).as_posix() for package in ("app", "consolidation", "exports", "annotation_tasks")
               for path in (REPO / package).rglob("*.py")
               if re.search(r"^(from|import) (limits|redis)\b", path.read_text(), re.M)]
    assert loaders == []
