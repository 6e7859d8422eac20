"""A simulated crowd that works through the real HTTP API (api.md, worker routes), as annotators do.

Each worker is a thread with its own skill profile (`simulator.workers`) looping lease -> think ->
answer until the server answers 204. Workers also misbehave the way people and networks do: some
leases are abandoned (returned, or simply never answered so that they expire) and some answers
are sent twice with the same `client_submission_id` (a retry after a lost response); the server
must store those once.

    crowd = Crowd("http://127.0.0.1:8000", truth_of=TruthIndex.from_sources("var/lsp"), config=CrowdConfig(n_workers=8))
    run = crowd.run_project(project_id)
    run.counts  # {"submitted": ..., "retried": ..., "returned": ..., "abandoned": ..., ...}
"""
from __future__ import annotations

import threading
import time
import zlib
from collections import Counter
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

import httpx
import numpy as np

from simulator.workers import DEFAULT_MIX, SkillProfile, answer, draw_profiles

API = "/api/v1"


@dataclass
class CrowdConfig:
    n_workers: int = 8
    mix: Mapping[str, float] = field(default_factory=lambda: dict(DEFAULT_MIX))
    seed: int = 0
    think_time_s: float = 0.0  # mean of an exponential pause before each answer
    abandon_rate: float = 0.03  # leases not answered
    abandon_return_fraction: float = 0.5  # of those, the share given back (the rest expire)
    retry_rate: float = 0.05  # answers sent twice with the same client_submission_id
    max_seconds: float = 300.0
    max_answers: int | None = None
    max_tasks_per_worker: int | None = None
    worker_prefix: str = "sim"
    profile_jitter: float = 0.15
    request_timeout_s: float = 30.0
    idle_checks: int = 3  # after a 204, come back this many times after the crowd's last lease (it may expire)
    idle_wait_s: float = 0.25


@dataclass
class Submission:
    task_id: Any
    kind: str
    worker_id: str
    skill: str
    answer: dict
    truth: Any


@dataclass
class CrowdRun:
    project_id: Any
    counts: Counter = field(default_factory=Counter)
    submissions: list[Submission] = field(default_factory=list)
    tasks: dict[Any, dict] = field(default_factory=dict)  # task id -> {kind, payload, truth}
    workers: dict[str, str] = field(default_factory=dict)  # worker id -> skill
    errors: list[str] = field(default_factory=list)
    seconds: float = 0.0


