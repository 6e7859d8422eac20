"""A tiny stand-in for the worker routes of api.md, served by uvicorn on a free loopback port."""
from __future__ import annotations

import secrets
import threading
import time
from pathlib import Path

import pytest
import uvicorn
from fastapi import FastAPI, Header, HTTPException, Response
from pydantic import BaseModel

SHARED = Path(__file__).resolve().parents[2] / ".." / "shared"
VVN_PATH = SHARED / "data" / "vvn" / "visual_verbnet_beta2015_ids.json"
ADMIN_TOKEN = "fake-admin-token"


@pytest.fixture(scope="session")
def vvn_path() -> Path:
    return VVN_PATH


class SessionIn(BaseModel):
    worker_id: str


class LeaseIn(BaseModel):
    worker_id: str | None = None
    source: str | None = None


class AnswerIn(BaseModel):
    submit_token: str
    answer: dict
    client_submission_id: str | None = None
    active_ms: int | None = None


class ReturnIn(BaseModel):
    submit_token: str


def _check(kind: str, payload: dict, answer: dict) -> None:
    """Just enough of each kind's answer contract to catch a simulator that sends nonsense."""
    ok = True
    if kind == "pairwise_depth":
        ok = answer.keys() == {"closer"} and answer["closer"] in (0, 1)
    elif kind == "orientation":
        ok = answer.keys() == {"angle_deg"} and 0 <= answer["angle_deg"] < 360
    elif kind == "portrait_reorder":
        ids = [p["portrait_id"] for p in payload["portraits"]]
        ok = sorted(answer.get("order", [])) == sorted(ids) and len(set(answer["order"])) == len(ids)
    elif kind == "coco_a_interactions":
        cands = {c["ann_id"] for c in payload["candidates"]}
        inter = answer.get("interactions", [])
        ok = set(inter) <= cands and len(set(inter)) == len(inter) and not (answer.get("occluded") and inter)
    if not ok:
        raise HTTPException(422, f"invalid answer for {kind}: {answer}")


