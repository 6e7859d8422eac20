"""Numeric answers (ratings, counts, continuous scores): one estimate per task with a standard error.

Every model takes `fit(tasks, workers, values)` with finite numbers as values and sets `tasks_`,
`workers_`, `labels_` (= `estimates_`, the per-task estimate), `std_errors_` (NaN where the data
cannot give one: a single answer to a robust estimator) and `n_votes_`.
"""
from __future__ import annotations

import numpy as np

from consolidation._encoding import encode_ids
from consolidation._fitted import FitPredict

_MAD_TO_SD = 1.4826  # median absolute deviation of a normal sample -> its standard deviation


def _encode(tasks, workers, values):
    task_ids, t = encode_ids(tasks, "tasks")
    worker_ids, w = encode_ids(workers, "workers")
    try:
        x = np.asarray(values, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise ValueError("values must be numbers") from None
    if not (len(t) == len(w) == len(x)):
        raise ValueError(f"tasks, workers and values must have the same length, got {len(t)}, {len(w)}, {len(x)}")
    if len(x) == 0:
        raise ValueError("no votes: tasks, workers and values are empty")
    if not np.isfinite(x).all():
        raise ValueError("values must be finite numbers (no NaN or infinity)")
    return task_ids, worker_ids, t, w, x


def _task_medians(t: np.ndarray, x: np.ndarray, n_tasks: int) -> np.ndarray:
    """Median of each task's values: one sort by (task, value), then the middle of each run."""
    order = np.lexsort((x, t))
    xs = x[order]
    counts = np.bincount(t, minlength=n_tasks)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    lo = starts + (counts - 1) // 2
    hi = starts + counts // 2
    return 0.5 * (xs[lo] + xs[hi])


class _NumericModel(FitPredict):

    def _finish(self, task_ids, worker_ids, estimates, std_errors, counts) -> None:
        self.tasks_ = task_ids
        self.workers_ = worker_ids
        self.estimates_ = self.labels_ = estimates
        self.std_errors_ = std_errors
        self.n_votes_ = counts



class NumericMean(_NumericModel):
    r"""The mean of each task's answers; standard error ``s / \sqrt n`` (sample deviation; NaN for one answer).

    Attributes
    ----------
    tasks_ : ndarray (n_tasks,)
        The task ids (sorted where comparable): the order of every per-task array.
    workers_ : ndarray (n_workers,)
        The worker ids (sorted where comparable): the order of every per-worker array.
    estimates_, labels_ : ndarray (n_tasks,)
        Each task's estimate (the same array).
    std_errors_ : ndarray (n_tasks,)
        Its standard error; NaN where the data cannot give one.
    n_votes_ : ndarray (n_tasks,)
        Answers per task.
    """

    def fit(self, tasks, workers, values) -> "NumericMean":
        task_ids, worker_ids, t, w, x = _encode(tasks, workers, values)
        n = np.bincount(t, minlength=len(task_ids))
        mean = np.bincount(t, x, len(task_ids)) / n
        ss = np.bincount(t, (x - mean[t]) ** 2, len(task_ids))
        with np.errstate(invalid="ignore", divide="ignore"):
            se = np.where(n > 1, np.sqrt(ss / np.maximum(n - 1, 1) / n), np.nan)
        self._finish(task_ids, worker_ids, mean, se, n)
        return self


class NumericMedian(_NumericModel):
    r"""The median of each task's answers, robust to a minority of wild ones.

    Standard error ``1.2533 \cdot 1.4826\,\mathrm{MAD} / \sqrt n`` (the median's asymptotic error under
    normal noise, the spread from the median absolute deviation); NaN for a single answer.

    Attributes
    ----------
    tasks_ : ndarray (n_tasks,)
        The task ids (sorted where comparable): the order of every per-task array.
    workers_ : ndarray (n_workers,)
        The worker ids (sorted where comparable): the order of every per-worker array.
    estimates_, labels_ : ndarray (n_tasks,)
        Each task's estimate (the same array).
    std_errors_ : ndarray (n_tasks,)
        Its standard error; NaN where the data cannot give one.
    n_votes_ : ndarray (n_tasks,)
        Answers per task.
    """

    def fit(self, tasks, workers, values) -> "NumericMedian":
        task_ids, worker_ids, t, w, x = _encode(tasks, workers, values)
        n_tasks = len(task_ids)
        n = np.bincount(t, minlength=n_tasks)
        med = _task_medians(t, x, n_tasks)
        mad = _task_medians(t, np.abs(x - med[t]), n_tasks)
        se = np.where(n > 1, 1.2533 * _MAD_TO_SD * mad / np.sqrt(n), np.nan)
        self._finish(task_ids, worker_ids, med, se, n)
        return self


class NumericRobustMean(_NumericModel):
    r"""Huber's M-estimate of each task's location: a mean that gives answers far from the rest
    (more than ``c`` robust deviations) a weight ``c\,\sigma / |r|`` instead of 1.

    .. math:: \hat\mu_j = \arg\min_\mu \sum_{w} \rho_c\!\left(\frac{y^w_j - \mu}{\sigma_j}\right)

    ``\sigma_j`` is the task's MAD-based spread, or the crowd's median spread where the task has
    fewer than 3 answers or a zero MAD; solved by iteratively reweighted means from the median.
    Standard error ``\sigma_j / \sqrt{\sum_w u_w}`` (``u`` the final weights); NaN for one answer.

    Parameters
    ----------
    c : float, default=1.345
        Huber's threshold, in robust deviations.
    n_iter : int, default=50
        Most reweighting iterations.
    tol : float, default=1e-9
        Stop once no estimate moves by more than this, relative to the largest.

    Attributes
    ----------
    tasks_ : ndarray (n_tasks,)
        The task ids (sorted where comparable): the order of every per-task array.
    workers_ : ndarray (n_workers,)
        The worker ids (sorted where comparable): the order of every per-worker array.
    estimates_, labels_ : ndarray (n_tasks,)
        Each task's estimate (the same array).
    std_errors_ : ndarray (n_tasks,)
        Its standard error; NaN where the data cannot give one.
    n_votes_ : ndarray (n_tasks,)
        Answers per task.
    weights_ : ndarray (n_votes,)
        Each answer's final Huber weight ``u``, in input order.
    n_iter_ : int
        Iterations run.
    converged_ : bool
        Whether the estimates settled within ``tol`` before ``n_iter`` iterations ran out.
    """

    def __init__(self, c: float = 1.345, n_iter: int = 50, tol: float = 1e-9):
        self.c = c
        self.n_iter = n_iter
        self.tol = tol

    def fit(self, tasks, workers, values) -> "NumericRobustMean":
        task_ids, worker_ids, t, w, x = _encode(tasks, workers, values)
        n_tasks = len(task_ids)
        n = np.bincount(t, minlength=n_tasks)
        mu = _task_medians(t, x, n_tasks)
        scale = _MAD_TO_SD * _task_medians(t, np.abs(x - mu[t]), n_tasks)
        usable = (n >= 3) & (scale > 0)
        crowd = float(np.median(scale[usable])) if usable.any() else float(np.std(x - mu[t]))
        crowd = crowd or float(np.std(x)) or 1.0  # no spread within any task: the values' own
        scale = np.where(usable, scale, crowd)
        n_iter, converged = 0, False
        for _ in range(self.n_iter):
            n_iter += 1
            r = np.abs(x - mu[t]) / scale[t]
            u = np.minimum(1.0, self.c / np.maximum(r, 1e-12))
            new = np.bincount(t, u * x, n_tasks) / np.bincount(t, u, n_tasks)
            done = np.max(np.abs(new - mu)) <= self.tol * (1 + np.max(np.abs(mu)))
            mu = new
            if done:
                converged = True
                break
        u_sum = np.bincount(t, u, n_tasks)
        se = np.where(n > 1, scale / np.sqrt(u_sum), np.nan)
        self.weights_ = u
        self.n_iter_, self.converged_ = n_iter, converged
        self._finish(task_ids, worker_ids, mu, se, n)
        return self


class WorkerBiasNoise(_NumericModel):
    r"""Each worker adds its own bias and noise: ``y^w_j = \mu_j + b_w + \varepsilon``, ``\varepsilon \sim
    N(0, \sigma_w^2)`` (or Student-t with ``robust_df`` degrees of freedom), fitted by EM.

    The task values ``\mu_j`` are latent with a flat prior: given the workers, the E step's posterior
    is ``N(m_j, v_j)`` with

    .. math::
        m_j = v_j \sum_{w} u^w_j\,\frac{y^w_j - b_w}{\sigma_w^2}, \qquad
        v_j = \Big(\sum_w \frac{u^w_j}{\sigma_w^2}\Big)^{-1},

    ``u`` = 1 for normal noise, the Student-t weights ``(\nu + 1) / (\nu + r^2)`` otherwise (an answer
    far off counts less). The M step, with priors that keep few-answer workers near the crowd:
    ``b_w \sim N(0, \tau^2)`` (``bias_prior_sd`` = ``\tau``; so a worker with one answer gets a bias
    near 0, a worker with many its own mean offset) and ``\sigma_w^2 \sim`` inverse-gamma with
    ``noise_prior_strength`` pseudo-answers at the crowd's pooled variance:

    .. math::
        b_w = \frac{\sum_j u^w_j (y^w_j - m_j)}{\sum_j u^w_j + \sigma_w^2/\tau^2}, \qquad
        \sigma_w^2 = \frac{\sum_j u^w_j\big[(y^w_j - m_j - b_w)^2 + v_j\big] + \kappa\, s_0^2}{n_w + \kappa}.

    The biases are re-centred to mean 0 over the answers each step (only differences between workers
    are identified). ``estimates_`` = ``m``, ``std_errors_`` = ``\sqrt{v}`` (the posterior standard
    deviation of each task's value given the fitted workers), ``biases_``, ``noise_sd_`` per worker.

    Parameters
    ----------
    n_iter : int, default=100
        Most EM iterations.
    tol : float, default=1e-8
        Stop once no task's estimate moves by more than this, relative to the largest.
    bias_prior_sd : float or None, default=None
        ``\tau``, the biases' prior deviation; None: the crowd's pooled deviation.
    noise_prior_strength : float, default=2.0
        ``\kappa``, pseudo-answers at the pooled variance.
    robust_df : float or None, default=4.0
        Student-t degrees of freedom; None: normal noise.

    Attributes
    ----------
    tasks_ : ndarray (n_tasks,)
        The task ids (sorted where comparable): the order of every per-task array.
    workers_ : ndarray (n_workers,)
        The worker ids (sorted where comparable): the order of every per-worker array.
    estimates_, labels_ : ndarray (n_tasks,)
        Each task's estimate (the same array).
    std_errors_ : ndarray (n_tasks,)
        Its standard error; NaN where the data cannot give one.
    n_votes_ : ndarray (n_tasks,)
        Answers per task.
    biases_ : ndarray (n_workers,)
        ``b_w``, re-centred to mean 0 over the answers.
    noise_sd_ : ndarray (n_workers,)
        ``\sigma_w``.
    skills_ : ndarray (n_workers,)
        ``1 / noise_sd_``.
    n_iter_ : int
        Iterations run.
    converged_ : bool
        Whether the estimates settled within ``tol`` before ``n_iter`` iterations ran out.
    """

    def __init__(self, n_iter: int = 100, tol: float = 1e-8, bias_prior_sd: float | None = None,
                 noise_prior_strength: float = 2.0, robust_df: float | None = 4.0):
        self.n_iter = n_iter
        self.tol = tol
        self.bias_prior_sd = bias_prior_sd
        self.noise_prior_strength = noise_prior_strength
        self.robust_df = robust_df

    def fit(self, tasks, workers, values) -> "WorkerBiasNoise":
        task_ids, worker_ids, t, w, x = _encode(tasks, workers, values)
        n_t, n_w = len(task_ids), len(worker_ids)
        n_per_worker = np.bincount(w, minlength=n_w).astype(float)
        mu = _task_medians(t, x, n_t)
        resid = x - mu[t]
        pooled = float(np.median(np.abs(resid)) * _MAD_TO_SD) ** 2
        pooled = pooled or float(np.var(resid)) or float(np.var(x)) or 1.0  # no spread within tasks: the values' own
        tau2 = self.bias_prior_sd ** 2 if self.bias_prior_sd is not None else pooled
        kappa = float(self.noise_prior_strength)
        bias, var = np.zeros(n_w), np.full(n_w, pooled)
        u = np.ones(len(x))
        prev, converged = None, False
        for i in range(max(self.n_iter, 1)):  # noqa: B007 (read after the loop: the iterations run)
            # E step: each task's posterior given the workers.
            prec = u / var[w]
            v = 1.0 / np.bincount(t, prec, n_t)
            m = v * np.bincount(t, prec * (x - bias[w]), n_t)
            r = x - m[t] - bias[w]
            if self.robust_df:
                nu = float(self.robust_df)
                u = (nu + 1.0) / (nu + (r * r + v[t]) / var[w])
            # M step.
            bias = np.bincount(w, u * (x - m[t]), n_w) / (np.bincount(w, u, n_w) + var / tau2)
            bias -= np.average(bias[w])
            r = x - m[t] - bias[w]
            var = (np.bincount(w, u * (r * r + v[t]), n_w) + kappa * pooled) / (n_per_worker + kappa)
            var = np.maximum(var, 1e-12 * pooled)
            if prev is not None and np.max(np.abs(m - prev)) <= self.tol * (1 + np.max(np.abs(m))):
                converged = True
                break
            prev = m
        self.n_iter_, self.converged_ = i + 1, converged
        self.biases_ = bias
        self.noise_sd_ = np.sqrt(var)
        self.skills_ = 1.0 / self.noise_sd_
        self._finish(task_ids, worker_ids, m, np.sqrt(v), np.bincount(t, minlength=n_t))
        return self
