"""k-of-n vote thresholds: binary flags and set membership (COCO-a interactions and actions)."""
from __future__ import annotations

import operator
from collections.abc import Sequence as SequenceABC
from typing import Any, Callable, Iterable, Sequence

import numpy as np

from consolidation._encoding import encode_ids
from consolidation._fitted import FitPredict, FitPredictProba
from consolidation.ragged import Ragged


class KofN(FitPredictProba):
    r"""A flag is set when at least ``k`` of the ``n`` workers who saw the task set it.

    .. math:: \hat z_j = \Big[\sum_{w \in W_j} y_j^w \ge k\Big]

    The COCO-a pipeline (Ronchi & Perona, "Describing Common Human Visual Actions in Images",
    BMVC 2015) drops a subject flagged occluded by 3 of 5 workers. ``levels_[:, k - 1]`` holds the
    decision for every threshold ``k = 1 .. max n``, so a study can pick its k afterwards
    (see :func:`consolidation.agreement.kofn_precision_recall`). A task with fewer than ``k``
    votes is never flagged. ``skills_`` is each worker's agreement with the k-of-n decision.

    Parameters
    ----------
    k : int, default=3
        Votes needed to set the flag.

    Attributes
    ----------
    tasks_ : ndarray (n_tasks,)
        The task ids (sorted where comparable): the order of every per-task array.
    workers_ : ndarray (n_workers,)
        The worker ids (sorted where comparable): the order of every per-worker array.
    labels_ : ndarray (n_tasks,) of bool
        The k-of-n decision.
    proba_ : ndarray (n_tasks,)
        The fraction of votes that set the flag.
    n_votes_, n_positive_ : ndarray (n_tasks,)
        Votes, and votes that set the flag.
    levels_ : ndarray (n_tasks, max n) of bool
        The decision at every threshold 1 .. max n.
    skills_ : ndarray (n_workers,)
        Each worker's agreement with the decision.
    skill_sum_, skill_count_ : ndarray (n_workers,)
        The sums and counts behind ``skills_``: fits on disjoint sets of tasks combine by adding them.
    """

    def __init__(self, k: int = 3):
        self.k = k

    def fit(self, tasks, workers, flags) -> "KofN":
        _check_k(self.k)
        task_ids, t = encode_ids(tasks, "tasks")
        worker_ids, w = encode_ids(workers, "workers")
        flag_arr = _flags(flags)
        _same_length(t, w, flag_arr)
        n_votes = np.bincount(t, minlength=len(task_ids))
        n_pos = np.bincount(t, weights=flag_arr, minlength=len(task_ids)).astype(np.int64)
        levels = n_pos[:, None] >= np.arange(1, n_votes.max() + 1)[None, :]
        self.tasks_ = task_ids
        self.workers_ = worker_ids
        self.n_votes_ = n_votes
        self.n_positive_ = n_pos
        self.proba_ = n_pos / n_votes
        self.levels_ = levels
        self.labels_ = n_pos >= self.k
        agree = (self.labels_[t] == flag_arr.astype(bool)).astype(float)
        _set_skills(self, w, agree, len(worker_ids))
        return self

    def labels_at(self, k: int) -> np.ndarray:
        """The decisions at another threshold, without refitting."""
        _check_k(k)
        return self.n_positive_ >= k


