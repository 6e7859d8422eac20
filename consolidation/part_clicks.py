r"""Merge crowd clicks on body parts: a location, a visibility and a risk per part of each person.

After the part keypoint model of Lean Crowdsourcing (Branson, Van Horn & Perona, CVPR 2017). A
worker ``w`` who puts part ``k`` of person ``i`` in the image clicks

.. math::
    l \sim (1 - \epsilon_w)\,\mathcal N(\mu_{ik}, (\sigma_i \tau_w)^2 I) + \epsilon_w\,\mathcal U(\text{image}),

a Gaussian around the true location whose spread is the person's (``σ_i``: size, blur, pose)
times the worker's (``τ_w``, 1 for the average worker), plus a uniform "mistake" (wrong part, a
slip). Visibility answers (0 not in the image, 1 occluded, 2 visible, COCO's coding) follow a
per-worker confusion matrix with a Dirichlet prior pooled over the crowd. Everything is fitted
by EM with weak priors (MAP), so a single worker's record is pulled towards the crowd's.

The risk of a part is the chance the answer is wrong: the visibility is not the most probable
one, or the true location is farther than ``radius · scale`` from the estimate, or every click
there is a mistake:

.. math::
    \text{risk} = 1 - P(\hat v)\,\bigl(1 - \textstyle\prod_c (1 - \rho_c^{-})\bigr)\,
    \bigl(1 - e^{-R^2 / 2 s^2}\bigr)

with ``ρ_c⁻`` the chance that click ``c`` is right judged from the *other* clicks only (one
click alone is right with the prior ``1 − ε``), and ``s²`` the posterior variance of the mean.
A person is finished when every part's risk is at most ``min_risk`` (:meth:`is_finished`).

>>> model = PartClicks(min_risk=0.05).fit(tasks, workers, clicks)      # doctest: +SKIP
>>> model.keypoints_[0]      # [[x, y, v], ...] for the first of model.tasks_  # doctest: +SKIP
"""
from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from consolidation._encoding import encode_ids
from consolidation._fitted import FitPredict

N_VIS = 3


