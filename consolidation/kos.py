"""KOS: belief propagation on the bipartite task-worker graph, for yes/no tasks."""
from __future__ import annotations

import numpy as np

from consolidation._encoding import encode_votes
from consolidation._fitted import FitPredictProba, set_label_results


class KOS(FitPredictProba):
    r"""Karger, Oh & Shah (2011, NeurIPS, "Iterative Learning for Reliable Crowdsourcing Systems").

    Labels are mapped to ``A_{jw} = \pm 1`` (the first label in sorted order is +1). Messages along
    each vote, for ``n_iter`` rounds, from ``y_{w \to j} \sim N(1, 1)`` drawn from ``random_state`` as in
    crowd-kit, or from ``y_{w \to j} = 1`` (every worker trusted alike) with ``random_state=None``:

    .. math::
        x_{j \to w} = \sum_{w' \in W_j \setminus w} A_{jw'}\, y_{w' \to j}, \qquad
        y_{w \to j} = \sum_{j' \in J_w \setminus j} A_{j'w}\, x_{j' \to w},

        \hat z_j = \mathrm{sign}\Big(\sum_{w \in W_j} A_{jw}\, y_{w \to j}\Big).

    Each sum over the others is the full sum by task (or worker) less the vote's own term: two
    `np.bincount` passes a round. The messages are rescaled to unit mean absolute value every round
    (the signs, the only thing the rule uses, do not change; crowd-kit instead stops once a sum
    exceeds 1e20). ``proba_`` is ``\sigma(\sum_w A_{jw} y_{w \to j})`` over the two labels (a score,
    not a calibrated probability); ``skills_`` each worker's mean agreement with its tasks' last
    messages, scaled to at most 1 in absolute value (negative: answers against the crowd). A task
    whose sum is exactly 0 takes the first label (crowd-kit
    has no label for sign 0 and fails). Yes/no crowds only.

    Parameters
    ----------
    n_iter : int, default=10
        Message-passing rounds.
    random_state : int or None, default=None
        Seed of the ``N(1, 1)`` starting messages; None: every message 1.

    Attributes
    ----------
    tasks_ : ndarray (n_tasks,)
        The task ids (sorted where comparable): the order of every per-task array.
    workers_ : ndarray (n_workers,)
        The worker ids (sorted where comparable): the order of every per-worker array.
    classes_ : ndarray (K,)
        The labels (sorted where comparable): the columns of ``proba_``.
    proba_ : ndarray (n_tasks, 2)
        ``\sigma(score)`` over the two labels: a score, not calibrated.
    label_index_ : ndarray (n_tasks,)
        Index into ``classes_`` of each task's label.
    labels_ : ndarray (n_tasks,)
        Each task's label by the sign rule.
    scores_ : ndarray (n_tasks,)
        ``\sum_w A_{jw} y_{w \to j}``; its sign decides (0: the first label).
    skills_ : ndarray (n_workers,)
        Agreement with the tasks' last messages, in [-1, 1].
    n_iter_ : int
        Rounds run (always ``n_iter``).
    converged_ : bool
        Whether the last round changed no label.
    """

    def __init__(self, n_iter: int = 10, random_state: int | None = None):
        self.n_iter = n_iter
        self.random_state = random_state

    def fit(self, tasks, workers, labels) -> "KOS":
        votes = encode_votes(tasks, workers, labels)
        if votes.n_classes != 2:
            raise ValueError(f"KOS is for yes/no tasks: got {votes.n_classes} labels {votes.classes.tolist()}")
        t, w = votes.t, votes.w
        a = 1.0 - 2.0 * votes.y  # first label +1
        if self.random_state is None:
            y_msg = np.ones(len(t))
        else:
            y_msg = np.random.default_rng(self.random_state).normal(1.0, 1.0, len(t))
        before = None
        for i in range(self.n_iter):
            if i == self.n_iter - 1:  # the labels before the last round, for `converged_`
                before = np.bincount(t, a * y_msg, votes.n_tasks) < 0
            term = a * y_msg
            x_msg = np.bincount(t, term, votes.n_tasks)[t] - term
            term = a * x_msg
            y_msg = np.bincount(w, term, votes.n_workers)[w] - term
            scale = np.abs(y_msg).mean()
            if scale > 0:
                y_msg /= scale
        score = np.bincount(t, a * y_msg, votes.n_tasks)
        # Each worker's reliability: how its answers agree with the tasks' messages (<0: against them).
        x_msg = score[t] - a * y_msg
        reliability = np.bincount(w, a * x_msg, votes.n_workers) / np.bincount(w, minlength=votes.n_workers)
        scale = np.abs(reliability).max()
        self.skills_ = reliability / scale if scale > 0 else reliability
        p_first = 1.0 / (1.0 + np.exp(-np.clip(score, -500, 500)))
        self.scores_ = score
        set_label_results(self, votes, np.stack([p_first, 1.0 - p_first], axis=1))
        # The sign rule, not argmax of the rounded probabilities, decides: a tie (0) goes to the first label.
        self.label_index_ = (score < 0).astype(np.intp)
        self.labels_ = votes.classes[self.label_index_]
        self.n_iter_ = self.n_iter
        self.converged_ = before is not None and bool((before == (score < 0)).all())
        return self

