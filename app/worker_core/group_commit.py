"""Group commit for the worker routes: leases and answers queue here and run many to a transaction.

On SQLite a batch runs on the event loop itself, once per turn of the loop (everything the requests
parsed in that turn queued), when the write lock is free: a SQLite statement is a few microseconds of
C, and handing it to a thread cost more than the work, since every statement gives up the GIL and
the thread then waits for the loop to give it back (batches of 64 took 12 ms at the median and up to
110 ms on a thread; measured, docs/performance.md, "SQLite group commit on the event loop"). What the loop
must not do goes to a database
thread instead: a batch whose operation needs the ORM (adaptive redundancy, gold, a build's next
stage: `NeedsThread`), any batch that failed, and one whose write lock another process or thread
has held for longer than `lock_poll_limit` (until then the loop tries the lock again every
millisecond, without waiting for it, and the batch grows meanwhile).
On PostgreSQL every batch runs on a thread (a statement is a round trip), one per process and more
on demand, which keeps its connection from batch to batch and wakes the event loop once per batch; a
batch's answers are stored together and its leases placed together, in a few statements for the whole
batch (`answering.answer_many`, `leasing.lease_many`). Under `crowdset serve` that thread lives in a
child process (`db_process.DatabaseProcess`), so that the batches and the event loop run side by side instead of
taking turns on one GIL.

Why: per request, a transaction of its own cost a commit (on PostgreSQL an fsync), a thread hop there
and back, and, on SQLite, a turn on the write lock; under 64 annotators those, not the SQL, set the
rate. A batch pays each once. Nothing is answered before its batch is committed.

What runs: a typed worker request (`submit(request)`: app/worker_core/requests.py) or any function of
the transaction (`call(operation, *args)`). The group commit knows the requests' types, never their fields.

Failure rules: a ServiceError (404, 403, 409, 422) is an answer, and what its operation wrote before
raising is kept (a blocked worker's first visit, an expired lease marked expired). Any other error
rolls the whole batch back, and its operations run again one per transaction, so one bad request
cannot lose the others' work; alone, the failing one rolls back and its error reaches its caller.
"""
from __future__ import annotations

import asyncio
import threading
import time
from collections import deque
from contextlib import contextmanager
from typing import Any, Callable

from sqlalchemy import Engine

from app.db import WAIT_FOR_WRITE_LOCK, WalCheckpointer, WriteLockBusy, is_sqlite
from app.services.errors import Conflict, ServiceError
from app.worker_core import answering, leasing, sessions
from app.worker_core.calls import Call, deliver_to_loops, resolve
from app.worker_core.db_process import DatabaseProcess
from app.worker_core.requests import AnswerRequest, LeaseRequest, SessionRequest, SubmitResult, WorkerRequest
from app.worker_core.worker_sql import MIN_BATCH, RetryLater, WorkerTx

# One on PostgreSQL too: a batch's answers and leases are a few statements for all of them (answer_many,
# lease_many), and a second thread's batches competed for the same rows and the one GIL: 4 threads gave
# 0.6-0.75 of one thread's pairs/s (docs/performance.md, "PostgreSQL: batch leasing and batch answering").
POSTGRES_THREADS = 1
LOCK_POLL_SECONDS = 0.001  # how soon the loop tries a busy SQLite write lock again
MAX_RETRIES = 200  # RetryLater rounds of one lease, a few ms apart (about 2 s in all)
_RETRY = object()
_DONE, _BUSY, _THREAD = object(), object(), object()


def operation_of(request: WorkerRequest) -> Callable[[WorkerTx, Any], Any]:
    """The core's operation for a typed request (looked up at each call, so a test may replace it)."""
    if isinstance(request, LeaseRequest):
        return leasing.lease_in
    if isinstance(request, AnswerRequest):
        return answering.answer_request
    if isinstance(request, SessionRequest):
        return sessions.open_session_in
    raise TypeError(f"not a worker request: {request!r}")


