"""Per-worker and per-IP request budgets on the worker routes (abuse control, not correctness)."""
from __future__ import annotations

import threading
import time

from fastapi import HTTPException


class RateLimiter:
    """A sliding one-minute window per key; `per_minute = 0` turns it off."""

    def __init__(self, per_minute: int, clock=time.monotonic):
        self.per_minute = per_minute
        self._clock = clock
        self._hits: dict[str, list[float]] = {}
        self._lock = threading.Lock()

    def _allow(self, key: str) -> bool:
        now = self._clock()
        with self._lock:
            hits = [t for t in self._hits.get(key, ()) if now - t < 60.0]
            if len(hits) >= self.per_minute:
                self._hits[key] = hits
                return False
            hits.append(now)
            self._hits[key] = hits
            if len(self._hits) > 100_000:  # forget idle keys rather than grow without bound
                self._hits = {k: v for k, v in self._hits.items() if v and now - v[-1] < 60.0}
            return True

    def check(self, client_ip: str | None, worker_key: str) -> None:
        if self.per_minute <= 0:
            return
        for key in (f"ip:{client_ip or 'unknown'}", f"worker:{worker_key}"):
            if not self._allow(key):
                raise HTTPException(429, "too many requests: slow down", headers={"Retry-After": "60"})
