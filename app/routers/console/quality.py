"""The quality tab: agreement, the k-of-n curve and the kind's plots (SVG)."""
from __future__ import annotations

from fastapi import HTTPException, Request
from fastapi.responses import HTMLResponse, Response

from annotation_tasks import get_kind
from app.deps import SessionDep
from app.routers.console.common import ConsoleDep, page, router
from app.services import console_views as views
from app.services import projects as project_svc
from app.services import quality
from app.services import results as results_store


@router.get("/projects/{project_id}/quality", response_class=HTMLResponse)
def quality_page(project_id: int, request: Request, console: ConsoleDep, session: SessionDep) -> HTMLResponse:
    project = project_svc.get_project(session, project_id)
    votes = quality.votes_for(session, project)
    stats = quality.agreement(session, project, votes)
    kofn = quality.kofn_curve(session, project, votes) if get_kind(project.kind).votes_are_sets else []
    run = quality.latest_consolidation(session, project_id)
    return page(request, console, "quality.html", tab="quality", project=project, stats=stats, kofn=kofn, run=run,
                run_results=results_store.count(session, run.id) if run else 0,
                plots=quality.available_plots(project), below_chance=quality.at_or_below_chance(stats),
                skill_points=views.skill_points(session, project, run))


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
