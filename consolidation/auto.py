"""`method=auto`: pick a label model for this crowd from the data, and say which and why.

With gold (true labels for some tasks) the score is cross-validated gold accuracy: the gold tasks
are split in folds, each fold scored by a fit that saw the others' gold (models that take no gold
are fitted once, without it, and scored on all of it). Without gold it is the held-out likelihood of
answers: one answer of a random share of the tasks with two or more is held out, each model is
fitted on the rest, and scored by the mean log-probability it gives each held-out answer
(`answer_proba`: the task's posterior times the worker's answer model). The first candidate in
`candidates` order wins ties, so list the simpler models first.
"""
from __future__ import annotations

from typing import Any, Callable, Mapping

import numpy as np

from consolidation._encoding import encode_votes, lookup_codes
from consolidation._fitted import FitPredictProba
from consolidation.dawid_skene import BayesianDawidSkene, DawidSkene, OneCoinDawidSkene, _ConfusionEM
from consolidation.glad import GLAD
from consolidation.mace import MACE
from consolidation.majority_vote import MajorityVote
from consolidation.weighted_vote import Wawa

CANDIDATES: dict[str, Callable[[], Any]] = {
    "mv": MajorityVote,
    "wawa": Wawa,
    "ds1": OneCoinDawidSkene,
    "bds": BayesianDawidSkene,
    "ds": lambda: BayesianDawidSkene(pooling=False),
    "ds_ml": DawidSkene,
    "mace": MACE,
    "glad": GLAD,
}
DEFAULT_CANDIDATES = ("mv", "wawa", "ds1", "bds", "ds", "ds_ml", "mace")  # GLAD: the slowest, on request


def answer_proba(model, tasks, workers) -> np.ndarray:
    """`(n, K)`: P(a new answer of `workers[i]` to `tasks[i]` is class c | the votes `model` was fitted
    on) = sum_k P(z = k | votes) P(answer c | z = k, worker). Tasks must be ones the model saw; a
    worker it did not see answers like its average worker. Models with no answer model of their own
    (majority vote, Wawa, ZeroBasedSkill) use a one-coin one with their `skills_` (agreement with
    their labels), clipped to [0.01, 0.99]."""
    t = lookup_codes(model.tasks_, tasks, "tasks")
    if (t < 0).any():
        raise ValueError("answer_proba needs tasks the model was fitted on")
    w = lookup_codes(model.workers_, workers, "workers")
    known = w >= 0
    post = model.proba_[t]  # (n, K true)
    k = post.shape[1]
    if isinstance(model, (DawidSkene, BayesianDawidSkene)):
        conf = model.confusions_  # (W, true, answer)
        mean = conf.mean(axis=0)
        obs = np.where(known[:, None, None], conf[np.maximum(w, 0)], mean[None])
        return np.einsum("nk,nkc->nc", post, obs)
    if isinstance(model, MACE):
        spam = np.where(known[:, None], model.spamming_[np.maximum(w, 0)], model.spamming_.mean(axis=0))
        xi = np.where(known[:, None], model.thetas_[np.maximum(w, 0)], model.thetas_.mean(axis=0))
        spam, xi = spam / spam.sum(axis=1, keepdims=True), xi / xi.sum(axis=1, keepdims=True)  # VB's are sub-normalised
        return spam[:, :1] * xi + spam[:, 1:] * post
    if isinstance(model, GLAD):
        alpha = np.where(known, model.alphas_[np.maximum(w, 0)], model.alphas_.mean())
        skill = 1.0 / (1.0 + np.exp(-alpha * np.exp(model.betas_[t])))
    else:
        skills = np.asarray(model.skills_, dtype=float)
        skill = np.where(known, skills[np.maximum(w, 0)], np.nanmean(skills))
        skill = np.clip(skill, 0.01, 0.99)
    wrong = (1.0 - skill) / max(k - 1, 1)
    return post * skill[:, None] + (1.0 - post) * wrong[:, None]


def _fit(factory, tasks, workers, labels, gold=None):
    model = factory()
    if gold is not None and isinstance(model, _ConfusionEM):
        return model.fit(tasks, workers, labels, gold=gold)
    return model.fit(tasks, workers, labels)


def _accuracy(model, gold: Mapping) -> tuple[int, int]:
    pred = dict(zip(np.asarray(model.tasks_).tolist(), np.asarray(model.labels_).tolist()))
    hits = [pred[t] == y for t, y in gold.items() if t in pred]
    return int(sum(hits)), len(hits)


