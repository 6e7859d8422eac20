"""The database process: under `crowdset serve` on PostgreSQL, the worker routes' batches run in a child
process of their own, beside the event loop instead of taking turns with it on one GIL."""
from __future__ import annotations

import asyncio
import multiprocessing
import pickle
import signal
import threading
from typing import Callable

from app.db import make_engine
from app.worker_core.calls import Call, deliver_to_loops, dump_results, fail_unavailable


class DatabaseProcess:
    """A child process that runs the worker routes' batches (PostgreSQL), so that neither the database
    client's CPU nor its waits hold this process's GIL: on one process a batch's every round trip made the
    database thread wait for the event loop to give the GIL back (up to the 5 ms switch interval each), so
    the loop and the batch ran in turn instead of side by side (docs/performance.md, "PostgreSQL: the
    batches in a database process").

    Calls queued in a turn of the event loop go to the child as one message; the child runs them with a
    `WorkerDispatcher` of its own (`dispatcher_class`: same batches, failure rules and retries, after
    `setup`, which registers what the serving process registered at startup) and sends each batch's results
    back, which a reader thread here hands to the waiting requests. If the child dies, its pending calls
    fail with 503 and the next call starts a new one."""

    def __init__(self, database_url: str, *, max_batch: int, threads: int, dispatcher_class: type,
                 setup: Callable[[], None] | None = None):
        context = multiprocessing.get_context("spawn")  # not fork: this process has threads
        self._pipe, child_end = context.Pipe(duplex=True)
        # The class and `setup` go to the child by name (pickled as references): it imports them itself.
        self._child = context.Process(target=_database_process_main, name="crowdset-db", daemon=True,
                                      args=(child_end, database_url, max_batch, threads, dispatcher_class, setup))
        self._child.start()
        child_end.close()
        self._lock = threading.Lock()  # guards the two below and the pipe's sending side
        self._pending: dict[int, Call] = {}
        self._outbox: list[tuple] = []
        self._next_key = 0
        self._flush_scheduled = False
        self.alive = True
        self._reader = threading.Thread(target=self._read, name="crowdset-db-results", daemon=True)
        self._reader.start()

    def submit(self, item: Call, loop: asyncio.AbstractEventLoop) -> None:
        with self._lock:
            if not self.alive:
                fail_unavailable([item])
                return
            self._next_key += 1
            item.key = self._next_key
            self._pending[item.key] = item
            self._outbox.append((item.key, item.operation, item.args, item.request))
            if self._flush_scheduled:
                return
            self._flush_scheduled = True
        loop.call_soon(self._flush)

    def _flush(self) -> None:
        """What this turn of the loop queued, as one message."""
        with self._lock:
            calls, self._outbox, self._flush_scheduled = self._outbox, [], False
            if not calls:
                return
            try:
                message = pickle.dumps(calls, pickle.HIGHEST_PROTOCOL)
            except Exception:  # an argument that does not pickle: that call fails, the others go
                message, calls = self._without_unpicklable(calls)
            try:
                self._pipe.send_bytes(message)
            except (OSError, ValueError):  # the child is gone
                self._stopped()

    def _without_unpicklable(self, calls: list[tuple]) -> tuple[bytes, list[tuple]]:
        """(the message of the calls that pickle, those calls); the others fail now (the caller holds `_lock`)."""
        kept, failed = [], []
        for call in calls:
            try:
                pickle.dumps(call, pickle.HIGHEST_PROTOCOL)
                kept.append(call)
            except Exception as exc:
                item = self._pending.pop(call[0])
                item.outcome, item.failed = TypeError(f"cannot send this call to the database process: {exc}"), True
                failed.append(item)
        deliver_to_loops(failed)
        return pickle.dumps(kept, pickle.HIGHEST_PROTOCOL), kept

    def _read(self) -> None:
        try:
            while True:
                results = pickle.loads(self._pipe.recv_bytes())
                done = []
                with self._lock:
                    for key, failed, outcome in results:
                        item = self._pending.pop(key, None)
                        if item is not None:  # else failed already: the child was stopped and this came late
                            item.outcome, item.failed = outcome, failed
                            done.append(item)
                deliver_to_loops(done)
        except (EOFError, OSError):
            pass
        with self._lock:
            self._stopped()

    def _stopped(self) -> None:
        """The child is gone (the caller holds `_lock`): whatever it had not answered fails with 503."""
        self.alive = False
        left, self._pending = list(self._pending.values()), {}
        fail_unavailable(left)

    def close(self, timeout: float = 10.0) -> None:
        """Let the child finish what it was sent, then stop it."""
        with self._lock:
            try:
                if self._outbox:
                    self._pipe.send_bytes(pickle.dumps(self._outbox, pickle.HIGHEST_PROTOCOL))
                    self._outbox = []
                self._pipe.send_bytes(b"")  # the end
            except (OSError, ValueError):
                pass
        self._child.join(timeout)
        if self._child.is_alive():
            self._child.kill()
            self._child.join()
        self._reader.join(timeout)
        self._pipe.close()


class _PipeDelivery:
    """The database process's dispatcher hands its finished calls here: back through the pipe."""

    def __init__(self, pipe):
        self._pipe, self._send_lock = pipe, threading.Lock()

    def __call__(self, items: list[Call]) -> None:
        message = dump_results(items)
        with self._send_lock:
            try:
                self._pipe.send_bytes(message)
            except (OSError, ValueError):
                pass  # the serving process is gone: nobody waits for these (what they wrote is committed)


def _database_process_main(pipe, database_url: str, max_batch: int, threads: int, dispatcher_class: type,
                           setup: Callable[[], None] | None) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the whole group: the parent says when to stop
    if setup is not None:
        setup()
    engine = make_engine(database_url)
    dispatcher = dispatcher_class(engine, on_loop=False, max_batch=max_batch, threads=threads,
                                  deliver=_PipeDelivery(pipe))
    try:
        while True:
            try:
                message = pipe.recv_bytes()
            except (EOFError, OSError):
                break  # the parent is gone
            if not message:
                break
            dispatcher._enqueue([Call(operation, args, None, None, request=request, key=key)
                                 for key, operation, args, request in pickle.loads(message)])
    finally:
        dispatcher.close()
        engine.dispose()
        pipe.close()
