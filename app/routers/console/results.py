"""The results tab (paginated in SQL), a task's page (every answer over its image) and corrections."""
from __future__ import annotations

import json
from typing import Annotated

from fastapi import Form, HTTPException, Query, Request
from fastapi.responses import HTMLResponse, Response

from annotation_tasks import get_kind
from app.deps import ClockDep, SessionDep
from app.models import Task
from app.routers.console.common import PAGE_SIZE, ConsoleDep, FormValuesDep, PostDep, back, page, router, to_json
from app.services import console_views as views
from app.services import projects as project_svc
from app.services import quality
from app.services import results as results_store
from app.services.predictions import machine_votes


@router.get("/projects/{project_id}/results", response_class=HTMLResponse)
def results_page(project_id: int, request: Request, console: ConsoleDep, session: SessionDep,
                 show: str = Query("all", pattern="^(all|low|disagree|overridden)$"),
                 threshold: float = Query(quality.LOW_CONFIDENCE, ge=0, le=1),
                 page_number: int = Query(1, ge=1, alias="page")) -> HTMLResponse:
    project = project_svc.get_project(session, project_id)
    run = quality.latest_consolidation(session, project_id)
    shown = views.results_page(session, project, run, show=show, threshold=threshold, page=page_number,
                               page_size=PAGE_SIZE)
    return page(request, console, "results.html", tab="results", project=project, run=run, rows=shown.rows,
                total=shown.total, show=show, threshold=threshold, page=shown.page, pages=shown.pages)


@router.get("/projects/{project_id}/tasks/{task_id}", response_class=HTMLResponse)
def task_page(project_id: int, task_id: int, request: Request, console: ConsoleDep,
              session: SessionDep) -> HTMLResponse:
    project = project_svc.get_project(session, project_id)
    task = session.get(Task, task_id)
    if task is None or task.project_id != project_id:
        raise HTTPException(404, f"task {task_id} not found in project {project_id}")
    review = views.task_review(session, project, task)
    result = review["result"]
    kind = get_kind(project.kind)
    machine = [{"worker": f"machine:{name}", "summary": kind.answer_summary(answer, task.payload), "score": score}
               for _, name, answer, score in machine_votes(session, project_id, task_id)]
    forms = views.answer_forms(project, task, result, review["gold"].answer if review["gold"] else None)
    return page(request, console, "task.html", tab="results", project=project, task=task, **review, **forms,
                machine=machine,
                result_json=to_json(results_store.without_override(result)) if result else None,
                override_json=to_json(result["override"]) if result and "override" in result else "",
                payload_json=to_json(task.payload))


@router.post("/projects/{project_id}/tasks/{task_id}/override")
def override(project_id: int, task_id: int, console: PostDep, session: SessionDep,
             action: Annotated[str, Form()] = "save", result: Annotated[str, Form(max_length=100_000)] = "",
             note: Annotated[str, Form(max_length=2000)] = "") -> Response:
    """An author correction, stored as the API stores it: `override` in the last run's result of the task."""
    run = quality.latest_consolidation(session, project_id)
    if run is None or results_store.get(session, run.id, task_id) is None:
        raise HTTPException(409, "this task has no consolidated result to correct: run a consolidation first")
    if action == "save":
        try:
            value = json.loads(result)
        except json.JSONDecodeError as exc:
            raise HTTPException(422, f"the corrected result is not valid JSON: {exc}") from None
        if not isinstance(value, dict) or not value:
            raise HTTPException(422, "the corrected result must be a non-empty JSON object, e.g. {\"label\": 1}")
        results_store.set_override(session, run.id, task_id, value, note=note.strip() or None,
                                   by=console.admin_name, fresh=True)
    elif action == "clear":
        results_store.clear_override(session, run.id, task_id)
    else:
        raise HTTPException(422, "action must be save or clear")
    session.commit()
    return back(f"/admin/projects/{project_id}/tasks/{task_id}")


def _task(session, project_id: int, task_id: int) -> tuple:
    project = project_svc.get_project(session, project_id)
    task = session.get(Task, task_id)
    if task is None or task.project_id != project_id:
        raise HTTPException(404, f"task {task_id} not found in project {project_id}")
    return project, task


@router.post("/projects/{project_id}/tasks/{task_id}/correction")
def correction(project_id: int, task_id: int, console: PostDep, session: SessionDep, values: FormValuesDep,
               note: Annotated[str, Form(max_length=2000)] = "") -> Response:
    """An author correction from the kind's form: the answer is checked as a worker's would be, and the
    record fields it replaces are stored as the API stores a correction."""
    project, task = _task(session, project_id, task_id)
    views.correct_result(session, project, task, values, note=note.strip() or None, by=console.admin_name)
    return back(f"/admin/projects/{project_id}/tasks/{task_id}")


@router.post("/projects/{project_id}/tasks/{task_id}/gold")
def gold(project_id: int, task_id: int, console: PostDep, session: SessionDep, clock: ClockDep,
         values: FormValuesDep, action: Annotated[str, Form()] = "save") -> Response:
    """Mark the task gold with the form's answer (as `PUT .../gold` does), or make it an ordinary task."""
    project, task = _task(session, project_id, task_id)
    if action == "save":
        project_svc.set_gold(session, project, task_id, views.posted_answer(project, task, values), clock())
    elif action == "remove":
        project_svc.remove_gold(session, project, task_id)
    else:
        raise HTTPException(422, "action must be save or remove")
    return back(f"/admin/projects/{project_id}/tasks/{task_id}")