class SetKofN(FitPredict):
    r"""Keep an item of a task when at least ``k`` of its ``n`` answers contain it.

    Each answer is a set of item ids (e.g. the objects a worker clicked as interacting with the
    subject, COCO-a step 3, kept at 3 of 5). Repeated ids inside one answer count once.
    ``counts_[j]`` maps every item anyone chose to its number of votes, ``levels_[j][a]`` is the
    sorted tuple kept at agreement level ``a = 1 .. n_j`` and ``labels_[j] = levels_[j][k]``
    (empty when the task has fewer than ``k`` answers). ``skills_`` is each worker's mean Jaccard
    similarity with the kept set (1 when both are empty).

    The fit keeps only the (task, item) pairs that occur and their counts, as arrays;
    ``counts_``, ``levels_`` and ``labels_`` are sequences that build a task's dict or tuple when
    it is read, so a fit holds a few bytes per pair, not a dict and tuples per task. The answers
    may be a :class:`consolidation.ragged.Ragged` column (what the service reads them into): its
    arrays are used as they are, with no Python list per answer or per item.

    Parameters
    ----------
    k : int, default=3
        Answers that must contain an item for it to be kept.

    Attributes
    ----------
    tasks_ : ndarray (n_tasks,)
        The task ids (sorted where comparable): the order of every per-task array.
    workers_ : ndarray (n_workers,)
        The worker ids (sorted where comparable): the order of every per-worker array.
    labels_ : sequence of tuple
        The items kept at level ``k``, per task.
    counts_ : sequence of dict
        {item: votes} per task.
    levels_ : sequence of dict
        ``levels_[j][a]``: the sorted tuple kept at agreement ``a = 1 .. n_j``.
    n_votes_ : ndarray (n_tasks,)
        Answers per task.
    skills_ : ndarray (n_workers,)
        Each worker's mean Jaccard similarity with the kept set.
    skill_sum_, skill_count_ : ndarray (n_workers,)
        The sums and counts behind ``skills_``: fits on disjoint sets of tasks combine by adding them.
    """

    def __init__(self, k: int = 3):
        self.k = k

    def fit(self, tasks, workers, selections: Sequence[Iterable[Any]] | Ragged) -> "SetKofN":
        _check_k(self.k)
        task_ids, t = encode_ids(tasks, "tasks")
        worker_ids, w = encode_ids(workers, "workers")
        if not isinstance(selections, Ragged):
            selections = Ragged.from_rows([_as_collection(s, i) for i, s in enumerate(selections)])
        _same_length(t, w, selections)
        n_tasks, n_answers = len(task_ids), len(selections)
        n_votes = np.bincount(t, minlength=n_tasks)
        values = selections.values
        if len(values):
            # Integer ids as the array they are; other ids as the Python values of the answers.
            item_ids, item_code = encode_ids(values.tolist() if values.dtype == object else values, "items")
        else:
            item_ids, item_code = np.empty(0, dtype=object), np.empty(0, dtype=np.int64)
        n_items = max(1, len(item_ids))
        # Keys, not a tasks × items table: item ids are often global (COCO annotation ids), and a
        # dense table would grow with the square of the data. One int64 key per (answer, item),
        # sorted in place and deduplicated (np.unique's result, without its copies): an id
        # repeated in one answer counts once.
        answer_item = selections.row_of_values()
        answer_item *= n_items
        answer_item += item_code
        del item_code
        answer_item.sort()
        if len(answer_item) > 1:
            first = np.empty(len(answer_item), dtype=bool)
            first[0] = True
            np.not_equal(answer_item[1:], answer_item[:-1], out=first[1:])
            answer_item = answer_item[first]
            del first
        answer_of, item_code = np.divmod(answer_item, n_items)
        del answer_item
        # The (task, item) pairs: the entries sorted by pair key, each run of one key a pair (what
        # np.unique(..., return_inverse=True, return_counts=True) gives, without its int64 inverse
        # and copies: each entry only needs to know whether its pair is kept).
        pair_key = t[answer_of].astype(np.int64, copy=False)  # a new array already: t[...] copies
        pair_key *= n_items
        pair_key += item_code
        del item_code
        order = np.argsort(pair_key)
        pair_key = pair_key[order]
        head = np.empty(len(pair_key), dtype=bool)
        head[:1] = True
        np.not_equal(pair_key[1:], pair_key[:-1], out=head[1:])
        starts = np.flatnonzero(head)
        del head
        pairs = pair_key[starts]
        del pair_key
        pair_count = np.diff(np.append(starts, len(order)))
        del starts
        pair_task = pairs // n_items
        self.tasks_ = task_ids
        self.workers_ = worker_ids
        self.n_votes_ = n_votes
        self._items = item_ids
        self._pair_item = pairs % n_items
        self._pair_count = pair_count
        self._offsets = np.searchsorted(pair_task, np.arange(n_tasks + 1))
        self.counts_ = _PerTask(n_tasks, self._counts)
        self.levels_ = _PerTask(n_tasks, self._levels)
        self.labels_ = _PerTask(n_tasks, lambda j: self._kept(j, self.k))
        # Each answer's Jaccard similarity with its task's kept set: |A ∩ K| / (|A| + |K| − |A ∩ K|).
        kept = (pair_count >= self.k) & (n_votes[pair_task] >= self.k)
        entry_kept = np.empty(len(order), dtype=bool)
        entry_kept[order] = np.repeat(kept, pair_count)
        del order
        inter = np.bincount(answer_of, entry_kept, n_answers)
        del entry_kept
        size = np.bincount(answer_of, minlength=n_answers)
        del answer_of
        union = np.bincount(pair_task, kept, n_tasks)[t]  # whole numbers in float64: the sums are exact
        union += size
        del size
        union -= inter
        jaccard = np.divide(inter, union, out=np.ones(n_answers), where=union > 0)
        del inter, union
        _set_skills(self, w, jaccard, len(worker_ids))
        return self

    def _counts(self, j: int) -> dict[Any, int]:
        lo, hi = self._offsets[j], self._offsets[j + 1]
        return dict(zip(self._items[self._pair_item[lo:hi]].tolist(), self._pair_count[lo:hi].tolist()))

    def _levels(self, j: int) -> dict[int, tuple]:
        counts = self._counts(j)
        return {a: tuple(_sorted(i for i, c in counts.items() if c >= a)) for a in range(1, int(self.n_votes_[j]) + 1)}

    def _kept(self, j: int, k: int) -> tuple:
        if self.n_votes_[j] < k:
            return ()
        return tuple(_sorted(i for i, c in self._counts(j).items() if c >= k))

    def labels_at(self, k: int) -> list[tuple]:
        """The kept sets at another agreement level, without refitting."""
        _check_k(k)
        return [self._kept(j, k) for j in range(len(self.tasks_))]


