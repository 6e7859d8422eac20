"""The admin console: server-rendered pages over the same services as the JSON API.

Every page needs a console session (the login form trades the admin token for a cookie, see
app/console_auth.py); without one it redirects to the login page. Every POST checks the session's
CSRF token. Long work (consolidation, export) runs as in the API: started here, finished in the
background, with its status on the page.
"""
from __future__ import annotations

import json
import math
from collections import defaultdict
from datetime import datetime
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, BackgroundTasks, Depends, Form, HTTPException, Query, Request
from fastapi.responses import FileResponse, HTMLResponse, RedirectResponse, Response
from sqlalchemy import select
from sqlalchemy.orm import Session

from annotation_tasks import get_kind, vvn
from app import console_auth as auth
from app import jobs
from app.deps import ClockDep, SessionDep
from app.models import Answer, Assignment, Build, Consolidation, Export, GoldAnswer, Project, Task, Worker
from app.services import consolidate, exporting, quality
from app.services import projects as project_svc
from app.services import results as results_store
from app.services.predictions import machine_votes
from app.templating import templates

router = APIRouter(prefix="/admin", include_in_schema=False)

PAGE_SIZE = 50
STATUS_ACTIONS = {"start": "active", "pause": "paused", "retire": "retired"}


def _session_or_login(request: Request) -> auth.ConsoleSession:
    found = auth.current_session(request)
    if found is None:
        raise auth.login_redirect(request)
    return found


ConsoleDep = Annotated[auth.ConsoleSession, Depends(_session_or_login)]


async def _checked_post(request: Request, console: ConsoleDep) -> auth.ConsoleSession:
    form = await request.form()
    auth.check_csrf(console, form.get(auth.CSRF_FIELD))
    return console


PostDep = Annotated[auth.ConsoleSession, Depends(_checked_post)]


def _secure(request: Request) -> bool:
    return bool(request.app.state.settings.secure_cookies)


def _page(request: Request, console: auth.ConsoleSession | None, name: str, status_code: int = 200,
          **context: Any) -> HTMLResponse:
    context.update(console=console, csrf_field=auth.CSRF_FIELD,
                   csrf_token=console.csrf_token if console else None, path=request.url.path)
    return templates.TemplateResponse(request, f"admin/{name}", context, status_code=status_code)


def _back(url: str) -> RedirectResponse:
    return RedirectResponse(url, status_code=303)


def _json(value: Any) -> str:
    return json.dumps(value, indent=2, sort_keys=True, ensure_ascii=False)


# ---------------------------------------------------------------- login

def _login_page(request: Request, next: str | None, error: str | None, status_code: int = 200) -> HTMLResponse:
    token = auth.login_csrf_value(request)
    page = _page(request, None, "login.html", status_code=status_code, next=auth.safe_next(next), error=error,
                 login_csrf=token)
    auth.set_login_csrf(page, token, _secure(request))
    return page


@router.get("/login", response_class=HTMLResponse)
def login_form(request: Request, next: str | None = None) -> HTMLResponse:
    return _login_page(request, next, None)


@router.post("/login", response_class=HTMLResponse)
def login(request: Request, token: Annotated[str, Form(max_length=500)] = "",
          csrf_token: Annotated[str, Form(max_length=200)] = "",
          next: Annotated[str, Form(max_length=2000)] = "") -> Response:
    auth.check_login_csrf(request, csrf_token)
    token = token.strip()
    if not token or auth.find_admin(request, token) is None:
        return _login_page(request, next, "That is not a valid admin token (or it was revoked).", status_code=401)
    response = _back(auth.safe_next(next))
    auth.start_session(response, token, _secure(request))
    return response


@router.post("/logout")
def logout(request: Request, console: PostDep) -> Response:
    response = _back("/admin/login")
    auth.end_session(response, _secure(request))
    return response


# ---------------------------------------------------------------- builds and projects

def _project_card(session: Session, project: Project, now: datetime) -> dict[str, Any]:
    pace = quality.project_pace(session, project, now)
    return {"project": project, "pace": pace, "eta": quality.format_duration(pace["eta_seconds"]),
            "policy": quality.redundancy_policy(project)}


