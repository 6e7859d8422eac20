"""Serving benchmark: N simulated annotators doing lease → answer against `crowdset serve`.

Every annotator is one keep-alive connection in ONE asyncio process (bench/common.py's raw HTTP/1.1
client, far cheaper per request than httpx, so that on 2 cores the load generator is not what
limits the figure; its CPU is printed). Each configuration (SQLite / PostgreSQL × 1 / 2 server
processes) gets a fresh database and a `pairwise_depth` project with enough tasks that nobody runs
out; the figures are taken over a fixed window after a warm-up. In the same run, the same clients
hit a trivial FastAPI JSON POST on the same stack (uvicorn, same options, same process count): the
ceiling, and the ratio pairs/s ÷ ceiling requests/s (target ≥ 0.40, p99 < 100 ms at 64 clients).

Two server processes are two `crowdset serve` processes on two ports with the clients split evenly
(`--mode ports`, the default: the kernel's accept() spreads 64 connections opened at once unevenly
over uvicorn's `--workers`), or one `crowdset serve --workers N` (`--mode workers`).

    .venv/bin/python bench/serve.py                         # SQLite, 1 and 2 processes, 64 clients, 15 s
    ./scripts/with-postgres.sh .venv/bin/python bench/serve.py   # SQLite and PostgreSQL
    .venv/bin/python bench/serve.py --rounds 3 --duration 8  # 3 interleaved rounds; verdict on the medians
    .venv/bin/python bench/serve.py --postgres-url postgresql+psycopg://...
    .venv/bin/python bench/serve.py --tiny                  # a few seconds, a smoke test
    .venv/bin/python bench/serve.py --adaptive --protocols next  # an adaptive project: decisions in the
                                                            # answer's transaction vs the refit job
    .venv/bin/python bench/serve.py --profile               # where the time of one lease+answer goes
    ./scripts/with-postgres.sh .venv/bin/python bench/serve.py --round-trips
                                                            # what one statement costs the server's process
    CROWDSET_PG_SERVER_OPTIONS="-c shared_preload_libraries=pg_stat_statements" \
      ./scripts/with-postgres.sh .venv/bin/python bench/serve.py --backends postgres --pg-statements
                                                            # and what PostgreSQL spends on each statement
"""
from __future__ import annotations

import argparse
import asyncio
import json
import os
import random
import statistics
import subprocess
import sys
import tempfile
import time
import uuid
from collections import Counter
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

sys.path[:0] = [str(Path(__file__).resolve().parent), str(Path(__file__).resolve().parents[1])]
from common import (  # noqa: E402
    BENCH_DIR,
    ROOT,
    Connection,
    CpuMeter,
    dumps,
    free_port,
    machine_description,
    percentile,
    table,
    wait_http,
)

