"""GLAD: worker ability and task difficulty, learned together by EM."""
from __future__ import annotations

import numpy as np
from scipy.special import expit, log_expit

from consolidation._encoding import encode_votes
from consolidation._fitted import FitPredictProba, set_label_results
from consolidation._kernels import softmax_rows, weighted_counts


class GLAD(FitPredictProba):
    r"""Generative model of Labels, Abilities and Difficulties (Whitehill et al. 2009, NeurIPS).

    .. math::
        P(y^w_j = z_j) = \sigma(\alpha_w e^{\beta_j}), \qquad
        P(y^w_j = l \ne z_j) = \frac{1 - \sigma(\alpha_w e^{\beta_j})}{K - 1},

    ``\alpha_w`` the worker's ability (negative: an adversary), ``e^{\beta_j}`` the task's inverse
    difficulty, Gaussian priors ``\alpha_w \sim N(\mu_\alpha, 1)``, ``\beta_j \sim N(\mu_\beta, 1)`` and a
    fixed class prior (uniform by default). EM: the E step is the posterior of each ``z_j``; the M step
    maximises the expected complete log-likelihood

    .. math::
        Q = \sum_{v} \big[p_v \log\sigma(x_v) + (1 - p_v)(\log(1 - \sigma(x_v)) - \log(K - 1))\big]
            - \tfrac12\|\alpha - \mu_\alpha\|^2 - \tfrac12\|\beta - \mu_\beta\|^2,

    (``x_v = \alpha_w e^{\beta_j}``, ``p_v`` = the posterior of the vote's label) over all ``\alpha, \beta``
    at once, with the gradient ``\partial Q / \partial x_v = p_v - \sigma(x_v)`` summed by worker and by
    task (`np.bincount`): at most ``m_step_max_iter`` sweeps of a Newton step in every ``\alpha_w`` (exact:
    ``Q`` is concave in it) then a Fisher-scoring step in every ``\beta_j``, each a diagonal update
    halved where it would lower that parameter's own terms of ``Q``. crowd-kit's ``GLAD``
    semantics: ``\mu_\alpha = \mu_\beta = 1``, ``alphas_`` and ``betas_`` start at 1, the loop stops when
    the expected log-likelihood per vote gains less than ``tol``. (crowd-kit's M step is conjugate
    gradients over all parameters, up to 25 steps; the diagonal Newton steps reach the same optimum
    with no line search, since each parameter's terms touch only its own votes.)

    Parameters
    ----------
    n_iter : int, default=100
        Most EM iterations.
    tol : float, default=1e-5
        Stop once the expected log-likelihood per vote gains less.
    m_step_max_iter : int, default=25
        Most Newton sweeps per M step.
    m_step_tol : float, default=1e-2
        An M step stops once its largest gradient is smaller.
    alphas_prior_mean : float, default=1.0
        ``\mu_\alpha``, the abilities' prior mean.
    betas_prior_mean : float, default=1.0
        ``\mu_\beta``, the log inverse difficulties' prior mean.
    labels_priors : mapping or None, default=None
        {label: prior weight}; None: uniform.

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
    alphas_ : ndarray (n_workers,)
        Worker abilities (negative: adversarial).
    betas_ : ndarray (n_tasks,)
        Log inverse difficulties ``\beta_j``.
    skills_ : ndarray (n_workers,)
        ``alphas_``.
    priors_ : ndarray (K,)
        The fitted class prior.
    loss_history_ : list of float
        The expected log-likelihood per vote after each iteration.
    n_iter_ : int
        Iterations run.
    converged_ : bool
        Whether the gain fell below ``tol`` before ``n_iter`` iterations ran out.
    """

    labels_: np.ndarray  # set by fit

    def __init__(self, n_iter: int = 100, tol: float = 1e-5, m_step_max_iter: int = 25,
                 m_step_tol: float = 1e-2, alphas_prior_mean: float = 1.0, betas_prior_mean: float = 1.0,
                 labels_priors=None):
        self.n_iter = n_iter
        self.tol = tol
        self.m_step_max_iter = m_step_max_iter
        self.m_step_tol = m_step_tol
        self.alphas_prior_mean = alphas_prior_mean
        self.betas_prior_mean = betas_prior_mean
        self.labels_priors = labels_priors

    def fit(self, tasks, workers, labels) -> "GLAD":
        votes = encode_votes(tasks, workers, labels)
        k, t, w, y = votes.n_classes, votes.t, votes.w, votes.y
        n_w, n_t = votes.n_workers, votes.n_tasks
        if self.labels_priors is None:
            log_prior = np.full(k, -np.log(k))
        else:
            prior = np.asarray([self.labels_priors[c] for c in votes.classes.tolist()], dtype=float)
            log_prior = np.log(prior / prior.sum())
        log_wrong = np.log(k - 1) if k > 1 else 0.0
        mu_a, mu_b = float(self.alphas_prior_mean), float(self.betas_prior_mean)
        alpha, beta = np.full(n_w, 1.0), np.full(n_t, 1.0)

        def e_step(alpha, beta):
            x = alpha[w] * np.exp(beta[t])
            # log P(right) - log P(wrong): the only term that differs between the task's classes.
            gain = log_expit(x) - log_expit(-x) + log_wrong
            return softmax_rows(weighted_counts(votes, gain) + log_prior)[0]

        def q_value(a, b, p_vote):
            q = vote_terms(a[w] * np.exp(b[t]), p_vote).sum()
            return q - 0.5 * (np.square(a - mu_a).sum() + np.square(b - mu_b).sum())

        def vote_terms(x, p_vote):
            return p_vote * log_expit(x) + (1 - p_vote) * (log_expit(-x) - log_wrong)

        def ascend(theta, step, group, n, x_of, p_vote, mu):
            """`theta + step`, each parameter's step halved (up to 8 times) until its own terms of Q
            (its votes and its prior: Q is separable in one block given the other) do not fall."""
            before = np.bincount(group, vote_terms(x_of(theta), p_vote), n) - 0.5 * np.square(theta - mu)
            for _ in range(8):
                trial = theta + step
                after = np.bincount(group, vote_terms(x_of(trial), p_vote), n) - 0.5 * np.square(trial - mu)
                worse = after < before - 1e-12
                if not worse.any():
                    break
                step = np.where(worse, step / 2, step)
            return np.where(worse, theta, trial)

        def m_step(a, b, p_vote):
            """Alternating Newton steps, each safeguarded to ascend: exact Newton in alpha (Q is concave
            in it), Fisher scoring in beta, until the largest gradient is below `m_step_tol` or a sweep
            gains less than a tenth
            of the outer loop's `tol` per vote."""
            last, gain = q_value(a, b, p_vote), 0.1 * self.tol * len(t)
            for _ in range(max(self.m_step_max_iter, 1)):
                eb = np.exp(b[t])
                sig = expit(a[w] * eb)
                grad_a = np.bincount(w, (p_vote - sig) * eb, n_w) - (a - mu_a)
                step = grad_a / (np.bincount(w, sig * (1 - sig) * eb * eb, n_w) + 1.0)
                a = ascend(a, step, w, n_w, lambda th, eb=eb: th[w] * eb, p_vote, mu_a)
                aw = a[w]
                x = aw * eb
                sig = expit(x)
                grad_b = np.bincount(t, (p_vote - sig) * x, n_t) - (b - mu_b)
                step = grad_b / (np.bincount(t, sig * (1 - sig) * x * x, n_t) + 1.0)
                b = ascend(b, step, t, n_t, lambda th, aw=aw: aw * np.exp(th[t]), p_vote, mu_b)
                q = q_value(a, b, p_vote)
                if max(np.abs(grad_a).max(), np.abs(grad_b).max()) < self.m_step_tol or q - last < gain:
                    break
                last = q
            return a, b

        proba = e_step(alpha, beta)
        history: list[float] = []
        converged = False
        for _ in range(max(self.n_iter, 1)):
            p_vote = proba[t, y]
            alpha, beta = m_step(alpha, beta, p_vote)
            proba = e_step(alpha, beta)
            history.append(q_value(alpha, beta, proba[t, y]) / len(t))
            if len(history) > 1 and history[-1] - history[-2] < self.tol:
                converged = True
                break
        params = np.concatenate([alpha, beta])
        self.alphas_, self.betas_ = params[:n_w], params[n_w:]
        self.priors_ = np.exp(log_prior)
        self.loss_history_ = history
        self.n_iter_ = len(history)
        self.converged_ = converged
        self.skills_ = self.alphas_
        set_label_results(self, votes, proba)
        return self

