"""Which workers a consolidation leaves out: those the sybil and collusion signals flag
(`params.exclude_suspicious`) and those an admin names (`params.exclude_workers`, worker row ids).

The options are consolidation params, so they are stored with the run and copied into the export
manifest; the workers they resolved to when the run was fitted are recorded beside them (`excluded`:
signals, count, workers and the votes left out). A run started again from a finished run's params
resolves afresh, as method auto chooses afresh.
"""
from __future__ import annotations

from dataclasses import dataclass

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app.models import Answer, Assignment, Worker
from app.services.errors import Invalid
from app.statuses import counts_as_vote

#: The signals of app/services/suspicious.py a consolidation can act on, and the keys they are listed under.
SIGNALS = {"shared_address": "shared_address", "shared_user_agent": "shared_user_agent",
           "fast_agreeing_pairs": "fast_agreeing_pairs"}
#: What `exclude_suspicious: true` acts on. A shared user agent alone is left out: every participant on
#: the same browser release sends the same string, so it flags honest crowds; name it to use it.
DEFAULT_SIGNALS = ("shared_address", "fast_agreeing_pairs")
OPTIONS = ("exclude_suspicious", "exclude_workers")
RECORD = "excluded"  # where the resolved exclusion is recorded in the run's params


@dataclass(frozen=True)
class Exclusion:
    """The worker row ids to leave out, and the record of why (None: nothing was asked)."""
    worker_ids: frozenset[int]
    record: dict | None


NONE = Exclusion(frozenset(), None)


def _invalid(key: str, msg: str) -> Invalid:
    return Invalid([{"loc": ["body", "params", key], "msg": msg, "type": "value_error"}])


def signals_of(value) -> tuple[str, ...]:
    """The signals an `exclude_suspicious` value names: `true` the defaults, a list those it lists."""
    if value is None or value is False:
        return ()
    if value is True:
        return DEFAULT_SIGNALS
    if isinstance(value, list) and value and all(isinstance(v, str) for v in value):
        unknown = sorted(set(value) - set(SIGNALS))
        if unknown:
            raise _invalid("exclude_suspicious", f"unknown signal(s) {unknown}; choose from {sorted(SIGNALS)}")
        return tuple(dict.fromkeys(value))
    raise _invalid("exclude_suspicious", f"must be true, false or a list of signals from {sorted(SIGNALS)}")


def explicit_of(value) -> tuple[int, ...]:
    if value is None:
        return ()
    if not isinstance(value, list) or not all(isinstance(v, int) and not isinstance(v, bool) for v in value):
        raise _invalid("exclude_workers", "must be a list of worker ids (the `id` of /api/v1/projects/{id}/workers)")
    return tuple(sorted(set(value)))


def check(session: Session, params: dict | None) -> None:
    """Refuse malformed options and unknown workers when a run is asked for (a 422 then, not a failed
    job later)."""
    params = params or {}
    signals_of(params.get("exclude_suspicious"))
    _known(session, explicit_of(params.get("exclude_workers")))


def _known(session: Session, explicit: tuple[int, ...]) -> None:
    if not explicit:
        return
    known = set(session.scalars(select(Worker.id).where(Worker.id.in_(explicit))))
    missing = sorted(set(explicit) - known)
    if missing:
        raise _invalid("exclude_workers", f"no worker with id(s) {missing}")


def split(params: dict | None) -> tuple[dict, dict]:
    """(the method's own params, the exclusion options): a method never sees the options, nor an
    earlier run's record."""
    params = dict(params or {})
    options = {key: params.pop(key) for key in OPTIONS if key in params}
    params.pop(RECORD, None)
    return params, options


def resolve(session: Session, project_id: int, options: dict) -> Exclusion:
    """The workers to leave out now, by the project's signals and the ids named."""
    signals = signals_of(options.get("exclude_suspicious"))
    explicit = explicit_of(options.get("exclude_workers"))
    if not signals and not explicit:
        return NONE
    why: dict[int, set[str]] = {}
    if signals:
        from app.services.suspicious import suspicious

        found = suspicious(session, project_id)
        for signal in signals:
            for entry in found[SIGNALS[signal]]:
                for worker in entry["workers"]:
                    why.setdefault(worker["id"], set()).add(signal)
    if explicit:
        _known(session, explicit)
        for wid in explicit:
            why.setdefault(wid, set()).add("named")
    ids = frozenset(why)
    names = dict(session.execute(select(Worker.id, Worker.source + ":" + Worker.external_id)
                                 .where(Worker.id.in_(sorted(ids)))).all()) if ids else {}
    votes = session.scalar(
        select(func.count(Answer.id)).join(Worker, Worker.id == Answer.worker_id)
        .join(Assignment, Assignment.id == Answer.assignment_id)
        .where(Answer.project_id == project_id, Answer.worker_id.in_(sorted(ids)),
               counts_as_vote(Assignment.status, Worker.blocked))) if ids else 0
    record = {"signals": list(signals), "named": list(explicit), "count": len(ids), "votes": int(votes or 0),
              "workers": [{"id": wid, "worker": names.get(wid), "why": sorted(why[wid])} for wid in sorted(ids)]}
    return Exclusion(ids, record)


def for_manifest(session: Session, params: dict, *, raw_worker_ids: bool) -> dict:
    """A run's params as an export's manifest shows them: the excluded workers named as the export
    names workers (their pseudonyms, or "source:id" in an export with raw ids), never by row id."""
    record = params.get(RECORD)
    if not record:
        return params
    from app.services import pseudonyms

    key = None if raw_worker_ids else pseudonyms.deployment_key(session)
    workers = []
    for w in record.get("workers", []):
        name = w["worker"]
        if key is not None and name is not None:
            source, _, external_id = name.partition(":")
            name = pseudonyms.pseudonym(key, source, external_id)
        workers.append({"worker": name, "why": w["why"]})
    shown = {k: v for k, v in record.items() if k not in ("workers", "named")}
    return {**params, RECORD: {**shown, "workers": workers}}
