"""MACE: each worker either knows the answer or, with some probability, spams from its own
distribution over labels."""
from __future__ import annotations

import numpy as np
from scipy.special import digamma

from consolidation._encoding import encode_votes
from consolidation._fitted import FitPredictProba, set_label_results
from consolidation._kernels import softmax_rows, weighted_counts


class MACE(FitPredictProba):
    r"""Multi-Annotator Competence Estimation (Hovy, Berg-Kirkpatrick, Vaswani & Hovy 2013, NAACL).

    .. math::
        z_j \sim \mathrm{Uniform}(K), \qquad S^w_j \sim \mathrm{Bernoulli}(\theta_w), \qquad
        y^w_j = z_j \text{ if } S^w_j = 0, \text{ else } y^w_j \sim \xi_w,

        P(y^w_j = l \mid z_j = k) = (1 - \theta_w)\,[l = k] + \theta_w\, \xi_{w l}.

    ``spamming_[w] = (\theta_w, 1 - \theta_w)`` (P(spam), P(knows)), ``thetas_[w] = \xi_w`` (its spam
    distribution), ``skills_ = 1 - \theta_w``. EM over the latent ``z`` and ``S``: the E step gives each
    vote's expected spam indicator and each task's posterior, the M step normalises the expected
    counts. ``method="vb"`` (default, as crowd-kit) is variational Bayes with a Beta(``alpha``,
    ``beta``) prior on ``\theta_w`` and a symmetric Dirichlet(10) prior on ``\xi_w``: the parameters
    become ``exp(psi(n + prior) - psi(sum))`` (rows that sum to a little under 1, kept so as crowd-kit
    does); ``method="em"`` adds ``smoothing`` / K to the counts (0.01 / K: the value crowd-kit uses,
    whatever its ``smoothing`` says).
    Each of ``n_restarts`` runs starts from a random point (uniform in [1, 2 + ``default_noise``],
    normalised, from ``random_state``) and runs ``n_iter`` iterations; the run with the best marginal
    likelihood is kept. With ``random_state=None`` the first run starts from the symmetric point
    (P(knows) = 1/2, uniform spam distributions), so the fit does not depend on the order of the
    workers or the names of the labels. crowd-kit re-seeds every restart with the same state, so its default ten
    restarts are one run: ours default to one. crowd-kit 1.4.2 also reads its spam distributions back
    in sorted worker order while indexing them in first-seen order, so there each worker is given
    another's ``\xi`` unless the ids first appear in sorted order (replicating that reproduces its
    0.861 on bench/consolidate.py's sparse-2c crowd, against 0.842 for the model as written;
    on d_sentiment it costs crowd-kit 0.7 point).

    Parameters
    ----------
    n_restarts : int, default=1
        Runs from random starts; the best marginal likelihood is kept.
    n_iter : int, default=50
        EM iterations of each run (always all of them, as crowd-kit).
    method : {'vb', 'em'}, default='vb'
        Variational Bayes or plain EM.
    smoothing : float, default=0.01
        EM's pseudo-count, divided by K.
    default_noise : float, default=0.5
        Random starts are uniform in [1, 2 + default_noise], normalised.
    alpha, beta : float, default=0.5
        The Beta prior on P(spam) (``method='vb'``).
    random_state : int or None, default=None
        Seed of the random starts; None: the first run starts symmetric.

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
    spamming_ : ndarray (n_workers, 2)
        (P(spam), P(knows)) per worker.
    thetas_ : ndarray (n_workers, K)
        Each worker's spam distribution ``\xi_w``.
    skills_ : ndarray (n_workers,)
        P(knows), ``1 - \theta_w``.
    log_likelihood_ : float
        Marginal log-likelihood of the kept run.
    n_iter_ : int
        Iterations of the kept run (always ``n_iter``).
    converged_ : bool
        Whether the kept run's last iteration changed no label.
    """

    labels_: np.ndarray  # set by fit

    def __init__(self, n_restarts: int = 1, n_iter: int = 50, method: str = "vb", smoothing: float = 0.01,
                 default_noise: float = 0.5, alpha: float = 0.5, beta: float = 0.5,
                 random_state: int | None = None):
        self.n_restarts = n_restarts
        self.n_iter = n_iter
        self.method = method
        self.smoothing = smoothing
        self.default_noise = default_noise
        self.alpha = alpha
        self.beta = beta
        self.random_state = random_state

    def fit(self, tasks, workers, labels) -> "MACE":
        if self.method not in ("vb", "em"):
            raise ValueError(f"method must be 'vb' or 'em', got {self.method!r}")
        votes = encode_votes(tasks, workers, labels)
        k, n_w = votes.n_classes, votes.n_workers
        rng = np.random.default_rng(self.random_state)
        best = None
        for restart in range(max(self.n_restarts, 1)):
            if restart == 0 and self.random_state is None:  # the symmetric start: no worker or label favoured
                spam, xi = np.full((n_w, 2), 0.5), np.ones((n_w, k))
            else:
                spam = rng.uniform(1, 2 + self.default_noise, (n_w, 2))
                xi = rng.uniform(1, 2 + self.default_noise, (n_w, k))
            spam /= spam.sum(axis=1, keepdims=True)
            xi /= xi.sum(axis=1, keepdims=True)
            before = None
            for _ in range(self.n_iter):
                loglik, before, spam_counts, strategy_counts = self._e_step(votes, spam, xi)
                spam, xi = self._m_step(spam_counts, strategy_counts)
            loglik, proba, _, _ = self._e_step(votes, spam, xi)
            settled = before is not None and bool((before.argmax(axis=1) == proba.argmax(axis=1)).all())
            if best is None or loglik > best[0]:
                best = (loglik, proba, spam, xi, settled)
        assert best is not None  # the first restart always sets it
        self.log_likelihood_, proba, self.spamming_, self.thetas_, self.converged_ = best
        self.n_iter_ = self.n_iter
        self.skills_ = self.spamming_[:, 1]
        set_label_results(self, votes, proba)
        return self

    @staticmethod
    def _e_step(votes, spam, xi):
        k, t, w, y = votes.n_classes, votes.t, votes.w, votes.y
        spam_part = spam[w, 0] * xi[w, y]  # P(vote | spam), every class alike
        know = spam[w, 1]
        base = np.log(spam_part)
        gain = np.log(spam_part + know) - base  # extra log-likelihood when the vote is the true class
        scores = weighted_counts(votes, gain) - np.log(k)
        base_by_task = np.bincount(t, base, votes.n_tasks)
        proba, log_norm = softmax_rows(scores)
        loglik = float((log_norm + base_by_task).sum())
        p_right = proba[t, y]  # posterior that the vote's label is the truth
        knew = p_right * know / (spam_part + know)
        spammed = 1.0 - knew
        spam_counts = np.stack([np.bincount(w, spammed, votes.n_workers), np.bincount(w, knew, votes.n_workers)], 1)
        strategy_counts = np.bincount(w * k + y, spammed, votes.n_workers * k).reshape(votes.n_workers, k)
        return loglik, proba, spam_counts, strategy_counts

    def _m_step(self, spam_counts, strategy_counts):
        if self.method == "vb":
            prior = np.array([self.alpha, self.beta])
            spam = np.exp(digamma(spam_counts + prior) - digamma((spam_counts + prior).sum(axis=1, keepdims=True)))
            strat = strategy_counts + 10.0
            xi = np.exp(digamma(strat) - digamma(strat.sum(axis=1, keepdims=True)))
        else:
            smooth = self.smoothing / strategy_counts.shape[1]
            spam = (spam_counts + smooth) / (spam_counts + smooth).sum(axis=1, keepdims=True)
            xi = (strategy_counts + smooth) / (strategy_counts + smooth).sum(axis=1, keepdims=True)
        return spam, xi

