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
