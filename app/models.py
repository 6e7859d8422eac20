"""Database models (SQLAlchemy 2.0 typed ORM). Every change here needs an Alembic migration."""
from __future__ import annotations

from datetime import datetime
from typing import Any

from sqlalchemy import (
    BigInteger,
    Boolean,
    Float,
    ForeignKey,
    Index,
    Integer,
    String,
    Text,
    UniqueConstraint,
    false,
    text,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship

from annotation_tasks.review import vote_key
from app.db_types import JSONType, UTCDateTime


class Base(DeclarativeBase):
    type_annotation_map = {dict[str, Any]: JSONType, list[Any]: JSONType, Any: JSONType, datetime: UTCDateTime}


class AdminToken(Base):
    """Admin credentials; only the SHA-256 of the (high-entropy) token is stored."""

    __tablename__ = "admin_tokens"
    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(200), unique=True)
    token_hash: Mapped[str] = mapped_column(String(64), unique=True)
    created_at: Mapped[datetime]
    revoked_at: Mapped[datetime | None]


class Build(Base):
    """A recipe instance (COCO-a, LSP relative depth, ...) that owns and advances its stage projects."""

    __tablename__ = "builds"
    id: Mapped[int] = mapped_column(primary_key=True)
    recipe: Mapped[str] = mapped_column(String(100))
    source: Mapped[str] = mapped_column(Text)
    params: Mapped[dict[str, Any]] = mapped_column(default=dict)
    status: Mapped[str] = mapped_column(String(20), default="running")
    state: Mapped[dict[str, Any]] = mapped_column(default=dict)
    created_at: Mapped[datetime]
    projects: Mapped[list["Project"]] = relationship(back_populates="build", order_by="Project.id")


class Project(Base):
    __tablename__ = "projects"
    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(200))
    kind: Mapped[str] = mapped_column(String(50))
    redundancy: Mapped[int] = mapped_column(Integer, default=3)
    lease_seconds: Mapped[int] = mapped_column(Integer, default=900)
    # {"min_risk": .02, "min_votes": 2, "max_votes": 5} when redundancy is adaptive; null when fixed.
    adaptive: Mapped[dict[str, Any] | None]
    instructions: Mapped[str] = mapped_column(Text, default="")
    config: Mapped[dict[str, Any]] = mapped_column(default=dict)
    status: Mapped[str] = mapped_column(String(20), default="active")
    # How its workers identify: "invite" (signed links), "prolific", "mturk" or "open" (trials, simulations).
    identity: Mapped[str] = mapped_column(String(20), default="invite")
    build_id: Mapped[int | None] = mapped_column(ForeignKey("builds.id"))
    stage: Mapped[str | None] = mapped_column(String(100))
    created_at: Mapped[datetime]
    build: Mapped[Build | None] = relationship(back_populates="projects")


class Task(Base):
    __tablename__ = "tasks"
    __table_args__ = (
        UniqueConstraint("project_id", "external_id", name="uq_tasks_project_external"),
        Index("ix_tasks_project_status", "project_id", "status", "id"),
        # The lease's candidate query walks these in its ORDER BY and stops after a few rows.
        Index("ix_tasks_lease_order", "project_id", "status", text("answers_count DESC"), "id"),
        Index("ix_tasks_lease_order_gold", "project_id", "status", "is_gold", text("answers_count DESC"), "id"),
    )
    id: Mapped[int] = mapped_column(primary_key=True)
    project_id: Mapped[int] = mapped_column(ForeignKey("projects.id"))
    external_id: Mapped[str | None] = mapped_column(String(200))
    payload: Mapped[dict[str, Any]]
    status: Mapped[str] = mapped_column(String(20), default="open")
    # Fixed redundancy: the project's k. Adaptive: grows one vote at a time while the risk is high.
    required_answers: Mapped[int] = mapped_column(Integer)
    # Submitted answers that count (not rejected); kept in the same transaction as the answer.
    answers_count: Mapped[int] = mapped_column(Integer, default=0)
    is_gold: Mapped[bool] = mapped_column(Boolean, default=False)
    created_at: Mapped[datetime]
    # The online model's last risk of this task, machine votes included (adaptive projects; NULL: not
    # scored yet). Read by the "risk_first" lease order (app/worker_core/lease_order.py).
    risk: Mapped[float | None] = mapped_column(Float)


