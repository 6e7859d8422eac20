"""One settings object, read from the environment (prefix CROWDSET_) and overridable by the CLI.

`python -m app.settings` prints the configuration reference (docs/configuration.md is that output; a test
keeps the two equal), so every setting is documented where it is declared."""
from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

ENV_PREFIX = "CROWDSET_"
# `limits`' storages with a moving window that the `redis` package serves (app/ratelimit.py).
RATE_LIMIT_SCHEMES = ("memory", "redis", "rediss", "redis+unix", "redis+sentinel", "redis+cluster")


def default_database_url() -> str:
    return f"sqlite:///{Path('var') / 'crowdset.db'}"


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix=ENV_PREFIX, extra="ignore")

    database_url: str = Field(default_factory=default_database_url, description=(
        "SQLAlchemy URL of the database: `sqlite:///path.db` (the embedded default, `var/crowdset.db`) or "
        "`postgresql+psycopg://user@host/db`."))
    media_root: Path = Field(Path("var/media"), description="Directory of the task images, served under `/media`.")
    exports_root: Path = Field(Path("var/exports"), description="Directory the exports are written into.")
    backups_root: Path = Field(Path("var/backups"), description=(
        "Directory the backup jobs write into (`POST /api/v1/backups`, `crowdset backup --queue`)."))
    sources_root: Path = Field(Path("var/sources"), description=(
        "Builds created over HTTP may only read source datasets under this directory."))
    max_body_bytes: int = Field(2_000_000, description=(
        "Largest request body accepted, in bytes (answers are small; task uploads are batched)."))
    max_json_depth: int = Field(64, description="Deepest JSON nesting a request body may have.")
    max_tasks_per_request: int = Field(10_000, description="Most tasks one `POST .../tasks` may create.")
    default_lease_seconds: int = Field(900, description=(
        "How long a worker holds a task before it goes back to the pool, for projects that set none."))
    min_seconds_on_task: float | None = Field(None, ge=0, description=(
        "Answers faster than this (active time on the task, seconds) flag the worker for review, and the "
        "task page accepts no submission sooner; unset: each kind's own threshold "
        "(`annotation_tasks/pacing.py`, 1 to 4 s); 0: off."))
    # Abuse limits, on by default (docs/identity.md): sized so that a study of 500 people at once, each on
    # their own connection, never meets them; 0 turns one off.
    rate_limit_per_minute: int = Field(240, ge=0, description=(
        "Requests a minute per worker session (and per assignment on answers) on the lease and answer "
        "routes; 0: off."))
    address_rate_limit_per_minute: int = Field(2400, ge=0, description=(
        "Leases and answers a minute per client address; 0: off."))
    address_sessions_per_minute: int = Field(120, ge=0, description=(
        "New worker sessions a minute per client address (the page route included); 0: off."))
    max_active_leases_per_address: int = Field(50, ge=0, description=(
        "Leases active at once per client address and project (a worker holds one per project: a reload "
        "resumes it); 0: off."))
    rate_limit_storage: str = Field("memory://", description=(
        "Where the rate limits above count: `memory://`, in each process (N processes or replicas give a "
        "client N budgets), or a Redis URL (`redis://host:6379/0`, `rediss://…`, `redis+sentinel://…`), one "
        "budget shared by all of them. While Redis fails, each process counts on its own "
        "(docs/operations.md)."))
    trusted_proxies: list[str] = Field(default_factory=list, description=(
        "Peers whose `X-Forwarded-For` is believed (addresses or CIDR networks, JSON list); empty: every "
        "request's address is the peer's own."))
    default_identity: Literal["invite", "prolific", "mturk", "open"] = Field("invite", description=(
        "How the workers of a project created without an `identity` identify (`open` only for trials and "
        "simulations)."))
    secret_key: str = Field("", description=(
        "Signs invitation links and MTurk receipts; empty: the key the migration stored in the database "
        "(shared by every process)."))
    invite_seconds: int = Field(30 * 24 * 3600, ge=60, description=(
        "Lifetime of an invitation link when the admin does not give one, in seconds."))
    telemetry: bool = Field(False, description=(
        "OpenTelemetry tracing: a span per request (named by its route template) and per SQL statement, "
        "sent over OTLP/HTTP to `OTEL_EXPORTER_OTLP_ENDPOINT` (default `http://localhost:4318`); "
        "`OTEL_TRACES_EXPORTER=console` prints them. Off: nothing of the SDK is loaded (docs/operations.md)."))
    log_format: Literal["text", "json"] = Field("text", description=(
        "`json`: every log record one JSON object a line (time, level, logger, message, request_id, fields); "
        "`text`: readable lines. Used by `crowdset serve` and `crowdset worker`."))
    configure_logging: bool = Field(False, description=(
        "Let the app set up the root logger in `log_format` (`crowdset serve` sets it for its processes; "
        "an app embedded elsewhere keeps its host's logging)."))
    freeze_gc: bool = Field(False, description=(
        "Freeze the loaded app's objects out of the garbage collector at start: full collections then take "
        "milliseconds instead of stalling requests for hundreds (`crowdset serve` sets it; test processes, "
        "which create many apps, keep it off)."))
    dispatch_batch: int = Field(64, ge=1, le=10_000, description=(
        "Most leases and answers one transaction of the worker routes' group commit takes "
        "(app/worker_core/group_commit.py)."))
    dispatch_threads: int = Field(0, ge=0, le=64, description=(
        "Threads (and connections) of that group commit; 0: one (app/worker_core/group_commit.py says why)."))
    dispatch_process: bool = Field(False, description=(
        "PostgreSQL: run the group commit in a child process instead of threads of the serving process, so "
        "the database client's work does not hold the server's GIL (`crowdset serve` sets it when there "
        "are more cores than server processes)."))
    job_worker: bool = Field(True, description=(
        "Run background jobs (consolidations, exports, stage transitions, adaptive refits, gold checks, backups; "
        "docs/jobs.md) on a thread of each "
        "serving process; off: only `crowdset worker` processes run them."))
    after_answer_inline: bool = Field(False, description=(
        "The plain path, for differential tests and benchmarks: decide an adaptive task that reached its "
        "required answers, and check a worker's gold accuracy, inside the answer's transaction instead of "
        "in the refit and gold jobs (docs/jobs.md)."))
    job_lease_seconds: float = Field(60.0, gt=0, description=(
        "A running job's lease, renewed by its worker every quarter of it; once it runs out the worker is "
        "taken for dead and another may claim the job."))
    job_poll_seconds: float = Field(0.5, gt=0,
                                    description="How often an idle job worker looks for due jobs, in seconds.")
    job_retry_seconds: float = Field(2.0, ge=0, description=(
        "First retry delay of a job that met a transient error (database locked or down, disk full), doubling "
        "after each attempt."))
    job_max_attempts: int = Field(0, ge=0, description="At most this many attempts of any job; "
                                                         "0: each job's own (3 by default).")
    job_kick_grace: float = Field(5.0, ge=0, description=(
        "A job made by a request is run by that request's process; other workers may take it after this many "
        "seconds."))
    secure_cookies: bool | None = Field(None, description=(
        "Mark the console's and the annotator pages' cookies `Secure` (browsers then send them over HTTPS "
        "only). Unset: `Secure` when the request came over HTTPS, directly or as a trusted proxy's "
        "`X-Forwarded-Proto: https` says (`trusted_proxies`); `true`/`false` forces it."))
    check_schema: bool = Field(True, description=(
        "Refuse to start on a database whose schema is not at this version's head (`crowdset migrate`)."))

    @field_validator("rate_limit_storage")
    @classmethod
    def _known_storage(cls, value: str) -> str:
        """Refused at start with the choices, not at the first request."""
        scheme = value.split("://", 1)[0] if "://" in value else ""
        if scheme not in RATE_LIMIT_SCHEMES:
            raise ValueError(f"{value!r} is not memory:// or a Redis URL ({', '.join(RATE_LIMIT_SCHEMES)}://…)")
        return value

    @field_validator("min_seconds_on_task", mode="before")
    @classmethod
    def _empty_is_unset(cls, value):
        """`CROWDSET_MIN_SECONDS_ON_TASK=` (as `.env.example` writes it) means unset: each kind's threshold."""
        return None if isinstance(value, str) and not value.strip() else value


