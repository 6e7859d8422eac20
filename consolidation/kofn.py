"""k-of-n vote thresholds: binary flags and set membership (COCO-a interactions and actions)."""
from __future__ import annotations

from typing import Any, Iterable, Sequence

import numpy as np

from consolidation._encoding import encode_ids


class KofN:
    r"""A flag is set when at least ``k`` of the ``n`` workers who saw the task set it.

    .. math:: \hat z_j = \Big[\sum_{w \in W_j} y_j^w \ge k\Big]

    The COCO-a pipeline (Ronchi & Perona, "Describing Common Human Visual Actions in Images",
    BMVC 2015) drops a subject flagged occluded by 3 of 5 workers. ``levels_[:, k - 1]`` holds the
    decision for every threshold ``k = 1 .. max n``, so a study can pick its k afterwards
    (see :func:`consolidation.agreement.kofn_precision_recall`). A task with fewer than ``k``
    votes is never flagged. ``skills_`` is each worker's agreement with the k-of-n decision.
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
        self.skills_ = np.bincount(w, agree, len(worker_ids)) / np.bincount(w, minlength=len(worker_ids))
        return self

    def labels_at(self, k: int) -> np.ndarray:
        """The decisions at another threshold, without refitting."""
        _check_k(k)
        return self.n_positive_ >= k


class SetKofN:
    r"""Keep an item of a task when at least ``k`` of its ``n`` answers contain it.

    Each answer is a set of item ids (e.g. the objects a worker clicked as interacting with the
    subject, COCO-a step 3, kept at 3 of 5). Repeated ids inside one answer count once.
    ``counts_[j]`` maps every item anyone chose to its number of votes, ``levels_[j][a]`` is the
    sorted tuple kept at agreement level ``a = 1 .. n_j`` and ``labels_[j] = levels_[j][k]``
    (empty when the task has fewer than ``k`` answers). ``skills_`` is each worker's mean Jaccard
    similarity with the kept set (1 when both are empty).
    """

    def __init__(self, k: int = 3):
        self.k = k

    def fit(self, tasks, workers, selections: Sequence[Iterable[Any]]) -> "SetKofN":
        _check_k(self.k)
        task_ids, t = encode_ids(tasks, "tasks")
        worker_ids, w = encode_ids(workers, "workers")
        answers = [_as_set(s, i) for i, s in enumerate(selections)]
        _same_length(t, w, answers)
        n_tasks = len(task_ids)
        n_votes = np.bincount(t, minlength=n_tasks)
        pair_task = np.fromiter((t[i] for i, s in enumerate(answers) for _ in s), np.intp)
        flat_items = [item for s in answers for item in s]
        counts: list[dict[Any, int]] = [{} for _ in range(n_tasks)]
        if flat_items:
            item_ids, item_code = encode_ids(flat_items, "items")
            n_items = len(item_ids)
            # The (task, item) pairs that occur, counted sparsely: item ids are often global (COCO
            # annotation ids), so a dense tasks × items table would grow with the square of the data.
            pairs, pair_counts = np.unique(pair_task.astype(np.int64) * n_items + item_code, return_counts=True)
            items_list = item_ids.tolist()
            for code, c in zip(pairs.tolist(), pair_counts.tolist()):
                counts[code // n_items][items_list[code % n_items]] = c
        levels = [
            {a: tuple(_sorted(i for i, c in cnt.items() if c >= a)) for a in range(1, n + 1)}
            for cnt, n in zip(counts, n_votes.tolist())
        ]
        self.tasks_ = task_ids
        self.workers_ = worker_ids
        self.n_votes_ = n_votes
        self.counts_ = counts
        self.levels_ = levels
        self.labels_ = [lv.get(self.k, ()) for lv in levels]
        kept = [set(x) for x in self.labels_]
        jaccard = np.array([_jaccard(s, kept[ti]) for s, ti in zip(answers, t.tolist())])
        self.skills_ = np.bincount(w, jaccard, len(worker_ids)) / np.bincount(w, minlength=len(worker_ids))
        return self

    def labels_at(self, k: int) -> list[tuple]:
        """The kept sets at another agreement level, without refitting."""
        _check_k(k)
        return [lv.get(k, ()) for lv in self.levels_]


class MultiLabelAgreement(SetKofN):
    """Agreement levels of a multi-label answer (COCO-a actions: ids chosen by ≥ a of the workers).

    Same model as :class:`SetKofN`; the COCO-a export carries every level ``a = 1 .. n``
    (``levels_``), and ``labels_`` is the level ``k`` (default 2 of 3, a majority).
    """

    def __init__(self, k: int = 2):
        super().__init__(k=k)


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


def _as_set(selection, index: int) -> list:
    if isinstance(selection, (str, bytes)) or not isinstance(selection, Iterable):
        raise ValueError(f"selection {index} must be a collection of item ids, got {selection!r}")
    return list(dict.fromkeys(selection))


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


def _jaccard(a, b: set) -> float:
    a = set(a)
    union = a | b
    return 1.0 if not union else len(a & b) / len(union)
