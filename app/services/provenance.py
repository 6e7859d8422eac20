"""Where an export comes from: the software that made it and the crowd work behind it (manifest v2).

The software is read once per process. The commit comes from `CROWDSET_COMMIT` (set it when building an image, which
has no `.git`), else from the checkout the code runs from, else it is null: never a guess."""
from __future__ import annotations

import functools
import os
import platform
import subprocess
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

from sqlalchemy import distinct, func, select
from sqlalchemy.orm import Session

from app.models import Answer, Assignment, Build, Consolidation, Project, Task, Worker
from app.services.consolidate import exclusion

#: The distributions whose versions can change an export's bytes or a consolidation's numbers.
LIBRARIES = ("numpy", "scipy", "pandas", "pyarrow", "orjson", "pydantic", "sqlalchemy", "alembic", "fastapi",
             "torch")


def crowdset_version() -> str:
    try:
        return version("crowdset")
    except PackageNotFoundError:  # run from a checkout that was never installed
        return "unknown"


@functools.cache
def commit() -> str | None:
    configured = os.environ.get("CROWDSET_COMMIT", "").strip()
    if configured:
        return configured
    root = Path(__file__).resolve().parents[2]
    if not (root / ".git").exists():
        return None
    try:
        out = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                             timeout=5, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=5, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return f"{out}-dirty" if dirty else out


@functools.cache
def software() -> dict:
    libraries = {}
    for name in LIBRARIES:
        try:
            libraries[name] = version(name)
        except PackageNotFoundError:
            libraries[name] = None
    return {"crowdset": {"version": crowdset_version(), "commit": commit()},
            "python": platform.python_version(), "libraries": libraries}


# -- how the data was collected ------------------------------------------------------------------

GOLD_POLICY_KEYS = ("gold_rate", "gold_min_accuracy", "gold_min_answers")


def _iso(value) -> str | None:
    return value.isoformat() if value is not None else None


def collection(session: Session, project_ids: list[int], runs: dict[int, Consolidation | None], *,
               raw_worker_ids: bool) -> dict:
    """The manifest's account of the crowd work behind an export: per stage its task kind, redundancy,
    instructions, gold policy and the consolidation that merged it; the workers per platform (counted,
    never named); the answers per review status and their dates; how many gold tasks."""
    stages = []
    for pid in project_ids:
        project = session.get(Project, pid)
        run = runs.get(pid)
        config = project.config or {}
        stages.append({
            "project_id": pid, "name": project.name, "stage": project.stage, "kind": project.kind,
            "redundancy": project.redundancy, "adaptive": project.adaptive, "identity": project.identity,
            "instructions": project.instructions,
            "gold_policy": {k: config[k] for k in GOLD_POLICY_KEYS if k in config},
            "pay": config.get("pay"),
            "consolidation": None if run is None else {"id": run.id, "method": run.method,
                                                       "params": exclusion.for_manifest(
                                                           session, run.params, raw_worker_ids=raw_worker_ids),
                                                       "finished_at": _iso(run.finished_at)},
        })
    in_projects = Answer.project_id.in_(project_ids)
    by_platform = dict(session.execute(
        select(Worker.source, func.count(distinct(Worker.id))).join(Answer, Answer.worker_id == Worker.id)
        .where(in_projects).group_by(Worker.source).order_by(Worker.source)).all())
    blocked = session.scalar(select(func.count(distinct(Worker.id))).join(Answer, Answer.worker_id == Worker.id)
                             .where(in_projects, Worker.blocked.is_(True))) or 0
    first, last, n_answers = session.execute(
        select(func.min(Answer.submitted_at), func.max(Answer.submitted_at), func.count(Answer.id))
        .where(in_projects)).one()
    by_status = dict(session.execute(
        select(Assignment.status, func.count(Answer.id)).join(Assignment, Assignment.id == Answer.assignment_id)
        .where(in_projects).group_by(Assignment.status).order_by(Assignment.status)).all())
    gold_tasks = session.scalar(select(func.count(Task.id)).where(Task.project_id.in_(project_ids),
                                                                   Task.is_gold.is_(True))) or 0
    flagged_fast = session.scalar(select(func.count(Answer.id)).where(in_projects, Answer.flagged_fast.is_(True))) or 0
    return {
        "stages": stages,
        "workers": {"count": sum(by_platform.values()), "by_platform": by_platform, "blocked": int(blocked),
                    "ids": "raw" if raw_worker_ids else "pseudonym"},
        "answers": {"count": int(n_answers), "by_review_status": {str(k): int(v) for k, v in by_status.items()},
                    "flagged_too_fast": int(flagged_fast),
                    "first_submitted_at": _iso(first), "last_submitted_at": _iso(last)},
        "gold": {"tasks": int(gold_tasks)},
    }


def source_facts(session: Session, project: Project) -> dict:
    """The source dataset as the build recorded it (file name, sha256, recipe and parameters, never a
    path of this machine), or the project for a project made without a build."""
    build = session.get(Build, project.build_id) if project.build_id else None
    if build is None:
        return {"project_id": project.id, "name": project.name}
    recorded = (build.state or {}).get("source") or {}
    return {"build_id": build.id, "recipe": build.recipe, "name": recorded.get("name", Path(build.source).name),
            "sha256": recorded.get("sha256"), "params": build.params}


def source_licenses(session: Session, project: Project) -> list[dict]:
    """The licences the source gave its images (COCO's `licenses`), as the build kept them."""
    build = session.get(Build, project.build_id) if project.build_id else None
    if build is None:
        return list((project.config or {}).get("licenses") or [])
    meta = (build.state or {}).get("meta") or {}
    return list(meta.get("licenses") or (meta.get("co_lsp_header") or {}).get("licenses") or [])
