"""Online crowd models with pooled worker priors, for adaptive redundancy (stop asking when sure)."""
from __future__ import annotations

from typing import Any, Iterator, Sequence

import numpy as np

from consolidation._encoding import Votes, _as_1d, _homogeneous_scalars, bincount, encode_ids
from consolidation._fitted import FitPredictProba
from consolidation._kernels import normalise_log, vote_counts
from consolidation._vote_matrix import SpilledTaskVoteMatrix, TaskVoteMatrix


class OnlineMulticlass(FitPredictProba):
    r"""Dawid–Skene confusion matrices with a Dirichlet prior pooled over all workers, fit online.

    Lean Crowdsourcing (Branson, Van Horn & Perona, "Lean Crowdsourcing: Combining Humans and
    Machines in an Online System", CVPR 2017): a new worker is assumed to be like the average
    worker and moves towards their own record as their votes accumulate:

    .. math::
        \bar\pi_{k\cdot} \propto \sum_w N^w_{k\cdot} + \beta_0 b_{k\cdot}, \qquad
        \pi^w_{kl} = \frac{N^w_{kl} + \beta \bar\pi_{kl}}{\sum_l N^w_{kl} + \beta},

        P(z_j = k \mid y) \propto p_k \prod_{w \in W_j} \pi^w_{k, y_j^w},

    where :math:`N^w_{kl}` is the expected number of worker ``w``'s votes ``l`` on tasks whose
    true label is ``k`` (soft counts from the posteriors), ``beta = prior_strength`` the weight
    of the pooled prior in votes, and ``b`` a weak base belief (``prior_accuracy`` on the
    diagonal) that keeps the pooled matrix defined on a tiny crowd. Parameters are MAP estimates
    by EM, warm-started on every :meth:`partial_fit`.

    A task is finished when ``n_votes >= max_votes`` or ``n_votes >= min_votes`` and
    ``risk = 1 - max_k P(z = k | votes) <= min_risk`` (:meth:`is_finished`). Workers named in
    ``machine_workers`` (a predictor's votes, one on every task, unlike any person's) get their own
    record learned like anyone's, but do not shape the pooled prior a new person starts from, and
    with more than two classes their record is one accuracy (errors spread evenly): a model voting
    as several score-bin workers has few votes per bin, and a full confusion matrix fitted on them
    would read chance agreements as skill. Between refits the
    service gets one task's posterior from its votes and the stored worker records with
    :meth:`task_posterior`, which costs O(votes of that task).

    Parameters
    ----------
    classes : sequence or None, default=None
        The labels, fixed in advance (a new one is an error); None: the labels seen.
    min_risk : float, default=0.02
        A task with ``min_votes`` votes is finished once its risk is at most this.
    min_votes : int, default=2
        Fewest votes before a task can finish.
    max_votes : int or None, default=5
        A task with this many votes is finished; None: no cap.
    prior_strength : float, default=2.0
        ``\beta``, the pooled prior's weight in votes.
    prior_accuracy : float, default=0.7
        The diagonal of the base belief ``b``.
    pooled_strength : float, default=2.0
        ``\beta_0``, the base belief's weight in the pooled matrix.
    n_iter : int, default=50
        Most EM iterations of :meth:`fit` (and of a first :meth:`partial_fit`).
    partial_iter : int, default=10
        Most EM iterations of a later :meth:`partial_fit` (warm-started).
    tol : float, default=1e-6
        Stop once the mean log-likelihood per vote changes by less.
    machine_workers : sequence, default=()
        Workers that are predictors, not people: kept out of the pooled prior (above).

    Attributes
    ----------
    tasks_ : ndarray (n_tasks,)
        The task ids (sorted where comparable): the order of every per-task array.
    workers_ : ndarray (n_workers,)
        The worker ids (sorted where comparable): the order of every per-worker array.
    classes_ : ndarray (K,)
        The labels (sorted where comparable): the columns of ``proba_``.
    proba_ : ndarray (n_tasks, K)
        Each task's posterior over ``classes_``.
    label_index_ : ndarray (n_tasks,)
        Index into ``classes_`` of each task's label.
    labels_ : ndarray (n_tasks,)
        Each task's label (ties to the first class).
    risk_ : ndarray (n_tasks,)
        ``1 - max_k P(z = k | votes)``.
    n_votes_ : ndarray (n_tasks,)
        Answers per task.
    finished_ : ndarray (n_tasks,) of bool
        The stopping rule per task (:meth:`is_finished`).
    skills_ : ndarray (n_workers,)
        Each worker's expected accuracy.
    log_obs_ : ndarray (n_workers, K, K)
        Log confusion matrices, ``[w, true, vote]``.
    pooled_, log_pooled_ : ndarray (K, K)
        The pooled confusion matrix (the prior of a new worker) and its log.
    log_prior_ : ndarray (K,)
        Log class prior.
    soft_counts_ : ndarray (n_workers, K, K)
        Expected vote counts ``N^w``, ``[w, true, vote]``.
    n_iter_ : int
        Iterations of the last fit.
    converged_ : bool
        Whether the last fit's change fell below ``tol`` before its iterations ran out.

    Examples
    --------
    >>> model = OnlineMulticlass(min_risk=0.02).partial_fit(tasks, workers, labels)   # doctest: +SKIP
    >>> proba, risk = model.task_posterior(["w1", "w7"], ["cat", "dog"])               # doctest: +SKIP
    >>> model.is_finished(2, risk)                                                    # doctest: +SKIP
    """

    def __init__(
        self,
        classes: Sequence[Any] | None = None,
        min_risk: float = 0.02,
        min_votes: int = 2,
        max_votes: int | None = 5,
        prior_strength: float = 2.0,
        prior_accuracy: float = 0.7,
        pooled_strength: float = 2.0,
        n_iter: int = 50,
        partial_iter: int = 10,
        tol: float = 1e-6,
        machine_workers: Sequence[Any] = (),
    ):
        self.classes = classes
        self.min_risk = min_risk
        self.min_votes = min_votes
        self.max_votes = max_votes
        self.prior_strength = prior_strength
        self.prior_accuracy = prior_accuracy
        self.pooled_strength = pooled_strength
        self.n_iter = n_iter
        self.partial_iter = partial_iter
        self.tol = tol
        self.machine_workers = machine_workers

    # -- fitting --------------------------------------------------------------------------------
    def fit(self, tasks, workers, labels) -> "OnlineMulticlass":
        """Forget earlier votes and fit on these (to convergence, up to `n_iter` iterations)."""
        self._reset()
        return self._add_and_refit(tasks, workers, labels, self.n_iter)

    def partial_fit(self, tasks, workers, labels) -> "OnlineMulticlass":
        """Add votes and update the model with a few warm-started EM iterations (`partial_iter`)."""
        if not hasattr(self, "_task_index"):
            self._reset()
        first = len(self._t) == 0
        return self._add_and_refit(tasks, workers, labels, self.n_iter if first else self.partial_iter)

    def _reset(self) -> None:
        self._task_index: dict[Any, int] = {}
        self._worker_index: dict[Any, int] = {}
        self._class_index: dict[Any, int] = {}
        if self.classes is not None:
            for c in _as_1d(self.classes, "classes").tolist():
                if c in self._class_index:
                    raise ValueError(f"classes must not repeat, {c!r} does")
                self._class_index[c] = len(self._class_index)
        # The votes as codes, int32 while they fit (`_code_dtype`): the model keeps them for
        # `partial_fit`, and the vote matrix reads them without a copy.
        self._t = np.empty(0, np.int32)
        self._w = np.empty(0, np.int32)
        self._y = np.empty(0, np.int32)
        self._proba: np.ndarray | None = None

    def _codes(self, values, index: dict, name: str, grow: bool = True) -> np.ndarray:
        """Codes of `values` in `index`; unseen ids get new codes in order of first appearance."""
        uniques, codes = encode_ids(values, name)
        first = np.full(len(uniques), len(codes))
        np.minimum.at(first, codes, np.arange(len(codes)))
        order = np.argsort(first, kind="stable")  # the uniques in order of first appearance
        mapped = np.empty(len(uniques), _code_dtype(len(index) + len(uniques)))
        if not index and grow:
            # A fresh index (every `fit`): the codes are the ranks, and the index is built in C, not id by
            # id in Python (2*10^6 tasks at 10^7 votes: 1.2 s).
            index.update(zip(uniques[order].tolist(), range(len(uniques))))  # distinct keys: encode_ids's uniques
            mapped[order] = np.arange(len(uniques))
            return mapped[codes]
        unique_values = uniques.tolist()
        for u in order.tolist():
            v = unique_values[u]
            code = index.get(v)
            if code is None:
                if not grow:
                    raise ValueError(f"label {v!r} is not one of classes {list(index)}")
                code = index[v] = len(index)
            mapped[u] = code
        return mapped[codes]

    def _add_and_refit(self, tasks, workers, labels, n_iter: int) -> "OnlineMulticlass":
        tasks, workers, labels = _as_1d(tasks, "tasks"), _as_1d(workers, "workers"), _as_1d(labels, "labels")
        if not (len(tasks) == len(workers) == len(labels)):
            raise ValueError(
                f"tasks, workers and labels must have the same length, got "
                f"{len(tasks)}, {len(workers)}, {len(labels)}"
            )
        y_new = self._codes(labels, self._class_index, "labels", grow=self.classes is None)
        t_new = self._codes(tasks, self._task_index, "tasks")
        w_new = self._codes(workers, self._worker_index, "workers")
        if len(self._t):
            self._t, self._w, self._y = (_append(old, new) for old, new in
                                         ((self._t, t_new), (self._w, w_new), (self._y, y_new)))
        else:  # the first votes: the new codes are the model's (no copy of them)
            self._t, self._w, self._y = t_new, w_new, y_new
        del t_new, w_new, y_new  # not held through the EM
        if len(self._t) == 0:
            raise ValueError("no votes: tasks, workers and labels are empty")
        self._em(n_iter)
        return self

    def _votes(self) -> Votes:
        return Votes(
            tasks=_ids(self._task_index),
            workers=_ids(self._worker_index),
            classes=_ids(self._class_index),
            t=self._t,
            w=self._w,
            y=self._y,
        )

    def _em(self, n_iter: int) -> None:
        votes = self._votes()
        n_tasks, k = votes.n_tasks, votes.n_classes
        # float64: `risk_ = 1 - max P` feeds the stopping rule, and float32 would leave it
        # only ~1e-7 of absolute precision.
        matrix = TaskVoteMatrix(votes, dtype=np.float64)
        proba = np.empty((n_tasks, k))
        if self._proba is not None and self._proba.shape[1] == k and hasattr(self, "log_obs_"):
            # Warm start: score every task (old and new) with the current worker records.
            log_obs = self._log_obs_for(votes.n_workers)
            _, class_totals, by_vote = matrix.posterior(_by_vote(log_obs), self.log_prior_, out=proba, next_soft=True)
        else:
            if self.machine_workers:
                # Start from the people's votes alone: started from every vote, EM can settle where
                # the machine (on every task) is the truth and the people are noise.
                human = ~self._machine_mask(votes.n_workers)[votes.w]
                counts = vote_counts(votes.t[human], votes.y[human], n_tasks, k)
            else:
                counts = vote_counts(votes.t, votes.y, n_tasks, k)
            proba[:] = (counts + 1.0 / k) / (counts.sum(axis=1, keepdims=True) + 1.0)
            class_totals, by_vote = proba.sum(axis=0), matrix.soft_counts(proba)
        previous, converged = None, False
        for i in range(max(n_iter, 1)):
            soft = by_vote.reshape(votes.n_workers, k, k).transpose(0, 2, 1)
            self._m_step(soft, class_totals)
            loglik, class_totals, by_vote = matrix.posterior(
                _by_vote(self.log_obs_), self.log_prior_, out=proba, next_soft=i < n_iter - 1
            )
            loss = loglik / len(votes.t)
            if previous is not None and abs(loss - previous) < self.tol:
                converged = True
                break
            previous = loss
        self.n_iter_, self.converged_ = i + 1, converged
        del matrix, by_vote  # the vote matrix (12 B a vote) is not held while the results are made
        self._proba = proba
        self.soft_counts_ = soft
        self.tasks_ = votes.tasks
        self.workers_ = votes.workers
        self.classes_ = votes.classes
        self.proba_ = proba
        self.label_index_ = proba.argmax(axis=1)
        self.labels_ = votes.classes[self.label_index_]
        self.risk_ = 1.0 - proba.max(axis=1)
        self.n_votes_ = bincount(votes.t, minlength=n_tasks)
        self.finished_ = self.is_finished(self.n_votes_, self.risk_)
        obs = np.exp(self.log_obs_)
        self.skills_ = np.diagonal(obs, axis1=1, axis2=2) @ np.exp(self.log_prior_)

    def fit_blocks(self, matrix: SpilledTaskVoteMatrix) -> "OnlineMulticlass":
        """`fit` on votes spilled block by block (worker and label codes; the classes are
        `classes`, else the label codes): the same EM, with one block of votes in memory at a time.

        Fits the worker records (`log_obs_`, `pooled_`, `skills_`, ...; `workers_` are the codes
        0 .. n_workers - 1) but no per-task arrays: :meth:`posterior_blocks` gives those a block
        at a time. The sums run block by block, so the numbers equal `fit`'s but for rounding.
        """
        if matrix.n_votes == 0:
            raise ValueError("no votes: the vote matrix is empty")
        self._reset()
        k, n_workers = matrix.n_classes, matrix.n_workers
        if self._class_index and len(self._class_index) != k:
            raise ValueError(f"the vote matrix has {k} label codes, the model {len(self._class_index)} classes")
        # Start from smoothed vote fractions, as `fit` does, block by block.
        by_column = np.tile(np.eye(k), (n_workers, 1))
        by_vote, class_totals = np.zeros((n_workers * k, k)), np.zeros(k)
        for _, block in matrix.block_matrices():
            counts = block @ by_column
            proba = (counts + 1.0 / k) / (counts.sum(axis=1, keepdims=True) + 1.0)
            class_totals += proba.sum(axis=0)
            by_vote += block.T @ proba
        previous, converged = None, False
        n_iter = max(self.n_iter, 1)
        for i in range(n_iter):
            soft = by_vote.reshape(n_workers, k, k).transpose(0, 2, 1)
            self._m_step(soft, class_totals)
            loglik, class_totals, by_vote = matrix.posterior(_by_vote(self.log_obs_), self.log_prior_,
                                                             next_soft=i < n_iter - 1)
            loss = loglik / matrix.n_votes
            if previous is not None and abs(loss - previous) < self.tol:
                converged = True
                break
            previous = loss
        self.n_iter_, self.converged_ = i + 1, converged
        self._worker_index = {code: code for code in range(n_workers)}
        if not self._class_index:
            self._class_index = {code: code for code in range(k)}
        self.soft_counts_ = soft
        self.workers_ = np.arange(n_workers)
        self.classes_ = _ids(self._class_index)
        obs = np.exp(self.log_obs_)
        self.skills_ = np.diagonal(obs, axis1=1, axis2=2) @ np.exp(self.log_prior_)
        return self

    def posterior_blocks(self, matrix: SpilledTaskVoteMatrix) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """`(task ids, posteriors (tasks, K), number of votes)` of each block of `matrix`, in
        order, from the records fitted by :meth:`fit_blocks`."""
        self._check_fitted()
        table = _by_vote(self._log_obs_for(matrix.n_workers))
        for task_ids, block in matrix.block_matrices():
            proba, _ = normalise_log(block @ table + self.log_prior_)
            yield task_ids, proba, np.asarray(block.sum(axis=1), dtype=np.int64).reshape(-1)

    def _base_belief(self, k: int) -> np.ndarray:
        if k == 1:
            return np.ones((1, 1))
        base = np.full((k, k), (1.0 - self.prior_accuracy) / (k - 1))
        np.fill_diagonal(base, self.prior_accuracy)
        return base

    def _m_step(self, soft: np.ndarray, class_totals: np.ndarray) -> None:
        """`soft[w, true, observed]` expected counts, `class_totals` the posteriors summed over
        tasks -> pooled prior and per-worker log confusions."""
        k = soft.shape[1]
        machine = self._machine_mask(soft.shape[0]) if self.machine_workers else None
        pooled_from = soft if machine is None else soft[~machine]
        pooled = pooled_from.sum(axis=0) + self.pooled_strength * self._base_belief(k)
        pooled /= pooled.sum(axis=1, keepdims=True)
        per_worker = soft + self.prior_strength * pooled
        if machine is not None and machine.any():
            # A machine starts from knowing nothing (uniform rows), not from the crowd's prior. With more
            # than two classes its record is one coin fitted on few votes a score bin: twice the uniform
            # pseudo-votes there (bench/adaptive.py: then a random predictor costs no accuracy).
            per_worker[machine] = soft[machine] + self.prior_strength / k * (2.0 if k > 2 else 1.0)
        if machine is not None and k > 2 and machine.any():
            # One coin: right with probability `right`, each wrong label alike.
            counts = per_worker[machine]
            right = np.trace(counts, axis1=1, axis2=2) / counts.sum(axis=(1, 2))
            coin = np.broadcast_to(((1.0 - right) / (k - 1))[:, None, None], counts.shape).copy()
            idx = np.arange(k)
            coin[:, idx, idx] = right[:, None]
            per_worker[machine] = coin
        per_worker /= per_worker.sum(axis=2, keepdims=True)
        class_totals = class_totals + 1.0
        self.pooled_ = pooled
        self.log_pooled_ = np.log(pooled)
        self.log_obs_ = np.log(per_worker)
        self.log_prior_ = np.log(class_totals / class_totals.sum())

    def _machine_ids(self) -> set:
        return set(self.machine_workers)

    def _machine_mask(self, n_workers: int) -> np.ndarray:
        mask = np.zeros(n_workers, dtype=bool)
        for worker in self.machine_workers:
            code = self._worker_index.get(worker)
            if code is not None and code < n_workers:
                mask[code] = True
        return mask

    def _prior_state(self) -> None:
        if not hasattr(self, "_task_index"):
            self._reset()
        k = len(self._class_index)
        self.classes_ = _ids(self._class_index)
        self.pooled_ = self._base_belief(k)
        self.log_pooled_ = np.log(self.pooled_)
        self.log_obs_ = np.empty((0, k, k))
        self.log_prior_ = np.full(k, -np.log(k))

    def _log_obs_for(self, n_workers: int) -> np.ndarray:
        """Worker log confusions, new workers (not yet in the records) at the pooled prior."""
        have = self.log_obs_.shape[0]
        if have >= n_workers:
            return self.log_obs_[:n_workers]
        extra = np.broadcast_to(self.log_pooled_, (n_workers - have,) + self.log_pooled_.shape).copy()
        if self.machine_workers:
            extra[self._machine_mask(n_workers)[have:]] = -np.log(self.log_pooled_.shape[0])
        return np.concatenate([self.log_obs_, extra])

    # -- per-task queries (cheap: no refit) ----------------------------------------------------
    def task_posterior(self, worker_ids: Sequence[Any], votes: Sequence[Any]) -> tuple[np.ndarray, float]:
        """Posterior over `classes_` and risk of ONE task from its votes, with the stored records.

        Workers the model has not seen count at the pooled prior. O(len(votes)). Before any fit,
        a model whose classes are known (`classes=` or binary) scores votes with the base belief
        (every worker right with probability `prior_accuracy`, uniform class prior).
        """
        if not hasattr(self, "log_obs_") and (self.classes is not None or isinstance(self, OnlineBinary)):
            self._prior_state()
        self._check_fitted()
        worker_ids, votes = list(worker_ids), list(votes)
        if len(worker_ids) != len(votes):
            raise ValueError(f"worker_ids and votes must have the same length, got {len(worker_ids)}, {len(votes)}")
        log_post = self.log_prior_.copy()
        for worker, vote in zip(worker_ids, votes):
            label = self._class_index.get(_scalar(vote))
            if label is None or label >= self.log_obs_.shape[1]:
                raise ValueError(f"vote {vote!r} is not one of the model's classes {self.classes_.tolist()}")
            code = self._worker_index.get(worker)
            if code is not None and code < len(self.log_obs_):
                table = self.log_obs_[code]
            elif self.machine_workers and worker in self._machine_ids():
                table = np.full_like(self.log_pooled_, -np.log(len(self.log_prior_)))  # knows nothing yet
            else:
                table = self.log_pooled_
            log_post += table[:, label]
        proba, _ = normalise_log(log_post[None, :])
        return proba[0], float(1.0 - proba[0].max())

    def is_finished(self, n_votes, risk):
        """Stop asking for votes: at the cap, or past the floor and sure enough. Vectorised."""
        n_votes = np.asarray(n_votes)
        risk = np.asarray(risk, dtype=float)
        done = (n_votes >= self.min_votes) & (risk <= self.min_risk)
        if self.max_votes is not None:
            done |= n_votes >= self.max_votes
        return bool(done) if done.ndim == 0 else done

    def worker_record(self, worker_id) -> dict[str, Any]:
        """What the model knows about one worker: votes, expected accuracy, confusion matrix."""
        self._check_fitted()
        code = self._worker_index.get(worker_id)
        if code is None:
            obs = self.pooled_
            n_votes = 0
        else:
            obs = np.exp(self.log_obs_[code])
            n_votes = int(np.count_nonzero(self._w == code))
        return {
            "worker": worker_id,
            "n_votes": n_votes,
            "accuracy": float(np.diagonal(obs) @ np.exp(self.log_prior_)),
            "confusion": obs,
        }

    def _check_fitted(self) -> None:
        if not hasattr(self, "log_obs_"):
            raise RuntimeError(f"{type(self).__name__} is not fitted yet: call fit or partial_fit first")


