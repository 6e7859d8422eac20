"""Which task gets the next human vote: the least certain first, with a fairness floor.

Lean Crowdsourcing spends votes where the combined posterior (crowd and machine) is least sure.
Pure risk order can starve a task whose risk stays just below the others' for ever, so a task
that has waited `fairness_wait` turns (picks of other tasks since it was last served, or since
the start) goes first, the longest-waiting first. Ties in risk go to the task with fewer votes,
then to the lower index (the old order).
"""
from __future__ import annotations

import numpy as np


def risk_first_order(risk, n_votes, waited, fairness_wait: int | None = 50) -> np.ndarray:
    """Indices of the tasks, the next one to serve first (all of them, in order). Vectorised.

    `risk`: each task's current risk (1 - max posterior, the machine vote included); `n_votes`:
    its human votes; `waited`: turns since it was last served. ``fairness_wait=None``: no floor.
    """
    risk = np.asarray(risk, dtype=float)
    n_votes = np.asarray(n_votes)
    waited = np.asarray(waited)
    if not (risk.shape == n_votes.shape == waited.shape) or risk.ndim != 1:
        raise ValueError("risk, n_votes and waited must be 1-d arrays of the same length")
    starved = np.zeros(len(risk), dtype=bool) if fairness_wait is None else waited >= fairness_wait
    # np.lexsort: the last key is the primary one.
    index = np.arange(len(risk))
    return np.lexsort((index, n_votes, -risk, -np.where(starved, waited, -1), ~starved))


def next_task(risk, n_votes, waited, eligible, fairness_wait: int | None = 50) -> int | None:
    """The one task to serve next among `eligible` (a boolean mask), or None when none is.

    ``risk_first_order(...)[0]`` over the eligible tasks, in O(tasks) without a sort (the replay
    asks once a vote)."""
    eligible = np.asarray(eligible, dtype=bool)
    candidates = np.flatnonzero(eligible)
    if not len(candidates):
        return None
    waited = np.asarray(waited)[candidates]
    risk = np.asarray(risk, dtype=float)[candidates]
    n_votes = np.asarray(n_votes)[candidates]
    pool = np.arange(len(candidates))
    if fairness_wait is not None and (waited >= fairness_wait).any():
        pool = np.flatnonzero(waited == waited.max())  # the longest-waiting (starved) tasks
    pool = pool[risk[pool] == risk[pool].max()]
    pool = pool[n_votes[pool] == n_votes[pool].min()]
    return int(candidates[pool[0]])
