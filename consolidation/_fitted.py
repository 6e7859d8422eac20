"""What every aggregator shares: `fit_predict` and `fit_predict_proba` (one mixin each), and what a
label model sets once its posteriors are known (one rule, written once)."""
from __future__ import annotations

from typing import Any, Callable

import numpy as np

from consolidation._encoding import Votes
from consolidation._kernels import break_ties


def set_label_results(model, votes: Votes, proba: np.ndarray) -> None:
    """`tasks_`, `workers_`, `classes_`, `proba_`, `label_index_`, `labels_` (ties: the first class)."""
    model.tasks_ = votes.tasks
    model.workers_ = votes.workers
    model.classes_ = votes.classes
    model.proba_ = np.asarray(proba, dtype=np.float64)
    model.label_index_ = break_ties(model.proba_, "first", None)
    model.labels_ = votes.classes[model.label_index_]


class FitPredict:
    """`fit_predict`: `fit` with the same arguments, then the fitted result (`labels_`, or the
    attribute a model names in `_prediction`), as scikit-learn's estimators do."""

    fit: Callable[..., Any]  # each model's own
    _prediction = "labels_"

    def fit_predict(self, *args, **kwargs):
        """Fit on the arguments of `fit` and return the per-task result (`labels_`)."""
        return getattr(self.fit(*args, **kwargs), self._prediction)


class FitPredictProba(FitPredict):
    """`fit_predict` and `fit_predict_proba`, for the models that set `proba_`."""

    def fit_predict_proba(self, *args, **kwargs) -> np.ndarray:
        """Fit on the arguments of `fit` and return `proba_` (one row per task of `tasks_`)."""
        return self.fit(*args, **kwargs).proba_