class PartClicks(FitPredict):
    r"""EM over part clicks; ``fit(tasks, workers, clicks)`` with ``clicks`` of shape (n, K, 3).

    ``tasks`` (a person) and ``workers`` are ids, one per answer; ``clicks[a, k] = [x, y, v]``.
    Optional per-answer ``image_sizes`` (n, 2: width, height) set the area of the uniform mistake
    (default: four times the span of its clicks), ``scales`` (n,) a person's size in pixels, e.g.
    the square root of its box area (default: the same of the box around its median clicks), so
    that the spread prior and ``radius`` are relative to the person.

    Parameters
    ----------
    radius : float, default=0.05
        A location is right within ``radius * scale`` of the truth.
    min_risk : float, default=0.05
        A person is finished once every part's risk is at most this.
    min_votes : int, default=2
        Fewest answers before a person can finish.
    max_votes : int or None, default=6
        A person with this many answers is finished; None: no cap.
    prior_spread : float, default=0.03
        Prior click spread, relative to the person's scale.
    spread_strength : float, default=2.0
        Its weight in pseudo-clicks.
    prior_mistake : float, default=0.1
        Prior mistake rate ``\epsilon``.
    mistake_strength : float, default=10.0
        Its weight in pseudo-clicks.
    visibility_strength : float, default=4.0
        Weight in votes of the pooled visibility confusion prior.
    prior_vis_accuracy : float, default=0.8
        The diagonal of the visibility base belief.
    strict_visibility : bool, default=True
        A part's risk counts a wrong visibility as wrong.
    n_iter : int, default=30
        Most EM iterations (of the clicks and of the visibilities).
    tol : float, default=1e-6
        Stop once the change is below this (relative log-likelihood; visibility posteriors).

    Attributes
    ----------
    tasks_ : ndarray (n_tasks,)
        The task ids (sorted where comparable): the order of every per-task array.
    workers_ : ndarray (n_workers,)
        The worker ids (sorted where comparable): the order of every per-worker array.
    keypoints_ : ndarray (n_tasks, K, 3)
        ``[x, y, v]`` per part: what ``fit_predict`` returns.
    location_ : ndarray (n_tasks, K, 2)
        Estimated part locations.
    location_sd_ : ndarray (n_tasks, K)
        Posterior deviation of each location.
    visibility_ : ndarray (n_tasks, K)
        Most probable visibility (0, 1, 2).
    visibility_proba_ : ndarray (n_tasks, K, 3)
        Visibility posteriors.
    visibility_confusion_ : ndarray (n_workers, 3, 3)
        Each worker's visibility confusion matrix.
    visibility_prior_ : ndarray (3,)
        Visibility class prior.
    risk_ : ndarray (n_tasks, K)
        The chance each part's answer is wrong.
    scales_ : ndarray (n_tasks,)
        Each person's scale in pixels.
    person_spread_ : ndarray (n_tasks,)
        ``\sigma_i``.
    worker_spread_ : ndarray (n_workers,)
        ``\tau_w``.
    worker_mistake_ : ndarray (n_workers,)
        ``\epsilon_w``.
    click_inlier_proba_ : ndarray
        Each given click's posterior of being no mistake.
    n_votes_ : ndarray (n_tasks,)
        Answers per task.
    n_iter_ : int
        Iterations of the clicks' EM.
    visibility_n_iter_ : int
        Iterations of the visibilities' EM.
    visibility_converged_ : bool
        Whether the visibilities' EM settled within ``tol``.
    converged_ : bool
        Whether both EMs settled within ``tol`` before ``n_iter`` iterations ran out.
    """

    _prediction = "keypoints_"  # what `fit_predict` returns

    def __init__(self, radius: float = 0.05, min_risk: float = 0.05, min_votes: int = 2,
                 max_votes: int | None = 6, prior_spread: float = 0.03, spread_strength: float = 2.0,
                 prior_mistake: float = 0.1, mistake_strength: float = 10.0, visibility_strength: float = 4.0,
                 prior_vis_accuracy: float = 0.8, strict_visibility: bool = True, n_iter: int = 30,
                 tol: float = 1e-6):
        self.radius = radius
        self.min_risk = min_risk
        self.min_votes = min_votes
        self.max_votes = max_votes
        self.prior_spread = prior_spread
        self.spread_strength = spread_strength
        self.prior_mistake = prior_mistake
        self.mistake_strength = mistake_strength
        self.visibility_strength = visibility_strength
        self.prior_vis_accuracy = prior_vis_accuracy
        self.strict_visibility = strict_visibility
        self.n_iter = n_iter
        self.tol = tol

    # ------------------------------------------------------------------ input
    @staticmethod
    def _check(tasks, workers, clicks):
        clicks = np.asarray(clicks, dtype=float)
        if clicks.ndim != 3 or clicks.shape[2] != 3:
            raise ValueError(f"clicks must have shape (n_answers, n_parts, 3) of [x, y, v], got {clicks.shape}")
        n = clicks.shape[0]
        if len(tasks) != n or len(workers) != n:
            raise ValueError(f"tasks ({len(tasks)}), workers ({len(workers)}) and clicks ({n}) "
                             "must have one row per answer")
        v = clicks[:, :, 2]
        if not np.all(np.isin(v, (0, 1, 2))):
            raise ValueError("clicks[..., 2] (visibility) must be 0, 1 or 2")
        if not np.all(np.isfinite(clicks)):
            raise ValueError("clicks must be finite numbers")
        return clicks

    def fit(self, tasks: Sequence[Any], workers: Sequence[Any], clicks, *, image_sizes=None,
            scales=None) -> "PartClicks":
        clicks = self._check(tasks, workers, clicks)
        self.tasks_, t_code = encode_ids(tasks, "tasks")
        self.workers_, w_code = encode_ids(workers, "workers")
        n_t, n_w, k = len(self.tasks_), len(self.workers_), clicks.shape[1]
        n = clicks.shape[0]
        # The answers in one fixed order (task, worker, clicks), whatever order they came in: every sum of the
        # fit, the iteration its EM stops at and a tie between two visibilities are then the same for any
        # order of the same answers (hypothesis found orders that flipped a tied visibility).
        order = np.lexsort((*clicks.reshape(n, -1).T[::-1], w_code, t_code))
        t_code, w_code, clicks = t_code[order], w_code[order], clicks[order]
        vis = clicks[:, :, 2].astype(int)

        # -- the clicks that carry a location, flattened: answer a, part j, group g = (task, part)
        a_idx, j_idx = np.nonzero(vis > 0)
        g_idx = t_code[a_idx] * k + j_idx
        xy = clicks[a_idx, j_idx, :2]
        c_task, c_worker = t_code[a_idx], w_code[a_idx]
        n_g = n_t * k

        # image area for the uniform component, and person scale
        if image_sizes is not None:
            sizes = np.asarray(image_sizes, dtype=float).reshape(n, 2)[order]
            area_t = np.ones(n_t)
            area_t[t_code] = sizes[:, 0] * sizes[:, 1]
        else:
            area_t = np.ones(n_t)
            for t in range(n_t):
                pts = xy[c_task == t]
                if len(pts):
                    span = pts.max(axis=0) - pts.min(axis=0)
                    area_t[t] = max((span[0] + 1) * (span[1] + 1) * 4.0, 1.0)
        mu = self._medians(xy, g_idx, n_g)
        if scales is not None:
            scale_t = np.ones(n_t)
            scale_t[t_code] = np.asarray(scales, dtype=float).reshape(n)[order]
        else:
            scale_t = np.ones(n_t)
            grid = mu.reshape(n_t, k, 2)
            for t in range(n_t):
                ok = np.isfinite(grid[t, :, 0])
                if ok.sum() >= 2:
                    span = np.nanmax(grid[t, ok], axis=0) - np.nanmin(grid[t, ok], axis=0)
                    scale_t[t] = max(np.sqrt(max(span[0], 1) * max(span[1], 1)), 1.0)
                else:
                    scale_t[t] = np.sqrt(area_t[t]) / 4
        scale_t = np.maximum(scale_t, 1e-6)
        self.scales_ = scale_t
        uniform = 1.0 / area_t[c_task]

        # -- EM over locations
        sigma_t = self.prior_spread * scale_t            # per-person spread (pixels)
        tau_w = np.ones(n_w)                             # per-worker factor
        eps_w = np.full(n_w, self.prior_mistake)
        mu_c = mu[g_idx] if len(g_idx) else np.zeros((0, 2))
        resp = np.ones(len(g_idx))
        prev, n_iter, converged = np.inf, 0, False
        for _ in range(self.n_iter):
            n_iter += 1
            var = (sigma_t[c_task] * tau_w[c_worker]) ** 2
            d2 = ((xy - mu_c) ** 2).sum(axis=1)
            inlier = (1 - eps_w[c_worker]) * np.exp(-d2 / (2 * var)) / (2 * np.pi * var)
            outlier = eps_w[c_worker] * uniform
            resp = inlier / np.maximum(inlier + outlier, 1e-300)
            loglik = float(np.log(np.maximum(inlier + outlier, 1e-300)).sum())
            # M: locations (precision-weighted means of the inliers), spreads and mistake rates
            wgt = resp / var
            wsum = np.bincount(g_idx, wgt, n_g)
            new_mu = np.stack([np.bincount(g_idx, wgt * xy[:, 0], n_g), np.bincount(g_idx, wgt * xy[:, 1], n_g)], 1)
            has = wsum > 1e-12
            mu = np.where(has[:, None], new_mu / np.maximum(wsum, 1e-300)[:, None], mu)
            mu_c = mu[g_idx]
            # Spreads are fitted on leave-one-out residuals (each click against the others' mean): with
            # its own click in the mean a worker looks precise, gets more weight, and EM collapses every
            # location onto that one worker's clicks.
            d2 = self._leave_one_out_d2(xy, wgt, g_idx, n_g, new_mu, wsum, mu_c)
            a0 = self.spread_strength
            s0 = (self.prior_spread * scale_t) ** 2
            num: np.ndarray = np.bincount(c_task, resp * d2 / tau_w[c_worker] ** 2, n_t) + a0 * s0
            den = 2 * np.bincount(c_task, resp, n_t) + a0
            sigma_t = np.sqrt(num / den)
            num = np.bincount(c_worker, resp * d2 / sigma_t[c_task] ** 2, n_w) + a0
            den = 2 * np.bincount(c_worker, resp, n_w) + a0
            tau_w = np.sqrt(num / den)
            b = self.mistake_strength
            eps_w = (np.bincount(c_worker, 1 - resp, n_w) + b * self.prior_mistake) / (
                np.bincount(c_worker, minlength=n_w) + b)
            eps_w = np.clip(eps_w, 1e-4, 0.9)
            if abs(loglik - prev) <= self.tol * max(1.0, abs(loglik)):
                converged = True
                break
            prev = loglik

        # -- visibility: per-worker confusion with a pooled Dirichlet prior (Dawid-Skene, MAP)
        post = self._visibility(t_code, w_code, vis, n_t, n_w, k)
        self.n_iter_, self.converged_ = n_iter, converged and self.visibility_converged_

        # -- risk
        var = (sigma_t[c_task] * tau_w[c_worker]) ** 2
        prec_c = resp / var
        w_g = np.bincount(g_idx, prec_c, n_g)
        s2 = 1.0 / np.maximum(w_g, 1e-300)
        # each click judged from the others: its predictive density under the others' estimate
        w_other = w_g[g_idx] - prec_c
        sx = np.bincount(g_idx, prec_c * xy[:, 0], n_g)[g_idx] - prec_c * xy[:, 0]
        sy = np.bincount(g_idx, prec_c * xy[:, 1], n_g)[g_idx] - prec_c * xy[:, 1]
        alone = w_other <= 1e-12
        # A click alone in its group is judged by the uniform density (below), so the others' weight is not
        # divided by: it can be 0 while their weighted sum is a rounding residue (4e-44), and over the 1e-300
        # floor that made a mean of 4e256, which overflowed when squared.
        w_other = np.where(alone, 1.0, w_other)
        mu_o = np.stack([sx, sy], 1) / w_other[:, None]
        pred_var = var + 1.0 / w_other
        d2o = ((xy - mu_o) ** 2).sum(axis=1)
        pin = np.where(alone, uniform, np.exp(-d2o / (2 * pred_var)) / (2 * np.pi * pred_var))
        e_c = eps_w[c_worker]
        rho = (1 - e_c) * pin / np.maximum((1 - e_c) * pin + e_c * uniform, 1e-300)
        log_all_wrong = np.bincount(g_idx, np.log(np.maximum(1 - rho, 1e-300)), n_g)
        any_clicks = np.bincount(g_idx, minlength=n_g) > 0
        p_some_right = np.where(any_clicks, 1 - np.exp(log_all_wrong), 0.0)
        radius_g = np.repeat(self.radius * scale_t, k)
        p_within = np.where(any_clicks, 1 - np.exp(-radius_g ** 2 / (2 * s2)), 0.0)
        p_loc = (p_some_right * p_within).reshape(n_t, k)

        vis_hat = post.argmax(axis=2)
        if self.strict_visibility:
            p_vis = np.take_along_axis(post, vis_hat[..., None], axis=2)[..., 0]
        else:
            p_in = post[..., 1:].sum(axis=2)
            p_vis = np.where(vis_hat > 0, p_in, post[..., 0])
        risk = np.where(vis_hat > 0, 1 - p_vis * p_loc, 1 - p_vis)

        loc = mu.reshape(n_t, k, 2)
        loc = np.where(np.isfinite(loc), loc, 0.0)
        keypoints = np.concatenate([np.where(vis_hat[..., None] > 0, loc, 0.0), vis_hat[..., None]], axis=2)
        self.location_ = loc
        self.visibility_ = vis_hat
        self.visibility_proba_ = post
        self.keypoints_ = keypoints
        self.risk_ = np.clip(risk, 0.0, 1.0)
        self.location_sd_ = np.sqrt(s2).reshape(n_t, k)
        self.person_spread_ = sigma_t
        self.worker_spread_ = tau_w
        self.worker_mistake_ = eps_w
        # per click, in the order of the answers as given (answer, then part)
        by_answer = np.zeros((n, k))
        by_answer[a_idx, j_idx] = resp
        given = np.argsort(order)
        self.click_inlier_proba_ = by_answer[given][vis[given] > 0]
        self.n_votes_ = np.bincount(t_code, minlength=n_t)
        return self

    @staticmethod
    def _leave_one_out_d2(xy, wgt, g_idx, n_g, sums, wsum, mu_c):
        """Squared distance of each click to the weighted mean of the other clicks on its part (to the
        full mean when it is the only one)."""
        w_rest = wsum[g_idx] - wgt
        alone = w_rest <= 1e-12 * np.maximum(wsum[g_idx], 1e-300)
        rest = (sums[g_idx] - wgt[:, None] * xy) / np.where(alone, 1.0, w_rest)[:, None]
        rest = np.where(alone[:, None], mu_c, rest)
        return ((xy - rest) ** 2).sum(axis=1)

    @staticmethod
    def _medians(xy, g_idx, n_g):
        mu = np.full((n_g, 2), np.nan)
        if len(g_idx) == 0:
            return mu
        order = np.argsort(g_idx, kind="stable")
        g_sorted = g_idx[order]
        bounds = np.flatnonzero(np.diff(g_sorted)) + 1
        for chunk in np.split(order, bounds):
            mu[g_idx[chunk[0]]] = np.median(xy[chunk], axis=0)
        return mu

    def _visibility(self, t_code, w_code, vis, n_t, n_w, k):
        acc = self.prior_vis_accuracy
        base = np.full((N_VIS, N_VIS), (1 - acc) / (N_VIS - 1))
        np.fill_diagonal(base, acc)
        # votes flattened over (answer, part)
        t_rep = np.repeat(t_code, k)
        j_rep = np.tile(np.arange(k), len(t_code))
        w_rep = np.repeat(w_code, k)
        v_rep = vis.reshape(-1)
        g_rep = t_rep * k + j_rep
        n_g = n_t * k
        counts = np.zeros((n_g, N_VIS))
        np.add.at(counts, (g_rep, v_rep), 1.0)
        post = (counts + 0.5) / (counts + 0.5).sum(axis=1, keepdims=True)   # majority start
        prior = np.full(N_VIS, 1.0 / N_VIS)
        beta = self.visibility_strength
        n_iter, self.visibility_converged_ = 0, False
        for _ in range(self.n_iter):
            n_iter += 1
            soft = post[g_rep]                                           # (m, 3) P(true class)
            conf_w = np.zeros((n_w, N_VIS, N_VIS))
            for v in range(N_VIS):
                sel = v_rep == v
                np.add.at(conf_w[:, :, v], w_rep[sel], soft[sel])
            pooled = conf_w.sum(axis=0) + beta * base
            pooled /= pooled.sum(axis=1, keepdims=True)
            conf = conf_w + beta * pooled[None]
            conf /= conf.sum(axis=2, keepdims=True)
            prior = (post.sum(axis=0) + 1.0) / (n_g + N_VIS)
            logp = np.zeros((n_g, N_VIS)) + np.log(prior)[None]
            np.add.at(logp, g_rep, np.log(conf[w_rep, :, v_rep]))
            logp -= logp.max(axis=1, keepdims=True)
            new = np.exp(logp)
            new /= new.sum(axis=1, keepdims=True)
            done = np.abs(new - post).max() < self.tol
            post = new
            if done:
                self.visibility_converged_ = True
                break
        self.visibility_n_iter_ = n_iter
        self.visibility_confusion_ = conf
        self.visibility_prior_ = prior
        return post.reshape(n_t, k, N_VIS)

    # ------------------------------------------------------------------ adaptive redundancy
    def is_finished(self, n_votes=None, risk=None):
        """Stop asking about a person: at ``max_votes``, or past ``min_votes`` with every part's risk
        at most ``min_risk``. Vectorised over persons; with no arguments, for every fitted person."""
        if n_votes is None:
            n_votes = self.n_votes_
        if risk is None:
            risk = self.risk_
        n_votes = np.asarray(n_votes)
        risk = np.asarray(risk, dtype=float)
        done = (n_votes >= self.min_votes) & np.all(risk <= self.min_risk, axis=-1)
        if self.max_votes is not None:
            done |= n_votes >= self.max_votes
        return bool(done) if np.ndim(done) == 0 else done

    def task_index(self, task) -> int:
        hits = np.flatnonzero(self.tasks_ == task)
        if not hits.size:
            raise KeyError(f"unknown task {task!r}")
        return int(hits[0])


def part_clicks_results(task_ids: Sequence[Any], workers: Sequence[Any], answers: Sequence[dict], *,
                        image_sizes=None, scales=None, **params) -> tuple[dict, PartClicks]:
    """Fit on keypoints answers (`{"keypoints": [[x, y, v], ...]}`) and return JSON-ready results
    per task: keypoints [[x, y, v]], risk per part, n_votes and whether the task is finished."""
    clicks = np.array([np.asarray(a["keypoints"], dtype=float) for a in answers])
    if clicks.ndim != 3:
        raise ValueError("every answer must have the same number of [x, y, v] keypoints")
    model = PartClicks(**params).fit(task_ids, workers, clicks, image_sizes=image_sizes, scales=scales)
    finished = np.atleast_1d(model.is_finished())
    results = {}
    for i, task in enumerate(np.asarray(model.tasks_).tolist()):
        results[task] = {
            "keypoints": [[float(x), float(y), int(v)] for x, y, v in model.keypoints_[i]],
            "risk": [float(r) for r in model.risk_[i]],
            "max_risk": float(model.risk_[i].max()),
            "n_votes": int(model.n_votes_[i]),
            "finished": bool(finished[i]),
        }
    return results, model
