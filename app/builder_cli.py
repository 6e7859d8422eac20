"""`crowdset build`, `crowdset export` and `crowdset consolidate`: the dataset builder from the command line
(no server needed)."""
from __future__ import annotations

import json
import sys
from pathlib import Path

from app.cli import describe_error, example


def add_commands(subparsers) -> None:
    from app.services.builds import RECIPES

    p = subparsers.add_parser("build", help="start a dataset build from a source dataset",
                              epilog=_recipe_params_help() + "\n\n" + example(
                                  "crowdset build coco-a --source coco/instances.json --images coco/images "
                                  "--params '{\"k\": 3}'",
                                  "crowdset build lsp-relative --source lsp/joints.mat "
                                  "--params '{\"pairs_per_pose\": 3}'"))
    p.add_argument("recipe", choices=sorted(RECIPES))
    p.add_argument("--source", required=True, help="COCO JSON, pose JSON/CSV/joints.mat, or a CMDP folder")
    p.add_argument("--images", help="image folder (default: next to the source)")
    p.add_argument("--params", default="{}", help='JSON object, e.g. \'{"votes": 5, "k": 3}\'')
    p.add_argument("--database-url")
    p.add_argument("--media-root")
    p.set_defaults(func=cmd_build)

    p = subparsers.add_parser("export", help="write an export of a project (or the last stage of a build)",
                              epilog=example("crowdset export --build 1", "crowdset export --project 3 --format votes"))
    target = p.add_mutually_exclusive_group(required=True)
    target.add_argument("--project", type=int)
    target.add_argument("--build", type=int)
    p.add_argument("--format", help="default: the kind's release format (cocoa, lsp_relative, co_lsp, cmdp, votes)")
    p.add_argument("--raw-worker-ids", action="store_true",
                   help="name workers by their platform ids, not pseudonyms (recorded in the manifest)")
    p.add_argument("--database-url")
    p.add_argument("--exports-root")
    p.set_defaults(func=cmd_export)

    p = subparsers.add_parser("consolidate", help="run a consolidation of a project and print its summary",
                              epilog=example("crowdset consolidate --project 3 --method ds --exclude-suspicious",
                                             "crowdset consolidate --project 3 --exclude-workers 17,18"))
    p.add_argument("--project", type=int, required=True)
    p.add_argument("--method", help="default: the kind's own merge")
    p.add_argument("--params", default="{}", help="the method's parameters, a JSON object")
    p.add_argument("--exclude-suspicious", nargs="?", const="default", metavar="SIGNALS",
                   help="leave out the workers the sybil and collusion signals flag: shared_address and "
                        "fast_agreeing_pairs, or the comma-separated signals given (also shared_user_agent)")
    p.add_argument("--exclude-workers", metavar="IDS", help="comma-separated worker ids to leave out")
    p.add_argument("--database-url")
    p.set_defaults(func=cmd_consolidate)


def _recipe_params_help() -> str:
    """Each recipe's --params, with defaults, from the recipes themselves (app/services/builds.py)."""
    from app.services.builds import COMMON_PARAMS, RECIPES

    def line(p) -> str:
        default = "" if p.default is None else f" (default {json.dumps(p.default)})"
        return f"    {p.name}: {p.help}{default}"

    blocks = [f"  {r.name}: {r.description}\n" + "\n".join(line(p) for p in r.params) if r.params else
              f"  {r.name}: {r.description}" for r in RECIPES.values()]
    return ("--params of each recipe:\n" + "\n".join(blocks) + "\n  every recipe:\n"
            + "\n".join(line(p) for p in COMMON_PARAMS))


def _settings(args):
    from app.settings import Settings

    overrides = {k: v for k, v in (("database_url", args.database_url),
                                   ("media_root", getattr(args, "media_root", None)),
                                   ("exports_root", getattr(args, "exports_root", None))) if v}
    return Settings(**overrides)


def _session(settings):
    from app.db import make_engine, make_sessionmaker
    from app.migrate import check_schema_at_head

    engine = make_engine(settings.database_url)
    check_schema_at_head(engine)
    return make_sessionmaker(engine)


def _fail(message: str) -> int:
    print(f"crowdset: {message}", file=sys.stderr)
    return 2


def _params_object(text: str) -> dict | str:
    """`--params` as a JSON object, else the line saying what is wrong with it."""
    try:
        params = json.loads(text)
    except json.JSONDecodeError as exc:
        return f"--params is not JSON: {exc}"
    return params if isinstance(params, dict) else "--params must be a JSON object"


