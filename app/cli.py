"""`crowdset` command line: migrate, serve, tokens, and the commands of the domain packages."""
from __future__ import annotations

import argparse
import importlib
import logging
import os
import secrets
import sys

from app.clock import utcnow


def _database_url(args) -> str:
    from app.settings import Settings

    return args.database_url or Settings().database_url


def cmd_migrate(args) -> int:
    from app.migrate import upgrade_to_head

    url = _database_url(args)
    head = upgrade_to_head(url)
    print(f"database at revision {head}: {_display_url(url)}")
    return 0


def _display_url(url: str) -> str:
    from sqlalchemy.engine import make_url

    return make_url(url).render_as_string(hide_password=True)


def cmd_serve(args) -> int:
    import uvicorn

    from app.migrate import SchemaNotAtHead

    if args.database_url:
        os.environ["CROWDSET_DATABASE_URL"] = args.database_url
    if args.media_root:
        os.environ["CROWDSET_MEDIA_ROOT"] = args.media_root
    if args.exports_root:
        os.environ["CROWDSET_EXPORTS_ROOT"] = args.exports_root
    if args.no_job_worker:
        os.environ["CROWDSET_JOB_WORKER"] = "false"
    os.environ.setdefault("CROWDSET_FREEZE_GC", "true")
    os.environ.setdefault("CROWDSET_CONFIGURE_LOGGING", "true")  # each process's root logger: log_format
    # PostgreSQL: each serving process's batches in a database process of its own, where a core is left for it.
    os.environ.setdefault("CROWDSET_DISPATCH_PROCESS", "true" if args.workers < (os.cpu_count() or 1) else "false")
    try:
        from app.main import create_app

        create_app().state.engine.dispose()  # fail here, with the message, not inside a worker process
    except SchemaNotAtHead as exc:
        print(f"crowdset serve: {exc}", file=sys.stderr)
        return 2
    # uvicorn's own log config off: its records go through the app's handler (request ids, `log_format`);
    # the access lines are the app's (`crowdset.access`, with route template, status and duration).
    logging.getLogger("crowdset.access").disabled = args.no_access_log
    # uvicorn's proxy headers off: it would believe X-Forwarded-For and -Proto from any local peer; the app
    # believes them from `trusted_proxies` only (app/identity.py).
    uvicorn.run("app.main:create_app", factory=True, host=args.host, port=args.port, workers=args.workers,
                log_level=args.log_level, access_log=False, log_config=None, proxy_headers=False)
    return 0


def cmd_worker(args) -> int:
    """Run jobs until SIGTERM or Ctrl-C: the job being run goes back to the queue, untouched."""
    import signal

    from app.db import make_engine, make_sessionmaker
    from app.jobs import JobRunner, Stopping
    from app.migrate import check_schema_at_head
    from app.settings import Settings

    overrides = {k: v for k, v in (("database_url", args.database_url), ("media_root", args.media_root),
                                   ("exports_root", args.exports_root)) if v}
    if args.lease_seconds:
        overrides["job_lease_seconds"] = args.lease_seconds
    if args.poll_seconds:
        overrides["job_poll_seconds"] = args.poll_seconds
    settings = Settings(**overrides)
    engine = make_engine(settings.database_url)
    check_schema_at_head(engine)
    from app.observability import configure_logging
    from app.settings import Settings

    configure_logging(Settings().log_format, args.log_level)
    runner = JobRunner(make_sessionmaker(engine), settings)

    def stop(signum, _frame):
        raise Stopping(signal.Signals(signum).name)

    signal.signal(signal.SIGTERM, stop)
    print(f"crowdset worker {runner.owner}: running jobs from {engine.url.render_as_string(hide_password=True)}",
          flush=True)
    try:
        if args.once:
            while runner.run_one() is not None:
                pass
        else:
            runner.run_forever()
    except (Stopping, KeyboardInterrupt):
        pass
    finally:
        engine.dispose()
        for job_id in runner.ran:
            print(f"ran job {job_id}", flush=True)
    return 0


def _session(args):
    from app.db import make_engine, make_sessionmaker
    from app.migrate import check_schema_at_head

    engine = make_engine(_database_url(args))
    check_schema_at_head(engine)
    return make_sessionmaker(engine)()


