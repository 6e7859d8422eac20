"""The votes a consolidation reads: a project's counted answers as compact columns, a range of tasks at a time.

A vote counts (`app.statuses.counts_as_vote`) when its answer is submitted or approved and its worker
is not blocked: a blocked worker's answers stay in the database and in `votes.jsonl`, but never move
a label.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Iterator, Mapping

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from annotation_tasks import get_kind
from app.db import keyset_batches
from app.models import Answer, Assignment, Task, Worker
from app.services.errors import Invalid
from app.statuses import counts_as_vote
from consolidation.ragged import Ragged, RaggedBuilder, concatenate_chunks

VOTE_BATCH = 5_000  # counted votes per query (the rows and answer dicts of one batch are all that is held)
TASK_RANGE = 10_000  # tasks a per-task method fits at a time, at most
VOTE_RANGE = 50_000  # and about this many votes (by the tasks' answer counts; at least one task)


@dataclass(frozen=True, eq=False)
class Votes:
    """A project's counted votes in answer-id order, as compact columns (one row per vote).

    `task_ids` (int64) and `worker_codes` (int32, indexes into `worker_names`) are numpy arrays;
    `worker_names` are the workers' "source:external_id" in sorted order, so the codes sort as the
    names do and a model fitted on the codes orders its workers exactly as on the names (its
    `workers_` are codes: map them back with `names_of`). `columns` holds what the caller asked to
    keep of each answer (`counted_votes(columns=...)`): a numpy array when every value is a plain
    int, float or bool (int64 / float64 / bool, what `np.asarray` makes of the list), a
    `consolidation.ragged.Ragged` (offsets and flat values, read as tuples) for a column declared
    `ListValued` whose values are all lists or tuples, else a list.
    """

    task_ids: np.ndarray
    worker_codes: np.ndarray
    worker_names: tuple[str, ...]
    columns: dict[str, np.ndarray | Ragged | list]

    def __len__(self) -> int:
        return len(self.task_ids)

    def __getitem__(self, column: str) -> np.ndarray | Ragged | list:
        return self.columns[column]

    @property
    def answers(self) -> list[dict]:
        """The whole answers, when they were kept (`counted_votes` without `columns`)."""
        return self.columns["answer"]

    def names_of(self, codes) -> list[str]:
        """Worker names of worker codes (a fitted model's `workers_`)."""
        names = self.worker_names
        return [names[c] for c in np.asarray(codes, dtype=np.intp).tolist()]


class _Column:
    """One column of `Votes`, filled batch by batch: numpy chunks while every batch is of one plain
    scalar type, a list from the first batch that is not (the chunks turned back into the same
    Python values)."""

    _DTYPES = {int: np.int64, float: np.float64, bool: np.bool_}

    def __init__(self) -> None:
        self.chunks: list[np.ndarray] = []
        self.dtype = None
        self.items: list | None = None

    def add(self, values: list) -> None:
        if self.items is None:
            kinds = {type(v) for v in values}
            dtype = self._DTYPES.get(kinds.pop()) if len(kinds) == 1 else None
            if dtype is not None and self.dtype in (None, dtype):
                try:
                    self.chunks.append(np.array(values, dtype=dtype))
                    self.dtype = dtype
                    return
                except OverflowError:  # an int beyond int64: np.asarray would make objects too
                    pass
            self.items = [v for chunk in self.chunks for v in chunk.tolist()]
            self.chunks = []
        self.items.extend(values)

    def finish(self) -> np.ndarray | list:
        if self.items is not None:
            return self.items
        return concatenate_chunks(self.chunks, self.dtype) if self.chunks else []


class ListValued:
    """A `counted_votes` column whose values are lists of ids (set, multi-label and ranking answers):
    kept as a `Ragged` column (8 B a vote and 8 B an integer id, not a Python list a vote)."""

    def __init__(self, fn: Callable[[dict], Any]):
        self.fn = fn

    def __call__(self, answer: dict) -> Any:
        return self.fn(answer)


class _RaggedColumn:
    """A `ListValued` column, filled batch by batch: a `Ragged` while every value is a list or a
    tuple, a list of the values from the first batch with one that is not (the earlier rows turned
    back into lists), so that a model sees the odd value and says what is wrong with it, as before."""

    def __init__(self) -> None:
        self.builder: RaggedBuilder | None = RaggedBuilder()
        self.items: list | None = None

    def add(self, values: list) -> None:
        if self.items is None:
            if all(type(v) in (list, tuple) for v in values):
                self.builder.add(values)
                return
            self.items = self.builder.finish().tolist()
            self.builder = None
        self.items.extend(values)

    def finish(self) -> Ragged | list:
        return self.items if self.items is not None else self.builder.finish()


def _answer_batches(session: Session, project_id: int, batch: int, tasks: tuple[int, int] | None,
                    excluded: frozenset[int] = frozenset()) -> Iterator[list]:
    """Rows `(answer id, task id, worker id, source, external id, answer)` of the counted votes, `batch`
    at a time: all of them in keyset batches by answer id, or those of the tasks with ids in the
    closed range `tasks` in (task id, answer id) order, one statement streamed in batches (the
    task-id index gives that order without a sort). The workers `excluded` (row ids) are left out."""
    query = (select(Answer.id, Answer.task_id, Answer.worker_id, Worker.source, Worker.external_id, Answer.answer)
             .join(Worker, Worker.id == Answer.worker_id)
             .join(Assignment, Assignment.id == Answer.assignment_id)
             .where(Answer.project_id == project_id, counts_as_vote(Assignment.status, Worker.blocked)))
    if excluded:
        query = query.where(Answer.worker_id.not_in(sorted(excluded)))
    if tasks is not None:
        ranged = query.where(Answer.task_id.between(*tasks)).order_by(Answer.task_id, Answer.id)
        yield from session.execute(ranged.execution_options(yield_per=batch)).partitions()
        return
    yield from keyset_batches(session, query, Answer.id, batch)


def counted_votes(session: Session, project_id: int, columns: Mapping[str, Callable[[dict], Any]] | None = None,
                  *, batch: int = VOTE_BATCH, tasks: tuple[int, int] | None = None,
                  excluded: frozenset[int] = frozenset()) -> Votes:
    """The project's counted votes, read in keyset batches of `batch` answers (by answer id); with
    `tasks = (first, last)`, only the votes on the tasks with ids in that range, in (task id, answer
    id) order (a task's votes in answer-id order, as in the whole read). `excluded`: worker row ids
    whose votes are left out (a consolidation's `exclude_suspicious` / `exclude_workers`).

    `columns` says what to keep of each answer: `{name: answer -> value}`; the answer dicts
    themselves are dropped batch by batch, so memory is the columns (a few bytes a vote for scalar
    values: 20 B a vote for a label; a `ListValued` column of int ids: 8 B a vote and 8 B an id),
    never the answers. Without `columns` the whole answers are
    kept (`Votes.answers`), for small reads only.

    Each batch of the whole read is its own statement (a range is one). On SQLite the session's
    read transaction spans them all (one snapshot, as one query had); under PostgreSQL's read
    committed a later batch may see a newer state (a vote rejected or a worker blocked meanwhile
    drops out of the batches still to come, answers committed meanwhile join them if their ids come
    later), as a read a moment later would; so may a later range.
    """
    if columns is None:
        columns = {"answer": lambda a: a}
    extract = list(columns.items())
    filled = {name: _RaggedColumn() if isinstance(fn, ListValued) else _Column() for name, fn in columns.items()}
    task_chunks: list[np.ndarray] = []
    worker_chunks: list[np.ndarray] = []
    code_of_id: dict[int, int] = {}  # worker row id -> code (first seen)
    code_of_name: dict[str, int] = {}  # "source:external_id" -> code (first seen)
    for rows in _answer_batches(session, project_id, batch, tasks, excluded):
        codes = []
        for row in rows:
            code = code_of_id.get(row[2])
            if code is None:
                code = code_of_id[row[2]] = code_of_name.setdefault(f"{row[3]}:{row[4]}", len(code_of_name))
            codes.append(code)
        task_chunks.append(np.array([row[1] for row in rows], dtype=np.int64))
        worker_chunks.append(np.array(codes, dtype=np.int32))
        answers = [row[5] for row in rows]
        for name, fn in extract:
            filled[name].add([fn(a) for a in answers])
        del rows, answers
    # Codes in the order of the sorted names (np.unique's order of the names as strings).
    names = list(code_of_name)
    order = sorted(range(len(names)), key=names.__getitem__)
    rank = np.empty(len(names), dtype=np.int32)
    rank[order] = np.arange(len(names), dtype=np.int32)
    # Each column's chunks are freed as they are copied: only one column is held twice at a time.
    task_ids = concatenate_chunks(task_chunks, np.int64)
    worker_codes = rank[concatenate_chunks(worker_chunks, np.int32)]
    return Votes(
        task_ids=task_ids,
        worker_codes=worker_codes,
        worker_names=tuple(names[i] for i in order),
        columns={name: column.finish() for name, column in filled.items()},
    )


def label_column(kind_name: str) -> Callable[[dict], Any]:
    """What one answer of the kind votes, for the methods that merge single labels (`TaskKind.vote` of a
    yes/no kind); for another kind a column that refuses once there is a vote to label, as the
    methods did before the batched reads."""
    kind = get_kind(kind_name)
    if kind.single_label and kind.vote is not None:
        return kind.vote

    def refuse(answer: dict):
        raise Invalid(f"task kind {kind_name!r} has no single-label answer for this method")
    return refuse


def vote_column(kind_name: str) -> dict[str, Callable[[dict], Any]]:
    """`{"value": TaskKind.vote}` for `counted_votes` (a `ListValued` column for list votes), or `{}` for a
    kind whose vote is not one value."""
    kind = get_kind(kind_name)
    if kind.vote is None:
        return {}
    return {"value": ListValued(kind.vote) if kind.votes_are_lists else kind.vote}


def _task_ranges(session: Session, project_id: int, *, tasks: int | None = None,
                 votes: int | None = None) -> Iterator[tuple[int, int]]:
    """`(first, last)` task ids of consecutive ranges of a project's tasks, in id order: at most
    `tasks` tasks (`TASK_RANGE`) and at most `votes` answers (`VOTE_RANGE`, by the tasks' answer
    counts) each, but at least one task."""
    tasks, votes = tasks or TASK_RANGE, votes or VOTE_RANGE
    last = 0
    while True:
        rows = session.execute(select(Task.id, Task.answers_count).where(Task.project_id == project_id, Task.id > last)
                               .order_by(Task.id).limit(tasks)).all()
        if not rows:
            return
        end = total = 0
        for i, (_, count) in enumerate(rows):
            total += count or 0
            if i and total > votes:
                break
            end = i
        last = rows[end][0]
        yield rows[0][0], last