@router.get("", response_class=HTMLResponse, include_in_schema=False)
@router.get("/", response_class=HTMLResponse)
def overview(request: Request, console: ConsoleDep, session: SessionDep, clock: ClockDep) -> HTMLResponse:
    now = clock()
    builds = []
    for build in session.scalars(select(Build).order_by(Build.id.desc())):
        stages = [{**_project_card(session, p, now), "stage": p.stage} for p in build.projects]
        builds.append({"build": build, "stages": stages,
                       "stage_index": (build.state or {}).get("stage_index", 0)})
    loose = [_project_card(session, p, now)
             for p in session.scalars(select(Project).where(Project.build_id.is_(None)).order_by(Project.id))]
    from app.models import Job

    recent_jobs = list(session.scalars(select(Job).order_by(Job.id.desc()).limit(20)))
    return _page(request, console, "overview.html", builds=builds, projects=loose, jobs=recent_jobs)


@router.get("/projects/{project_id}", response_class=HTMLResponse)
def project_page(project_id: int, request: Request, console: ConsoleDep, session: SessionDep,
                 clock: ClockDep) -> HTMLResponse:
    project = project_svc.get_project(session, project_id)
    card = _project_card(session, project, clock())
    runs = list(session.scalars(select(Consolidation).where(Consolidation.project_id == project_id)
                                .order_by(Consolidation.id.desc()).limit(20)))
    result_counts = results_store.counts(session, [r.id for r in runs])
    exports_ = list(session.scalars(select(Export).where(Export.project_id == project_id)
                                    .order_by(Export.id.desc())))
    formats = sorted({exporting.FORMAT_OF_KIND.get(project.kind), "votes"} - {None})
    return _page(request, console, "project.html", tab="overview", card=card, project=project, runs=runs,
                 result_counts=result_counts, exports=exports_,
                 methods=sorted(consolidate.methods_for(project.kind)),
                 default_method=get_kind(project.kind).default_method, formats=formats,
                 kind_title=get_kind(project.kind).title)


@router.post("/projects/{project_id}/status")
def set_status(project_id: int, console: PostDep, session: SessionDep,
               action: Annotated[str, Form()]) -> Response:
    if action not in STATUS_ACTIONS:
        raise HTTPException(422, f"action must be one of {sorted(STATUS_ACTIONS)}")
    project = project_svc.get_project(session, project_id)
    project.status = STATUS_ACTIONS[action]
    session.commit()
    return _back(f"/admin/projects/{project_id}")


@router.post("/projects/{project_id}/consolidations")
def run_consolidation(project_id: int, request: Request, background: BackgroundTasks, console: PostDep,
                      session: SessionDep, clock: ClockDep, method: Annotated[str, Form(max_length=50)] = "",
                      params: Annotated[str, Form(max_length=5000)] = "") -> Response:
    project = project_svc.get_project(session, project_id)
    try:
        parsed = json.loads(params) if params.strip() else {}
    except json.JSONDecodeError as exc:
        raise HTTPException(422, f"parameters are not valid JSON: {exc}") from None
    if not isinstance(parsed, dict):
        raise HTTPException(422, "parameters must be a JSON object")
    run = consolidate.start(session, project, method or None, parsed, clock(),
                            job_delay=jobs.start_delay(request.app.state))
    job_id = jobs.job_for(session, consolidate.job_key(run.id)).id
    session.commit()
    background.add_task(jobs.run_here, request.app.state, job_id)
    return _back(f"/admin/projects/{project_id}")


# ---------------------------------------------------------------- workers

def _skill_text(skill: Any) -> str:
    if skill is None:
        return "–"
    if isinstance(skill, dict):
        return ", ".join(f"{k} {v:.2f}" if isinstance(v, (int, float)) else f"{k} {v}"
                         for k, v in sorted(skill.items()))
    if isinstance(skill, (int, float)):
        return f"{skill:.2f}"
    return str(skill)


@router.get("/projects/{project_id}/workers", response_class=HTMLResponse)
def workers_page(project_id: int, request: Request, console: ConsoleDep, session: SessionDep) -> HTMLResponse:
    project = project_svc.get_project(session, project_id)
    rows = project_svc.worker_stats(session, project)
    for row in rows:
        row["skill_text"] = _skill_text(row["skill"])
    rows.sort(key=lambda r: (-r["answers"], r["worker_id"]))
    return _page(request, console, "workers.html", tab="workers", project=project, workers=rows)


