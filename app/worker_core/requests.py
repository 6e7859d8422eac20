"""The typed requests the group commit queues and the replies the core gives back.

A request says everything its operation needs (nothing is read from positional arguments), and pickles,
so that the same object goes to the database process (`db_process.py`) unchanged.
"""
from __future__ import annotations

import json
import random
from dataclasses import dataclass
from datetime import datetime
from enum import StrEnum
from typing import Any

from app.statuses import AssignmentStatus


@dataclass(frozen=True)
class LeaseRequest:
    """One worker session asking for its next task of a project (`leasing.lease_in`). `rng` decides the
    gold mix for a test; a request with one goes one at a time, never into a batch."""
    project_id: int
    credential_hash: str | None
    now: datetime
    rng: random.Random | None = None


@dataclass(frozen=True)
class AnswerRequest:
    """One answer (`answering.answer_in`); with `lease_next`, the worker's next lease of the same project in
    the same transaction (`answering.answer_and_lease_next`). `credential_hash`: the digest of the worker
    token presented, or of each (a browser's session cookies)."""
    assignment_id: str
    submit_token: str
    answer: Any
    client_submission_id: str | None
    active_ms: int | None
    now: datetime
    min_seconds_on_task: float | None = 0.0  # None: each kind's own threshold (annotation_tasks/pacing.py)
    credential_hash: str | tuple[str, ...] | None = None
    lease_next: bool = False


@dataclass(frozen=True)
class SessionClaim:
    """Who a client says it is at first contact, already normalised and (invitations) verified by the web
    layer: the identity mode it came through, the platform's ids, and where it came from."""
    mode: str  # "open", "invite", "prolific" or "mturk"
    external_id: str
    platform_study: str | None = None  # Prolific STUDY_ID, MTurk hitId
    platform_session: str | None = None  # Prolific SESSION_ID, MTurk assignmentId
    client_ip: str | None = None
    user_agent: str | None = None


@dataclass(frozen=True)
class SessionRequest:
    """First contact (`sessions.open_session_in`): a claim to open a worker session of a project with."""
    project_id: int
    claim: SessionClaim
    now: datetime
    address_lease_cap: int = 0


WorkerRequest = LeaseRequest | AnswerRequest | SessionRequest


@dataclass
class Lease:
    assignment_id: str
    submit_token: str
    expires_at: datetime
    task_id: int
    kind: str
    payload_json: str  # the stored JSON text, passed through to the response without a parse
    project_id: int
    external_id: str | None = None  # the admin's id of the task: never sent to a worker (routers/assignments.py)

    @property
    def payload(self) -> dict[str, Any]:
        return json.loads(self.payload_json)


@dataclass
class SubmitResult:
    status: str
    receipt: str
    task_complete: bool
    duplicate: bool = False
    project_id: int | None = None
    build_id: int | None = None
    worker: tuple[str, str] | None = None  # (source, external id) of the worker who answered
    credential_hash: str | None = None  # the session that answered (its next lease is that session's)
    # The task reached its required answers under adaptive redundancy: the refit job decides it.
    awaiting_decision: bool = False
    gold_worker_id: int | None = None  # a gold task's answer: this worker's gold check is queued

    @classmethod
    def stored(cls, task_complete: bool, **fields) -> SubmitResult:
        return cls(AssignmentStatus.SUBMITTED, "", task_complete, **fields)


class NextStatus(StrEnum):
    """An answer's `next_status` when it asked for the worker's next task."""
    LEASED = "leased"  # the lease is in `next`
    NOTHING_LEFT = "nothing_left"  # the project has nothing more for them, or is not active
    RETRY = "retry"  # no slot could be taken in this transaction: lease with the lease route


@dataclass
class NextLease:
    """What an answer that asked for the worker's next task got (`lease` when `status` is LEASED)."""
    status: NextStatus
    lease: Lease | None = None


@dataclass
class SessionOpened:
    worker_token: str
    token_hash: str
    worker_id: int
    external_id: str