def cmd_build(args) -> int:
    from app.clock import utcnow
    from app.services import builds
    from app.services.errors import ServiceError

    params = _params_object(args.params)
    if isinstance(params, str):
        return _fail(params)
    from app.progress import progress

    settings = _settings(args)
    make_session = _session(settings)
    bar = None

    def copied(done: int, total: int) -> None:
        nonlocal bar
        if bar is None:
            bar = progress(desc="copying images", total=total, unit="image")
        bar.update(done - bar.n)

    with make_session() as session:
        try:
            build = builds.create_build(session, recipe_name=args.recipe, source=Path(args.source).resolve(),
                                        images=Path(args.images).resolve() if args.images else None, params=params,
                                        media_root=Path(settings.media_root), now=utcnow(), on_copied=copied)
        except ServiceError as exc:
            return _fail(describe_error(exc))
        finally:
            if bar is not None:
                bar.close()
        described = builds.describe(session, build, utcnow())
    print(json.dumps(described, indent=2, default=str))
    return 0


PROGRESS_POLL_S = 0.5


def _run_showing_progress(run, make_session, export_id: int) -> None:
    """Run the export job in a thread while a bar follows the export row's progress (what the API shows)."""
    import threading

    from app.models import Export
    from app.progress import progress

    failure: list[BaseException] = []

    def target() -> None:
        try:
            run()
        except BaseException as exc:  # noqa: BLE001 - re-raised in the calling thread
            failure.append(exc)

    worker = threading.Thread(target=target, name=f"export-{export_id}")
    worker.start()
    with progress(desc=f"export {export_id}", total=100, unit="%") as bar:
        while worker.is_alive():
            worker.join(PROGRESS_POLL_S)
            with make_session() as session:
                export = session.get(Export, export_id)
                value = round(100 * float(export.progress or 0)) if export is not None else 0
            bar.update(max(0, value - bar.n))
    if failure:
        raise failure[0]


def cmd_export(args) -> int:
    from app.clock import utcnow
    from app.models import Export
    from app.services import builds, exporting
    from app.services import projects as project_svc
    from app.services.errors import ServiceError

    settings = _settings(args)
    make_session = _session(settings)
    with make_session() as session:
        try:
            if args.build is not None:
                build = builds.get_build(session, args.build)
                project_id = build.state["stages"][-1]["project_id"]
            else:
                project_id = args.project
            project = project_svc.get_project(session, project_id)
            export = exporting.start(session, project, args.format, None, utcnow(),
                                     raw_worker_ids=args.raw_worker_ids)
        except ServiceError as exc:
            return _fail(describe_error(exc))
        export_id = export.id
    from app.jobs import JobRunner, job_for

    with make_session() as session:
        job_id = job_for(session, exporting.job_key(export_id)).id
    _run_showing_progress(lambda: JobRunner(make_session, settings).run_one(job_id),  # as a job: retried, and
                          make_session, export_id)                                   # failed with a reason
    with make_session() as session:
        export = session.get(Export, export_id)
        if export.status != "done":
            return _fail(f"export {export_id} failed: {export.error}")
        print(json.dumps({"id": export.id, "path": export.path, "manifest": export.manifest}, indent=2, default=str))
    return 0


def cmd_consolidate(args) -> int:
    """The run as a job, here (retried, failed with a reason), as the API's would be."""
    from app.clock import utcnow
    from app.jobs import JobRunner, job_for
    from app.models import Consolidation
    from app.services import consolidate
    from app.services import projects as project_svc
    from app.services.errors import ServiceError
    from app.statuses import RunStatus

    params = _params_object(args.params)
    if isinstance(params, str):
        return _fail(params)
    if args.exclude_suspicious is not None:
        params["exclude_suspicious"] = (True if args.exclude_suspicious == "default"
                                        else [s.strip() for s in args.exclude_suspicious.split(",") if s.strip()])
    if args.exclude_workers:
        try:
            params["exclude_workers"] = [int(w) for w in args.exclude_workers.split(",") if w.strip()]
        except ValueError:
            return _fail("--exclude-workers takes worker ids (integers), comma-separated")
    settings = _settings(args)
    make_session = _session(settings)
    with make_session() as session:
        try:
            run = consolidate.start(session, project_svc.get_project(session, args.project), args.method, params,
                                    utcnow())
        except ServiceError as exc:
            return _fail(describe_error(exc))
        run_id = run.id
        job_id = job_for(session, consolidate.job_key(run_id)).id
    JobRunner(make_session, settings).run_one(job_id)
    with make_session() as session:
        run = session.get(Consolidation, run_id)
        if run.status != RunStatus.DONE:
            return _fail(f"consolidation {run_id} failed: {run.error}")
        excluded = run.params.get("excluded") or {}
        print(json.dumps({"id": run.id, "method": run.method, "params": run.params,
                          "excluded_workers": excluded.get("count", 0)}, indent=2, default=str))
    return 0
