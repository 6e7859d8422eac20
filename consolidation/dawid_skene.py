"""Dawid–Skene: per-worker confusion matrices learned by EM, and its one-coin special case."""
from __future__ import annotations

from typing import Any, Mapping

import numpy as np
from scipy import sparse

from consolidation._encoding import Votes, encode_ids, encode_votes
from consolidation.majority_vote import vote_counts


def vote_matrix(votes: Votes) -> sparse.csr_matrix:
    """Sparse `(n_tasks, n_workers * n_classes)` count of votes: column `w * K + y`.

    One product with it sums anything over a task's votes (E step); one product with its
    transpose sums anything over a worker's votes per given label (M step).
    """
    k = votes.n_classes
    data = np.ones(len(votes.t), dtype=float)
    cols = votes.w * k + votes.y
    matrix = sparse.csr_matrix((data, (votes.t, cols)), shape=(votes.n_tasks, votes.n_workers * k))
    matrix.sum_duplicates()
    return matrix


def normalise_log(log_scores: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Row-wise softmax in log space; returns `(posteriors, log normalisers)`.

    Works on the transposed `(K, n_tasks)` copy, row by row: with few classes and many tasks,
    numpy's per-row reductions (and `scipy.special.logsumexp`) cost several times more.
    """
    scores = np.array(np.atleast_2d(log_scores).T, dtype=float, order="C")
    peak = scores[0].copy()
    for row in scores[1:]:
        np.maximum(peak, row, out=peak)
    scores -= peak
    np.exp(scores, out=scores)
    total = scores[0].copy()
    for row in scores[1:]:
        total += row
    scores /= total
    return scores.T, peak + np.log(total)


def _gold_codes(gold, task_ids: np.ndarray, classes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    if gold is None:
        return np.empty(0, np.intp), np.empty(0, np.intp)
    items = gold.items() if isinstance(gold, Mapping) else zip(*gold)
    task_index = {v: i for i, v in enumerate(task_ids.tolist())}
    class_index = {v: i for i, v in enumerate(classes.tolist())}
    pairs = [(task_index[t], class_index[c]) for t, c in items if t in task_index]
    if not pairs:
        return np.empty(0, np.intp), np.empty(0, np.intp)
    rows, labels = zip(*pairs)
    return np.asarray(rows, np.intp), np.asarray(labels, np.intp)


class _ConfusionEM:
    """EM over a latent true label with per-worker observation models; subclasses give the M step."""

    def __init__(self, n_iter: int = 100, tol: float = 1e-6, smoothing: float = 0.01):
        self.n_iter = n_iter
        self.tol = tol
        self.smoothing = smoothing

    def fit(self, tasks, workers, labels, gold: Mapping[Any, Any] | tuple | None = None):
        """Fit on the votes; `gold` ({task: true label} or `(tasks, labels)`) pins those tasks."""
        classes = None
        if gold is not None:
            gold_labels = list(gold.values()) if isinstance(gold, Mapping) else list(gold[1])
            label_values, _ = encode_ids(list(labels) + gold_labels, "labels")
            classes = label_values
        votes = encode_votes(tasks, workers, labels, classes=classes)
        gold_rows, gold_labels_idx = _gold_codes(gold, votes.tasks, votes.classes)
        n_tasks, k = votes.n_tasks, votes.n_classes
        matrix = vote_matrix(votes)
        matrix_t = matrix.T.tocsr()

        counts = vote_counts(votes.t, votes.y, n_tasks, k)
        proba = counts / counts.sum(axis=1, keepdims=True)
        proba[gold_rows] = np.eye(k)[gold_labels_idx]
        history: list[float] = []
        for _ in range(max(self.n_iter, 1)):
            log_prior, log_obs = self._m_step(matrix_t, proba, votes)
            log_post = np.asarray(matrix @ log_obs) + log_prior
            proba, norm = normalise_log(log_post)
            proba[gold_rows] = np.eye(k)[gold_labels_idx]
            history.append(float(norm.sum() / len(votes.t)))
            if len(history) > 1 and abs(history[-1] - history[-2]) < self.tol:
                break
        self.tasks_ = votes.tasks
        self.workers_ = votes.workers
        self.classes_ = votes.classes
        self.proba_ = proba
        self.label_index_ = proba.argmax(axis=1)
        self.labels_ = votes.classes[self.label_index_]
        self.priors_ = np.exp(log_prior)
        self.loss_history_ = history
        self.n_iter_ = len(history)
        self._set_skills(log_obs.reshape(votes.n_workers, k, k), self.priors_)
        return self

    def fit_predict(self, tasks, workers, labels, gold=None) -> np.ndarray:
        return self.fit(tasks, workers, labels, gold).labels_

    def _soft_counts(self, matrix_t, proba, votes: Votes) -> np.ndarray:
        """`(n_workers, K observed, K true)` expected counts of each worker's votes."""
        k = votes.n_classes
        return np.asarray(matrix_t @ proba).reshape(votes.n_workers, k, k)

    def _log_prior(self, proba: np.ndarray) -> np.ndarray:
        totals = proba.sum(axis=0) + self.smoothing
        return np.log(totals / totals.sum())

    def _set_skills(self, log_obs: np.ndarray, priors: np.ndarray) -> None:
        obs = np.exp(log_obs)  # (W, observed, true)
        diag = np.diagonal(obs, axis1=1, axis2=2)  # (W, K): P(y = k | z = k)
        self.skills_ = diag @ priors


class DawidSkene(_ConfusionEM):
    r"""Each worker ``w`` has a full confusion matrix; the true label ``z_j`` is latent.

    .. math::
        P(z_j = k) = p_k, \qquad P(y_j^w = l \mid z_j = k) = \pi^w_{kl},

        P(z_j = k \mid y) \propto p_k \prod_{w \in W_j} \pi^w_{k, y_j^w}.

    EM starting from the majority-vote fractions (Dawid & Skene 1979, "Maximum Likelihood
    Estimation of Observer Error-Rates Using the EM Algorithm", JRSS C 28(1)). The M step adds a
    symmetric Dirichlet pseudo-count ``smoothing`` to every cell of every confusion row (a MAP
    estimate, so a worker with few votes never gets a zero probability), the E step works in log
    space. Both steps are one sparse-matrix product over the votes. Stops after ``n_iter``
    iterations or when the mean log-likelihood per vote changes by less than ``tol`` (``tol=0``
    runs all iterations). ``skills_`` is each worker's expected accuracy, ``confusions_[w, k, l]``
    = P(vote l | true k).

    >>> ds = DawidSkene(n_iter=50).fit(tasks, workers, labels)          # doctest: +SKIP
    >>> ds.labels_, ds.proba_.max(axis=1), ds.skills_                   # doctest: +SKIP
    """

    def __init__(self, n_iter: int = 100, tol: float = 1e-6, smoothing: float = 0.01):
        super().__init__(n_iter=n_iter, tol=tol, smoothing=smoothing)

    def _m_step(self, matrix_t, proba, votes):
        k = votes.n_classes
        soft = self._soft_counts(matrix_t, proba, votes) + self.smoothing  # (W, obs, true)
        log_obs = np.log(soft) - np.log(soft.sum(axis=1, keepdims=True))
        return self._log_prior(proba), log_obs.reshape(votes.n_workers * k, k)

    def _set_skills(self, log_obs, priors):
        super()._set_skills(log_obs, priors)
        self.confusions_ = np.exp(log_obs).transpose(0, 2, 1)


class OneCoinDawidSkene(_ConfusionEM):
    r"""Dawid–Skene with one accuracy per worker; errors are spread evenly over the other labels.

    .. math::
        P(y_j^w = l \mid z_j = k) = s_w \text{ if } l = k, \text{ else } \frac{1 - s_w}{K - 1}.

    Fewer parameters than the full model, so it is steadier on workers with few votes (the
    "one-coin" model of e.g. Zhang, Chen, Zhou & Jordan 2014, "Spectral Methods meet EM", NeurIPS).
    ``s_w`` is a MAP estimate with Beta(``smoothing``, ``smoothing``) pseudo-counts; the E and M
    steps are those of :class:`DawidSkene`. ``skills_`` is ``s_w``.
    """

    def __init__(self, n_iter: int = 100, tol: float = 1e-6, smoothing: float = 0.01):
        super().__init__(n_iter=n_iter, tol=tol, smoothing=smoothing)

    def _m_step(self, matrix_t, proba, votes):
        k = votes.n_classes
        soft = self._soft_counts(matrix_t, proba, votes)
        correct = np.trace(soft, axis1=1, axis2=2)
        total = soft.sum(axis=(1, 2))
        skill = (correct + self.smoothing) / (total + 2 * self.smoothing)
        skill = np.clip(skill, 1e-12, 1 - 1e-12)
        wrong = np.log1p(-skill) - np.log(max(k - 1, 1))
        log_obs = np.repeat(wrong[:, None, None], k, axis=1).repeat(k, axis=2)
        idx = np.arange(k)
        log_obs[:, idx, idx] = np.log(skill)[:, None]
        return self._log_prior(proba), log_obs.reshape(votes.n_workers * k, k)

    def _set_skills(self, log_obs, priors):
        self.skills_ = np.exp(log_obs[:, 0, 0]) if log_obs.shape[1] else np.empty(0)
