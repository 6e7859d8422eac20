"""A machine worker: a predictor's answers enter the crowd models as votes of one more worker.

After Lean Crowdsourcing (Branson, Van Horn & Perona, CVPR 2017), where a computer-vision model
is combined with the crowd with a reliability learned from the crowd's own labels. Here the
predictor is never trusted by fiat: its votes go to :class:`~consolidation.online.OnlineMulticlass`
(or any Dawid–Skene model) as the votes of a worker whose confusion matrix is learned like a
person's. A predictor that gives a score is split into score bins, one worker per bin, so that
the crowd learns how far each level of confidence can be believed (a calibration for free); a
useless predictor ends with rows that carry no information, and its votes stop moving posteriors.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import numpy as np

MACHINE_PREFIX = "machine:"


@dataclass(frozen=True)
class MachineWorker:
    """Names the worker(s) a predictor votes as: ``machine:<name>``, or one per score bin.

    ``score_bins`` are the lower edges of the bins above the lowest (a score below the first edge
    falls in the bottom bin); without scores, or with no bins, the predictor is a single worker.
    """

    name: str = "model"
    score_bins: tuple[float, ...] = (0.6, 0.8, 0.9, 0.97)

    def worker_of(self, score: float | None = None) -> str:
        base = f"{MACHINE_PREFIX}{self.name}"
        if score is None or not self.score_bins:
            return base
        if not np.isfinite(score):
            raise ValueError(f"a prediction's score must be a finite number, got {score!r}")
        level = int(np.searchsorted(np.asarray(self.score_bins), score, side="right"))
        return f"{base}@{level}"

    @property
    def workers(self) -> list[str]:
        """Every worker id this predictor can vote as (for ``machine_workers``)."""
        base = f"{MACHINE_PREFIX}{self.name}"
        return [base] + [f"{base}@{level}" for level in range(len(self.score_bins) + 1)]

    def votes(self, tasks: Sequence[Any], labels: Sequence[Any],
              scores: Sequence[float] | None = None) -> tuple[list, list[str], list]:
        """`(tasks, workers, labels)` of the predictions, ready to append to the human votes."""
        tasks, labels = list(tasks), list(labels)
        if len(tasks) != len(labels) or (scores is not None and len(scores) != len(tasks)):
            raise ValueError("tasks, labels and scores must have the same length")
        if scores is None:
            return tasks, [self.worker_of()] * len(tasks), labels
        return tasks, [self.worker_of(float(s)) for s in scores], labels


def is_machine(worker: Any) -> bool:
    return isinstance(worker, str) and worker.startswith(MACHINE_PREFIX)


def vote_information(confusion: np.ndarray, class_prior: np.ndarray) -> float:
    r"""What one vote of a worker with this confusion matrix tells about the truth, in nats.

    The mutual information :math:`I(z; y) = \sum_k p_k \sum_l \pi_{kl} \log(\pi_{kl} / q_l)`,
    with :math:`q = p\pi` the vote's marginal: 0 for a worker whose votes do not depend on the
    truth (they cannot move a posterior), ``log K`` for a perfect one. The machine's weight.
    """
    confusion = np.asarray(confusion, dtype=float)
    prior = np.asarray(class_prior, dtype=float)
    marginal = prior @ confusion
    with np.errstate(divide="ignore", invalid="ignore"):
        terms = confusion * np.log(confusion / marginal[None, :])
    return float(prior @ np.nansum(np.where(confusion > 0, terms, 0.0), axis=1))


def simulated_predictions(truth: Sequence[int], n_classes: int, accuracy: float | None,
                          seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """`(labels, scores)` of a simulated predictor with planted mean accuracy `accuracy`.

    Each task's prediction is right with its own probability c, drawn uniformly around `accuracy`
    (as wide as [1/K, 1] allows), and the score is c: a calibrated predictor, better on some tasks
    than on others. ``accuracy=None``: a useless predictor (uniform labels, uniform scores).
    """
    rng = np.random.default_rng(seed)
    true = np.asarray(truth, dtype=np.int64)
    n = len(true)
    if accuracy is None:
        return rng.integers(n_classes, size=n), rng.random(n)
    if not 1.0 / n_classes <= accuracy <= 1.0:
        raise ValueError(f"accuracy must be between 1/K = {1 / n_classes:g} and 1, got {accuracy}")
    half = min(accuracy - 1.0 / n_classes, 1.0 - accuracy)
    confidence = rng.uniform(accuracy - half, accuracy + half, size=n)
    right = rng.random(n) < confidence
    wrong = (true + rng.integers(1, max(n_classes, 2), size=n)) % n_classes
    return np.where(right, true, wrong), confidence


def machine_records(model, machine: MachineWorker) -> dict[str, dict[str, Any]]:
    """The fitted model's record of each machine worker that voted: votes, accuracy, information."""
    out = {}
    prior = np.exp(model.log_prior_)
    for worker in machine.workers:
        if worker not in model._worker_index:
            continue
        record = model.worker_record(worker)
        record["information"] = vote_information(record["confusion"], prior)
        out[worker] = record
    return out


def predictions_as_votes(predictions: Mapping[Any, tuple[Any, float | None]], machine: MachineWorker,
                         tasks: Sequence[Any] | None = None) -> tuple[list, list[str], list]:
    """Votes of `predictions` (task -> (label, score or None)), for `tasks` only if given."""
    keys = list(predictions) if tasks is None else [t for t in tasks if t in predictions]
    workers = [machine.worker_of(_score(predictions[t][1])) for t in keys]
    return keys, workers, [predictions[t][0] for t in keys]


def _score(value) -> float | None:
    return None if value is None else float(value)
