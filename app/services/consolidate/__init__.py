"""Consolidation: a project's counted votes → consolidation/ models → per-task results.

Three modules, read in the order of the data: `votes` (what counts and how it is read, a range of
tasks at a time), `methods` (the registry of methods by answer type and the fit of one), `runs` (a
run's row, its job and its lifecycle). What one answer votes is its task kind's
(`annotation_tasks.TaskKind.vote`).
"""
from app.services.consolidate import methods, runs, votes
from app.services.consolidate.methods import (
    METHODS,
    NO_RESULTS,
    Method,
    RangeResults,
    Results,
    SpilledResults,
    compute,
    fit_results,
    methods_for,
)
from app.services.consolidate.runs import (
    current,
    execute,
    get,
    job_key,
    latest,
    made,
    mark_failed,
    mark_retrying,
    run_now,
    start,
    store_done,
    task_payloads,
)
from app.services.consolidate.votes import ListValued, Votes, counted_votes, label_column, vote_column

__all__ = [
    "METHODS", "NO_RESULTS", "ListValued", "Method", "RangeResults", "Results", "SpilledResults", "Votes", "compute",
    "counted_votes", "current", "execute", "fit_results", "get", "job_key", "label_column", "latest",
    "made", "mark_failed", "mark_retrying", "methods", "methods_for", "run_now", "runs", "start", "store_done",
    "task_payloads", "vote_column", "votes",
]