@router.post("/workers/{worker_id}/block")
def block_worker(worker_id: int, console: PostDep, session: SessionDep,
                 reason: Annotated[str, Form(max_length=2000)] = "",
                 next: Annotated[str, Form(max_length=2000)] = "") -> Response:
    project_svc.set_worker_blocked(session, worker_id, True, reason or "blocked in the console")
    return _back(auth.safe_next(next or f"/admin/workers/{worker_id}"))


@router.post("/workers/{worker_id}/unblock")
def unblock_worker(worker_id: int, console: PostDep, session: SessionDep,
                   next: Annotated[str, Form(max_length=2000)] = "") -> Response:
    project_svc.set_worker_blocked(session, worker_id, False)
    return _back(auth.safe_next(next or f"/admin/workers/{worker_id}"))


@router.get("/workers/{worker_id}", response_class=HTMLResponse)
def worker_page(worker_id: int, request: Request, console: ConsoleDep, session: SessionDep,
                project: int | None = None) -> HTMLResponse:
    worker = session.get(Worker, worker_id)
    if worker is None:
        raise HTTPException(404, f"worker {worker_id} not found")
    stmt = (select(Answer, Assignment.status, Project.name, Project.kind)
            .join(Assignment, Assignment.id == Answer.assignment_id)
            .join(Project, Project.id == Answer.project_id)
            .where(Answer.worker_id == worker_id).order_by(Answer.id.desc()).limit(500))
    if project is not None:
        stmt = stmt.where(Answer.project_id == project)
    answers = []
    for answer, status, project_name, kind in session.execute(stmt):
        answers.append({"answer": answer, "status": status, "project_name": project_name, "kind": kind,
                        "seconds": _seconds(answer), "summary": summarize_answer(kind, answer.answer)})
    skills = {pid: _skill_text(s) for pid, s in sorted((worker.skill or {}).items())}
    return _page(request, console, "worker.html", worker=worker, answers=answers, skills=skills,
                 project_filter=project, keypoint_errors=_keypoint_errors(session, worker_id, project))


def _keypoint_errors(session: Session, worker_id: int, project_id: int | None) -> list[dict]:
    """Per keypoints project, the worker's gold answers diagnosed as pose-estimation errors (what kind
    of mistake a worker makes says more than one accuracy figure: swapped sides can be taught)."""
    from annotation_tasks.keypoints import COCO_KEYPOINT_NAMES
    from evaluation.diagnosis import LABELS, worker_error_counts
    from exports.coco_keypoints import polygon_area

    stmt = (select(Answer.project_id, Answer.task_id, Answer.answer)
            .join(Project, Project.id == Answer.project_id)
            .join(GoldAnswer, GoldAnswer.task_id == Answer.task_id)
            .where(Answer.worker_id == worker_id, Project.kind == "keypoints").order_by(Answer.id))
    if project_id is not None:
        stmt = stmt.where(Answer.project_id == project_id)
    answers_by_project: dict[int, list[dict]] = defaultdict(list)
    for pid, task_id, answer in session.execute(stmt):
        answers_by_project[pid].append({"person_id": task_id, "keypoints": answer["keypoints"]})
    out = []
    for pid, answers in sorted(answers_by_project.items()):
        gold = {}
        for task, gold_answer in session.execute(select(Task, GoldAnswer.answer)
                                                 .join(GoldAnswer, GoldAnswer.task_id == Task.id)
                                                 .where(Task.project_id == pid)):
            payload = task.payload
            if list(payload.get("keypoint_names") or COCO_KEYPOINT_NAMES) != list(COCO_KEYPOINT_NAMES):
                continue  # the OKS constants are COCO's: other skeletons have none
            bbox = payload["bbox"]
            image = payload["image"]
            gold[task.id] = {"image_id": image.get("coco_image_id", image["url"]),
                             "keypoints": gold_answer["keypoints"],
                             "area": polygon_area(payload["segmentation"]) if payload.get("segmentation")
                             else bbox[2] * bbox[3]}
        counts = worker_error_counts([a for a in answers if a["person_id"] in gold], gold)
        if not counts["n_answers"]:
            continue
        placed = sum(counts[label] for label in LABELS)
        out.append({"project": session.get(Project, pid), "counts": counts, "placed": placed,
                    "share": {label: counts[label] / placed for label in LABELS} if placed else {}})
    return out


# ---------------------------------------------------------------- quality

