"""Dawid–Skene: per-worker confusion matrices learned by EM, and its one-coin special case."""
from __future__ import annotations

from typing import Any, Callable, Iterator, Mapping

import numpy as np

from consolidation._encoding import encode_ids, encode_votes
from consolidation._fitted import FitPredictProba
from consolidation._kernels import normalise_log, vote_counts
from consolidation._vote_matrix import SpilledTaskVoteMatrix, TaskVoteMatrix

# SpilledTaskVoteMatrix: what `fit_blocks` takes, so callers import it with the models.
__all__ = ["BayesianDawidSkene", "DawidSkene", "OneCoinDawidSkene", "SpilledTaskVoteMatrix"]


def _gold_codes(gold, task_ids: np.ndarray, classes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    if gold is None:
        return np.empty(0, np.intp), np.empty(0, np.intp)
    items = gold.items() if isinstance(gold, Mapping) else zip(*gold)
    task_index = {v: i for i, v in enumerate(task_ids.tolist())}
    class_index = {v: i for i, v in enumerate(classes.tolist())}
    pairs = [(task_index[t], class_index[c]) for t, c in items if t in task_index]
    if not pairs:
        return np.empty(0, np.intp), np.empty(0, np.intp)
    rows, labels = (np.asarray(column, np.intp) for column in zip(*pairs))
    # A task given twice keeps its last label, as a dict would.
    _, last_from_end = np.unique(rows[::-1], return_index=True)
    keep = np.sort(len(rows) - 1 - last_from_end)
    return rows[keep], labels[keep]


class _ConfusionEM(FitPredictProba):
    """EM over a latent true label with per-worker observation models; subclasses give the M step."""

    _m_step: Callable[[np.ndarray, np.ndarray], tuple[Any, np.ndarray]]  # each subclass's own M step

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
        k = votes.n_classes
        matrix = TaskVoteMatrix(votes)

        # Counted from the codes, not as `matrix @ one-hot`: that gathers from a (workers * K, K) table,
        # as slow as an E step once it outgrows the cache (120 against 54 ms at 10^7 votes).
        proba = vote_counts(votes.t, votes.y, votes.n_tasks, k).astype(matrix.dtype)
        proba /= proba.sum(axis=1, keepdims=True)
        proba[gold_rows] = np.eye(k, dtype=proba.dtype)[gold_labels_idx]
        class_totals = proba.sum(axis=0, dtype=np.float64)
        soft = matrix.soft_counts(proba)
        history: list[float] = []
        n_iter, converged = max(self.n_iter, 1), False
        for i in range(n_iter):
            log_prior, log_obs = self._m_step(soft.reshape(votes.n_workers, k, k), class_totals)
            loglik, class_totals, soft = matrix.posterior(
                log_obs, log_prior, out=proba, gold=(gold_rows, gold_labels_idx), next_soft=i < n_iter - 1
            )
            history.append(loglik / len(votes.t))
            if len(history) > 1 and abs(history[-1] - history[-2]) < self.tol:
                converged = True
                break
        proba = proba.astype(np.float64)
        self.tasks_ = votes.tasks
        self.workers_ = votes.workers
        self.classes_ = votes.classes
        self.proba_ = proba
        self.label_index_ = proba.argmax(axis=1)
        self.labels_ = votes.classes[self.label_index_]
        self.priors_ = np.exp(log_prior)
        self.loss_history_ = history
        self.n_iter_ = len(history)
        self.converged_ = converged
        self._set_skills(log_obs.reshape(votes.n_workers, k, k), self.priors_)
        return self

    def fit_blocks(self, matrix: "SpilledTaskVoteMatrix") -> "_ConfusionEM":
        """`fit` on votes spilled block by block (worker and label codes, no gold): the same EM
        with one block of votes in memory at a time. Fits the worker records (`workers_` and
        `classes_` are the codes) but no per-task arrays: :meth:`posterior_blocks` gives those a
        block at a time. Sums run block by block: equal to `fit`'s but for rounding."""
        if matrix.n_votes == 0:
            raise ValueError("no votes: the vote matrix is empty")
        k, n_workers = matrix.n_classes, matrix.n_workers
        by_column = np.tile(np.eye(k, dtype=matrix.dtype), (n_workers, 1))
        class_totals, soft = np.zeros(k), np.zeros((n_workers * k, k))
        for _, block in matrix.block_matrices():  # start from the vote fractions, as `fit` does
            proba = block @ by_column
            proba /= proba.sum(axis=1, keepdims=True)
            class_totals += proba.sum(axis=0, dtype=np.float64)
            soft += block.T @ proba
        history: list[float] = []
        n_iter, converged = max(self.n_iter, 1), False
        for i in range(n_iter):
            log_prior, log_obs = self._m_step(soft.reshape(n_workers, k, k), class_totals)
            loglik, class_totals, soft = matrix.posterior(log_obs, log_prior, next_soft=i < n_iter - 1)
            history.append(loglik / matrix.n_votes)
            if len(history) > 1 and abs(history[-1] - history[-2]) < self.tol:
                converged = True
                break
        self.workers_ = np.arange(n_workers)
        self.classes_ = np.arange(k)
        self.log_obs_, self.log_prior_ = log_obs, log_prior
        self.priors_ = np.exp(log_prior)
        self.loss_history_ = history
        self.n_iter_ = len(history)
        self.converged_ = converged
        self._set_skills(log_obs.reshape(n_workers, k, k), self.priors_)
        return self

    def posterior_blocks(self, matrix: "SpilledTaskVoteMatrix") -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """`(task ids, posteriors (tasks, K), number of votes)` of each block, from :meth:`fit_blocks`."""
        table = np.asarray(self.log_obs_, dtype=matrix.dtype)
        for task_ids, block in matrix.block_matrices():
            proba, _ = normalise_log(block @ table + self.log_prior_)
            yield task_ids, proba, np.asarray(block.sum(axis=1), dtype=np.int64).reshape(-1)

    def _log_prior(self, class_totals: np.ndarray) -> np.ndarray:
        """`class_totals` = the posteriors summed over tasks."""
        totals = class_totals + self.smoothing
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

    Parameters
    ----------
    n_iter : int, default=100
        Most EM iterations.
    tol : float, default=1e-6
        Stop once the mean log-likelihood per vote changes by less (0: run every iteration).
    smoothing : float, default=0.01
        Dirichlet pseudo-count added to every confusion cell and class (a MAP estimate).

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
    priors_ : ndarray (K,)
        The fitted class prior.
    skills_ : ndarray (n_workers,)
        Each worker's expected accuracy.
    confusions_ : ndarray (n_workers, K, K)
        ``confusions_[w, k, l]`` = P(vote l | true k).
    loss_history_ : list of float
        The mean log-likelihood per vote after each iteration.
    n_iter_ : int
        Iterations run.
    converged_ : bool
        Whether the change fell below ``tol`` before ``n_iter`` iterations ran out.

    Examples
    --------
    >>> ds = DawidSkene(n_iter=50).fit(tasks, workers, labels)          # doctest: +SKIP
    >>> ds.labels_, ds.proba_.max(axis=1), ds.skills_                   # doctest: +SKIP
    """

    def __init__(self, n_iter: int = 100, tol: float = 1e-6, smoothing: float = 0.01):
        super().__init__(n_iter=n_iter, tol=tol, smoothing=smoothing)

    def _m_step(self, soft, class_totals):
        """`soft[w, observed, true]` expected counts -> log prior, `(W * K, K)` log confusions."""
        n_workers, k, _ = soft.shape
        soft = soft + self.smoothing
        log_obs = np.log(soft) - np.log(soft.sum(axis=1, keepdims=True))
        return self._log_prior(class_totals), log_obs.reshape(n_workers * k, k)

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

    Parameters
    ----------
    n_iter : int, default=100
        Most EM iterations.
    tol : float, default=1e-6
        Stop once the mean log-likelihood per vote changes by less (0: run every iteration).
    smoothing : float, default=0.01
        Beta pseudo-counts of each worker's accuracy, and the class prior's.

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
    priors_ : ndarray (K,)
        The fitted class prior.
    skills_ : ndarray (n_workers,)
        Each worker's accuracy ``s_w``.
    loss_history_ : list of float
        The mean log-likelihood per vote after each iteration.
    n_iter_ : int
        Iterations run.
    converged_ : bool
        Whether the change fell below ``tol`` before ``n_iter`` iterations ran out.
    """

    def __init__(self, n_iter: int = 100, tol: float = 1e-6, smoothing: float = 0.01):
        super().__init__(n_iter=n_iter, tol=tol, smoothing=smoothing)

    def _m_step(self, soft, class_totals):
        n_workers, k, _ = soft.shape
        correct = np.trace(soft, axis1=1, axis2=2)
        total = soft.sum(axis=(1, 2))
        skill = (correct + self.smoothing) / (total + 2 * self.smoothing)
        skill = np.clip(skill, 1e-12, 1 - 1e-12)
        wrong = np.log1p(-skill) - np.log(max(k - 1, 1))
        log_obs = np.repeat(wrong[:, None, None], k, axis=1).repeat(k, axis=2)
        idx = np.arange(k)
        log_obs[:, idx, idx] = np.log(skill)[:, None]
        return self._log_prior(class_totals), log_obs.reshape(n_workers * k, k)

    def _set_skills(self, log_obs, priors):
        self.skills_ = np.exp(log_obs[:, 0, 0]) if log_obs.shape[1] else np.empty(0)


class BayesianDawidSkene(_ConfusionEM):
    r"""Dawid–Skene with Dirichlet priors on the confusion rows, their strength learned from the crowd.

    .. math::
        \pi^w_{k\cdot} \sim \mathrm{Dir}(1 + s\, m_{k\cdot}), \qquad p \sim \mathrm{Dir}(1 + a), \qquad
        d_{kl} = \delta \text{ if } l = k \text{ else } \frac{1 - \delta}{K - 1}.

    ``m`` is the prior mean of a worker's confusion matrix: with ``pooling=True`` the population
    confusion matrix, the mean of every worker's rows (each row shrunk toward ``d`` by ``s`` votes;
    each worker counts once, so one prolific spammer cannot drag it); with ``pooling=False`` the
    diagonal-favouring ``d`` itself (``\delta`` = ``diagonal``). ``s`` = ``strength`` is the prior's
    weight in votes; ``"auto"`` (default) learns it in each M step as the precision that best explains
    how much the workers' counts differ from ``m`` (a Dirichlet-multinomial fit, Minka 2000): workers
    who answer alike shrink hard, workers who differ keep their own matrices. ``a`` = ``class_prior``
    pseudo-votes per class. EM to the MAP (``method="map"``):

    .. math::
        \pi^w_{kl} = \frac{n^w_{kl} + s\, m_{kl}}{n^w_k + s},

    with ``n^w_{kl}`` the expected count of ``w``'s votes ``l`` on tasks of true class ``k``. So a worker
    with one vote gets ``m`` moved by ``1 / (1 + s)`` of a vote toward that answer: its vote weighs
    about what an average worker's does (a majority vote weighted by the crowd's log-odds), never
    what a perfect or a useless worker's would, which is what plain Dawid–Skene's ML estimate makes
    of it (its one vote agrees with the posterior it helped make, so it looks perfect). A worker with
    hundreds of votes gets its own matrix, as in Dawid–Skene. ``method="vb"``: mean-field variational
    Bayes on the same model, the E step using ``E[log pi] = psi(n + s m) - psi(n_k + s)`` (discounts
    few-vote workers a little more).

    The E and M steps are those of :class:`DawidSkene` (one sparse product over the votes each);
    ``confusions_[w, k, l]`` = P(vote l | true k), ``population_confusion_`` = ``m``,
    ``strength_`` the ``s`` used last, ``skills_`` each worker's expected accuracy.

    Parameters
    ----------
    strength : float or 'auto', default='auto'
        The prior's weight ``s`` in votes; ``'auto'`` learns it in each M step.
    diagonal : float, default=0.7
        ``\delta``, the diagonal of the hyper-prior ``d``.
    class_prior : float, default=1.0
        Pseudo-votes per class of the class prior.
    pooling : bool, default=True
        Shrink toward the population confusion matrix (else toward ``d``).
    method : {'map', 'vb'}, default='map'
        EM to the MAP, or mean-field variational Bayes.
    n_iter : int, default=100
        Most EM iterations.
    tol : float, default=1e-6
        Stop once the mean log-likelihood per vote changes by less (0: run every iteration).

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
    priors_ : ndarray (K,)
        The fitted class prior.
    skills_ : ndarray (n_workers,)
        Each worker's expected accuracy.
    confusions_ : ndarray (n_workers, K, K)
        ``confusions_[w, k, l]`` = P(vote l | true k).
    population_confusion_ : ndarray (K, K)
        ``m``, the prior mean of a worker's confusion matrix.
    strength_ : float
        The ``s`` of the last M step.
    loss_history_ : list of float
        The mean log-likelihood per vote after each iteration.
    n_iter_ : int
        Iterations run.
    converged_ : bool
        Whether the change fell below ``tol`` before ``n_iter`` iterations ran out.
    """

    def __init__(self, strength: float | str = "auto", diagonal: float = 0.7, class_prior: float = 1.0,
                 pooling: bool = True, method: str = "map", n_iter: int = 100, tol: float = 1e-6):
        super().__init__(n_iter=n_iter, tol=tol, smoothing=class_prior)
        self.strength = strength
        self.diagonal = diagonal
        self.class_prior = class_prior
        self.pooling = pooling
        self.method = method

    def _check(self, k: int) -> None:
        if not (isinstance(self.strength, str) and self.strength == "auto") and not (
                isinstance(self.strength, (int, float)) and self.strength > 0):
            raise ValueError(f"strength must be 'auto' or a positive number, got {self.strength!r}")
        if not 0 < self.diagonal < 1 and k > 1:
            raise ValueError(f"diagonal must be between 0 and 1, got {self.diagonal!r}")
        if not self.class_prior >= 0:
            raise ValueError(f"class_prior must be non-negative, got {self.class_prior!r}")
        if self.method not in ("map", "vb"):
            raise ValueError(f"method must be 'map' or 'vb', got {self.method!r}")

    def fit(self, tasks, workers, labels, gold=None):
        self._strength, self._strength_settled = 1.0, False  # each M step starts from the last one's
        return super().fit(tasks, workers, labels, gold)

    def fit_blocks(self, matrix):
        self._strength, self._strength_settled = 1.0, False
        return super().fit_blocks(matrix)

    def hyper_prior(self, k: int) -> np.ndarray:
        """`d[observed, true]`: the diagonal-favouring rows (as columns, like the soft counts)."""
        if k == 1:
            return np.ones((1, 1))
        d = np.full((k, k), (1 - self.diagonal) / (k - 1))
        np.fill_diagonal(d, self.diagonal)
        return d

    def _m_step(self, soft, class_totals):
        """`soft[w, observed, true]` expected counts -> log prior, `(W * K, K)` log confusions."""
        n_workers, k, _ = soft.shape
        self._check(k)
        d = self.hyper_prior(k)
        learn = isinstance(self.strength, str)
        s = getattr(self, "_strength", 1.0) if learn else float(self.strength)
        if self.pooling:
            active = soft.sum(axis=(1, 2)) > 0  # a worker with no votes (in a spilled matrix) is no one
            rows = soft[active] + s * d if active.any() else s * d[None]
            population = (rows / rows.sum(axis=1, keepdims=True)).mean(axis=0)
        else:
            population = d
        if learn and not getattr(self, "_strength_settled", False):
            new = _dirichlet_precision(soft, population, s)
            # Settled once an M step moves it by under 0.1%: later ones would cost the digammas for nothing.
            self._strength_settled = abs(new - s) < 1e-3 * s
            s = self._strength = new
        self.strength_ = s
        self.population_confusion_ = population.T.copy()
        counts = soft + s * population
        totals = counts.sum(axis=1, keepdims=True)
        if self.method == "vb":
            from scipy.special import digamma

            log_obs = digamma(counts) - digamma(totals)
            prior_counts = class_totals + self.class_prior
            log_prior = digamma(prior_counts) - digamma(prior_counts.sum())
        else:
            log_obs = np.log(counts) - np.log(totals)
            log_prior = self._log_prior(class_totals)
        return log_prior, log_obs.reshape(n_workers * k, k)

    def _set_skills(self, log_obs, priors):
        obs = np.exp(log_obs)
        if self.method == "vb":  # exp E[log pi] is sub-normalised: report the normalised rows
            obs = obs / obs.sum(axis=1, keepdims=True)
        self.skills_ = np.diagonal(obs, axis1=1, axis2=2) @ priors
        self.confusions_ = obs.transpose(0, 2, 1)


def _dirichlet_precision(soft: np.ndarray, mean: np.ndarray, start: float, n_iter: int = 8,
                         bounds: tuple[float, float] = (0.05, 200.0)) -> float:
    """The precision `s` of Dirichlet(s * mean) rows that maximises the Dirichlet-multinomial
    likelihood of every worker's (expected) counts, the mean held (Minka 2000, "Estimating a
    Dirichlet distribution"): Newton's method in log s from `start` (the last M step's), the second
    derivative by a finite difference of the first (scipy's trigamma is 20x slower than digamma).
    Only the cells with votes are evaluated: an empty cell or row adds nothing. `soft[w, observed,
    true]`, `mean[observed, true]`. Workers who all answer alike give a large `s` (shrink hard),
    workers who differ a small one."""
    from scipy.special import digamma

    totals = soft.sum(axis=1)  # (W, true)
    cells = soft > 0
    n_cell = soft[cells]
    m_cell = np.broadcast_to(mean, soft.shape)[cells]
    n_row = totals[totals > 0]

    def slope(u: float) -> float:  # d/du of the log-likelihood, u = log s
        s = np.exp(u)
        a = s * m_cell
        return s * (float((digamma(s) - digamma(n_row + s)).sum())
                    + float((m_cell * (digamma(n_cell + a) - digamma(a))).sum()))

    lo, hi = np.log(bounds[0]), np.log(bounds[1])
    u = float(np.clip(np.log(start), lo, hi))
    for _ in range(n_iter):
        g = slope(u)
        h = (slope(u + 1e-4) - g) / 1e-4
        step = -g / h if h < 0 else np.sign(g)  # not concave here: a unit step uphill
        u_new = float(np.clip(u + np.clip(step, -2.0, 2.0), lo, hi))
        done = abs(u_new - u) < 1e-5
        u = u_new
        if done:
            break
    return float(np.exp(u))
