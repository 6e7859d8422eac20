"""A call queued on the group commit, and how its outcome reaches the request waiting for it (on its event
loop, or back through the database process's pipe)."""
from __future__ import annotations

import asyncio
import pickle
from dataclasses import dataclass, field
from typing import Any, Callable

from app.services.errors import Unavailable
from app.worker_core.requests import WorkerRequest


@dataclass(eq=False)
class Call:
    """`request`: a typed worker request (the core's operations); else `operation(tx, *args)`, any function
    run in the shared transaction (tests, tools)."""
    operation: Callable[..., Any] | None
    args: tuple
    loop: asyncio.AbstractEventLoop | None  # None in the database process: its results go back by pipe
    future: asyncio.Future | None
    request: WorkerRequest | None = None
    key: int = 0  # which call a database process's result is for
    retries: int = 0
    outcome: Any = None
    failed: bool = False
    not_before: float = field(default=0.0)


def fail_unavailable(items: list[Call]) -> None:
    """The database process is gone: these calls fail with 503."""
    for item in items:
        item.outcome, item.failed = Unavailable("the database process stopped: try again"), True
    deliver_to_loops(items)


def deliver_to_loops(items: list[Call]) -> None:
    by_loop: dict[asyncio.AbstractEventLoop, list[Call]] = {}
    for item in items:
        assert item.loop is not None
        by_loop.setdefault(item.loop, []).append(item)
    for loop, calls in by_loop.items():
        try:
            loop.call_soon_threadsafe(resolve, calls)
        except RuntimeError:
            pass  # that loop has closed: nobody is waiting any more


def resolve(calls: list[Call]) -> None:
    """On the calls' loop: each outcome to its request (a result, or the error raised there)."""
    for item in calls:
        assert item.future is not None
        if item.future.done():
            continue  # the request was cancelled (client went away); its work is committed anyway
        if item.failed:
            item.future.set_exception(item.outcome)
        else:
            item.future.set_result(item.outcome)


def dump_results(items: list[Call]) -> bytes:
    """The outcomes of a database process's calls, as the message back to the serving process."""
    results = [(item.key, item.failed, item.outcome) for item in items]
    try:
        return pickle.dumps(results, pickle.HIGHEST_PROTOCOL)
    except Exception:  # something that does not pickle (a driver's error): its text, as a failure (a 500)
        return pickle.dumps([(key, failed, outcome) if _pickles(outcome) else (key, True, RuntimeError(repr(outcome)))
                             for key, failed, outcome in results], pickle.HIGHEST_PROTOCOL)


def _pickles(value: Any) -> bool:
    try:
        pickle.dumps(value, pickle.HIGHEST_PROTOCOL)
        return True
    except Exception:
        return False