@router.get("/projects/{project_id}/quality", response_class=HTMLResponse)
def quality_page(project_id: int, request: Request, console: ConsoleDep, session: SessionDep) -> HTMLResponse:
    project = project_svc.get_project(session, project_id)
    votes = quality.votes_for(session, project)
    stats = quality.agreement(session, project, votes)
    kofn = quality.kofn_curve(session, project, votes) if get_kind(project.kind).answer_type in ("set", "multilabel") \
        else []
    run = quality.latest_consolidation(session, project_id)
    return _page(request, console, "quality.html", tab="quality", project=project, stats=stats, kofn=kofn, run=run,
                 run_results=results_store.count(session, run.id) if run else 0,
                 plots=quality.available_plots(project))


@router.get("/projects/{project_id}/plots/{name}.svg")
def plot(project_id: int, name: str, console: ConsoleDep, session: SessionDep) -> Response:
    project = project_svc.get_project(session, project_id)
    svg = quality.plot_svg(session, project, name)
    if svg is None:
        raise HTTPException(404, f"project {project_id} has no plot {name!r}")
    # matplotlib styles its SVG inline; as an <img> it runs no script, so inline styles are harmless here.
    return Response(svg, media_type="image/svg+xml", headers={
        "Content-Security-Policy": "default-src 'none'; style-src 'unsafe-inline'; frame-ancestors 'none'",
        "Cache-Control": "no-store"})


# ---------------------------------------------------------------- results

OVERRIDE_HINTS = {"binary": '{"label": 1}', "set": '{"object_ids": [12, 34], "occluded": false}',
                  "multilabel": '{"action_votes": {"18": 3}}', "angle": '{"angle_avg": 90.0}',
                  "ranking": '{"consensus_order": ["p1", "p2"]}'}


def _seconds(answer: Answer) -> float:
    """Active time on the task when the page measured it, else the time from lease to submit."""
    if answer.active_ms is not None:
        return answer.active_ms / 1000
    return (answer.submitted_at - answer.started_at).total_seconds()

def _part_name(payload: dict | None, which: int) -> str:
    names = (payload or {}).get("keypoint_names") or []
    pair = (payload or {}).get("pair") or [0, 1]
    if which in (0, 1) and len(pair) == 2 and len(names) > max(pair):
        return names[pair[which]].replace("_", " ")
    return f"part {which + 1}"


def summarize_answer(kind: str, answer: dict | None, payload: dict | None = None) -> str:
    if not answer:
        return "–"
    answer_type = get_kind(kind).answer_type
    if answer_type == "binary" and "closer" in answer:
        return f"{_part_name(payload, int(answer['closer']))} closer"
    if answer_type == "set":
        return "occluded" if answer.get("occluded") else \
            ("objects " + ", ".join(map(str, answer.get("interactions", []))) if answer.get("interactions") else "none")
    if answer_type == "multilabel":
        names = vvn.actions_by_id()
        actions = [names[a].name if a in names else str(a) for a in answer.get("visual_actions", [])]
        return ", ".join(actions) or "no action"
    if answer_type == "angle" and "angle_deg" in answer:
        return f"{float(answer['angle_deg']):.0f}°"
    if answer_type == "ranking":
        return " < ".join(map(str, answer.get("order", [])))
    return json.dumps(answer, sort_keys=True)[:120]


def summarize_result(kind: str, result: dict | None, payload: dict | None = None) -> str:
    if not result:
        return "–"
    merged = {**result, **result.get("override", {})}
    answer_type = get_kind(kind).answer_type
    if answer_type == "binary" and merged.get("label") is not None:
        return f"{_part_name(payload, int(merged['label']))} closer"
    if answer_type == "set":
        if merged.get("occluded"):
            return "occluded"
        objects = merged.get("object_ids", [])
        return ("objects " + ", ".join(map(str, objects))) if objects else "no interaction"
    if answer_type == "multilabel":
        names = vvn.actions_by_id()
        n = merged.get("n_votes") or 0
        kept = [int(a) for a, c in (merged.get("action_votes") or {}).items() if n and c * 2 > n]
        return ", ".join(names[a].name if a in names else str(a) for a in kept) or "no majority action"
    if answer_type == "angle" and merged.get("angle_avg") is not None:
        return f"{merged['angle_avg']:.0f}° ± {merged.get('angle_dev', 0):.0f}°"
    if answer_type == "ranking" and merged.get("consensus_order"):
        return " < ".join(map(str, merged["consensus_order"]))
    return json.dumps({k: v for k, v in merged.items() if k != "override"}, sort_keys=True)[:120]


