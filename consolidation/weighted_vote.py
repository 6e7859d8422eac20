"""Majority votes weighted by a skill learned against the vote itself: Wawa and ZeroBasedSkill
(crowd-kit's names and semantics, so that a user can switch)."""
from __future__ import annotations

import numpy as np

from consolidation._encoding import encode_votes
from consolidation._fitted import FitPredictProba, set_label_results
from consolidation._kernels import weighted_counts


def _agreement(votes, label_index: np.ndarray) -> np.ndarray:
    """Per worker, the fraction of its votes equal to its task's label."""
    agreed = (label_index[votes.t] == votes.y).astype(float)
    return np.bincount(votes.w, agreed, votes.n_workers) / np.bincount(votes.w, minlength=votes.n_workers)


def _weighted_vote(votes, skills: np.ndarray) -> np.ndarray:
    counts = weighted_counts(votes, skills[votes.w])
    totals = counts.sum(axis=1, keepdims=True)
    # A task whose only workers all have skill 0 falls back to its plain vote fractions.
    plain = weighted_counts(votes)
    return np.where(totals > 0, counts / np.where(totals > 0, totals, 1), plain / plain.sum(axis=1, keepdims=True))


class Wawa(FitPredictProba):
    r"""Worker Agreement With Aggregate: a majority vote, then a vote weighted by each worker's
    agreement with it.

    .. math::
        s_w = \frac{1}{|J_w|}\sum_{j \in J_w} [y^w_j = \hat z^{MV}_j], \qquad
        P(z_j = k) = \frac{\sum_w s_w [y^w_j = k]}{\sum_w s_w}.

    As crowd-kit's ``Wawa``: one re-weighting, ties to the first label in sorted order. ``skills_``
    is ``s_w``; a repeated answer counts as many times as it was given.

    Attributes
    ----------
    tasks_ : ndarray (n_tasks,)
        The task ids (sorted where comparable): the order of every per-task array.
    workers_ : ndarray (n_workers,)
        The worker ids (sorted where comparable): the order of every per-worker array.
    classes_ : ndarray (K,)
        The labels (sorted where comparable): the columns of ``proba_``.
    proba_ : ndarray (n_tasks, K)
        The skill-weighted vote fractions.
    label_index_ : ndarray (n_tasks,)
        Index into ``classes_`` of each task's label.
    labels_ : ndarray (n_tasks,)
        Each task's label (ties to the first class).
    skills_ : ndarray (n_workers,)
        ``s_w``, each worker's agreement with the majority vote.
    """

    labels_: np.ndarray  # set by fit

    def fit(self, tasks, workers, labels) -> "Wawa":
        votes = encode_votes(tasks, workers, labels)
        mv = weighted_counts(votes).argmax(axis=1)
        self.skills_ = _agreement(votes, mv)
        set_label_results(self, votes, _weighted_vote(votes, self.skills_))
        return self



class ZeroBasedSkill(FitPredictProba):
    r"""Skills learned by damped fixed-point iteration on a weighted majority vote.

    .. math::
        s^{(0)}_w = \tfrac{1}{K} + \epsilon, \qquad
        s^{(i+1)}_w = s^{(i)}_w + \eta_i\,\big(\mathrm{acc}_w(\hat z^{(i)}) - s^{(i)}_w\big),

    where ``\hat z^{(i)}`` is the majority vote weighted by ``s^{(i)}`` and ``acc_w`` the fraction of
    ``w``'s votes that agree with it; the rate starts at ``lr_init`` and is multiplied by
    ``lr_reduce_factor`` every ``lr_steps_to_reduce`` iterations. crowd-kit's ``ZeroBasedSkill``
    (same parameters, same schedule: the rate is first reduced at iteration ``lr_steps_to_reduce``).
    The labels are the vote weighted by the final skills.

    Parameters
    ----------
    n_iter : int, default=100
        Fixed-point iterations (always all of them, as crowd-kit).
    lr_init : float, default=1.0
        The first learning rate.
    lr_steps_to_reduce : int, default=20
        The rate is reduced every this many iterations.
    lr_reduce_factor : float, default=0.5
        ...by this factor.
    eps : float, default=1e-5
        The skills start at ``1 / K + eps``.

    Attributes
    ----------
    tasks_ : ndarray (n_tasks,)
        The task ids (sorted where comparable): the order of every per-task array.
    workers_ : ndarray (n_workers,)
        The worker ids (sorted where comparable): the order of every per-worker array.
    classes_ : ndarray (K,)
        The labels (sorted where comparable): the columns of ``proba_``.
    proba_ : ndarray (n_tasks, K)
        The vote fractions weighted by the final skills.
    label_index_ : ndarray (n_tasks,)
        Index into ``classes_`` of each task's label.
    labels_ : ndarray (n_tasks,)
        Each task's label (ties to the first class).
    skills_ : ndarray (n_workers,)
        The final skills.
    n_iter_ : int
        Iterations run (always ``n_iter``).
    converged_ : bool
        Whether the last iteration changed no label.
    """

    labels_: np.ndarray  # set by fit
    label_index_: np.ndarray

    def __init__(self, n_iter: int = 100, lr_init: float = 1.0, lr_steps_to_reduce: int = 20,
                 lr_reduce_factor: float = 0.5, eps: float = 1e-5):
        self.n_iter = n_iter
        self.lr_init = lr_init
        self.lr_steps_to_reduce = lr_steps_to_reduce
        self.lr_reduce_factor = lr_reduce_factor
        self.eps = eps

    def fit(self, tasks, workers, labels) -> "ZeroBasedSkill":
        votes = encode_votes(tasks, workers, labels)
        skills = np.full(votes.n_workers, 1.0 / votes.n_classes + self.eps)
        rate, label_index = self.lr_init, None
        for i in range(1, self.n_iter + 1):
            if i % self.lr_steps_to_reduce == 0:
                rate *= self.lr_reduce_factor
            label_index = weighted_counts(votes, skills[votes.w]).argmax(axis=1)
            skills = skills + rate * (_agreement(votes, label_index) - skills)
        self.skills_ = skills
        set_label_results(self, votes, _weighted_vote(votes, skills))
        self.n_iter_ = self.n_iter
        self.converged_ = label_index is not None and bool((label_index == self.label_index_).all())
        return self

