"""Per-worker and per-address request budgets on the worker routes (abuse control, not correctness).

A budget is a moving one-minute window: a request is refused while the key already has `limit` requests
in the last 60 seconds (60 s ago included, as `limits` counts). Where the windows live is `rate_limit_storage`:

- `memory://` (the default): a dict in this process, so N processes give an address N budgets.
- `redis://host:port/db` (any Redis URL of the `limits` library): one budget shared by every process and
  replica, kept by `limits`' Redis storage (a list per key, trimmed and expired by a Lua script).

The in-process window is our own rather than `limits`' `MemoryStorage`: that one expires entries on a
thread that walks every key each 10 ms (334 ms a walk at the 30,000 keys a minute of answers at 500/s),
which would hold the GIL the serving loop needs. Both answer the same question through the same call,
`acquire_entry(key, limit, expiry)`; a test holds them to the same answers.
"""
from __future__ import annotations

import asyncio
import logging
import threading
import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Callable, Protocol

from app.services.errors import TooMany

log = logging.getLogger("crowdset.ratelimit")
WINDOW_SECONDS = 60
# While the shared storage is failing, this process counts on its own for this long before trying again.
SHARED_RETRY_SECONDS = 5.0


class WindowStorage(Protocol):
    def acquire_entry(self, key: str, limit: int, expiry: int, amount: int = 1) -> bool: ...


class MemoryWindows:
    """Moving windows in a dict: per key, the times of its last `limit` accepted requests.

    A request is accepted unless `limit` of them already lie within the window, that is unless the oldest
    of the last `limit` does; a deque of at most `limit` times answers that in O(1) (the plain filter of
    every time and `limits`' Redis script give the same answers: tests/reliability/test_ratelimit.py).
    """

    def __init__(self, clock: Callable[[], float] = time.monotonic):
        self._clock = clock
        self._hits: dict[str, deque[float]] = {}
        self._lock = threading.Lock()
        self._sweep_at = 4096

    def acquire_entry(self, key: str, limit: int, expiry: int, amount: int = 1) -> bool:
        if amount > limit:
            return False
        now = self._clock()
        with self._lock:
            hits = self._hits.get(key)
            if hits is None:
                hits = self._hits[key] = deque(maxlen=limit)
                if len(self._hits) > self._sweep_at:
                    self._forget_idle(now, expiry)
            elif len(hits) + amount > limit and now - hits[len(hits) - limit + amount - 1] <= expiry:
                return False
            hits.extend((now,) * amount)
            return True

    def _forget_idle(self, now: float, expiry: int) -> None:
        """Drop the keys with nothing in their window; run when the dict doubled, so O(1) a request."""
        self._hits = {k: v for k, v in self._hits.items() if v and now - v[-1] <= expiry}
        self._sweep_at = max(4096, 2 * len(self._hits))


def is_shared(storage_url: str) -> bool:
    return not storage_url.startswith("memory://")


def shared_storage(storage_url: str) -> WindowStorage:
    """`limits`' storage for the URL (imported only then: the default path never loads it)."""
    from limits.errors import ConfigurationError
    from limits.storage import MovingWindowSupport, storage_from_string

    try:
        storage = storage_from_string(storage_url, key_prefix="crowdset", wrap_exceptions=True,
                                      socket_timeout=1.0, socket_connect_timeout=1.0)
    except ConfigurationError as exc:
        raise ValueError(f"rate_limit_storage {storage_url!r}: {exc}") from None
    if not isinstance(storage, MovingWindowSupport):
        raise ValueError(f"rate_limit_storage {storage_url!r}: that storage has no moving window (use Redis)")
    return storage  # type: ignore[return-value]


def _storage_error() -> type[Exception]:
    from limits.errors import StorageError

    return StorageError


class RateLimiter:
    """`per_minute` is a worker's (a session's, an assignment's) budget, `address_per_minute` an address's
    (default: the same), `sessions_per_minute` the new worker sessions an address may open; 0 turns one
    off. `storage` is `rate_limit_storage` (memory:// or a Redis URL)."""

    def __init__(self, per_minute: int, clock=time.monotonic, *, address_per_minute: int | None = None,
                 sessions_per_minute: int = 0, storage: str = "memory://"):
        self.per_minute = per_minute
        self.address_per_minute = per_minute if address_per_minute is None else address_per_minute
        self.sessions_per_minute = sessions_per_minute
        self.shared = is_shared(storage)
        self._local = MemoryWindows(clock)
        self._shared: Any = shared_storage(storage) if self.shared else None
        self._storage_error: type[Exception] = _storage_error() if self.shared else Exception
        self._shared_down_until = 0.0
        # A shared storage is a network round trip: the async routes wait for it off the event loop.
        self._executor = ThreadPoolExecutor(4, thread_name_prefix="crowdset-ratelimit") if self.shared else None

    def _allow(self, key: str, limit: int) -> bool:
        if limit <= 0:
            return True
        if self._shared is not None and time.monotonic() >= self._shared_down_until:
            try:
                return self._shared.acquire_entry(key, limit, WINDOW_SECONDS)
            except self._storage_error as exc:
                # Abuse control must not take the service down with it: count in this process meanwhile.
                self._shared_down_until = time.monotonic() + SHARED_RETRY_SECONDS
                log.warning("rate-limit storage failed (%s); counting in this process for %.0f s",
                            getattr(exc, "storage_error", exc), SHARED_RETRY_SECONDS)
        return self._local.acquire_entry(key, limit, WINDOW_SECONDS)

    def check(self, client_ip: str | None, worker_key: str) -> None:
        if not self._allow(f"ip:{client_ip or 'unknown'}", self.address_per_minute):
            raise TooMany("too many requests from this address: slow down")
        if not self._allow(f"worker:{worker_key}", self.per_minute):
            raise TooMany("too many requests for this worker: slow down")

    def check_session(self, client_ip: str | None) -> None:
        """A new worker session from this address."""
        if not self._allow(f"sessions:{client_ip or 'unknown'}", self.sessions_per_minute):
            raise TooMany("too many new worker sessions from this address: try again in a minute")

    async def check_async(self, client_ip: str | None, worker_key: str) -> None:
        """`check` for the event loop: in memory at once, a shared storage's round trip on a thread."""
        if self._executor is None:
            self.check(client_ip, worker_key)
        else:
            await asyncio.get_running_loop().run_in_executor(self._executor, self.check, client_ip, worker_key)

    async def check_session_async(self, client_ip: str | None) -> None:
        if self._executor is None:
            self.check_session(client_ip)
        else:
            await asyncio.get_running_loop().run_in_executor(self._executor, self.check_session, client_ip)