def cmd_token_create(args) -> int:
    from app.tokens import create_token

    name = args.name or f"admin-{secrets.token_hex(3)}"
    with _session(args) as session:
        try:
            token = create_token(session, name, utcnow())
        except ValueError as exc:
            print(f"crowdset token create: {exc}", file=sys.stderr)
            return 2
    print(f"created admin token {name!r} (shown once; store it safely):")
    print(token)
    return 0


def cmd_token_revoke(args) -> int:
    from app.tokens import revoke_token

    with _session(args) as session:
        if not revoke_token(session, args.name, utcnow()):
            print(f"crowdset token revoke: no token named {args.name!r}", file=sys.stderr)
            return 1
    print(f"revoked admin token {args.name!r}")
    return 0


def cmd_invite(args) -> int:
    """Invitation links of an `invite` project, one person each, written as CSV (worker_id, url, expires_at)."""
    import csv

    from app.main import signing_key
    from app.services.errors import ServiceError
    from app.services.invites import issue_invites
    from app.settings import Settings

    settings = Settings(**({"database_url": args.database_url} if args.database_url else {}))
    with _session(args) as session:
        try:
            invites = issue_invites(session, args.project, args.count, signing_key(settings, session.get_bind()),
                                    utcnow(), int(args.days * 24 * 3600))
        except ServiceError as exc:
            print(f"crowdset invite: {exc.detail}", file=sys.stderr)
            return 2
    base = args.base_url.rstrip("/")
    with (open(args.out, "w", newline="") if args.out != "-" else sys.stdout) as out:
        writer = csv.writer(out)
        writer.writerow(["worker_id", "url", "expires_at"])
        for invite in invites:
            writer.writerow([invite.worker_id, base + invite.path(args.project), invite.expires_at.isoformat()])
    if args.out != "-":
        print(f"wrote {len(invites)} invitation links to {args.out}", file=sys.stderr)
    return 0


class CommandParser(argparse.ArgumentParser):
    """Every (sub)command's parser: its epilog keeps its line breaks, so each example is a line to copy."""

    def __init__(self, *args, **kwargs) -> None:
        kwargs.setdefault("formatter_class", argparse.RawDescriptionHelpFormatter)
        super().__init__(*args, **kwargs)


def example(*commands: str) -> str:
    """A subcommand's epilog: the commands to copy, one a line."""
    return ("example:\n" if len(commands) == 1 else "examples:\n") + "\n".join(f"  {c}" for c in commands)


CORE_COMMANDS = ("migrate", "serve", "token", "invite", "worker")