class MachineVote(Base):
    """A predictor's answer to a task: a vote of a worker whose source is "machine" (docs/machine-worker.md).

    Not an Answer: it takes no assignment and no slot, and never counts towards `answers_count`."""
    __tablename__ = "machine_votes"
    __table_args__ = (UniqueConstraint("task_id", "worker_id", name="uq_machine_votes_task_worker"),
                      Index("ix_machine_votes_project", "project_id", "id"))
    id: Mapped[int] = mapped_column(primary_key=True)
    project_id: Mapped[int] = mapped_column(ForeignKey("projects.id"))
    task_id: Mapped[int] = mapped_column(ForeignKey("tasks.id"))
    worker_id: Mapped[int] = mapped_column(ForeignKey("workers.id"))
    answer: Mapped[dict[str, Any]]
    score: Mapped[float | None] = mapped_column(Float)
    created_at: Mapped[datetime]


class GoldAnswer(Base):
    __tablename__ = "gold_answers"
    task_id: Mapped[int] = mapped_column(ForeignKey("tasks.id"), primary_key=True)
    answer: Mapped[dict[str, Any]]
    created_at: Mapped[datetime]


class Worker(Base):
    __tablename__ = "workers"
    __table_args__ = (UniqueConstraint("source", "external_id", name="uq_workers_source_external"),)
    id: Mapped[int] = mapped_column(primary_key=True)
    source: Mapped[str] = mapped_column(String(20))
    external_id: Mapped[str] = mapped_column(String(200))
    blocked: Mapped[bool] = mapped_column(Boolean, default=False)
    blocked_reason: Mapped[str | None] = mapped_column(Text)
    flagged: Mapped[bool] = mapped_column(Boolean, default=False)
    flag_reason: Mapped[str | None] = mapped_column(Text)
    # Last consolidation's estimate per project: {"<project_id>": {...}}.
    skill: Mapped[dict[str, Any]] = mapped_column(default=dict)
    created_at: Mapped[datetime]
    # What exports call it (app/services/pseudonyms.py): made at its first export, then kept.
    pseudonym: Mapped[str | None] = mapped_column(String(24))
    # The person this identity is linked to by an admin (app/services/persons.py, migration 0011_i26): the
    # id of the lowest-numbered identity of the group, on every identity of it; NULL for an identity alone.
    person_id: Mapped[int | None] = mapped_column(Integer, index=True)


class WorkerSession(Base):
    """A credential the service issued to one worker for one project (migration 0006_i26): the cookie of
    the pages or the bearer worker token of API clients. Only its SHA-256 is stored. One per worker and
    project, so a second client claiming the same worker id is refused instead of sharing the first's work."""

    __tablename__ = "worker_sessions"
    __table_args__ = (
        UniqueConstraint("project_id", "worker_id", name="uq_worker_sessions_project_worker"),
        Index("ix_worker_sessions_project_address", "project_id", "client_ip"),
    )
    id: Mapped[int] = mapped_column(primary_key=True)
    project_id: Mapped[int] = mapped_column(ForeignKey("projects.id"))
    worker_id: Mapped[int] = mapped_column(ForeignKey("workers.id"))
    token_hash: Mapped[str] = mapped_column(String(64), unique=True)
    client_ip: Mapped[str | None] = mapped_column(String(64))
    user_agent: Mapped[str | None] = mapped_column(String(300))
    # Prolific STUDY_ID / MTurk hitId, and Prolific SESSION_ID / MTurk assignmentId, as the platform gave them.
    platform_study: Mapped[str | None] = mapped_column(String(200))
    platform_session: Mapped[str | None] = mapped_column(String(200))
    # More sessions of this project came from this address than `max_active_leases_per_address`: its
    # leases are counted against this cap (null: a lone address, whose leases need no count).
    address_lease_cap: Mapped[int | None] = mapped_column(Integer)
    created_at: Mapped[datetime]


class PracticeAnswer(Base):
    """A worker's first answer to one practice item of a project (migration 0012_i30): the practice score
    is counted from these, and an item's expected answer is shown only once its row exists."""

    __tablename__ = "practice_answers"
    __table_args__ = (UniqueConstraint("project_id", "worker_id", "item_key", name="uq_practice_answers_worker_item"),)
    id: Mapped[int] = mapped_column(primary_key=True)
    project_id: Mapped[int] = mapped_column(ForeignKey("projects.id"))
    worker_id: Mapped[int] = mapped_column(ForeignKey("workers.id"))
    session_id: Mapped[int] = mapped_column(ForeignKey("worker_sessions.id"))
    # app/worker_core/practice.py `item_key`: the item's payload and expected answer, digested.
    item_key: Mapped[str] = mapped_column(String(32))
    item_index: Mapped[int] = mapped_column(Integer)
    answer: Mapped[dict[str, Any]]
    correct: Mapped[bool] = mapped_column(Boolean)
    created_at: Mapped[datetime]


