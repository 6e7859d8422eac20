"""Angles: circular mean and circular standard deviation in degrees (LSP orientation)."""
from __future__ import annotations

import numpy as np

from consolidation._encoding import encode_ids
from consolidation._fitted import FitPredict


def circular_mean(angles_deg, weights=None) -> float:
    """Mean direction in [0, 360): the angle of the (weighted) sum of unit vectors."""
    rad = np.deg2rad(np.asarray(angles_deg, dtype=float))
    w = np.ones_like(rad) if weights is None else np.asarray(weights, dtype=float)
    return float(np.rad2deg(np.arctan2((w * np.sin(rad)).sum(), (w * np.cos(rad)).sum())) % 360.0)


def circular_std(angles_deg) -> float:
    r"""``sqrt(-2 ln R)`` in degrees, R the mean resultant length (``scipy.stats.circstd``)."""
    rad = np.deg2rad(np.asarray(angles_deg, dtype=float))
    resultant = np.hypot(np.sin(rad).mean(), np.cos(rad).mean())
    return float(np.rad2deg(np.sqrt(-2.0 * np.log(np.clip(resultant, 1e-300, 1.0)))))


def _kappa(resultant: np.ndarray) -> np.ndarray:
    """von Mises concentration from a mean resultant length (Best & Fisher 1981 approximation)."""
    r = np.clip(resultant, 0.0, 1 - 1e-9)
    return np.where(
        r < 0.53,
        2 * r + r**3 + 5 * r**5 / 6,
        np.where(r < 0.85, -0.4 + 1.39 * r + 0.43 / (1 - r), 1 / (r**3 - 4 * r**2 + 3 * r)),
    )