def _task_answers(session: Session, project_id: int, task_ids: list[int] | None = None) -> dict[int, list[dict]]:
    stmt = (select(Answer, Worker, Assignment.status).join(Worker, Worker.id == Answer.worker_id)
            .join(Assignment, Assignment.id == Answer.assignment_id)
            .where(Answer.project_id == project_id).order_by(Answer.id))
    if task_ids is not None:
        stmt = stmt.where(Answer.task_id.in_(task_ids))
    out: dict[int, list[dict]] = defaultdict(list)
    for answer, worker, status in session.execute(stmt):
        out[answer.task_id].append({"answer": answer, "worker": worker, "status": status,
                                    "counted": status in ("submitted", "approved") and not worker.blocked})
    return out


@router.get("/projects/{project_id}/results", response_class=HTMLResponse)
def results_page(project_id: int, request: Request, console: ConsoleDep, session: SessionDep,
                 show: str = Query("all", pattern="^(all|low|disagree|overridden)$"),
                 threshold: float = Query(quality.LOW_CONFIDENCE, ge=0, le=1),
                 page: int = Query(1, ge=1)) -> HTMLResponse:
    project = project_svc.get_project(session, project_id)
    run = quality.latest_consolidation(session, project_id)
    results = results_store.as_dict(session, run.id) if run else {}
    answers = _task_answers(session, project_id)
    tasks = list(session.scalars(select(Task).where(Task.project_id == project_id).order_by(Task.id)))
    rows = []
    for task in tasks:
        counted = [a["answer"].answer for a in answers.get(task.id, []) if a["counted"]]
        result = results.get(str(task.id))
        confidence = quality.result_confidence(result)
        split = quality.disagreement(project.kind, counted)
        row = {"task": task, "n_answers": len(counted), "result": result, "confidence": confidence,
               "disagreement": split, "overridden": bool(result and "override" in result),
               "summary": summarize_result(project.kind, result, task.payload)}
        if show == "low" and not (confidence is not None and confidence < threshold):
            continue
        if show == "disagree" and not split > 0:
            continue
        if show == "overridden" and not row["overridden"]:
            continue
        rows.append(row)
    if show in ("low", "disagree"):
        rows.sort(key=lambda r: (r["confidence"] if r["confidence"] is not None else 2, -r["disagreement"]))
    pages = max(1, math.ceil(len(rows) / PAGE_SIZE))
    shown = rows[(page - 1) * PAGE_SIZE: page * PAGE_SIZE]
    return _page(request, console, "results.html", tab="results", project=project, run=run, rows=shown, total=len(rows),
                 show=show, threshold=threshold, page=page, pages=pages)


@router.get("/projects/{project_id}/tasks/{task_id}", response_class=HTMLResponse)
def task_page(project_id: int, task_id: int, request: Request, console: ConsoleDep,
              session: SessionDep) -> HTMLResponse:
    project = project_svc.get_project(session, project_id)
    task = session.get(Task, task_id)
    if task is None or task.project_id != project_id:
        raise HTTPException(404, f"task {task_id} not found in project {project_id}")
    run = quality.latest_consolidation(session, project_id)
    result = results_store.get(session, run.id, task_id) if run else None
    answers = _task_answers(session, project_id, [task_id]).get(task_id, [])
    for a in answers:
        a["summary"] = summarize_answer(project.kind, a["answer"].answer, task.payload)
        a["seconds"] = _seconds(a["answer"])
    gold = session.get(GoldAnswer, task_id)
    machine = [{"worker": f"machine:{name}", "summary": summarize_answer(project.kind, answer, task.payload),
                "score": score} for _, name, answer, score in machine_votes(session, project_id, task_id)]
    scene = build_scene(project.kind, task.payload, [a["answer"].answer for a in answers if a["counted"]], result)
    base = {k: v for k, v in (result or {}).items() if k not in ("override", "override_note", "override_by")}
    return _page(request, console, "task.html", tab="results", project=project, task=task, run=run, result=result,
                 result_json=_json(base) if result else None,
                 override_json=_json(result["override"]) if result and "override" in result else "",
                 summary=summarize_result(project.kind, result, task.payload),
                 confidence=quality.result_confidence(result), answers=answers, scene=scene, machine=machine,
                 gold=gold, gold_summary=summarize_answer(project.kind, gold.answer, task.payload) if gold else None,
                 override_hint=OVERRIDE_HINTS.get(get_kind(project.kind).answer_type, '{"label": 1}'),
                 payload_json=_json(task.payload))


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
    return _back(f"/admin/projects/{project_id}/tasks/{task_id}")