class OnlineBinary(OnlineMulticlass):
    r"""The two-coin model of Lean Crowdsourcing for yes/no questions, fit online.

    Each worker has a true-positive rate :math:`a_w = P(y^w = 1 \mid z = 1)` and a true-negative
    rate :math:`b_w = P(y^w = 0 \mid z = 0)` with Beta priors pooled over workers:

    .. math::
        a_w = \frac{TP_w + \beta \bar a}{P_w + \beta}, \qquad
        b_w = \frac{TN_w + \beta \bar b}{N_w + \beta},

    soft counts from the current posteriors (Branson, Van Horn & Perona, CVPR 2017). Labels are 0
    and 1 (or booleans); ``prob_`` is :math:`P(z = 1)`, ``risk_ = min(prob, 1 - prob)`` (which is
    ``prob·(1−label) + (1−prob)·label``), ``tpr_``/``tnr_`` the worker rates. Everything else is
    :class:`OnlineMulticlass` with ``classes=(0, 1)``.

    Parameters
    ----------
    min_risk : float, default=0.02
        A task with ``min_votes`` votes is finished once its risk is at most this.
    min_votes : int, default=2
        Fewest votes before a task can finish.
    max_votes : int or None, default=5
        A task with this many votes is finished; None: no cap.
    prior_strength : float, default=2.0
        ``\beta``, the pooled prior's weight in votes.
    prior_accuracy : float, default=0.7
        The diagonal of the base belief ``b``.
    pooled_strength : float, default=2.0
        ``\beta_0``, the base belief's weight in the pooled matrix.
    n_iter : int, default=50
        Most EM iterations of :meth:`fit` (and of a first :meth:`partial_fit`).
    partial_iter : int, default=10
        Most EM iterations of a later :meth:`partial_fit` (warm-started).
    tol : float, default=1e-6
        Stop once the mean log-likelihood per vote changes by less.
    machine_workers : sequence, default=()
        Workers that are predictors, not people: kept out of the pooled prior (above).

    Attributes
    ----------
    tasks_ : ndarray (n_tasks,)
        The task ids (sorted where comparable): the order of every per-task array.
    workers_ : ndarray (n_workers,)
        The worker ids (sorted where comparable): the order of every per-worker array.
    classes_ : ndarray (K,)
        The labels (sorted where comparable): the columns of ``proba_``.
    proba_ : ndarray (n_tasks, K)
        Each task's posterior over ``classes_``.
    label_index_ : ndarray (n_tasks,)
        Index into ``classes_`` of each task's label.
    labels_ : ndarray (n_tasks,)
        Each task's label (ties to the first class).
    risk_ : ndarray (n_tasks,)
        ``1 - max_k P(z = k | votes)``.
    n_votes_ : ndarray (n_tasks,)
        Answers per task.
    finished_ : ndarray (n_tasks,) of bool
        The stopping rule per task (:meth:`is_finished`).
    skills_ : ndarray (n_workers,)
        Each worker's expected accuracy.
    log_obs_ : ndarray (n_workers, K, K)
        Log confusion matrices, ``[w, true, vote]``.
    pooled_, log_pooled_ : ndarray (K, K)
        The pooled confusion matrix (the prior of a new worker) and its log.
    log_prior_ : ndarray (K,)
        Log class prior.
    soft_counts_ : ndarray (n_workers, K, K)
        Expected vote counts ``N^w``, ``[w, true, vote]``.
    n_iter_ : int
        Iterations of the last fit.
    converged_ : bool
        Whether the last fit's change fell below ``tol`` before its iterations ran out.
    prob_ : ndarray (n_tasks,)
        P(z = 1).
    tpr_, tnr_ : ndarray (n_workers,)
        Each worker's true-positive and true-negative rate.
    """

    def __init__(
        self,
        min_risk: float = 0.02,
        min_votes: int = 2,
        max_votes: int | None = 5,
        prior_strength: float = 2.0,
        prior_accuracy: float = 0.7,
        pooled_strength: float = 2.0,
        n_iter: int = 50,
        partial_iter: int = 10,
        tol: float = 1e-6,
        machine_workers: Sequence[Any] = (),
    ):
        super().__init__(
            classes=None,
            min_risk=min_risk,
            min_votes=min_votes,
            max_votes=max_votes,
            prior_strength=prior_strength,
            prior_accuracy=prior_accuracy,
            pooled_strength=pooled_strength,
            n_iter=n_iter,
            partial_iter=partial_iter,
            tol=tol,
            machine_workers=machine_workers,
        )

    def _reset(self) -> None:
        super()._reset()
        self._class_index = {0: 0, 1: 1}

    def _codes(self, values, index, name, grow=True):
        if index is self._class_index:
            return binary_codes(values, name)
        return super()._codes(values, index, name, grow)

    def _em(self, n_iter):
        super()._em(n_iter)
        self.prob_ = self.proba_[:, 1]
        self._rates()

    def fit_blocks(self, matrix: SpilledTaskVoteMatrix) -> "OnlineBinary":
        """:meth:`OnlineMulticlass.fit_blocks` with label codes 0 and 1 (and `tpr_`, `tnr_`)."""
        super().fit_blocks(matrix)
        self._rates()
        return self

    def _rates(self) -> None:
        obs = np.exp(self.log_obs_)
        self.tpr_ = obs[:, 1, 1]
        self.tnr_ = obs[:, 0, 0]

    # Returns P(label = 1), not the posterior over `classes_`: the binary API, by design.
    def task_posterior(self, worker_ids, votes) -> tuple[float, float]:  # type: ignore[override]
        """`(P(label = 1), risk)` of ONE task from its votes and the stored worker records."""
        votes = [int(bool(v)) if isinstance(v, (bool, np.bool_)) else v for v in votes]
        proba, risk = super().task_posterior(worker_ids, votes)
        return float(proba[1]), risk