class ServiceSecret(Base):
    """Server-side secrets shared by every process (the MTurk receipt and invitation key), made by migration."""

    __tablename__ = "service_secrets"
    name: Mapped[str] = mapped_column(String(50), primary_key=True)
    value: Mapped[str] = mapped_column(String(200))


class Assignment(Base):
    """Worker × task. leased → submitted → (approved | rejected); leased → expired | returned."""

    __tablename__ = "assignments"
    __table_args__ = (
        UniqueConstraint("task_id", "worker_id", name="uq_assignments_task_worker"),
        Index("ix_assignments_task_status", "task_id", "status"),
        Index("ix_assignments_project_status", "project_id", "status"),
        # The lease a worker holds, found without visiting the worker's past assignments (migration 0004).
        Index("ix_assignments_worker_status", "worker_id", "project_id", "status", "leased_at"),
    )
    id: Mapped[str] = mapped_column(String(32), primary_key=True)
    project_id: Mapped[int] = mapped_column(ForeignKey("projects.id"))
    task_id: Mapped[int] = mapped_column(ForeignKey("tasks.id"))
    worker_id: Mapped[int] = mapped_column(ForeignKey("workers.id"))
    status: Mapped[str] = mapped_column(String(20), default="leased")
    submit_token_hash: Mapped[str] = mapped_column(String(64))
    # The worker session that leased it: only that session may answer, return or resume it.
    session_id: Mapped[int | None] = mapped_column(ForeignKey("worker_sessions.id", name="fk_assignments_session"))
    leased_at: Mapped[datetime]
    expires_at: Mapped[datetime]
    submitted_at: Mapped[datetime | None]
    answer: Mapped["Answer | None"] = relationship(back_populates="assignment", uselist=False)


def _vote_key_of_insert(context) -> str | None:
    """An ORM or Core insert's `vote_key`, from its answer (the worker core's SQL passes its own)."""
    answer = context.get_current_parameters().get("answer")
    return None if answer is None else vote_key(answer)


class Answer(Base):
    __tablename__ = "answers"
    __table_args__ = (Index("ix_answers_project_id", "project_id", "id"),)
    id: Mapped[int] = mapped_column(primary_key=True)
    assignment_id: Mapped[str] = mapped_column(ForeignKey("assignments.id"), unique=True)
    project_id: Mapped[int] = mapped_column(ForeignKey("projects.id"))
    task_id: Mapped[int] = mapped_column(ForeignKey("tasks.id"), index=True)
    worker_id: Mapped[int] = mapped_column(ForeignKey("workers.id"), index=True)
    answer: Mapped[dict[str, Any]]
    client_submission_id: Mapped[str | None] = mapped_column(String(100))
    started_at: Mapped[datetime]
    submitted_at: Mapped[datetime]
    active_ms: Mapped[int | None] = mapped_column(Integer)
    flagged_fast: Mapped[bool] = mapped_column(Boolean, default=False)
    # `annotation_tasks.review.vote_key(answer)`: equal for answers that mean the same, so that a task's
    # disagreement is a query (the console's "disagree" results filter).
    vote_key: Mapped[str | None] = mapped_column(String(16), default=_vote_key_of_insert)
    assignment: Mapped[Assignment] = relationship(back_populates="answer")


class Consolidation(Base):
    __tablename__ = "consolidations"
    id: Mapped[int] = mapped_column(primary_key=True)
    project_id: Mapped[int] = mapped_column(ForeignKey("projects.id"), index=True)
    method: Mapped[str] = mapped_column(String(50))
    params: Mapped[dict[str, Any]] = mapped_column(default=dict)
    status: Mapped[str] = mapped_column(String(20), default="pending")
    # The per-task results are rows of `consolidation_results` (app/services/results.py).
    worker_skills: Mapped[dict[str, Any]] = mapped_column(default=dict)
    error: Mapped[str | None] = mapped_column(Text)
    created_at: Mapped[datetime]
    finished_at: Mapped[datetime | None]


class ConsolidationResult(Base):
    """One task's result of a consolidation run: `{"label": ..., "confidence": ..., ...}`, plus
    `override` (and `override_note`, `override_by`) once an author corrected it. Read and written
    through app/services/results.py only (which keeps `overridden` in step with the record)."""

    __tablename__ = "consolidation_results"
    __table_args__ = {"sqlite_with_rowid": False}  # rows are small and read by primary-key ranges
    consolidation_id: Mapped[int] = mapped_column(ForeignKey("consolidations.id"), primary_key=True)
    task_id: Mapped[int] = mapped_column(ForeignKey("tasks.id"), primary_key=True)
    result: Mapped[dict[str, Any]]
    overridden: Mapped[bool] = mapped_column(Boolean, default=False)
    # `TaskKind.confidence(result)`, kept in step by results.py: the console's "low confidence" filter
    # and its order are a query.
    confidence: Mapped[float | None] = mapped_column(Float)