# ---------------------------------------------------------------- scenes (a task as the annotator saw it)

GREEN, PINK, BLUE, WHITE, YELLOW = "#1f9d55", "#e0489b", "#2f6db5", "#ffffff", "#f0b400"


def media_href(url: str | None) -> str | None:
    """The same rule as the task page: media root paths, or http(s) URLs; nothing else."""
    if not url:
        return None
    if url.startswith(("http://", "https://")):
        return url
    if ":" in url.split("/")[0]:
        return None
    return url if url.startswith("/") else f"/media/{url}"


def _polygon_points(region: dict) -> list[str]:
    polys = region.get("segmentation") or []
    if polys:
        return [" ".join(f"{x:.1f},{y:.1f}" for x, y in zip(p[0::2], p[1::2])) for p in polys]
    x, y, w, h = region["bbox"]
    return [f"{x:.1f},{y:.1f} {x + w:.1f},{y:.1f} {x + w:.1f},{y + h:.1f} {x:.1f},{y + h:.1f}"]


def build_scene(kind: str, payload: dict, answers: list[dict], result: dict | None) -> dict[str, Any]:
    """Shapes to draw over the task's image: the payload as shown, the votes, the consolidated result."""
    image = payload.get("image") or {}
    width, height = image.get("width", 640), image.get("height", 480)
    # Marks keep about the same size on screen whatever the image's resolution.
    scale = max(width, height) / 420.0
    scene: dict[str, Any] = {"width": width, "height": height, "href": media_href(image.get("url")),
                             "polygons": [], "circles": [], "texts": [], "lines": [], "legend": [],
                             "portraits": [], "dial": None}
    merged = {**(result or {}), **((result or {}).get("override") or {})}
    answer_type = get_kind(kind).answer_type
    n = len(answers)
    if answer_type == "binary":
        points = payload.get("keypoints", [])
        names = payload.get("keypoint_names", [])
        pair = payload.get("pair", [0, 1])
        votes = [sum(1 for a in answers if a.get("closer") == i) for i in (0, 1)]
        for i, colour in zip((0, 1), (GREEN, PINK)):
            x, y = points[pair[i]]
            chosen = merged.get("label") == i
            scene["circles"].append({"x": x, "y": y, "r": 11 * scale, "stroke": colour, "fill": "none",
                                     "width": (5 if chosen else 3) * scale})
            scene["texts"].append({"x": x + 12 * scale, "y": y + 4 * scale, "size": 16 * scale, "fill": colour,
                                   "text": f"{votes[i]}/{n}"})
            label = names[pair[i]].replace("_", " ") if len(names) > pair[i] else f"part {i + 1}"
            scene["legend"].append({"colour": colour, "text": f"{label}: {votes[i]} of {n} votes"
                                    + (" — consolidated" if chosen else "")})
    elif answer_type in ("set", "multilabel"):
        subject = payload.get("subject")
        if subject:
            for pts in _polygon_points(subject):
                scene["polygons"].append({"points": pts, "stroke": BLUE, "fill": BLUE, "opacity": 0.45,
                                          "width": 3 * scale})
            scene["legend"].append({"colour": BLUE, "text": f"subject {subject.get('ann_id')}"})
        if answer_type == "set":
            kept = set(merged.get("object_ids", []))
            for cand in payload.get("candidates", []):
                clicks = sum(1 for a in answers if cand["ann_id"] in a.get("interactions", []))
                colour = GREEN if cand["ann_id"] in kept else WHITE
                for pts in _polygon_points(cand):
                    scene["polygons"].append({"points": pts, "stroke": colour, "fill": GREEN if clicks else "none",
                                              "opacity": 0.12 + 0.5 * clicks / max(n, 1) if clicks else 0,
                                              "width": (3 if colour == GREEN else 1.5) * scale})
                x, y = cand["bbox"][0], cand["bbox"][1]
                scene["texts"].append({"x": x + 3 * scale, "y": y + 14 * scale, "size": 15 * scale, "fill": YELLOW,
                                       "text": f"{cand.get('category', '')} {clicks}/{n}"})
            scene["legend"].append({"colour": GREEN, "text": "kept by the consolidation (fill: share of clicks)"})
            scene["legend"].append({"colour": WHITE, "text": "candidate not kept"})
        else:
            obj = payload.get("object")
            if obj:
                for pts in _polygon_points(obj):
                    scene["polygons"].append({"points": pts, "stroke": GREEN, "fill": GREEN, "opacity": 0.3,
                                              "width": 2 * scale})
                scene["legend"].append({"colour": GREEN, "text": f"object: {obj.get('category', obj.get('ann_id'))}"})
    elif answer_type == "angle":
        box = payload.get("bbox")
        if box:
            for pts in _polygon_points({"bbox": box}):
                scene["polygons"].append({"points": pts, "stroke": BLUE, "fill": "none", "opacity": 0,
                                          "width": 2 * scale})
        def ray(angle: float, length: float) -> tuple[float, float]:
            # 0 = facing the camera (down on the dial, towards the viewer), 90 = facing the image's right.
            rad = math.radians(angle)
            return 100 + length * math.sin(rad), 100 + length * math.cos(rad)

        dial = {"rays": [], "mean": None}
        for a in answers:
            if "angle_deg" in a:
                x, y = ray(float(a["angle_deg"]), 80)
                dial["rays"].append({"x": x, "y": y, "text": f"{float(a['angle_deg']):.0f}°"})
        if merged.get("angle_avg") is not None:
            x, y = ray(float(merged["angle_avg"]), 88)
            dial["mean"] = {"x": x, "y": y, "text": f"{merged['angle_avg']:.0f}°"}
        scene["dial"] = dial
    elif answer_type == "ranking":
        order = merged.get("consensus_order") or [p["portrait_id"] for p in payload.get("portraits", [])]
        by_id = {str(p["portrait_id"]): p for p in payload.get("portraits", [])}
        agreement = merged.get("position_agreement") or []
        for i, pid in enumerate(order):
            p = by_id.get(str(pid), {})
            scene["portraits"].append({"id": pid, "href": media_href(p.get("url")), "position": i + 1,
                                       "agreement": agreement[i] if i < len(agreement) else None})
        scene["href"] = None
    return scene