class _PerTask(SequenceABC):
    """A read-only sequence whose item `j` is built from the fitted arrays when it is read."""

    def __init__(self, n: int, make: Callable[[int], Any]):
        self._n = n
        self._make = make

    def __len__(self) -> int:
        return self._n

    def __getitem__(self, j):
        if isinstance(j, slice):
            return [self._make(i) for i in range(*j.indices(self._n))]
        j = operator.index(j)
        if j < 0:
            j += self._n
        if not 0 <= j < self._n:
            raise IndexError("task index out of range")
        return self._make(j)

    def __eq__(self, other) -> bool:
        return isinstance(other, SequenceABC) and list(self) == list(other)

    def __repr__(self) -> str:
        return f"<{self._n} per-task values>"


class MultiLabelAgreement(SetKofN):
    """Agreement levels of a multi-label answer (COCO-a actions: ids chosen by ≥ a of the workers).

    Same model as :class:`SetKofN`; the COCO-a export carries every level ``a = 1 .. n``
    (``levels_``), and ``labels_`` is the level ``k`` (default 2 of 3, a majority).

    Parameters
    ----------
    k : int, default=2
        The level ``labels_`` is (2 of 3: a majority).

    Attributes
    ----------
    tasks_ : ndarray (n_tasks,)
        The task ids (sorted where comparable): the order of every per-task array.
    workers_ : ndarray (n_workers,)
        The worker ids (sorted where comparable): the order of every per-worker array.
    labels_ : sequence of tuple
        The items kept at level ``k``, per task.
    counts_ : sequence of dict
        {item: votes} per task.
    levels_ : sequence of dict
        ``levels_[j][a]``: the sorted tuple kept at agreement ``a = 1 .. n_j``.
    n_votes_ : ndarray (n_tasks,)
        Answers per task.
    skills_ : ndarray (n_workers,)
        Each worker's mean Jaccard similarity with the kept set.
    skill_sum_, skill_count_ : ndarray (n_workers,)
        The sums and counts behind ``skills_``: fits on disjoint sets of tasks combine by adding them.
    """

    def __init__(self, k: int = 2):
        super().__init__(k=k)


def _set_skills(model, w: np.ndarray, scores: np.ndarray, n_workers: int) -> None:
    """`skills_` as each worker's mean score, and the sums and counts behind it (`skill_sum_`,
    `skill_count_`): the decisions are per task, so fits on disjoint sets of tasks combine by adding those."""
    model.skill_sum_ = np.bincount(w, scores, n_workers)
    model.skill_count_ = np.bincount(w, minlength=n_workers)
    model.skills_ = model.skill_sum_ / model.skill_count_


def _check_k(k: int) -> None:
    if not isinstance(k, (int, np.integer)) or k < 1:
        raise ValueError(f"k must be a positive integer, got {k!r}")


def _flags(flags) -> np.ndarray:
    arr = np.asarray(list(flags) if not isinstance(flags, np.ndarray) else flags)
    if arr.dtype.kind == "b":
        return arr.astype(float)
    if arr.dtype.kind in "iuf" and np.isin(arr, (0, 1)).all():
        return arr.astype(float)
    raise ValueError("flags must be booleans or 0/1")


def _as_collection(selection, index: int) -> Sequence:
    if isinstance(selection, (str, bytes)) or not isinstance(selection, Iterable):
        raise ValueError(f"selection {index} must be a collection of item ids, got {selection!r}")
    return selection if isinstance(selection, (list, tuple)) else list(selection)


def _same_length(t, w, y) -> None:
    if not (len(t) == len(w) == len(y)):
        raise ValueError(f"tasks, workers and answers must have the same length, got {len(t)}, {len(w)}, {len(y)}")
    if len(t) == 0:
        raise ValueError("no votes: tasks, workers and answers are empty")


def _sorted(items):
    items = list(items)
    try:
        return sorted(items)
    except TypeError:
        return items
