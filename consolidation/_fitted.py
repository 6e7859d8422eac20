"""What every label model sets once its posteriors are known (one rule, written once)."""
from __future__ import annotations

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