class Export(Base):
    __tablename__ = "exports"
    id: Mapped[int] = mapped_column(primary_key=True)
    project_id: Mapped[int | None] = mapped_column(ForeignKey("projects.id"), index=True)
    build_id: Mapped[int | None] = mapped_column(ForeignKey("builds.id"))
    consolidation_id: Mapped[int | None] = mapped_column(ForeignKey("consolidations.id"))
    format: Mapped[str] = mapped_column(String(50))
    version: Mapped[int] = mapped_column(Integer, default=1)
    status: Mapped[str] = mapped_column(String(20), default="pending")
    progress: Mapped[float] = mapped_column(default=0.0)
    path: Mapped[str | None] = mapped_column(Text)
    manifest: Mapped[dict[str, Any]] = mapped_column(default=dict)
    error: Mapped[str | None] = mapped_column(Text)
    created_at: Mapped[datetime]
    # The zip a download serves, checked against these before it is sent (migration 0007).
    archive_bytes: Mapped[int | None] = mapped_column(BigInteger)
    archive_sha256: Mapped[str | None] = mapped_column(String(64))
    # Workers by their platform ids instead of pseudonyms: only when the admin asked (migration 0009).
    raw_worker_ids: Mapped[bool] = mapped_column(Boolean, default=False)


class Job(Base):
    """Durable background work (app/jobs): queued → running → done | failed, leased by one worker at a time.

    `dedup_key` makes enqueuing idempotent (one job per consolidation, export, stage); a lease that runs
    out without a heartbeat means its worker died: the job is taken again or ends `failed` with why."""

    __tablename__ = "jobs"
    __table_args__ = (Index("ix_jobs_claim", "status", "run_after", "id"),)
    id: Mapped[int] = mapped_column(primary_key=True)
    kind: Mapped[str] = mapped_column(String(50))
    dedup_key: Mapped[str] = mapped_column(String(200), unique=True)
    payload: Mapped[dict[str, Any]] = mapped_column(default=dict)
    status: Mapped[str] = mapped_column(String(20), default="queued")
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    max_attempts: Mapped[int] = mapped_column(Integer, default=3)
    run_after: Mapped[datetime]
    lease_owner: Mapped[str | None] = mapped_column(String(100))
    lease_expires_at: Mapped[datetime | None]
    progress: Mapped[float] = mapped_column(Float, default=0.0)
    error: Mapped[str | None] = mapped_column(Text)
    created_at: Mapped[datetime]
    started_at: Mapped[datetime | None]
    finished_at: Mapped[datetime | None]
    # A coalesced job asked for again while it ran: run it once more when it ends (migration 0011).
    rerun: Mapped[bool] = mapped_column(Boolean, default=False, server_default=false())


class Backup(Base):
    """A backup of the whole database, written by a job (app/backup.py): the file under a temporary name
    renamed into place, then its manifest (size, sha256); `done` only after both (migration 0011)."""

    __tablename__ = "backups"
    id: Mapped[int] = mapped_column(primary_key=True)
    status: Mapped[str] = mapped_column(String(20), default="pending")
    path: Mapped[str | None] = mapped_column(Text)
    manifest: Mapped[dict[str, Any]] = mapped_column(default=dict)
    error: Mapped[str | None] = mapped_column(Text)
    created_at: Mapped[datetime]
    finished_at: Mapped[datetime | None]


class DatabaseIdentity(Base):
    """One random id per database (made by migration 0007): an exports root is claimed by one database."""

    __tablename__ = "database_identity"
    id: Mapped[str] = mapped_column(String(36), primary_key=True)


class TaskProblem(Base):
    """A worker's report that a task cannot be answered (its image did not load, ...); the report gave the
    assignment back, so the task went to someone else (migration 0008_i30_task_problems)."""

    __tablename__ = "task_problems"
    __table_args__ = (Index("ix_task_problems_project", "project_id", "id"),)
    id: Mapped[int] = mapped_column(primary_key=True)
    project_id: Mapped[int] = mapped_column(ForeignKey("projects.id"))
    task_id: Mapped[int] = mapped_column(ForeignKey("tasks.id"))
    worker_id: Mapped[int] = mapped_column(ForeignKey("workers.id"))
    assignment_id: Mapped[str] = mapped_column(String(32))
    problem: Mapped[str] = mapped_column(String(40))
    detail: Mapped[str | None] = mapped_column(Text)
    created_at: Mapped[datetime]
