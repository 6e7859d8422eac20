"""The adaptive refit job: decide the tasks of an adaptive project that reached their required answers.

Why a job: deciding asks the project's crowd model (a fit on all its votes, then each task's posterior),
which inside the answer's transaction held the group commit (and SQLite's write lock) for as long as it
took. Now an answer that brings a task to its required answers only records it: the task stays `open`
with `answers_count == required_answers`, so no lease can take it (leasing's invariant), and the answer
queues the project's refit job, coalesced (one pending job a project, `jobs.enqueue_coalesced_in`). The
job fits the model on a read-only session (no write lock while it fits), then in one short write decides
every such task with the rule the inline path used (`redundancy.next_state`): `complete`, or one more
slot (`required_answers + 1`), and its `risk` for the risk-first order. A task is therefore never
over-leased while its decision waits; it is only not leased until the job ran (the staleness window:
docs/jobs.md). The job is idempotent: a task already decided is no longer waiting.
"""
from __future__ import annotations

from sqlalchemy import and_, exists, select
from sqlalchemy.orm import Session

from app.db import read_only_bind
from app.models import Build, Job, Project, Task
from app.statuses import BuildStatus, JobStatus, TaskStatus

#: A task whose answers reached what it requires but whose decision (complete, or one more vote) waits
#: for the refit job. Leasing sees no free slot in it.
AWAITING = and_(Task.status == TaskStatus.OPEN, Task.answers_count >= Task.required_answers)


def decide_pending(make_session, project_id: int) -> int:
    """The refit job's work: how many waiting tasks of the project it decided."""
    from app.services import adaptive, redundancy

    # The fit first, read-only: it fills the process's model cache, which the decisions below reuse.
    with make_session() as probe:
        bind = read_only_bind(probe.get_bind())
    with make_session(bind=bind) as reader:
        project = reader.get(Project, project_id)
        waiting = project is not None and reader.scalar(
            select(exists().where(Task.project_id == project_id, AWAITING))) is True
        if waiting and project.adaptive:
            adaptive.warm(reader, project)
        reader.commit()
    if not waiting:
        return 0
    with make_session() as session:
        project = session.get(Project, project_id)
        assert project is not None
        stmt = select(Task).where(Task.project_id == project_id, AWAITING).order_by(Task.id)
        if session.get_bind().dialect.name == "postgresql":
            stmt = stmt.with_for_update()  # a review changing a count meanwhile waits (it locks the task too)
        tasks = session.scalars(stmt).all()
        completed = False
        for task in tasks:
            status, required = redundancy.next_state(session, project_id, task.id, task.answers_count,
                                                     task.required_answers, adaptive=bool(project.adaptive))
            task.status, task.required_answers = status, required
            completed = completed or status == TaskStatus.COMPLETE
        if completed and project.build_id is not None:
            from app.services import builds

            session.flush()
            build = session.get(Build, project.build_id)
            if build is not None and build.status == BuildStatus.RUNNING:
                builds.request_advance(session, build)  # commits
        session.commit()
        return len(tasks)


def projects_awaiting(session: Session) -> list[int]:
    """Projects with a task waiting for its decision and no refit job pending, for the runners' sweep
    (tasks that wait without a job: adaptive redundancy turned on for a project with answers)."""
    from app.jobs import refit_key

    pending = select(Job.dedup_key).where(Job.kind == "refit", Job.status.in_((JobStatus.QUEUED, JobStatus.RUNNING)))
    keys = set(session.scalars(pending))
    out = []
    for pid, policy in session.execute(select(Project.id, Project.adaptive)):
        if policy and refit_key(pid) not in keys and session.scalar(
                select(exists().where(Task.project_id == pid, AWAITING))):
            out.append(pid)
    return out