class Crowd:
    """N simulated workers answering one project (or the stage projects of a build)."""

    def __init__(self, base_url: str, truth_of: Callable[[Mapping[str, Any]], Any], config: CrowdConfig | None = None,
                 token: str | None = None, vocabulary: Mapping[str, Any] | None = None,
                 transport: httpx.BaseTransport | None = None, on_submit: Callable[[Submission], None] | None = None):
        self.base_url = base_url.rstrip("/")
        self.truth_of = truth_of
        self.config = config or CrowdConfig()
        self.vocabulary = vocabulary
        self.on_submit = on_submit
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self.client = httpx.Client(base_url=self.base_url, headers=headers, transport=transport,
                                   timeout=self.config.request_timeout_s)
        self.token = token
        rng = np.random.default_rng([self.config.seed, 0])
        self.profiles: list[SkillProfile] = draw_profiles(self.config.n_workers, self.config.mix, rng,
                                                          self.config.profile_jitter)
        self.worker_ids = [f"{self.config.worker_prefix}-{self.config.seed}-{i:03d}"
                           for i in range(self.config.n_workers)]
        self._lock = threading.Lock()
        self._tokens: dict[tuple[str, str], str] = {}  # (project, worker id) -> the session's worker token

    def close(self) -> None:
        self.client.close()

    def __enter__(self) -> "Crowd":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- one project ------------------------------------------------------------------------------
    def run_project(self, project_id: Any, deadline: float | None = None, run: CrowdRun | None = None) -> CrowdRun:
        run = run or CrowdRun(project_id)
        self._link_tasks(project_id)
        start = time.monotonic()
        deadline = deadline or start + self.config.max_seconds
        stop = threading.Event()
        threads = [threading.Thread(target=self._work, args=(i, project_id, run, deadline, stop), daemon=True,
                                    name=self.worker_ids[i]) for i in range(self.config.n_workers)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(max(deadline - time.monotonic(), 0) + self.config.request_timeout_s)
        stop.set()
        run.seconds += time.monotonic() - start
        return run

    def _link_tasks(self, project_id: Any) -> None:
        """A truth map by external id, matched to the project's task ids through the admin task listing: a
        lease carries no external id (an admin's id may carry the answer, so workers never see it)."""
        link = getattr(self.truth_of, "link_tasks", None)
        if link is None or not getattr(self.truth_of, "by_external_id", None):
            return
        if not self.token:
            raise ValueError("a truth map by external id needs an admin token: the task ids of its external ids "
                             "come from the admin task listing")
        cursor = None
        while True:
            r = self.client.get(f"{API}/projects/{project_id}/tasks",
                                params={"limit": 1000, **({} if cursor is None else {"cursor": cursor})})
            r.raise_for_status()
            page = r.json()
            link((t["id"], t.get("external_id")) for t in page["tasks"])
            cursor = page.get("next_cursor")
            if cursor is None:
                return

    def _count(self, run: CrowdRun, key: str, error: str | None = None) -> None:
        with self._lock:
            run.counts[key] += 1
            if error is not None and len(run.errors) < 50:
                run.errors.append(error)

    def _post(self, path: str, body: dict, token: str | None = None) -> httpx.Response | None:
        headers = {"Authorization": f"Bearer {token}"} if token else None
        throttled_until = time.monotonic() + 60
        attempt = 0
        while attempt < 3:
            try:
                response = self.client.post(path, json=body, headers=headers)
            except httpx.TransportError:
                time.sleep(0.05 * 2 ** attempt)
                attempt += 1
                continue
            if response.status_code == 429 and time.monotonic() < throttled_until:
                # A server's abuse limits (sized for people) slow a fast simulated crowd down: wait, try again.
                time.sleep(1.0)
                continue
            return response
        return None

    def _session(self, project_id: Any, worker_id: str, run: CrowdRun) -> str | None:
        """The worker's session in the project (first contact: our id, in an `open` project), as a worker's
        browser keeps its cookie; None when the service refuses it (counted)."""
        key = (str(project_id), worker_id)
        with self._lock:
            token = self._tokens.get(key)
        if token is not None:
            return token
        r = self._post(f"{API}/projects/{project_id}/sessions", {"worker_id": worker_id})
        if r is None or r.status_code != 201:
            status = "no response" if r is None else f"{r.status_code}: {r.text[:200]}"
            self._count(run, "session_refused", f"session {status}")
            return None
        token = r.json()["worker_token"]
        with self._lock:
            self._tokens[key] = token
        return token

    def _work(self, index: int, project_id: Any, run: CrowdRun, deadline: float, stop: threading.Event) -> None:
        cfg, profile, worker_id = self.config, self.profiles[index], self.worker_ids[index]
        # Same seed, same worker: the stream of decisions is reproducible per worker.
        rng = np.random.default_rng([cfg.seed, 1, index, zlib.crc32(str(project_id).encode())])
        with self._lock:
            run.workers[worker_id] = profile.name
        done = server_errors = idle = 0
        leases_seen = -1
        token_of_worker = self._session(project_id, worker_id, run)
        if token_of_worker is None:
            return
        while not stop.is_set() and time.monotonic() < deadline:
            if cfg.max_tasks_per_worker is not None and done >= cfg.max_tasks_per_worker:
                return
            with self._lock:
                if cfg.max_answers is not None and run.counts["submitted"] >= cfg.max_answers:
                    return
            lease = self._post(f"{API}/projects/{project_id}/assignments", {}, token_of_worker)
            if lease is None or lease.status_code >= 500:
                server_errors += 1
                self._count(run, "server_errors", f"lease: {'no response' if lease is None else lease.status_code}")
                if server_errors >= 3:
                    return
                time.sleep(0.1)
                continue
            if lease.status_code == 204:
                # A lease granted to anyone since this worker's last look may be abandoned and expire,
                # freeing a slot only this worker can still fill: the streak counts from there.
                with self._lock:
                    granted = run.counts["leased"]
                idle = 1 if granted != leases_seen else idle + 1
                leases_seen = granted
                if idle > cfg.idle_checks:
                    return
                time.sleep(min(cfg.idle_wait_s, max(deadline - time.monotonic(), 0)))
                continue
            idle = 0
            if lease.status_code == 403:
                self._count(run, "blocked")
                return
            if lease.status_code != 201:
                self._count(run, "lease_refused", f"lease {lease.status_code}: {lease.text[:200]}")
                return
            body = lease.json()
            assignment_id, token, task = body["assignment_id"], body["submit_token"], body["task"]
            self._count(run, "leased")
            truth = self.truth_of(task)
            if truth is None:
                self._count(run, "no_truth", f"no truth for task {task.get('id')} ({task.get('kind')})")
                self._post(f"{API}/assignments/{assignment_id}/return", {"submit_token": token}, token_of_worker)
                continue
            with self._lock:
                run.tasks.setdefault(task["id"], {"kind": task["kind"], "payload": task["payload"], "truth": truth})
            if rng.random() < cfg.abandon_rate:
                if rng.random() < cfg.abandon_return_fraction:
                    r = self._post(f"{API}/assignments/{assignment_id}/return", {"submit_token": token},
                                   token_of_worker)
                    self._count(run, "returned" if r is not None and r.status_code == 200 else "return_failed")
                else:
                    self._count(run, "abandoned")
                continue
            started = time.monotonic()
            if cfg.think_time_s > 0:
                time.sleep(min(rng.exponential(cfg.think_time_s), max(deadline - time.monotonic(), 0)))
            given = answer(task["kind"], task["payload"], truth, profile, rng, self.vocabulary)
            submission = {"submit_token": token, "answer": given,
                          "client_submission_id": f"{worker_id}-{assignment_id}",
                          "active_ms": int((time.monotonic() - started) * 1000)}
            tries = 2 if rng.random() < cfg.retry_rate else 1
            responses = [self._post(f"{API}/assignments/{assignment_id}/answer", submission, token_of_worker)
                         for _ in range(tries)]
            last = responses[-1]
            if last is not None and last.status_code == 200:
                sub = Submission(task["id"], task["kind"], worker_id, profile.name, given, truth)
                with self._lock:
                    run.counts["submitted"] += 1
                    run.counts["retried"] += tries - 1
                    if tries == 2 and (responses[0] is None or responses[0].status_code != 200):
                        run.counts["retry_mismatch"] += 1
                    run.submissions.append(sub)
                done += 1
                if self.on_submit is not None:
                    self.on_submit(sub)
            elif last is not None and last.status_code == 409:
                self._count(run, "late_conflict")
            elif last is not None and last.status_code == 422:
                self._count(run, "invalid_answer", f"422 for {task['kind']}: {last.text[:200]}")
            else:
                self._count(run, "answer_failed", f"answer: {'no response' if last is None else last.status_code}")

    # -- a build: its stage projects appear as earlier stages complete ------------------------------
    def run_build(self, build_id: Any, poll_s: float = 1.0) -> dict[Any, CrowdRun]:
        deadline = time.monotonic() + self.config.max_seconds
        runs: dict[Any, CrowdRun] = {}
        idle_rounds = 0
        while time.monotonic() < deadline:
            r = self.client.get(f"{API}/builds/{build_id}")
            r.raise_for_status()
            build = r.json()
            before = sum(run.counts["submitted"] for run in runs.values())
            for project_id in stage_project_ids(build):
                runs.setdefault(project_id, CrowdRun(project_id))
                self.run_project(project_id, deadline, runs[project_id])
            after = sum(run.counts["submitted"] for run in runs.values())
            if str(build.get("status", "")).lower() in {"complete", "completed", "consolidated", "done", "failed",
                                                        "exported"}:
                break
            idle_rounds = idle_rounds + 1 if after == before else 0
            if idle_rounds >= 5:
                break
            time.sleep(poll_s)
        return runs


def stage_project_ids(build: Mapping[str, Any]) -> list[Any]:
    """Project ids of a build's stages, tolerant of `stages[].project_id`, `stages[].project.id`
    and `projects[].id` / `project_ids`."""
    ids: list[Any] = []
    for stage in build.get("stages") or []:
        if isinstance(stage, Mapping):
            pid = stage.get("project_id", (stage.get("project") or {}).get("id")
                            if isinstance(stage.get("project"), Mapping) else None)
            if pid is not None:
                ids.append(pid)
    for project in build.get("projects") or []:
        ids.append(project["id"] if isinstance(project, Mapping) else project)
    ids += list(build.get("project_ids") or [])
    return list(dict.fromkeys(ids))
