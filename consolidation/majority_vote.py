"""Majority vote: the baseline every other model has to beat."""
from __future__ import annotations

import numpy as np

from consolidation._encoding import encode_votes
from consolidation._fitted import FitPredictProba
from consolidation._kernels import agreement_counts, break_ties, key_buffer, vote_counts


class MajorityVote(FitPredictProba):
    r"""Each task gets the label most of its workers chose.

    .. math:: \hat z_j = \arg\max_k \sum_{w} [y_j^w = k]

    Ties are deterministic: with ``tie_break="first"`` the smallest label (in sorted order) wins;
    with ``tie_break="random"`` a tied label is drawn with ``random_state``, so repeated fits with
    one seed agree.

    Parameters
    ----------
    tie_break : {'first', 'random'}, default='first'
        A tie goes to the first label in sorted order, or to a seeded random one.
    random_state : int or None, default=None
        Seed of ``tie_break='random'``.

    Attributes
    ----------
    tasks_ : ndarray (n_tasks,)
        The task ids (sorted where comparable): the order of every per-task array.
    workers_ : ndarray (n_workers,)
        The worker ids (sorted where comparable): the order of every per-worker array.
    classes_ : ndarray (K,)
        The labels (sorted where comparable): the columns of ``proba_``.
    proba_ : ndarray (n_tasks, K)
        The vote fractions.
    label_index_ : ndarray (n_tasks,)
        Index into ``classes_`` of each task's label.
    labels_ : ndarray (n_tasks,)
        Each task's label (ties as ``tie_break`` says).
    counts_ : ndarray (n_tasks, K)
        Votes per task and label (int32; floats with weights).
    skills_ : ndarray (n_workers,)
        The fraction of each worker's votes that agree with the majority.
    skill_sum_, skill_count_ : ndarray (n_workers,)
        The sums and counts behind ``skills_``: fits on disjoint sets of tasks combine by adding them.

    Examples
    --------
    >>> mv = MajorityVote().fit(["a", "a", "b"], ["w1", "w2", "w1"], [1, 1, 0])
    >>> {str(task): int(label) for task, label in zip(mv.tasks_, mv.labels_)}
    {'a': 1, 'b': 0}
    """

    def __init__(self, tie_break: str = "first", random_state: int | None = None):
        self.tie_break = tie_break
        self.random_state = random_state

    def fit(self, tasks, workers, labels, weights=None, classes=None) -> "MajorityVote":
        """`weights`, one per vote, turns it into a weighted vote (e.g. by worker skill). `classes` fixes
        the labels and their order (`proba_` has a column for each, voted for or not); default: the
        labels seen."""
        votes = encode_votes(tasks, workers, labels, classes=classes)
        if weights is not None:
            weights = np.asarray(weights, dtype=float)
            if weights.shape != votes.t.shape:
                raise ValueError(f"weights must have one value per vote ({len(votes.t)}), got {weights.shape}")
        key = key_buffer(len(votes.t), 2 * votes.n_workers)  # both passes
        counts = vote_counts(votes.t, votes.y, votes.n_tasks, votes.n_classes, weights, key=key)
        best = break_ties(counts, self.tie_break, self.random_state)
        # A product with ones rather than `sum(axis=1)`: numpy's reduction over a short axis costs
        # 8x more (5.4 against 0.7 ms at 200,000 tasks by 5 classes).
        totals = (counts @ np.ones(votes.n_classes, counts.dtype))[:, None]
        if weights is not None:  # without weights every task has at least one vote
            np.copyto(totals, 1.0, where=~(totals > 0))
        self.tasks_ = votes.tasks
        self.workers_ = votes.workers
        self.classes_ = votes.classes
        self.counts_ = counts
        self.proba_ = counts / totals
        self.label_index_ = best
        self.labels_ = votes.classes[best]
        # The sums and counts behind `skills_`: fits on disjoint sets of tasks combine by adding them.
        self.skill_sum_, self.skill_count_ = agreement_counts(best, votes.t, votes.w, votes.y, votes.n_workers,
                                                              key=key)
        self.skills_ = self.skill_sum_ / self.skill_count_
        return self

