"""The lifecycle states of every stored row, one enum per table.

They are `StrEnum`s so a member equals the string stored in the database and written into SQL templates:
`TaskStatus.OPEN == "open"`. Compare and assign with the members, never with bare strings."""

from enum import StrEnum


class BuildStatus(StrEnum):
    RUNNING = "running"
    CONSOLIDATED = "consolidated"


class ProjectStatus(StrEnum):
    ACTIVE = "active"
    PAUSED = "paused"
    RETIRED = "retired"


class TaskStatus(StrEnum):
    OPEN = "open"
    COMPLETE = "complete"


class AssignmentStatus(StrEnum):
    LEASED = "leased"
    SUBMITTED = "submitted"
    APPROVED = "approved"
    REJECTED = "rejected"
    RETURNED = "returned"
    EXPIRED = "expired"


class RunStatus(StrEnum):
    """A consolidation's or an export's run."""

    PENDING = "pending"
    RUNNING = "running"
    DONE = "done"
    FAILED = "failed"


class JobStatus(StrEnum):
    QUEUED = "queued"
    RUNNING = "running"
    DONE = "done"
    FAILED = "failed"


#: The states of an answer that fill one of its task's `required_answers` slots (and count in
#: `Task.answers_count`): submitted, or approved on review. A rejected answer frees its slot.
SLOT_FILLING = (AssignmentStatus.SUBMITTED, AssignmentStatus.APPROVED)


def fills_a_slot(status):
    """Whether an answer in `status` fills a slot of its task: a bool for a value, an SQL condition
    for a column (`fills_a_slot(Assignment.status)`)."""
    if isinstance(status, str):
        return status in SLOT_FILLING
    return status.in_(SLOT_FILLING)


def counts_as_vote(status, worker_blocked):
    """Whether an answer moves a consolidated label: it fills a slot and its worker is not blocked (a
    blocked worker's answers keep their slots and stay stored, but never vote). A bool for values,
    an SQL condition for columns (`counts_as_vote(Assignment.status, Worker.blocked)`)."""
    if isinstance(status, str):
        return status in SLOT_FILLING and not worker_blocked
    from sqlalchemy import and_

    return and_(status.in_(SLOT_FILLING), worker_blocked.is_(False))