HOST = "127.0.0.1"
TARGET_RATIO = 0.40
TARGET_P99_MS = 100.0
TASK_BATCH = 5_000
def depth_payload(i: int) -> dict:
    """A valid `pairwise_depth` payload (the shape of tests/support.py's), varied per task."""
    names = ["nose", "left_wrist", "right_wrist", "left_ankle", "right_ankle"]
    a = i % len(names)
    return {
        "image": {"url": f"/media/bench/im{i // 10:06d}.jpg", "width": 640, "height": 480},
        "keypoints": [[10.0 + 7 * k, 20.0 + 5 * k] for k in range(len(names))],
        "keypoint_names": names,
        "pair": [a, (a + 1 + (i // len(names)) % (len(names) - 1)) % len(names)],
    }


# ------------------------------------------------------------------------- servers -----------------
@dataclass
class Servers:
    procs: list[subprocess.Popen]
    ports: list[int]

    @property
    def pids(self) -> list[int]:
        return [p.pid for p in self.procs]


@contextmanager
def start_servers(argv_for_port, processes: int, mode: str, log_dir: Path, name: str, env=None):
    """`processes` server processes: N commands on N ports, or one command with `--workers N`."""
    commands = ([(argv_for_port(free_port(), 1))] if mode == "workers" and processes == 1 else
                [argv_for_port(free_port(), processes)] if mode == "workers" else
                [argv_for_port(free_port(), 1) for _ in range(processes)])
    procs, ports = [], []
    try:
        for i, (argv, port) in enumerate(commands):
            log = open(log_dir / f"{name}-{i}.log", "w")
            procs.append(subprocess.Popen(argv, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, env=env,
                                          start_new_session=True))
            ports.append(port)
        for proc, port in zip(procs, ports):
            wait_http(HOST, port, "/healthz", proc=proc)
        yield Servers(procs, ports)
    except Exception:
        for i in range(len(procs)):
            sys.stderr.write((log_dir / f"{name}-{i}.log").read_text()[-3000:])
        raise
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.terminate()
        for proc in procs:
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def crowdset_argv(database_url: str):
    def argv(port: int, workers: int):
        return ([sys.executable, "-m", "app.cli", "serve", "--host", HOST, "--port", str(port),
                 "--database-url", database_url, "--workers", str(workers), "--no-access-log",
                 "--log-level", "warning"], port)
    return argv


def ceiling_argv(port: int, workers: int):
    return ([sys.executable, "-m", "uvicorn", "common:ceiling_app", "--factory", "--app-dir", str(BENCH_DIR),
             "--host", HOST, "--port", str(port), "--workers", str(workers), "--no-access-log",
             "--log-level", "warning"], port)


def migrate_and_token(database_url: str) -> str:
    """Migrate the database and create an admin token, in this process (cheaper than two CLI runs)."""
    from app.clock import utcnow
    from app.db import make_engine, make_sessionmaker
    from app.migrate import upgrade_to_head
    from app.tokens import create_token

    upgrade_to_head(database_url)
    engine = make_engine(database_url)
    try:
        with make_sessionmaker(engine)() as session:
            return create_token(session, f"bench-{uuid.uuid4().hex[:6]}", utcnow())
    finally:
        engine.dispose()


# ------------------------------------------------------------------------- databases ---------------
@contextmanager
def fresh_database(backend: str, tmp: Path, postgres_url: str | None, label: str):
    """A migrated, empty database for one configuration (dropped afterwards on PostgreSQL)."""
    if backend == "sqlite":
        yield f"sqlite:///{tmp / f'{label}.db'}"
        return
    import sqlalchemy as sa

    name = f"crowdset_bench_{uuid.uuid4().hex[:10]}"
    with _admin(postgres_url) as conn:
        conn.exec_driver_sql(f"CREATE DATABASE {name}")
    try:
        yield sa.engine.make_url(postgres_url).set(database=name).render_as_string(hide_password=False)
    finally:
        with _admin(postgres_url) as conn:
            conn.exec_driver_sql(f"DROP DATABASE IF EXISTS {name} WITH (FORCE)")


def make_project(port: int, token: str, n_tasks: int, redundancy: int,
                 adaptive: dict | None = None) -> tuple[int, float]:
    """A `pairwise_depth` project with n_tasks tasks, through the admin API; (id, upload seconds)."""
    import httpx

    t0 = time.perf_counter()
    with httpx.Client(base_url=f"http://{HOST}:{port}", headers={"Authorization": f"Bearer {token}"},
                      timeout=300) as client:
        # `open`: the bench's annotators name themselves at first contact, as a simulation does.
        r = client.post("/api/v1/projects", json={"name": "bench depth", "kind": "pairwise_depth",
                                                  "redundancy": redundancy, "lease_seconds": 3600, "identity": "open",
                                                  **({"adaptive": adaptive} if adaptive else {})})
        r.raise_for_status()
        pid = r.json()["id"]
        for start in range(0, n_tasks, TASK_BATCH):
            tasks = [{"external_id": f"t{i}", "payload": depth_payload(i)}
                     for i in range(start, min(n_tasks, start + TASK_BATCH))]
            r = client.post(f"/api/v1/projects/{pid}/tasks", json={"tasks": tasks})
            if r.status_code != 201:
                raise RuntimeError(f"task upload failed: {r.status_code} {r.text[:500]}")
    return pid, time.perf_counter() - t0


# ------------------------------------------------------------------------- load ---------------------
@dataclass
class Window:
    start: float = float("inf")
    end: float = float("inf")
    stop: bool = False

    def inside(self, t: float) -> bool:
        return self.start <= t <= self.end


@dataclass
class Record:
    lease_ms: list[float] = field(default_factory=list)
    answer_ms: list[float] = field(default_factory=list)
    request_ms: list[float] = field(default_factory=list)
    pairs: int = 0
    requests: int = 0  # of the lease → answer rows, in the window
    errors: Counter = field(default_factory=Counter)
    ran_out: int = 0


async def annotator(i: int, conn: Connection, pid: int, prefix: str, window: Window, rec: Record,
                    lease_next: bool = False) -> None:
    """Lease, then answer, in a loop. With `lease_next` (the annotator page's protocol) each answer asks
    for the next task too, so a pair is one request once the first lease is held; the lease route is
    asked again only when an answer's lease part says "retry"."""
    rng = random.Random(i)
    lease_path = f"/api/v1/projects/{pid}/assignments"
    lease_body = dumps({"worker_id": f"{prefix}-{i}"})  # first contact: it opens the worker's session
    credential = b""  # then every request carries the session's worker token
    clock = time.perf_counter
    lease = None
    while not window.stop:
        if lease is None:
            t0 = clock()
            status, body = await conn.request("POST", lease_path, lease_body if not credential else b"{}",
                                              credential)
            t1 = clock()
            if status == 204:
                rec.ran_out += 1
                return
            if status != 201:
                rec.errors[f"lease {status}"] += 1
                continue
            if window.inside(t1):
                rec.lease_ms.append((t1 - t0) * 1000)
                rec.requests += lease_next  # two requests a pair are counted with the pair
            lease = json.loads(body)
            if not credential:
                credential = b"Authorization: Bearer %s\r\n" % lease["worker_token"].encode()
        fields = {"submit_token": lease["submit_token"], "answer": {"closer": rng.randint(0, 1)},
                  "client_submission_id": lease["assignment_id"], "active_ms": 2500}
        if lease_next:
            fields["lease_next"] = True
        t1 = clock()
        status, body = await conn.request("POST", f"/api/v1/assignments/{lease['assignment_id']}/answer",
                                          dumps(fields), credential)
        t2 = clock()
        if status != 200:
            rec.errors[f"answer {status}"] += 1
            lease = None
            continue
        if window.inside(t2):
            rec.answer_ms.append((t2 - t1) * 1000)
            rec.pairs += 1
            rec.requests += 1 if lease_next else 2
        if not lease_next:
            lease = None
            continue
        reply = json.loads(body)
        if reply["next_status"] == "nothing_left":
            rec.ran_out += 1
            return
        lease = reply["next"]  # None after "retry": the lease route next


PROTOCOL_NAMES = {"two": "lease, answer", "next": "answer+next"}


async def trivial_client(i: int, conn: Connection, window: Window, rec: Record) -> None:
    body = dumps({"worker_id": f"c-{i}"})
    clock = time.perf_counter
    while not window.stop:
        t0 = clock()
        status, _ = await conn.request("POST", "/echo", body)
        t1 = clock()
        if status != 200:
            rec.errors[f"echo {status}"] += 1
        elif window.inside(t1):
            rec.request_ms.append((t1 - t0) * 1000)


async def drive(ports: list[int], clients: int, warmup: float, duration: float, server_pids: list[int],
                make_worker) -> tuple[Record, dict]:
    """Run `clients` connections (split evenly over `ports`); measure over [warmup, warmup + duration]."""
    conns = [Connection(HOST, ports[i % len(ports)]) for i in range(clients)]
    await asyncio.gather(*(c.connect() for c in conns))
    window, rec = Window(), Record()
    workers = [asyncio.create_task(make_worker(i, conn, window, rec)) for i, conn in enumerate(conns)]
    await asyncio.sleep(warmup)
    meter = CpuMeter(server_pids)
    meter.start()
    window.start = time.perf_counter()
    window.end = window.start + duration
    await asyncio.sleep(duration)
    cpu = meter.stop()
    window.stop = True
    done, pending = await asyncio.wait(workers, timeout=30)
    for task in pending:
        task.cancel()
    for task in done:
        if task.exception() is not None:
            raise task.exception()
    await asyncio.gather(*(c.close() for c in conns))
    cpu["window_s"] = duration
    return rec, cpu


# ------------------------------------------------------------------------- configurations ----------
def run_ceiling(args, processes: int, tmp: Path) -> dict:
    with start_servers(ceiling_argv, processes, args.mode, tmp, f"ceiling-{processes}") as servers:
        rec, cpu = asyncio.run(drive(servers.ports, args.clients, args.warmup, args.duration, servers.pids,
                                     trivial_client))
    lat = sorted(rec.request_ms)
    return {"rps": len(lat) / args.duration, "p50": percentile(lat, 50), "p95": percentile(lat, 95),
            "p99": percentile(lat, 99), "errors": dict(rec.errors), **cpu}


# Every annotator of the bench is one address (loopback) answering at machine speed: the abuse limits, on by
# default and sized for people, would stop it in the first second. It measures the core without them.
BENCH_LIMITS = {"CROWDSET_RATE_LIMIT_PER_MINUTE": "0", "CROWDSET_ADDRESS_RATE_LIMIT_PER_MINUTE": "0",
                "CROWDSET_ADDRESS_SESSIONS_PER_MINUTE": "0", "CROWDSET_MAX_ACTIVE_LEASES_PER_ADDRESS": "0"}


# `--adaptive`: an adaptive project (2 to 5 votes a task), whose answers at a task's required votes ask the
# crowd model; run with the decision in the answer's transaction (the plain path) and as the refit job.
ADAPTIVE_POLICY = {"min_votes": 2, "max_votes": 5, "min_risk": 0.05}
AFTER_ANSWER_PATHS = {"inline": "true", "job": "false"}


def run_crowdset(args, backend: str, processes: int, tmp: Path, protocol: str = "two",
                 after_answer: str | None = None) -> dict:
    label = f"{backend}-{processes}-{protocol}" + (f"-{after_answer}" if after_answer else "")
    lease_next = protocol == "next"
    env = {**os.environ, "CROWDSET_MEDIA_ROOT": str(tmp / "media"), "CROWDSET_EXPORTS_ROOT": str(tmp / "exports"),
           **BENCH_LIMITS}
    if after_answer:
        env["CROWDSET_AFTER_ANSWER_INLINE"] = AFTER_ANSWER_PATHS[after_answer]
    with fresh_database(backend, tmp, args.postgres_url, label) as url:
        token = migrate_and_token(url)
        with start_servers(crowdset_argv(url), processes, args.mode, tmp, f"crowdset-{label}", env=env) as servers:
            pid, upload_s = make_project(servers.ports[0], token, args.tasks, args.redundancy,
                                         ADAPTIVE_POLICY if after_answer else None)
            rec, cpu = asyncio.run(drive(
                servers.ports, args.clients, args.warmup, args.duration, servers.pids,
                lambda i, conn, window, rec: annotator(i, conn, pid, "bench", window, rec, lease_next)))
    lease, answer = sorted(rec.lease_ms), sorted(rec.answer_ms)
    return {"backend": backend, "processes": processes, "protocol": protocol, "pairs_per_s": rec.pairs / args.duration,
            "requests_per_s": rec.requests / args.duration,
            "lease": [percentile(lease, q) for q in (50, 95, 99)],
            "answer": [percentile(answer, q) for q in (50, 95, 99)],
            "errors": dict(rec.errors), "ran_out": rec.ran_out, "upload_s": upload_s, "after_answer": after_answer,
            **cpu}


def adaptive_report(args, results: list[dict]) -> None:
    """`--adaptive`: the two after-answer paths side by side, per database and protocol."""
    ms = lambda v: "-" if v != v else f"{v:.0f}" if v >= 10 else f"{v:.1f}"  # noqa: E731
    print(f"\nmachine: {machine_description()}; {args.clients} clients; {args.duration:g} s window after "
          f"{args.warmup:g} s warm-up; {args.tasks} tasks; adaptive {ADAPTIVE_POLICY}; {args.rounds} round(s)\n")
    print(table(["round", "db", "protocol", "after answer", "pairs/s", "answer p50 ms", "answer p99 ms",
                 "server CPU", "errors"],
                [[r["round"] + 1, r["backend"], PROTOCOL_NAMES[r["protocol"]], r["after_answer"],
                  f"{r['pairs_per_s']:.0f}", ms(r["answer"][0]), ms(r["answer"][2]), f"{r['server_cpu']:.2f}",
                  sum(r["errors"].values())] for r in results]))


def verdict(ratio: float, worst_p99: float) -> str:
    return "ok" if ratio >= TARGET_RATIO and worst_p99 < TARGET_P99_MS else "MISSED"


def report(args, results: list[dict], ceilings: dict[tuple[int, int], dict]) -> None:
    ms = lambda v: "-" if v != v else f"{v:.0f}" if v >= 10 else f"{v:.1f}"  # noqa: E731  (nan: none measured)
    print(f"\nmachine: {machine_description()}; {args.clients} clients in one asyncio process; "
          f"{args.duration:g} s window after {args.warmup:g} s warm-up; {args.tasks} tasks, "
          f"redundancy {args.redundancy}; server processes: {args.mode}; {args.rounds} round(s)")
    print("\nCeiling (trivial FastAPI JSON POST, same uvicorn options):\n")
    per_request = lambda cpu, rate: f"{cpu / rate * 1000:.2f}" if rate else "-"  # noqa: E731
    print(table(["round", "processes", "req/s", "p50 ms", "p95 ms", "p99 ms", "client CPU", "server CPU",
                 "server CPU ms/req", "machine CPU"],
                [[r + 1, p, f"{c['rps']:.0f}", ms(c["p50"]), ms(c["p95"]), ms(c["p99"]), f"{c['client_cpu']:.2f}",
                  f"{c['server_cpu']:.2f}", per_request(c["server_cpu"], c["rps"]),
                  f"{c['machine_cpu']:.2f}/{c['cores']}"]
                 for (r, p), c in sorted(ceilings.items())]))
    print("\nLease → answer (pairs/s; latency of each request; CPU in cores; ratio to the same round's ceiling):\n")
    rows = []
    for r in results:
        ceiling = ceilings[(r["round"], r["processes"])]["rps"]
        r["ratio"] = r["pairs_per_s"] / ceiling if ceiling else float("nan")
        # answer+next leases only at a client's start (or after "retry"): often no lease in the window.
        r["worst_p99"] = max((v for v in (r["lease"][2], r["answer"][2]) if v == v), default=float("nan"))
        rows.append([r["round"] + 1, r["backend"], r["processes"], PROTOCOL_NAMES[r["protocol"]],
                     f"{r['pairs_per_s']:.0f}", f"{r['requests_per_s']:.0f}", f"{r['ratio']:.2f}",
                     "/".join(ms(v) for v in r["lease"]),
                     "/".join(ms(v) for v in r["answer"]), f"{r['client_cpu']:.2f}", f"{r['server_cpu']:.2f}",
                     per_request(r["server_cpu"], r["requests_per_s"]), f"{r['machine_cpu']:.2f}/{r['cores']}",
                     sum(r["errors"].values()) + r["ran_out"], verdict(r["ratio"], r["worst_p99"])])
    print(table(["round", "db", "processes", "requests", "pairs/s", "req/s", "pairs/ceiling", "lease p50/p95/p99 ms",
                 "answer p50/p95/p99 ms", "client CPU", "server CPU", "server CPU ms/req", "machine CPU", "errors",
                 "target"], rows))
    if args.rounds > 1:
        print(f"\nMedians over {args.rounds} rounds (min–max):\n")
        summary = []
        for key in dict.fromkeys((r["backend"], r["processes"], r["protocol"]) for r in results):
            group = [r for r in results if (r["backend"], r["processes"], r["protocol"]) == key]
            spread = lambda name, fmt, group=group: (f"{fmt(statistics.median(g[name] for g in group))} "  # noqa: E731
                                        f"({fmt(min(g[name] for g in group))}–{fmt(max(g[name] for g in group))})")
            ratio = statistics.median(g["ratio"] for g in group)
            worst = statistics.median(g["worst_p99"] for g in group)
            summary.append([*key[:2], PROTOCOL_NAMES[key[2]], spread("pairs_per_s", lambda v: f"{v:.0f}"),
                            spread("ratio", lambda v: f"{v:.2f}"),
                            spread("worst_p99", ms), verdict(ratio, worst)])
        print(table(["db", "processes", "requests", "pairs/s", "pairs/ceiling", "worst p99 ms", "target (medians)"],
                    summary))
    print(f"\ntarget: pairs/s >= {TARGET_RATIO:.0%} of the ceiling's req/s at the same process count, "
          f"p99 < {TARGET_P99_MS:.0f} ms (lease and answer)")
    for r in results:
        if r["errors"] or r["ran_out"]:
            print(f"round {r['round'] + 1}, {r['backend']} × {r['processes']} "
                  f"({PROTOCOL_NAMES[r['protocol']]}): errors {r['errors']}, "
                  f"workers out of tasks {r['ran_out']}")
    if any(r["ran_out"] for r in results):
        print("some annotators ran out of tasks: raise --tasks")


# ------------------------------------------------------------------------- profile ------------------
async def _asgi_post(app, path: str, body: bytes, headers: list | None = None) -> tuple[int, bytes]:
    """One POST through the ASGI app, no socket: what the server does per request, minus HTTP parsing."""
    scope = {"type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": "POST",
             "scheme": "http", "path": path, "raw_path": path.encode(), "query_string": b"", "root_path": "",
             "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
                         *(headers or ())],
             "client": ("127.0.0.1", 40000), "server": (HOST, 80), "state": {}}
    messages = [{"type": "http.request", "body": body, "more_body": False}]
    status, chunks = 0, []

    async def receive():
        if messages:
            return messages.pop()
        await asyncio.sleep(3600)

    async def send(message):
        nonlocal status
        if message["type"] == "http.response.start":
            status = message["status"]
        else:
            chunks.append(message.get("body", b""))

    await app(scope, receive, send)
    return status, b"".join(chunks)


def bytes_written(engine) -> float:
    """A counter of what the database writes: PostgreSQL's WAL position; for SQLite (in this process, no
    sockets) the bytes this process passed to write(2), which are its WAL and checkpoints."""
    if engine.dialect.name == "postgresql":
        with engine.connect() as conn:
            return float(conn.exec_driver_sql("SELECT pg_current_wal_insert_lsn() - '0/0'::pg_lsn").scalar())
    with open("/proc/self/io") as io:
        return float(next(line.split()[1] for line in io if line.startswith("wchar:")))


def profile(args) -> None:
    """One process, no sockets: `clients` coroutines doing lease → answer through the ASGI app (routes,
    group commit and SQL as served), timed, then again under cProfile (the event loop's thread)."""
    import cProfile
    import pstats

    from app.clock import Clock
    from app.main import create_app
    from app.services import projects as project_svc
    from app.settings import Settings

    with tempfile.TemporaryDirectory(prefix="crowdset-bench-") as tmp:
        backend = "postgres" if args.postgres_url else "sqlite"
        with fresh_database(backend, Path(tmp), args.postgres_url, "profile") as url:
            migrate_and_token(url)
            app = create_app(Settings(database_url=url, media_root=Path(tmp) / "media",
                                      exports_root=Path(tmp) / "exports", rate_limit_per_minute=0,
                                      address_rate_limit_per_minute=0, address_sessions_per_minute=0,
                                      max_active_leases_per_address=0))
            now = Clock()()
            with app.state.sessionmaker() as session:
                project = project_svc.create_project(
                    session, name="profile", kind="pairwise_depth", redundancy=args.redundancy, lease_seconds=3600,
                    adaptive=None, instructions=None, config={}, now=now, identity="open")
                for start in range(0, args.tasks, TASK_BATCH):
                    project_svc.add_tasks(session, project,
                                          [{"external_id": f"t{i}", "payload": depth_payload(i)}
                                           for i in range(start, min(args.tasks, start + TASK_BATCH))],
                                          now)
                pid = project.id
            counter = iter(range(10**9))

            async def pair(credential: list) -> None:
                """One lease → answer as `annotator` does it over HTTP: the first lease of a client opens its
                worker's session, the later ones carry that session's token."""
                status, body = await _asgi_post(app, f"/api/v1/projects/{pid}/assignments",
                                                dumps({"worker_id": f"p{next(counter)}"}) if not credential else b"{}",
                                                credential)
                assert status == 201, (status, body[:300])
                lease = json.loads(body)
                if not credential:
                    credential.append((b"authorization", b"Bearer " + lease["worker_token"].encode()))
                status, body = await _asgi_post(app, f"/api/v1/assignments/{lease['assignment_id']}/answer",
                                                dumps({"submit_token": lease["submit_token"], "answer": {"closer": 1},
                                                       "client_submission_id": lease["assignment_id"],
                                                       "active_ms": 2500}),
                                                credential)
                assert status == 200, (status, body[:300])

            def pairs_run(pairs: int) -> int:
                return max(1, pairs // args.clients) * args.clients

            async def run(pairs: int) -> tuple[float, float, float]:
                per_client = pairs_run(pairs) // args.clients

                async def client():
                    credential: list = []
                    for _ in range(per_client):
                        await pair(credential)

                w0, c0, m0 = time.perf_counter(), time.process_time(), time.thread_time()
                await asyncio.gather(*(client() for _ in range(args.clients)))
                n = per_client * args.clients
                return ((time.perf_counter() - w0) / n, (time.process_time() - c0) / n, (time.thread_time() - m0) / n)

            async def measure():
                await run(args.clients * 2)  # warm-up: caches, prepared statements, the thread pool
                dispatcher = app.state.dispatcher
                batches, calls, retries = dispatcher.batches, dispatcher.calls, dispatcher.retries
                written = bytes_written(app.state.engine)
                timed = await run(args.profile_pairs)
                written = (bytes_written(app.state.engine) - written) / pairs_run(args.profile_pairs)
                per_batch = (dispatcher.calls - calls) / max(1, dispatcher.batches - batches)
                retried = (dispatcher.retries - retries) / max(1, dispatcher.calls - calls)
                profiler = cProfile.Profile()
                profiler.enable()
                await run(args.profile_pairs)
                profiler.disable()
                return timed, (per_batch, retried, written), profiler

            (wall, cpu, loop_cpu), (per_batch, retried, written), profiler = asyncio.run(measure())
            app.state.dispatcher.close()
            dialect = app.state.engine.dialect.name
            app.state.engine.dispose()
    print(f"\n{args.profile_pairs} lease+answer pairs by {args.clients} concurrent clients through the ASGI app, "
          f"no sockets, {args.tasks} tasks, redundancy {args.redundancy} ({dialect}):")
    print(f"  {wall * 1000:.3f} ms wall, {cpu * 1000:.3f} ms CPU per pair ({1 / wall:.0f} pairs/s); "
          f"event loop thread {loop_cpu * 1000:.3f} ms, database thread(s) {(cpu - loop_cpu) * 1000:.3f} ms; "
          f"{per_batch:.1f} requests per group commit, {retried:.2f} retries (RetryLater) per request")
    what = "WAL generated" if dialect == "postgresql" else "written by this process (WAL, checkpoints)"
    print(f"  {written / 1024:.1f} KiB a pair {what}")
    print("\ncProfile of the event loop's thread (one more round):")
    pstats.Stats(profiler).sort_stats(args.profile_sort).print_stats(args.profile_lines)


# ------------------------------------------------------------------------- round trips --------------
def round_trips(backends: list[str], postgres_url: str | None, n: int) -> list[list]:
    """Wall and CPU time of this process per statement (`SELECT` of a parameter, the row fetched), one
    at a time as the worker routes run them, and on PostgreSQL also pipelined (psycopg's pipeline mode,
    one sync for all). The CPU is what a statement costs the serving process besides the database's own
    work: on PostgreSQL the driver, the socket and the wake-up, paid per round trip."""
    rows = []
    for backend in backends:
        if backend == "sqlite":
            import sqlite3

            with tempfile.TemporaryDirectory(prefix="crowdset-rtt-") as tmp:
                conn = sqlite3.connect(Path(tmp) / "rtt.db")
                conn.execute("PRAGMA journal_mode=WAL")
                run = lambda i, conn=conn: conn.execute("SELECT ?", (i,)).fetchone()  # noqa: E731
                wall, cpu = _per_statement(run, n)
                conn.close()
            rows.append(["sqlite", n, f"{wall:.1f}", f"{cpu:.1f}", "-"])
            continue
        import psycopg
        from sqlalchemy.engine import make_url

        url = make_url(postgres_url).set(drivername="postgresql").render_as_string(hide_password=False)
        with psycopg.connect(url, autocommit=True) as conn:
            cursor = conn.cursor()
            wall, cpu = _per_statement(lambda i, cursor=cursor: cursor.execute("SELECT %s::int", (i,)).fetchone(), n)
            start = time.perf_counter()
            with conn.pipeline():
                for i in range(n):
                    cursor.execute("SELECT %s::int", (i,))
            pipelined = (time.perf_counter() - start) / n * 1e6
        rows.append(["postgres", n, f"{wall:.1f}", f"{cpu:.1f}", f"{pipelined:.1f}"])
    return rows


@contextmanager
def _admin(postgres_url: str):
    """A connection to the server's `postgres` database, outside any transaction (CREATE / DROP DATABASE)."""
    import sqlalchemy as sa

    engine = sa.create_engine(sa.engine.make_url(postgres_url).set(database="postgres"), isolation_level="AUTOCOMMIT",
                              poolclass=sa.pool.NullPool)
    try:
        with engine.connect() as conn:
            yield conn
    finally:
        engine.dispose()


def reset_statement_stats(postgres_url: str) -> str | None:
    """Start pg_stat_statements afresh; the reason it cannot be used, or None."""
    import sqlalchemy as sa

    try:
        with _admin(postgres_url) as conn:
            conn.exec_driver_sql("CREATE EXTENSION IF NOT EXISTS pg_stat_statements")
            conn.exec_driver_sql("SELECT pg_stat_statements_reset()")
    except sa.exc.DBAPIError as exc:
        return str(exc.orig).strip().splitlines()[0]
    return None


def statement_stats(postgres_url: str, limit: int = 24, min_calls: int = 100) -> list[list]:
    """The statements PostgreSQL spent most time executing since the reset (all databases: every
    configuration ran in a database of its own, dropped since), of those run at least `min_calls`
    times (which leaves out the setup's: databases created, tasks uploaded)."""
    with _admin(postgres_url) as conn:
        rows = conn.exec_driver_sql(
            "SELECT calls, mean_exec_time, total_exec_time, regexp_replace(query, '\\s+', ' ', 'g') "
            "FROM pg_stat_statements WHERE calls >= %(min_calls)s ORDER BY total_exec_time DESC LIMIT %(limit)s",
            {"limit": limit, "min_calls": min_calls}).all()
    return [[f"{calls:,}", f"{mean * 1e3:.1f}", f"{total:,.0f}", text[:110]] for calls, mean, total, text in rows]


def _per_statement(run, n: int) -> tuple[float, float]:
    for i in range(min(n, 200)):  # warm: prepared statements, caches
        run(i)
    wall, cpu = time.perf_counter(), time.process_time()
    for i in range(n):
        run(i)
    return (time.perf_counter() - wall) / n * 1e6, (time.process_time() - cpu) / n * 1e6


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--clients", type=int, default=64)
    parser.add_argument("--duration", type=float, default=15.0, help="measured seconds, after the warm-up")
    parser.add_argument("--warmup", type=float, default=3.0)
    parser.add_argument("--tasks", type=int, default=20_000)
    parser.add_argument("--redundancy", type=int, default=3)
    parser.add_argument("--rounds", type=int, default=1,
                        help="repeat the ceiling and every configuration, interleaved; the verdict is on the medians")
    parser.add_argument("--processes", help="server process counts (default 1,2; --tiny: 1)")
    parser.add_argument("--mode", choices=["ports", "workers"], default="ports")
    parser.add_argument("--backends", default=None, help="sqlite,postgres (default: sqlite, and postgres "
                                                         "when a PostgreSQL URL is given)")
    parser.add_argument("--postgres-url", default=os.environ.get("CROWDSET_TEST_POSTGRES_URL"),
                        help="default $CROWDSET_TEST_POSTGRES_URL")
    parser.add_argument("--protocols", default="two,next",
                        help="two: lease, then answer (two requests a pair); next: answer with lease_next, the "
                             "annotator page's protocol (one request a pair); default both, side by side")
    parser.add_argument("--tiny", action="store_true", help="seconds, not minutes: a smoke test")
    parser.add_argument("--profile", action="store_true", help="cProfile the service calls instead")
    parser.add_argument("--profile-pairs", type=int, default=500)
    parser.add_argument("--profile-sort", default="cumulative", help="pstats order: cumulative, tottime, ...")
    parser.add_argument("--profile-lines", type=int, default=25)
    parser.add_argument("--pg-statements", action="store_true",
                        help="after the runs, what PostgreSQL spent executing each statement (pg_stat_statements, "
                             "which the server must preload: see scripts/with-postgres.sh)")
    parser.add_argument("--adaptive", action="store_true",
                        help="instead: an adaptive project, its decisions in the answer's transaction (inline) "
                             "and as the refit job (job), side by side, one server process")
    parser.add_argument("--round-trips", action="store_true",
                        help="time one statement of each database, serial and (PostgreSQL) pipelined, instead")
    args = parser.parse_args(argv)
    if args.tiny:
        args.clients, args.duration, args.warmup, args.tasks = min(args.clients, 8), 1.0, 0.3, 3_000
        args.rounds = min(args.rounds, 2)
        args.profile_pairs = 50
    if args.profile:
        profile(args)
        return 0
    backends = (args.backends.split(",") if args.backends else
                ["sqlite", "postgres"] if args.postgres_url else ["sqlite"])
    if "postgres" in backends and not args.postgres_url:
        parser.error("postgres needs --postgres-url or $CROWDSET_TEST_POSTGRES_URL")
    if args.round_trips:
        n = 500 if args.tiny else 5_000
        print(f"One statement, {n} times (µs per statement; CPU of this process):\n")
        print(table(["db", "statements", "serial wall µs", "serial CPU µs", "pipelined wall µs"],
                    round_trips(backends, args.postgres_url, n)))
        return 0
    if args.pg_statements:
        if "postgres" not in backends:
            parser.error("--pg-statements needs PostgreSQL among --backends")
        problem = reset_statement_stats(args.postgres_url)
        if problem:
            parser.error(f"--pg-statements: {problem}")
    protocols = args.protocols.split(",")
    if not protocols or set(protocols) - set(PROTOCOL_NAMES):
        parser.error(f"--protocols: a comma-separated list of {', '.join(PROTOCOL_NAMES)}")
    processes = [int(p) for p in (args.processes or ("1" if args.tiny else "1,2")).split(",")]
    results, ceilings = [], {}
    if args.adaptive:
        with tempfile.TemporaryDirectory(prefix="crowdset-bench-") as tmp:
            for round_no in range(args.rounds):
                for backend in backends:
                    for protocol in protocols:
                        for path in AFTER_ANSWER_PATHS:
                            results.append({**run_crowdset(args, backend, 1, Path(tmp), protocol, path),
                                            "round": round_no})
                            print(f"round {round_no + 1}: {backend} ({PROTOCOL_NAMES[protocol]}, {path}): "
                                  f"{results[-1]['pairs_per_s']:.0f} pairs/s", flush=True)
        adaptive_report(args, results)
        return 0
    with tempfile.TemporaryDirectory(prefix="crowdset-bench-") as tmp:
        # Rounds interleave the ceiling and every configuration, so that a change in the machine's load
        # shows as a spread across rounds instead of biasing one configuration.
        for round_no in range(args.rounds):
            for n in processes:
                ceilings[(round_no, n)] = run_ceiling(args, n, Path(tmp))
                print(f"round {round_no + 1}: ceiling × {n}: {ceilings[(round_no, n)]['rps']:.0f} req/s", flush=True)
                for backend in backends:
                    for protocol in protocols:
                        results.append({**run_crowdset(args, backend, n, Path(tmp), protocol), "round": round_no})
                        print(f"round {round_no + 1}: {backend} × {n} ({PROTOCOL_NAMES[protocol]}): "
                              f"{results[-1]['pairs_per_s']:.0f} pairs/s "
                              f"(tasks uploaded in {results[-1]['upload_s']:.1f} s)", flush=True)
    report(args, results, ceilings)
    if args.pg_statements:
        print("\nPostgreSQL's execution time per statement, all configurations (pg_stat_statements):\n")
        print(table(["calls", "mean µs", "total ms", "statement"], statement_stats(args.postgres_url)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