def configuration_reference() -> str:
    """docs/configuration.md, from the fields above."""
    lines = [
        "# Configuration",
        "",
        f"Every setting is read from the environment variable `{ENV_PREFIX}<NAME>`. `.env.example` lists them "
        "all at their defaults: copy it to `.env`, edit, and load it with `set -a; . ./.env; set +a` or "
        "`docker run --env-file .env`. Command-line options such as "
        "`crowdset serve --database-url` override the environment. This page is generated: "
        "`python -m app.settings > docs/configuration.md`.",
        "",
        "| variable | default | what it does |",
        "|---|---|---|",
    ]
    for name, field in Settings.model_fields.items():
        default = field.default_factory() if field.default_factory is not None else field.default
        shown = str(default).lower() if isinstance(default, bool) else "(unset)" if default is None else str(default)
        lines.append(f"| `{ENV_PREFIX}{name.upper()}` | `{shown}` | {field.description} |")
    return "\n".join(lines) + "\n"


def env_example() -> str:
    """`.env.example`: every setting at its default, commented out."""
    lines = ["# crowdset settings: uncomment and edit. docs/configuration.md says what each does."]
    for name, field in Settings.model_fields.items():
        default = field.default_factory() if field.default_factory is not None else field.default
        shown = str(default).lower() if isinstance(default, bool) else "" if default is None else str(default)
        lines.append(f"# {ENV_PREFIX}{name.upper()}={shown}")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    import sys

    sys.stdout.write(env_example() if sys.argv[1:] == ["--env-example"] else configuration_reference())
