"""Request and response bodies of the HTTP API (api.md is the contract for these names)."""
from __future__ import annotations

from datetime import datetime
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field


class Body(BaseModel):
    model_config = ConfigDict(extra="forbid")


class AdaptivePolicy(Body):
    min_risk: float = Field(0.02, gt=0, lt=0.5)
    min_votes: int = Field(2, ge=1, le=100)
    max_votes: int = Field(5, ge=1, le=100)


class ProjectCreate(Body):
    name: str = Field(min_length=1, max_length=200)
    kind: str = Field(min_length=1, max_length=50)
    redundancy: int = Field(3, ge=1, le=100)
    lease_seconds: int = Field(900, ge=10, le=7 * 24 * 3600)
    adaptive: AdaptivePolicy | bool | None = None
    instructions: str | None = Field(None, max_length=100_000)
    config: dict[str, Any] = Field(default_factory=dict)
    identity: Literal["invite", "prolific", "mturk", "open"] | None = Field(None, description=(
        "how workers identify: signed invitation links, Prolific (config.prolific_study_id), MTurk, or `open` "
        "(any worker_id: trials and simulations); default: the server's default_identity (`invite`)"))


class ProjectUpdate(Body):
    status: Literal["active", "paused", "retired"] | None = None
    name: str | None = Field(None, min_length=1, max_length=200)
    instructions: str | None = Field(None, max_length=100_000)
    config: dict[str, Any] | None = None
    identity: Literal["invite", "prolific", "mturk", "open"] | None = Field(None, description=(
        "how new workers identify from now on (sessions already open stay open)"))


class ProjectOut(BaseModel):
    id: int
    name: str
    kind: str
    redundancy: int
    lease_seconds: int
    adaptive: dict[str, Any] | None
    instructions: str
    config: dict[str, Any]
    status: str
    build_id: int | None
    stage: str | None
    created_at: datetime
    annotate_url: str
    identity: str


class TaskIn(Body):
    external_id: str | None = Field(None, min_length=1, max_length=200)
    payload: dict[str, Any]
    gold: dict[str, Any] | None = None


class TasksCreate(Body):
    tasks: list[TaskIn] = Field(min_length=1)


class TasksCreated(BaseModel):
    created: int
    task_ids: list[int]


class TaskOut(BaseModel):
    id: int
    external_id: str | None
    status: str
    payload: dict[str, Any]
    required_answers: int
    answers_count: int
    is_gold: bool


class TaskPage(BaseModel):
    tasks: list[TaskOut]
    next_cursor: int | None


class GoldIn(Body):
    answer: dict[str, Any]


class Progress(BaseModel):
    tasks_total: int
    tasks_complete: int
    answers_submitted: int
    leases_active: int
    workers: int


class LeaseRequest(Body):
    worker_id: str | None = Field(None, min_length=1, max_length=200, description=(
        "first contact only, in `open` projects: the worker id to open a session for (its worker token comes "
        "back in `worker_token`); with a worker credential it is ignored: the session says who the worker is"))
    source: Literal["local", "mturk", "prolific", "sim"] = Field("local", description=(
        "ignored: the project's identity mode says which platform its workers come from"))


class SessionIn(Body):
    """First contact: who the worker says they are, as the project's identity mode wants it."""
    worker_id: str | None = Field(None, max_length=400, description="`open` projects")
    invite: str | None = Field(None, max_length=400, description="`invite` projects: the invitation's token")
    PROLIFIC_PID: str | None = Field(None, max_length=400)
    STUDY_ID: str | None = Field(None, max_length=400)
    SESSION_ID: str | None = Field(None, max_length=400)
    workerId: str | None = Field(None, max_length=400, description="MTurk")
    assignmentId: str | None = Field(None, max_length=400)
    hitId: str | None = Field(None, max_length=400)


class SessionOut(BaseModel):
    worker_token: str | None = Field(None, description="the bearer credential (API clients); shown once, stored hashed")
    worker_id: str
    project_id: int
    resumed: bool = False


class InvitesIn(Body):
    count: int = Field(1, ge=1, le=10_000)
    expires_in_seconds: int | None = Field(None, ge=60, le=366 * 24 * 3600)


class InviteOut(BaseModel):
    worker_id: str
    url: str
    expires_at: datetime


class InvitesOut(BaseModel):
    invites: list[InviteOut]


class TaskForWorker(BaseModel):
    """A task as a worker receives it: no external_id (an admin's id may carry the answer)."""
    id: int
    kind: str
    payload: dict[str, Any]


class LeaseOut(BaseModel):
    assignment_id: str
    submit_token: str
    expires_at: datetime
    task: TaskForWorker
    worker_token: str | None = Field(None, description="at first contact only: the new session's worker token")


class AnswerIn(Body):
    submit_token: str = Field(min_length=1, max_length=200)
    answer: Any
    client_submission_id: str | None = Field(None, min_length=1, max_length=100)
    active_ms: int | None = Field(None, ge=0, le=7 * 24 * 3600 * 1000)
    lease_next: bool = Field(False, description="also lease this worker's next task of the project, in the same "
                                                "request (the answer stands whatever that gives)")


class AnswerOut(BaseModel):
    status: Literal["submitted"]
    receipt: str
    task_complete: bool
    duplicate: bool
    next_status: Literal["leased", "nothing_left", "retry"] | None = Field(
        None, description="with lease_next only: 'leased' (the lease is in next), 'nothing_left' (as a 204 of the "
                          "lease route) or 'retry' (lease with the lease route)")
    next: LeaseOut | None = None


class ReturnIn(Body):
    submit_token: str = Field(min_length=1, max_length=200)


class StatusOut(BaseModel):
    status: str


class WorkerOut(BaseModel):
    id: int
    worker_id: str
    source: str
    blocked: bool
    flagged: bool
    person_id: int | None = Field(None, description="the person this identity is linked to (the id of its "
                                  "lowest-numbered identity); null when linked to nobody")


class LinkIn(Body):
    worker_ids: list[int] = Field(min_length=1, max_length=1000,
                                  description="the other identities of the same person (worker ids)")


class PersonOut(BaseModel):
    person_id: int | None
    workers: list[WorkerOut]


class BlockIn(Body):
    reason: str | None = Field(None, max_length=2000)