class CircularMean(FitPredict):
    r"""Consensus angle per task: the circular mean, with the circular std as its spread.

    .. math::
        \bar\theta_j = \operatorname{atan2}\Big(\sum_w \kappa_w \sin(\theta^w_j - b_w),
        \sum_w \kappa_w \cos(\theta^w_j - b_w)\Big), \qquad
        \sigma_j = \sqrt{-2 \ln R_j}

    (Mardia & Jupp, "Directional Statistics", 2000, §2.3). The mean of 350° and 10° is 0°, not
    180°. ``std_`` follows ``scipy.stats.circstd`` (the CO_LSP release's ``angle_dev``: that file
    keeps only the per-person mean and deviation, not the raw worker angles, so the definition
    could not be checked against it). Without options every worker has ``b_w = 0``,
    ``kappa_w = 1``. ``estimate_bias`` learns a per-worker offset ``b_w`` (a worker who always
    turns the dial 20° too far), shrunk towards 0 by ``prior_strength`` pseudo-votes and
    anchored so that the median worker has none (a common rotation of all workers cannot be
    told from the data);
    ``estimate_spread`` weights workers by a von Mises concentration ``kappa_w`` fitted to their
    residuals. ``skills_`` is each worker's mean cosine of residuals (1 = always on the consensus,
    about 0 = random); ``bias_`` and ``spread_`` are in degrees.

    Parameters
    ----------
    estimate_bias : bool, default=False
        Learn a per-worker offset ``b_w``.
    estimate_spread : bool, default=False
        Weight workers by a fitted concentration ``kappa_w``.
    prior_strength : float, default=2.0
        Pseudo-votes shrinking ``b_w`` toward 0 and ``kappa_w`` toward the crowd's.
    n_iter : int, default=20
        Most iterations (none without a worker model).
    tol : float, default=1e-6
        Stop once no task's mean moves by more (radians).

    Attributes
    ----------
    tasks_ : ndarray (n_tasks,)
        The task ids (sorted where comparable): the order of every per-task array.
    workers_ : ndarray (n_workers,)
        The worker ids (sorted where comparable): the order of every per-worker array.
    labels_ : ndarray (n_tasks,)
        Each task's mean angle, degrees in [0, 360).
    std_ : ndarray (n_tasks,)
        Circular standard deviation, degrees.
    resultant_length_ : ndarray (n_tasks,)
        ``R_j`` in [0, 1].
    n_votes_ : ndarray (n_tasks,)
        Answers per task.
    bias_ : ndarray (n_workers,)
        ``b_w`` in degrees (0 without ``estimate_bias``).
    concentration_ : ndarray (n_workers,)
        ``kappa_w`` (1 without ``estimate_spread``).
    skills_ : ndarray (n_workers,)
        Each worker's mean cosine of residuals.
    skill_sum_, skill_count_ : ndarray (n_workers,)
        The sums and counts behind ``skills_``: fits on disjoint sets of tasks combine by adding them.
    spread_ : ndarray (n_workers,)
        Each worker's circular deviation, degrees.
    n_iter_ : int
        Iterations run (0 without a worker model).
    converged_ : bool
        Whether the means settled within ``tol`` before ``n_iter`` iterations ran out.
    """

    def __init__(
        self,
        estimate_bias: bool = False,
        estimate_spread: bool = False,
        prior_strength: float = 2.0,
        n_iter: int = 20,
        tol: float = 1e-6,
    ):
        self.estimate_bias = estimate_bias
        self.estimate_spread = estimate_spread
        self.prior_strength = prior_strength
        self.n_iter = n_iter
        self.tol = tol

    def fit(self, tasks, workers, angles_deg) -> "CircularMean":
        task_ids, t = encode_ids(tasks, "tasks")
        worker_ids, w = encode_ids(workers, "workers")
        theta = np.deg2rad(np.asarray(list(angles_deg) if not isinstance(angles_deg, np.ndarray) else angles_deg,
                                      dtype=float))
        if not (len(t) == len(w) == len(theta)):
            raise ValueError(f"tasks, workers and angles must have the same length, "
                             f"got {len(t)}, {len(w)}, {len(theta)}")
        if len(t) == 0:
            raise ValueError("no votes: tasks, workers and angles are empty")
        if not np.isfinite(theta).all():
            raise ValueError("angles must be finite numbers")
        n_tasks, n_workers = len(task_ids), len(worker_ids)
        n_w = np.bincount(w, minlength=n_workers).astype(float)
        bias = np.zeros(n_workers)
        kappa = np.ones(n_workers)
        mean = self._task_mean(t, theta, np.ones_like(theta), n_tasks)
        # Without a worker model to learn the mean is final at once: no iteration, converged.
        n_iter, converged = 0, not (self.estimate_bias or self.estimate_spread)
        for _ in range(0 if converged else self.n_iter):
            n_iter += 1
            resid = theta - mean[t]
            if self.estimate_bias:
                s = np.bincount(w, np.sin(resid), n_workers)
                c = np.bincount(w, np.cos(resid), n_workers) + self.prior_strength
                bias = np.arctan2(s, c)
                # Only relative offsets are identifiable: assume the median worker is unbiased.
                bias = np.angle(np.exp(1j * (bias - np.median(bias))))
            if self.estimate_spread:
                centred = np.cos(resid - bias[w])
                pooled = max(centred.mean(), 0.0)
                r_w = (np.bincount(w, centred, n_workers) + self.prior_strength * pooled) / (n_w + self.prior_strength)
                kappa = _kappa(r_w) + 1e-6
            new_mean = self._task_mean(t, theta - bias[w], kappa[w], n_tasks)
            change = np.abs(np.angle(np.exp(1j * (new_mean - mean)))).max()
            mean = new_mean
            if change < self.tol:
                converged = True
                break
        corrected = theta - bias[w]
        counts = np.bincount(t, minlength=n_tasks)
        resultant = np.hypot(np.bincount(t, np.sin(corrected), n_tasks),
                             np.bincount(t, np.cos(corrected), n_tasks)) / counts
        resid = corrected - mean[t]
        self.tasks_ = task_ids
        self.workers_ = worker_ids
        labels = np.rad2deg(mean) % 360.0
        # A mean of -1e-15 rad is 360.0 after the modulo in floating point; the range is [0, 360).
        self.labels_ = np.where(labels >= 360.0, 0.0, labels)
        self.resultant_length_ = resultant
        self.std_ = np.rad2deg(np.sqrt(-2.0 * np.log(np.clip(resultant, 1e-300, 1.0))))
        self.n_votes_ = counts
        self.n_iter_, self.converged_ = n_iter, converged
        self.bias_ = np.rad2deg(bias)
        # The sums and counts behind `skills_`: without bias or spread estimation each task's mean is its
        # own, so fits on disjoint sets of tasks combine by adding them.
        self.skill_sum_ = np.bincount(w, np.cos(resid), n_workers)
        self.skill_count_ = n_w
        self.skills_ = self.skill_sum_ / n_w
        self.spread_ = np.rad2deg(np.sqrt(-2.0 * np.log(np.clip(self.skills_, 1e-300, 1.0))))
        self.concentration_ = kappa
        return self

    @staticmethod
    def _task_mean(t, theta, weights, n_tasks) -> np.ndarray:
        s = np.bincount(t, weights * np.sin(theta), n_tasks)
        c = np.bincount(t, weights * np.cos(theta), n_tasks)
        return np.arctan2(s, c)