class AutoLabelModel(FitPredictProba):
    """Fits every candidate, keeps the best by the module's rule; the chosen model's fitted
    attributes are copied onto this one (`labels_`, `proba_`, `skills_`, ...).

    `chosen_` (its name), `criterion_`, `scores_` ({name: score}), `reason_` (a sentence) and
    `model_` (the fitted model) record the choice. `holdout`: the share of tasks with two or more
    answers that lend one answer to the held-out set; `n_folds`: gold folds.

    Parameters
    ----------
    candidates : tuple of str
        Names of the models to choose from (``CANDIDATES``).
    n_folds : int, default=5
        Cross-validation folds over the gold tasks.
    holdout : float, default=0.2
        Share of the tasks with two or more answers that lend one to the held-out set.
    random_state : int, default=0
        Seed of the folds and the held-out answers.

    Attributes
    ----------
    chosen_ : str
        The chosen model's name.
    criterion_ : str
        What chose it.
    scores_ : dict
        {name: score} of every candidate.
    reason_ : str
        The choice, as a sentence.
    model_ : object
        The chosen model, fitted; its fitted attributes (``labels_``, ``proba_``, ``skills_``,
        ``converged_``, ...) are copied onto this one.
    """

    labels_: np.ndarray  # set by fit

    def __init__(self, candidates: tuple[str, ...] = DEFAULT_CANDIDATES, n_folds: int = 5,
                 holdout: float = 0.2, random_state: int = 0):
        self.candidates = candidates
        self.n_folds = n_folds
        self.holdout = holdout
        self.random_state = random_state

    def fit(self, tasks, workers, labels, gold: Mapping | None = None) -> "AutoLabelModel":
        unknown = [c for c in self.candidates if c not in CANDIDATES]
        if unknown or not self.candidates:
            raise ValueError(f"candidates must be among {sorted(CANDIDATES)}, got {list(self.candidates)}")
        votes = encode_votes(tasks, workers, labels)
        tasks_arr, workers_arr, labels_arr = (votes.tasks[votes.t], votes.workers[votes.w], votes.classes[votes.y])
        gold = {t: y for t, y in (gold or {}).items()}
        seen = set(votes.tasks.tolist())
        gold = {t: y for t, y in gold.items() if t in seen}
        rng = np.random.default_rng(self.random_state)
        if gold:
            self.criterion_ = f"gold accuracy, {self.n_folds}-fold cross-validated over {len(gold)} gold tasks"
            self.scores_ = self._gold_scores(tasks_arr, workers_arr, labels_arr, gold, rng)
        else:
            scores, n_held = self._likelihood_scores(votes, tasks_arr, workers_arr, labels_arr, rng)
            self.criterion_ = f"mean log-likelihood of {n_held} held-out answers"
            self.scores_ = scores
        ranked = sorted(self.candidates, key=lambda c: -self.scores_[c])  # stable: ties keep the order
        best = max(self.scores_.values())
        self.chosen_ = next(c for c in self.candidates if self.scores_[c] == best)
        runner_up = next((c for c in ranked if c != self.chosen_), None)
        self.reason_ = (f"{self.chosen_}: best {self.criterion_} ({self.scores_[self.chosen_]:.4f}"
                        + (f"; next {runner_up} {self.scores_[runner_up]:.4f})" if runner_up else ")"))
        self.model_ = _fit(CANDIDATES[self.chosen_], tasks_arr, workers_arr, labels_arr, gold or None)
        for name, value in vars(self.model_).items():
            if name.endswith("_") and not name.startswith("_"):
                setattr(self, name, value)
        return self

    def _gold_scores(self, tasks, workers, labels, gold: dict, rng) -> dict[str, float]:
        keys = list(gold)
        order = rng.permutation(len(keys))
        folds = [[keys[i] for i in order[f::self.n_folds]] for f in range(min(self.n_folds, len(keys)))]
        scores = {}
        for name in self.candidates:
            factory = CANDIDATES[name]
            if not isinstance(factory(), _ConfusionEM):
                hits, n = _accuracy(_fit(factory, tasks, workers, labels), gold)
            else:
                hits = n = 0
                for fold in folds:
                    held = set(fold)
                    train = {t: y for t, y in gold.items() if t not in held}
                    h, c = _accuracy(_fit(factory, tasks, workers, labels, train or None), {t: gold[t] for t in fold})
                    hits, n = hits + h, n + c
            scores[name] = hits / n if n else float("nan")
        return scores

    def _likelihood_scores(self, votes, tasks, workers, labels, rng) -> tuple[dict[str, float], int]:
        counts = np.bincount(votes.t, minlength=votes.n_tasks)
        # One answer of each chosen task (with two or more), whose label some other answer also has.
        order = rng.permutation(len(votes.t))
        first_of_task = np.full(votes.n_tasks, -1)
        first_of_task[votes.t[order[::-1]]] = order[::-1]
        candidates = np.flatnonzero((counts >= 2) & (rng.random(votes.n_tasks) < self.holdout))
        held = first_of_task[candidates]
        mask = np.zeros(len(votes.t), bool)
        mask[held] = True
        label_left = np.bincount(votes.y[~mask], minlength=votes.n_classes)
        mask &= label_left[votes.y] > 0
        if not mask.any():
            raise ValueError("method auto needs gold or tasks with two or more answers to hold one out")
        train = ~mask
        scores = {}
        for name in self.candidates:
            model = _fit(CANDIDATES[name], tasks[train], workers[train], labels[train])
            p = answer_proba(model, tasks[mask], workers[mask])
            cls = lookup_codes(model.classes_, labels[mask], "labels")
            scores[name] = float(np.mean(np.log(np.clip(p[np.arange(len(cls)), cls], 1e-12, 1.0))))
        return scores, int(mask.sum())