class WorkerDispatcher:
    """`await dispatcher.submit(request)` runs a typed worker request's operation, and
    `await dispatcher.call(operation, *args)` runs `operation(tx, *args)`, in a shared transaction.

    On SQLite (`on_loop`) it runs on the event loop when it can, on a connection the dispatcher keeps.
    Threads start on demand, up to `threads` (one by default: SQLite has one writer at a time, and a
    PostgreSQL batch's answers and leases take a few statements for all of them; more threads, each with
    its own connection, overlap long batches), and stop after `idle_seconds` without work. On SQLite a thread
    holds a database connection only while it runs a batch; on PostgreSQL it keeps one until it stops."""

    def __init__(self, engine: Engine, *, max_batch: int = 64, threads: int | None = None,
                 idle_seconds: float = 5.0, on_loop: bool | None = None, lock_poll_limit: float = 1.0,
                 process: bool = False, child_setup: Callable[[], None] | None = None,
                 deliver: Callable[[list[Call]], None] | None = None):
        """`child_setup`: run first in the database process (it registers the after-answer hooks there);
        `deliver`: where finished calls go (the database process's pipe), else to their event loops."""
        self._engine = engine
        self._child_setup = child_setup
        self._deliver_to = deliver or deliver_to_loops
        # PostgreSQL: the batches run in a child process (`DatabaseProcess`), not on this process's threads.
        self._process_mode = process and not is_sqlite(engine)
        self._process: DatabaseProcess | None = None
        self._lock_poll_limit = lock_poll_limit  # a lock busy longer than this: the batch waits on a thread
        self._busy_since: float | None = None
        # SQLite only: a PostgreSQL statement is a round trip, which the event loop must not wait for.
        self._on_loop = is_sqlite(engine) if on_loop is None else on_loop and is_sqlite(engine)
        self._loop_queue: deque[Call] = deque()
        self._drain_scheduled = False
        self._loop_conn = None  # the connection the loop's batches use, opened on first use
        self._max_batch = max_batch
        self._max_threads = threads or (1 if is_sqlite(engine) else POSTGRES_THREADS)
        self._idle_seconds = idle_seconds
        self._queue: deque[Call] = deque()
        self._wake = threading.Condition()
        self._threads: set[threading.Thread] = set()
        self._idle = 0  # threads waiting for work
        self._closing = False
        self._checkpointer = WalCheckpointer(engine) if is_sqlite(engine) else None
        self.batches = 0  # counters for benchmarks and tests
        self.calls = 0
        self.retries = 0
        self.loop_batches = 0  # of `batches`, those run on the event loop
        self.handed_off = 0  # loop batches that went to a thread instead

    async def submit(self, request: WorkerRequest) -> Any:
        """The outcome of a lease, an answer or a first contact, run in a batch."""
        loop = asyncio.get_running_loop()
        return await self._queue_call(Call(None, (), loop, loop.create_future(), request=request), loop)

    async def call(self, operation: Callable[..., Any], *args) -> Any:
        loop = asyncio.get_running_loop()
        return await self._queue_call(Call(operation, args, loop, loop.create_future()), loop)

    async def _queue_call(self, item: Call, loop: asyncio.AbstractEventLoop) -> Any:
        assert item.future is not None
        if self._process_mode:
            self._database_process().submit(item, loop)
        elif self._on_loop:
            self._loop_queue.append(item)
            if not self._drain_scheduled:
                self._drain_scheduled = True
                loop.call_soon(self._drain_on_loop)
        else:
            self._enqueue([item])
        return await item.future

    def _enqueue(self, items: list[Call]) -> None:
        with self._wake:
            self._queue.extend(items)
            self._dispatch()

    def _dispatch(self) -> None:
        """Wake an idle thread for what is queued, or start one (the caller holds `_wake`)."""
        if self._idle:
            self._wake.notify()
        elif len(self._threads) < self._max_threads:
            thread = threading.Thread(target=self._serve, name="crowdset-dispatch", daemon=True)
            self._threads.add(thread)
            thread.start()

    def start(self) -> None:
        """At startup: the database process now (a new interpreter takes a second or more to import the
        service), not at the first request, which would wait for it. Threads still start on demand."""
        if self._process_mode:
            self._database_process()

    def _database_process(self) -> "DatabaseProcess":
        """The child process, started on first use and again after it died (its calls then failed with 503)."""
        if self._process is None or not self._process.alive:
            if self._process is not None:
                self._process.close()
            self._process = DatabaseProcess(self._engine.url.render_as_string(hide_password=False),
                                            max_batch=self._max_batch, threads=self._max_threads,
                                            dispatcher_class=type(self), setup=self._child_setup)
        return self._process

    @property
    def running(self) -> int:
        return len(self._threads)

    def close(self, timeout: float = 10.0) -> None:
        """Finish what is queued and stop the threads (at shutdown); a later call starts them again."""
        if self._process is not None:
            self._process.close(timeout)
            self._process = None
        if self._loop_queue:
            self._enqueue([self._loop_queue.popleft() for _ in range(len(self._loop_queue))])
        self._close_loop_connection()
        with self._wake:
            self._closing = True
            self._wake.notify_all()
            threads = list(self._threads)
        for thread in threads:
            thread.join(timeout)
        with self._wake:
            self._closing = False

    # ------------------------------------------------------------------ on the event loop ---------
    def _drain_on_loop(self) -> None:
        """One batch of what is queued, in a transaction on the loop's thread; a thread's, if it cannot."""
        self._drain_scheduled = False
        batch = [self._loop_queue.popleft() for _ in range(min(self._max_batch, len(self._loop_queue)))]
        if not batch:
            return
        loop = asyncio.get_running_loop()
        ran = self._run_on_loop(batch)
        if ran is _BUSY and time.monotonic() - self._busy_since < self._lock_poll_limit:
            # Another process or thread is writing: try again in a moment, with what queues meanwhile.
            self._loop_queue.extendleft(reversed(batch))
            self._drain_scheduled = True
            loop.call_later(LOCK_POLL_SECONDS, self._drain_on_loop)
            return
        if ran is _DONE:
            self.loop_batches += 1
            retry = [item for item in batch if item.outcome is _RETRY]
            resolve([item for item in batch if item.outcome is not _RETRY])
            if retry:
                self._enqueue(retry)  # a thread runs them again once their `not_before` has passed
        else:  # needs a thread: an operation wants the ORM, something failed, or the lock stays busy
            self._busy_since = None
            self.handed_off += 1
            for item in batch:
                item.outcome, item.failed = None, False
            self._enqueue(batch)
        if self._loop_queue:  # more than a batch was queued: the rest in the next turn, after the loop's I/O
            self._drain_scheduled = True
            loop.call_soon(self._drain_on_loop)

    def _run_on_loop(self, batch: list[Call]):
        """_DONE when the batch ran and committed; else nothing of it was stored, and _BUSY means the write
        lock was taken, _THREAD that it must run on a thread (which also applies the failure rules)."""
        conn = None
        try:
            conn = self._loop_connection()
            with conn.begin():
                tx = WorkerTx(conn, orm=False)
                for item in batch:
                    self._run_one(tx, item)
        except WriteLockBusy:
            if self._busy_since is None:
                self._busy_since = time.monotonic()
            return _BUSY
        except Exception:
            if conn is not None and (conn.invalidated or conn.in_transaction()):
                self._close_loop_connection()  # not rolled back cleanly: the next batch opens a fresh one
            return _THREAD
        self._busy_since = None
        self.batches += 1
        self.calls += len(batch)
        if self._checkpointer is not None:
            self._checkpointer.request()
        return _DONE

    def _loop_connection(self):
        if self._loop_conn is None:
            conn = self._engine.connect().execution_options(**{WAIT_FOR_WRITE_LOCK: False})
            # No WAL checkpoint inside its commits (the checkpointer thread runs them).
            conn.connection.driver_connection.execute("PRAGMA wal_autocheckpoint=0")
            self._loop_conn = conn
        return self._loop_conn

    def _close_loop_connection(self) -> None:
        conn, self._loop_conn = self._loop_conn, None
        if conn is None:
            return
        try:
            if not conn.invalidated:
                # for the pool's other users
                conn.connection.driver_connection.execute("PRAGMA wal_autocheckpoint=1000")
        except Exception:
            conn.invalidate()
        finally:
            conn.close()

    # ------------------------------------------------------------------ the threads ----------------
    def _serve(self) -> None:
        me = threading.current_thread()
        # PostgreSQL: the thread keeps its connection from batch to batch, so a batch pays no pool checkout
        # and no pre-ping (a round trip each, and the thread waits for the GIL after every round trip).
        kept: list | None = None if is_sqlite(self._engine) else [None]
        try:
            while True:
                with self._wake:
                    while not self._queue:
                        if self._closing:
                            self._threads.discard(me)
                            return
                        self._idle += 1
                        woken = self._wake.wait(self._idle_seconds)
                        self._idle -= 1
                        if not woken and not self._queue:
                            self._threads.discard(me)
                            return
                    batch = [self._queue.popleft() for _ in range(min(self._max_batch, len(self._queue)))]
                    if self._queue:
                        self._dispatch()  # more than one batch waits: another thread takes the rest
                wait = min(item.not_before for item in batch) - time.monotonic()
                if wait > 0:
                    time.sleep(wait)
                self._run_batch(batch, kept)
                retry = [item for item in batch if item.outcome is _RETRY]
                if retry:
                    with self._wake:
                        self._queue.extendleft(reversed(retry))
                self._deliver([item for item in batch if item.outcome is not _RETRY])
        finally:
            if kept and kept[0] is not None:
                kept[0].close()

    def _run_batch(self, batch: list[Call], kept: list | None = None) -> None:
        """`kept`: a one-item list holding the connection to run on (None: take one from the pool), where the
        connection stays for the next batch; after a failure it is closed and the slot emptied, so the next
        batch takes a fresh (pinged) one from the pool."""
        conn = kept[0] if kept else None
        reused = conn is not None
        try:
            if conn is None:
                conn = self._engine.connect()
            with self._checkpoints_elsewhere(conn):
                with conn.begin():
                    tx = WorkerTx(conn)
                    try:
                        if tx.postgres and len(batch) >= MIN_BATCH:
                            self._run_postgres_batch(tx, batch)
                        else:
                            for item in batch:
                                self._run_one(tx, item)
                    finally:
                        tx.close()
        except Exception as exc:  # an operation failed inside the batch, or BEGIN / COMMIT failed
            # A kept connection can have died since its last batch (the server restarted, the backend was
            # ended), which a pool checkout's ping would have caught: nothing of the batch ran, so it runs
            # again, whole, on a fresh connection from the pool.
            stale = reused and conn.invalidated
            if conn is not None:
                conn.close()
            if kept:
                kept[0] = None
            if stale:
                self._run_batch(batch, kept)
                return
            if len(batch) > 1:  # nothing of it was stored: one per transaction, only the failing one fails
                for item in batch:
                    self._run_batch([item])
                return
            batch[0].outcome, batch[0].failed = exc, True
        else:
            if kept is None:
                conn.close()
            else:
                kept[0] = conn
        self.batches += 1
        self.calls += len(batch)

    @contextmanager
    def _checkpoints_elsewhere(self, conn):
        """SQLite: no WAL checkpoint inside this connection's commits; the checkpointer thread runs it."""
        if self._checkpointer is None:
            yield
            return
        raw = conn.connection.driver_connection
        raw.execute("PRAGMA wal_autocheckpoint=0")
        try:
            yield
        finally:
            raw.execute("PRAGMA wal_autocheckpoint=1000")  # SQLite's default, for the pool's other users
        self._checkpointer.request()

    def _run_postgres_batch(self, tx: WorkerTx, batch: list[Call]) -> None:
        """PostgreSQL: the batch's answers stored at once (`answering.answer_many`: two statements for all of
        them instead of two an answer), then its other work one at a time as before, then all its leases at
        once (`leasing.lease_many`: a few statements for the whole batch instead of three a lease). What
        either leaves alone runs one at a time, as without them, after them. Any order of a batch's calls is
        one their callers could have seen, since they were all in flight together."""
        answers = [(item, item.request) for item in batch if isinstance(item.request, AnswerRequest)]
        stored = dict(zip((id(item) for item, _ in answers),
                          answering.answer_many(tx, [request for _, request in answers])))
        leases: list[tuple[Call, LeaseRequest, SubmitResult | None]] = []
        for item in batch:
            request = item.request
            if isinstance(request, LeaseRequest) and request.rng is None:
                leases.append((item, request, None))
                continue
            if not isinstance(request, AnswerRequest):
                self._run_one(tx, item)
                continue
            answered = stored[id(item)]
            if answered is answering.ANSWER_ALONE:
                self._run_one(tx, item, answering.answer_and_advance)
            else:  # stored: the rest of `answer_and_advance`
                self._run_one(tx, item, lambda tx, _, answered=answered: answering.after_answer(tx, answered))
            if request.lease_next and not item.failed and item.outcome is not _RETRY:
                result = item.outcome
                leases.append((item, answering.next_request(result, request.now), result))
        placed = leasing.lease_many(tx, [request for _, request, _ in leases])
        for (item, request, answered), lease in zip(leases, placed):
            if answered is None:
                if lease is leasing.LEASE_ALONE:
                    self._run_one(tx, item)
                else:
                    item.outcome, item.failed = lease, False
            else:
                following = (answering.lease_after_answer(tx, answered, request.now)
                             if lease is leasing.LEASE_ALONE else answering.next_lease(lease))
                item.outcome, item.failed = (answered, following), False

    def _run_one(self, tx: WorkerTx, item: Call, operation: Callable[..., Any] | None = None) -> None:
        """`operation` (default: the call's own) on the call's request or arguments, its outcome kept."""
        try:
            if item.request is not None:
                outcome = (operation or operation_of(item.request))(tx, item.request)
            else:
                assert item.operation is not None
                outcome = item.operation(tx, *item.args)
            item.outcome, item.failed = outcome, False
        except ServiceError as exc:
            item.outcome, item.failed = exc, True
        except RetryLater:
            self.retries += 1
            item.retries += 1
            if item.retries >= MAX_RETRIES:
                item.outcome, item.failed = Conflict("the service is busy: try again"), True
            else:
                item.outcome, item.not_before = _RETRY, time.monotonic() + min(0.002 * item.retries, 0.02)
        except Exception as exc:
            item.outcome, item.failed = exc, True
            raise  # rolls the transaction back (a shared one is then run again one per transaction)

    def _deliver(self, items: list[Call]) -> None:
        self._deliver_to(items)