class FakeService:
    """Fixed redundancy, leases that expire, idempotent answers, per api.md's worker routes; leases carry no
    external id, the admin task listing (`admin_token`) does."""

    admin_token = ADMIN_TOKEN

    def __init__(self, tasks: list[dict], redundancy: int = 3, lease_seconds: float = 0.3):
        self.tasks = {i + 1: {"id": i + 1, **t} for i, t in enumerate(tasks)}
        self.redundancy = redundancy
        self.lease_seconds = lease_seconds
        self.assignments: dict[int, dict] = {}
        self.answers: dict[str, dict] = {}  # client_submission_id -> stored answer
        self.posts = 0
        self.sessions: dict[str, str] = {}  # worker token -> worker id
        self.lock = threading.Lock()
        self.app = self._app()

    def _used(self, task_id: int, now: float) -> int:
        return sum(1 for a in self.assignments.values() if a["task_id"] == task_id and
                   (a["state"] == "submitted" or (a["state"] == "leased" and a["expires"] > now)))

    def _app(self) -> FastAPI:
        app = FastAPI()

        @app.post("/api/v1/projects/{project_id}/sessions", status_code=201)
        async def open_session(project_id: int, body: SessionIn):
            with self.lock:
                if body.worker_id in self.sessions.values():
                    raise HTTPException(409, "that worker has a session already")
                token = "csw_" + secrets.token_hex(8)
                self.sessions[token] = body.worker_id
                return {"worker_token": token, "worker_id": body.worker_id, "project_id": project_id}

        @app.post("/api/v1/projects/{project_id}/assignments", status_code=201)
        async def lease(project_id: int, body: LeaseIn, authorization: str = Header("")):
            with self.lock:
                worker_id = self.sessions.get(authorization.removeprefix("Bearer "))
                if worker_id is None:
                    raise HTTPException(401, "a worker credential is required")
                body = LeaseIn(worker_id=worker_id)
                now = time.monotonic()
                for task in self.tasks.values():
                    mine = any(a["task_id"] == task["id"] and a["worker_id"] == body.worker_id
                               for a in self.assignments.values())
                    if not mine and self._used(task["id"], now) < self.redundancy:
                        aid = len(self.assignments) + 1
                        token = secrets.token_hex(8)
                        self.assignments[aid] = {"task_id": task["id"], "worker_id": body.worker_id, "token": token,
                                                 "state": "leased", "expires": now + self.lease_seconds}
                        return {"assignment_id": aid, "submit_token": token, "expires_at": "later",
                                "task": {"id": task["id"], "kind": task["kind"], "payload": task["payload"]}}
            return Response(status_code=204)

        @app.get("/api/v1/projects/{project_id}/tasks")
        async def list_tasks(project_id: int, limit: int = 100, cursor: int = 0, authorization: str = Header("")):
            """The admin task listing (ids and external ids), paged as the service pages it."""
            if authorization != f"Bearer {ADMIN_TOKEN}":
                raise HTTPException(401, "an admin token is required")
            listed = [t for t in self.tasks.values() if t["id"] > cursor][:limit]
            more = len(listed) == limit and listed[-1]["id"] < max(self.tasks)
            return {"tasks": [{"id": t["id"], "external_id": t.get("external_id"), "payload": t["payload"]}
                              for t in listed], "next_cursor": listed[-1]["id"] if more else None}

        @app.post("/api/v1/assignments/{aid}/answer")
        async def answer(aid: int, body: AnswerIn, authorization: str = Header("")):
            with self.lock:
                self.posts += 1
                a = self.assignments.get(aid)
                if a is not None and self.sessions.get(authorization.removeprefix("Bearer ")) != a["worker_id"]:
                    raise HTTPException(403, "another worker's assignment")
                if a is None or a["token"] != body.submit_token:
                    raise HTTPException(403, "wrong submit token")
                if body.client_submission_id in self.answers:
                    return {"status": "submitted"}
                task = self.tasks[a["task_id"]]
                _check(task["kind"], task["payload"], body.answer)
                if a["state"] != "leased":
                    raise HTTPException(409, "assignment not leased")
                if a["expires"] <= time.monotonic() and self._used(task["id"], time.monotonic()) >= self.redundancy:
                    raise HTTPException(409, "lease expired and the slot is taken")
                a["state"] = "submitted"
                self.answers[body.client_submission_id or f"a{aid}"] = {"task_id": task["id"], "answer": body.answer,
                                                                         "worker_id": a["worker_id"]}
                return {"status": "submitted"}

        @app.post("/api/v1/assignments/{aid}/return")
        async def give_back(aid: int, body: ReturnIn):
            with self.lock:
                a = self.assignments.get(aid)
                if a is None or a["token"] != body.submit_token:
                    raise HTTPException(403, "wrong submit token")
                a["state"] = "returned"
            return {"status": "returned"}

        return app


@pytest.fixture
def fake_service():
    """The FakeService class (test modules cannot import conftest under --import-mode=importlib)."""
    return FakeService


@pytest.fixture
def serve():
    """serve(FakeService) -> base URL; the server stops at the end of the test."""
    servers = []

    def start(service: FakeService) -> str:
        # Port 0 through uvicorn itself: a socket bound by hand misses uvicorn's TCP_NODELAY
        # and every response then waits ~40 ms for a delayed ACK.
        server = uvicorn.Server(uvicorn.Config(service.app, host="127.0.0.1", port=0, log_level="warning",
                                               lifespan="off"))
        thread = threading.Thread(target=server.run, daemon=True)
        thread.start()
        deadline = time.monotonic() + 10
        while not server.started and time.monotonic() < deadline:
            time.sleep(0.01)
        servers.append((server, thread))
        return f"http://127.0.0.1:{server.servers[0].sockets[0].getsockname()[1]}"

    yield start
    for server, thread in servers:
        server.should_exit = True
        thread.join(5)
