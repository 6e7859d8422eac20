"""Real `crowdset serve` processes and a simulated crowd of HTTP workers, for the reliability tests."""
from __future__ import annotations

import contextlib
import io
import os
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import sqlalchemy as sa

REPO = Path(__file__).resolve().parents[2]
PYTHON = sys.executable


ONE_ADDRESS_CROWD = {"CROWDSET_MAX_ACTIVE_LEASES_PER_ADDRESS": "0", "CROWDSET_ADDRESS_RATE_LIMIT_PER_MINUTE": "0",
                     "CROWDSET_ADDRESS_SESSIONS_PER_MINUTE": "0"}


def run_cli(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    """`crowdset ARGS` from the repository root, in this process (a CLI start cost ~1.5 s of CPU; the CLIs'
    one subprocess smoke test is tests/consolidation/test_cli.py), with `env` added for the call."""
    from app.cli import main

    out, err = io.StringIO(), io.StringIO()
    saved = dict(os.environ)
    os.environ.update(env or {})
    try:
        with contextlib.chdir(REPO), contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                code = main(list(args))
            except SystemExit as exit_:  # argparse's errors
                code = exit_.code if isinstance(exit_.code, int) else 1
    finally:
        os.environ.clear()
        os.environ.update(saved)
    return subprocess.CompletedProcess(list(args), code, out.getvalue(), err.getvalue())


def cli(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    """:func:`run_cli`, raising with its output when it fails."""
    result = run_cli(*args, env=env)
    if result.returncode != 0:
        raise AssertionError(f"crowdset {' '.join(args)} exited {result.returncode}:\n{result.stdout}\n{result.stderr}")
    return result


def migrate_and_token(database_url: str) -> str:
    """`crowdset token create` on a database the fixtures migrated already (`crowdset migrate` is covered by
    tests/service; one CLI start less per test keeps this folder fast)."""
    out = cli("token", "create", "--database-url", database_url).stdout
    return out.strip().splitlines()[-1]


class ServerProcess:
    """One `crowdset serve` subprocess on a loopback port."""

    def __init__(self, database_url: str, port: int, workdir: Path, env: dict | None = None):
        self.database_url = database_url
        self.port = port
        self.workdir = workdir
        # Every simulated person of these tests comes from one loopback address: the per-address limits (sized
        # for people on addresses of their own, docs/identity.md) are lifted; the per-worker ones stay on.
        self.env = {**ONE_ADDRESS_CROWD, **(env or {})}
        self.proc: subprocess.Popen | None = None
        self.log_path = workdir / f"server-{port}.log"

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def start(self, timeout: float = 60) -> "ServerProcess":
        media = self.workdir / "media"
        media.mkdir(parents=True, exist_ok=True)
        log = open(self.log_path, "ab")
        self.proc = subprocess.Popen(
            [PYTHON, "-m", "app.cli", "serve", "--host", "127.0.0.1", "--port", str(self.port),
             "--database-url", self.database_url, "--media-root", str(media),
             "--exports-root", str(self.workdir / "exports"), "--log-level", "warning", "--no-access-log"],
            cwd=REPO, stdout=log, stderr=subprocess.STDOUT, env={**os.environ, **self.env},
        )
        log.close()
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise AssertionError(f"server exited {self.proc.returncode}:\n{self.log()}")
            try:
                if httpx.get(f"{self.url}/healthz", timeout=2).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.1)
        raise AssertionError(f"server on port {self.port} did not start:\n{self.log()}")

    def child_pids(self) -> list[int]:
        """The server's child processes (on PostgreSQL: its database process, and multiprocessing's resource
        tracker that came with it)."""
        assert self.proc is not None
        pids = []
        for task in Path(f"/proc/{self.proc.pid}/task").iterdir():
            pids += [int(p) for p in (task / "children").read_text().split()]
        return pids

    def database_process_pids(self) -> list[int]:
        return [pid for pid in self.child_pids()
                if b"spawn_main" in Path(f"/proc/{pid}/cmdline").read_bytes()]

    def kill9(self) -> None:
        assert self.proc is not None
        os.kill(self.proc.pid, signal.SIGKILL)
        self.proc.wait(timeout=10)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")[-5000:] if self.log_path.exists() else ""


def depth_payload(i: int) -> dict:
    return {
        "image": {"url": f"/media/im{i:04d}.png", "width": 100, "height": 200},
        "keypoints": [[10.0, 20.0], [30.0, 40.0], [50.0, 60.0]],
        "keypoint_names": ["nose", "left_wrist", "right_wrist"],
        "pair": [1, 2],
    }


def create_depth_project(admin: httpx.Client, n_tasks: int, redundancy: int, lease_seconds: int = 900,
                         name: str = "load") -> int:
    r = admin.post("/api/v1/projects", json={"name": name, "kind": "pairwise_depth", "redundancy": redundancy,
                                             "lease_seconds": lease_seconds, "identity": "open"})
    assert r.status_code == 201, r.text
    pid = r.json()["id"]
    r = admin.post(f"/api/v1/projects/{pid}/tasks",
                   json={"tasks": [{"external_id": f"t{i}", "payload": depth_payload(i)} for i in range(n_tasks)]})
    assert r.status_code == 201, r.text
    return pid


@dataclass
class CrowdLog:
    """What the clients saw: acknowledged answers, leases never answered, every status and 5xx body."""

    acked: dict[str, dict] = field(default_factory=dict)  # assignment_id -> answer acknowledged with 200
    held: dict[str, dict] = field(default_factory=dict)  # assignment_id -> lease body, not answered
    statuses: Counter = field(default_factory=Counter)
    server_errors: list[str] = field(default_factory=list)
    locked_errors: list[str] = field(default_factory=list)
    transport_errors: int = 0
    lock: threading.Lock = field(default_factory=threading.Lock)

    def note(self, route: str, response: httpx.Response) -> None:
        with self.lock:
            self.statuses[(route, response.status_code)] += 1
            if response.status_code >= 500:
                self.server_errors.append(f"{route} {response.status_code}: {response.text[:300]}")
            if "database is locked" in response.text:
                self.locked_errors.append(f"{route} {response.status_code}: {response.text[:300]}")


def crowd_worker(urls: list[str], project_id: int, worker_id: str, log: CrowdLog, stop: threading.Event,
                 hold_every: int = 0, think_s: float = 0.0) -> None:
    """Lease and answer until nothing is left (204) or `stop`; every `hold_every`-th lease is kept unanswered."""
    clients = [httpx.Client(base_url=u, timeout=60) for u in urls]
    n = 0
    auth: dict[str, str] = {}  # after first contact: the worker session's token
    try:
        while not stop.is_set():
            client = clients[n % len(clients)]
            n += 1
            try:
                r = client.post(f"/api/v1/projects/{project_id}/assignments", json={"worker_id": worker_id},
                                headers=auth)
            except httpx.TransportError:
                with log.lock:
                    log.transport_errors += 1
                return
            log.note("lease", r)
            if r.status_code == 204:
                return
            if r.status_code == 409:  # "busy, try again" is an allowed answer under contention
                time.sleep(0.01)
                continue
            if r.status_code != 201:
                return
            lease = r.json()
            if "worker_token" in lease:
                auth = {"Authorization": f"Bearer {lease['worker_token']}"}
            lease["worker_auth"] = auth
            if hold_every and n % hold_every == 0:
                with log.lock:
                    log.held[lease["assignment_id"]] = lease
                return  # walks away holding the lease
            if think_s:
                time.sleep(think_s)
            body = {"submit_token": lease["submit_token"], "answer": {"closer": n % 2},
                    "client_submission_id": f"{worker_id}-{n}", "active_ms": 2500}
            try:
                a = client.post(f"/api/v1/assignments/{lease['assignment_id']}/answer", json=body, headers=auth)
            except httpx.TransportError:
                with log.lock:
                    log.transport_errors += 1
                return
            log.note("answer", a)
            if a.status_code == 200:
                with log.lock:
                    log.acked[lease["assignment_id"]] = {"answer": body["answer"], "task_id": lease["task"]["id"],
                                                         "worker_id": worker_id}
    finally:
        for c in clients:
            c.close()


def run_crowd(urls: list[str], project_id: int, n_workers: int, log: CrowdLog | None = None,
              prefix: str = "w", stop: threading.Event | None = None,
              **kwargs) -> tuple[CrowdLog, list[threading.Thread]]:
    log = log or CrowdLog()
    stop = stop or threading.Event()
    threads = [threading.Thread(target=crowd_worker, args=(urls, project_id, f"{prefix}{i}", log, stop),
                                kwargs=kwargs, daemon=True) for i in range(n_workers)]
    for t in threads:
        t.start()
    return log, threads


def join_all(threads: list[threading.Thread], timeout: float) -> None:
    deadline = time.monotonic() + timeout
    for t in threads:
        t.join(max(0.0, deadline - time.monotonic()))
    alive = [t.name for t in threads if t.is_alive()]
    assert not alive, f"{len(alive)} simulated workers still running after {timeout} s"


def check_store(database_url: str, project_id: int, acked: dict[str, dict]) -> dict:
    """The invariants every store must satisfy, read straight from the database. Returns counts."""
    engine = sa.create_engine(database_url, poolclass=sa.pool.NullPool)
    try:
        with engine.connect() as conn:
            tasks = {r.id: r for r in conn.execute(sa.text(
                "SELECT id, required_answers, answers_count, status FROM tasks WHERE project_id = :p"),
                {"p": project_id})}
            answers = conn.execute(sa.text(
                "SELECT a.assignment_id, a.task_id, a.worker_id, a.answer, s.status, s.task_id AS s_task, "
                "s.worker_id AS s_worker FROM answers a JOIN assignments s ON s.id = a.assignment_id "
                "WHERE a.project_id = :p"), {"p": project_id}).all()
            submitted_without_answer = conn.execute(sa.text(
                "SELECT count(*) FROM assignments s LEFT JOIN answers a ON a.assignment_id = s.id "
                "WHERE s.project_id = :p AND s.status IN ('submitted', 'approved') AND a.id IS NULL"),
                {"p": project_id}).scalar()
            orphans = conn.execute(sa.text(
                "SELECT count(*) FROM answers a LEFT JOIN assignments s ON s.id = a.assignment_id "
                "WHERE a.project_id = :p AND s.id IS NULL"), {"p": project_id}).scalar()
    finally:
        engine.dispose()
    import json

    per_task = Counter(a.task_id for a in answers)
    pairs = Counter((a.task_id, a.worker_id) for a in answers)
    assert all(n == 1 for n in pairs.values()), "a worker answered the same task twice"
    for task_id, n in per_task.items():
        assert n <= tasks[task_id].required_answers, f"task {task_id} has {n} answers > required"
        assert tasks[task_id].answers_count == n, \
            f"task {task_id}: answers_count {tasks[task_id].answers_count} != {n} rows"
    for task_id, task in tasks.items():
        if task_id not in per_task:
            assert task.answers_count == 0, f"task {task_id} counts answers it does not have"
    assert submitted_without_answer == 0, "submitted assignments without an answer row (half-written)"
    assert orphans == 0, "answers without an assignment"
    for a in answers:
        assert a.s_task == a.task_id and a.s_worker == a.worker_id and a.status in ("submitted", "approved")
    stored = {a.assignment_id: (json.loads(a.answer) if isinstance(a.answer, str) else a.answer) for a in answers}
    missing = [aid for aid in acked if aid not in stored]
    assert not missing, f"{len(missing)} acknowledged answers are missing, e.g. {missing[:3]}"
    wrong = [aid for aid, rec in acked.items() if stored[aid] != rec["answer"]]
    assert not wrong, f"stored answers differ from the acknowledged ones: {wrong[:3]}"
    return {"tasks": len(tasks), "answers": len(answers),
            "complete": sum(t.status == "complete" for t in tasks.values()),
            "full": sum(per_task.get(t, 0) == tasks[t].required_answers for t in tasks)}