# ---------------------------------------------------------------- exports

@router.get("/exports", response_class=HTMLResponse)
def exports_page(request: Request, console: ConsoleDep, session: SessionDep) -> HTMLResponse:
    rows = session.execute(select(Export, Project.name).outerjoin(Project, Project.id == Export.project_id)
                           .order_by(Export.id.desc())).all()
    projects = list(session.scalars(select(Project).order_by(Project.id)))
    return _page(request, console, "exports.html", exports=[{"export": e, "project_name": n} for e, n in rows],
                 projects=projects)


@router.post("/projects/{project_id}/exports")
def create_export(project_id: int, request: Request, background: BackgroundTasks, console: PostDep,
                  session: SessionDep, clock: ClockDep, format: Annotated[str, Form(max_length=50)] = "",
                  consolidation_id: Annotated[str, Form(max_length=20)] = "") -> Response:
    project = project_svc.get_project(session, project_id)
    run_id = int(consolidation_id) if consolidation_id.strip().isdigit() else None
    export = exporting.start(session, project, format or None, run_id, clock(),
                             job_delay=jobs.start_delay(request.app.state))
    job_id = jobs.job_for(session, exporting.job_key(export.id)).id
    session.commit()
    background.add_task(jobs.run_here, request.app.state, job_id)
    return _back(f"/admin/exports/{export.id}")


@router.get("/exports/{export_id}", response_class=HTMLResponse)
def export_page(export_id: int, request: Request, console: ConsoleDep, session: SessionDep) -> HTMLResponse:
    export = exporting.get(session, export_id)
    project = session.get(Project, export.project_id) if export.project_id else None
    return _page(request, console, "export.html", export=export, project=project,
                 job=jobs.job_for(session, exporting.job_key(export.id)),
                 manifest_json=_json(export.manifest) if export.manifest else None)


@router.get("/exports/{export_id}/download")
def download_export(export_id: int, console: ConsoleDep, session: SessionDep) -> FileResponse:
    export = exporting.get(session, export_id)
    path = Path(exporting.zip_file(export))
    return FileResponse(path, media_type="application/zip", filename=f"{export.format}-v{export.version}.zip")