# Commands contributed by the domain packages: each module exposes add_commands(subparsers). Only the
# module of the command being run is imported, so that `crowdset serve` never loads torch.
COMMAND_MODULES = {
    "aggregate": "consolidation.cli", "replay": "consolidation.cli",
    "train": "training.cli",
    "simulate": "simulator.cli", "synth": "simulator.cli",
    "build": "app.builder_cli", "export": "app.builder_cli", "consolidate": "app.builder_cli",
    "demo": "app.demo",
    "backup": "app.backup", "restore": "app.backup",
    "evaluate": "evaluation.cli",
}


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    from app.services.provenance import crowdset_version

    parser = CommandParser(prog="crowdset", description=__doc__)
    parser.add_argument("--version", action="version", version=f"crowdset {crowdset_version()}")
    parser.add_argument("--debug", action="store_true", help="show a failing command's traceback")
    sub = parser.add_subparsers(dest="command", required=True)

    def db_option(p):
        p.add_argument("--database-url", help="SQLAlchemy URL (default: $CROWDSET_DATABASE_URL or "
                                              "sqlite:///var/crowdset.db)")

    p = sub.add_parser("migrate", help="upgrade the database schema to the latest revision",
                       epilog=example("crowdset migrate --database-url postgresql+psycopg://crowdset@db/crowdset"))
    db_option(p)
    p.set_defaults(func=cmd_migrate)

    p = sub.add_parser("serve", help="serve the HTTP API and the annotator pages",
                       epilog=example("crowdset serve --host 0.0.0.0 --port 8000 --workers 2"))
    db_option(p)
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--media-root", help="directory served under /media (default var/media)")
    p.add_argument("--exports-root", help="directory for exports (default var/exports)")
    p.add_argument("--workers", type=int, default=1, help="server processes")
    p.add_argument("--log-level", default="info")
    p.add_argument("--no-access-log", action="store_true")
    p.add_argument("--no-job-worker", action="store_true",
                   help="run no jobs in the server (then run `crowdset worker` beside it)")
    p.set_defaults(func=cmd_serve)

    p = sub.add_parser("worker", help="run background jobs (consolidations, exports, stage transitions)",
                       epilog=example("crowdset worker --database-url postgresql+psycopg://crowdset@db/crowdset"))
    db_option(p)
    p.add_argument("--media-root", help="media directory (default var/media)")
    p.add_argument("--exports-root", help="directory for exports (default var/exports)")
    p.add_argument("--lease-seconds", type=float, help="a running job's lease (default 60)")
    p.add_argument("--poll-seconds", type=float, help="how often to look for jobs when idle (default 0.5)")
    p.add_argument("--once", action="store_true", help="run the jobs that are due, then exit")
    p.add_argument("--log-level", default="warning")
    p.set_defaults(func=cmd_worker)

    token = sub.add_parser("token", help="admin tokens", epilog=example("crowdset token create --name alice")
                           ).add_subparsers(dest="token_command", required=True)
    p = token.add_parser("create", help="create an admin token; prints it as the last line",
                         epilog=example("TOKEN=$(crowdset token create --name alice | tail -1)"))
    db_option(p)
    p.add_argument("--name")
    p.set_defaults(func=cmd_token_create)
    p = token.add_parser("revoke", help="revoke an admin token by name", epilog=example("crowdset token revoke alice"))
    db_option(p)
    p.add_argument("name")
    p.set_defaults(func=cmd_token_revoke)

    p = sub.add_parser("invite", help="signed, expiring, single-person invitation links of an `invite` project",
                       epilog=example("crowdset invite --project 1 --count 50 --base-url https://crowd.example.org "
                                      "--out links.csv"))
    db_option(p)
    p.add_argument("--project", type=int, required=True)
    p.add_argument("--count", type=int, default=1)
    p.add_argument("--days", type=float, default=30.0, help="how long the links stay valid (default 30)")
    p.add_argument("--base-url", default="http://127.0.0.1:8000", help="where the service is reached")
    p.add_argument("--out", default="-", help="CSV file (default: standard output)")
    p.set_defaults(func=cmd_invite)

    if command in CORE_COMMANDS:
        modules = []
    elif command in COMMAND_MODULES:
        modules = [COMMAND_MODULES[command]]
    else:  # --help or an unknown command: list everything
        modules = list(dict.fromkeys(COMMAND_MODULES.values()))
    for module_name in modules:
        importlib.import_module(module_name).add_commands(sub)
    return parser


def describe_error(exc: BaseException, limit: int = 500) -> str:
    """One line a person can act on: a refused request's fields and reasons (never its raw JSON), the
    database's own reason when it cannot be used, else the error's first line, cut at `limit`."""
    from sqlalchemy.exc import OperationalError

    from app.services.errors import ServiceError

    if isinstance(exc, ServiceError):
        detail = exc.detail
        if isinstance(detail, list):
            parts = []
            for item in detail:
                if isinstance(item, dict):
                    where = ".".join(str(x) for x in item.get("loc", []) if x != "body")
                    parts.append(f"{where}: {item.get('msg', item)}" if where else str(item.get("msg", item)))
                else:
                    parts.append(str(item))
            text = "; ".join(parts)
        else:
            text = str(detail)
    elif isinstance(exc, OperationalError):
        reason = str(exc.orig if exc.orig is not None else exc).strip().splitlines() or [type(exc).__name__]
        text = f"cannot use the database: {reason[0]}"
    else:
        from app.jobs import describe_error as first_line  # how a failed job's error is recorded

        text = first_line(exc)
    return text if len(text) <= limit else text[:limit - 1] + "…"


def _command_of(argv: list[str]) -> str | None:
    return next((a for a in argv if not a.startswith("-")), None)


def main(argv: list[str] | None = None) -> int:
    """Run a command; an error is one line on stderr (exit 1; 2 for a schema that needs `migrate`), and
    its traceback only with `--debug`."""
    from app.migrate import SchemaNotAtHead

    argv = sys.argv[1:] if argv is None else argv
    parser = build_parser(_command_of(argv))
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except SchemaNotAtHead as exc:
        print(f"crowdset {args.command}: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"crowdset {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: BLE001 - the one place a command's failure becomes a line for a person
        if args.debug:
            raise
        print(f"crowdset {args.command}: {describe_error(exc)} (run with --debug for the traceback)",
              file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
