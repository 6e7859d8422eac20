"""What the rate limiter costs a worker request: `RateLimiter.check` in a tight loop.

Each request is one `check(address, key)` (two windows: the address's and the worker's), alternating a
lease (the worker's session key) and an answer (a fresh assignment id, so keys pile up as they do under
load), over 500 workers at the default budgets. Printed: CPU microseconds per check on the calling
thread and on the whole process (a storage's own threads included), for

- `memory`: this process's windows (the default, app/ratelimit.py),
- `plain`: the dict of lists filtered on every request that the limiter was before `limits` came in,
- `limits-memory`: `limits`' own MemoryStorage, with the thread that expires its entries,
- `redis`: `limits`' Redis storage, when a URL is given (one round trip per window).

    .venv/bin/python bench/ratelimit.py
    ./scripts/with-redis.sh sh -c '.venv/bin/python bench/ratelimit.py --redis-url "$CROWDSET_TEST_REDIS_URL"'
"""
from __future__ import annotations

import argparse
import sys
import time
import uuid
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.ratelimit import RateLimiter  # noqa: E402
from app.services.errors import TooMany  # noqa: E402
from app.settings import Settings  # noqa: E402


class PlainLimiter:
    """The limiter before this change: every request filters its key's list of times."""

    def __init__(self, per_minute: int, address_per_minute: int):
        self.per_minute, self.address_per_minute = per_minute, address_per_minute
        self._hits: dict[str, list[float]] = {}

    def _allow(self, key: str, limit: int) -> bool:
        now = time.monotonic()
        hits = [t for t in self._hits.get(key, ()) if now - t < 60.0]
        if len(hits) >= limit:
            self._hits[key] = hits
            return False
        hits.append(now)
        self._hits[key] = hits
        return True

    def check(self, client_ip, worker_key) -> None:
        if not self._allow(f"ip:{client_ip}", self.address_per_minute):
            raise TooMany("address")
        if not self._allow(f"worker:{worker_key}", self.per_minute):
            raise TooMany("worker")


class LimitsMemory:
    def __init__(self, per_minute: int, address_per_minute: int):
        from limits.storage import MemoryStorage

        self.per_minute, self.address_per_minute = per_minute, address_per_minute
        self.storage = MemoryStorage()

    def check(self, client_ip, worker_key) -> None:
        if not self.storage.acquire_entry(f"ip:{client_ip}", self.address_per_minute, 60):
            raise TooMany("address")
        if not self.storage.acquire_entry(f"worker:{worker_key}", self.per_minute, 60):
            raise TooMany("worker")


def run(name: str, limiter, requests: int, workers: int) -> None:
    addresses = [f"198.51.{i // 250}.{i % 250}" for i in range(workers)]
    sessions = [uuid.uuid4().hex * 2 for _ in range(workers)]
    assignments = [str(uuid.uuid4()) for _ in range(requests)]
    wall, cpu, thread = time.perf_counter(), time.process_time(), time.thread_time()
    for i in range(requests):
        w = i % workers
        limiter.check(addresses[w], sessions[w] if i % 2 else assignments[i])
    wall, cpu, thread = (time.perf_counter() - wall, time.process_time() - cpu, time.thread_time() - thread)
    print(f"{name:15s} {thread / requests * 1e6:7.2f} µs CPU a check on the caller, "
          f"{cpu / requests * 1e6:7.2f} µs with its threads, {wall / requests * 1e6:7.2f} µs wall")


def run_async(name: str, limiter: RateLimiter, requests: int, workers: int) -> None:
    """The routes' call, `await check_async(...)`, in one coroutine on an event loop."""
    import asyncio

    addresses = [f"198.51.{i // 250}.{i % 250}" for i in range(workers)]
    sessions = [uuid.uuid4().hex * 2 for _ in range(workers)]
    assignments = [str(uuid.uuid4()) for _ in range(requests)]

    async def loop() -> None:
        for i in range(requests):
            w = i % workers
            await limiter.check_async(addresses[w], sessions[w] if i % 2 else assignments[i])

    thread = time.thread_time()
    asyncio.run(loop())
    print(f"{name:15s} {(time.thread_time() - thread) / requests * 1e6:7.2f} µs CPU a check on the caller")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--requests", type=int, default=100_000)
    parser.add_argument("--workers", type=int, default=500)
    parser.add_argument("--redis-url", default="")
    args = parser.parse_args()
    s = Settings()
    per, address = s.rate_limit_per_minute, s.address_rate_limit_per_minute
    # every worker's requests stay under its budgets: a refusal would end the loop
    assert args.requests / args.workers <= min(per, address), "more requests a worker than its budget"
    print(f"{args.requests:,} checks, {args.workers} workers, budgets {per}/{address} a minute")
    run("memory", RateLimiter(per, address_per_minute=address), args.requests, args.workers)
    run_async("memory, awaited", RateLimiter(per, address_per_minute=address), args.requests, args.workers)
    run("plain", PlainLimiter(per, address), args.requests, args.workers)
    run("limits-memory", LimitsMemory(per, address), args.requests, args.workers)
    if args.redis_url:
        run("redis", RateLimiter(per, address_per_minute=address, storage=args.redis_url), args.requests // 10,
            args.workers)


if __name__ == "__main__":
    main()