def binary_codes(values, name: str = "labels") -> np.ndarray:
    """Yes/no votes (0/1 or booleans) as int32 label codes; anything else is refused."""
    arr = _as_1d(values, name)
    dtype = _code_dtype(2)
    if arr.dtype.kind == "b":
        return arr.astype(dtype)
    if arr.dtype.kind in "iu" and _all_binary(arr):
        return arr.astype(dtype)
    bad = [v for v in arr.tolist() if v not in (0, 1) or isinstance(v, str)]
    if bad:
        raise ValueError(f"binary votes must be 0/1 or booleans, got {bad[0]!r}")
    return np.asarray(arr.tolist(), dtype=dtype)


def _code_dtype(n: int):
    """int32 for codes below `n` when they fit (half the bytes a vote of intp), else intp."""
    return np.int32 if n < np.iinfo(np.int32).max else np.intp


def _append(old: np.ndarray, new: np.ndarray) -> np.ndarray:
    """`old` then `new`, in a dtype that holds both (int32 while the codes fit)."""
    dtype = np.promote_types(old.dtype, new.dtype)
    if dtype != np.intp and len(old) + len(new) >= np.iinfo(np.int32).max:
        dtype = np.dtype(np.intp)
    return np.concatenate([old, new]).astype(dtype, copy=False)


def _all_binary(arr: np.ndarray, chunk: int = 1 << 20) -> bool:
    """Every value 0 or 1? In chunks, so that no boolean temporary grows with the votes."""
    for start in range(0, len(arr), chunk):
        part = arr[start : start + chunk]
        if not ((part == 0) | (part == 1)).all():
            return False
    return True


def _by_vote(log_obs: np.ndarray) -> np.ndarray:
    """`(W, true, observed)` -> `(W * observed, true)`, the rows the vote matrix's columns index."""
    k = log_obs.shape[1]
    return np.ascontiguousarray(log_obs.transpose(0, 2, 1)).reshape(-1, k)


def _ids(index: dict) -> np.ndarray:
    """The index's ids as an array: typed where numpy keeps every id as it is, else objects."""
    ids = list(index)
    out = np.empty(len(ids), dtype=object)
    out[:] = ids
    try:
        return np.asarray(ids) if ids and _homogeneous_scalars(ids) else out
    except (ValueError, TypeError):
        return out


def _scalar(value):
    return value.item() if isinstance(value, np.generic) else value
