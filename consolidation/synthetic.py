"""Synthetic crowds with known truth, for tests and benchmarks (the product never needs them)."""
from __future__ import annotations

import numpy as np


def make_crowd(
    n_tasks: int = 200,
    n_workers: int = 20,
    votes_per_task: int = 5,
    n_classes: int = 3,
    accuracy: tuple[float, float] = (0.6, 0.9),
    seed: int = 0,
    distinct_workers: bool = True,
):
    """`(tasks, workers, labels, truth, skill)` as integer arrays.

    True labels are uniform; each worker is right with its own accuracy drawn uniformly in
    `accuracy`, and otherwise picks one of the wrong labels uniformly. With `distinct_workers`
    a task's votes come from different workers (otherwise a worker may see a task twice).
    """
    rng = np.random.default_rng(seed)
    truth = rng.integers(n_classes, size=n_tasks)
    skill = rng.uniform(accuracy[0], accuracy[1], size=n_workers)
    tasks = np.repeat(np.arange(n_tasks), votes_per_task)
    if distinct_workers:
        if votes_per_task > n_workers:
            raise ValueError("votes_per_task cannot exceed n_workers with distinct_workers")
        # Draw with replacement, then redraw the rows that repeat a worker (few when W >> k).
        grid = rng.integers(n_workers, size=(n_tasks, votes_per_task))
        while True:
            ordered = np.sort(grid, axis=1)
            bad = np.flatnonzero((ordered[:, 1:] == ordered[:, :-1]).any(axis=1))
            if not len(bad):
                break
            grid[bad] = rng.integers(n_workers, size=(len(bad), votes_per_task))
        workers = grid.reshape(-1)
    else:
        workers = rng.integers(n_workers, size=len(tasks))
    right = rng.random(len(tasks)) < skill[workers]
    wrong = (truth[tasks] + rng.integers(1, max(n_classes, 2), size=len(tasks))) % n_classes
    labels = np.where(right, truth[tasks], wrong)
    return tasks, workers, labels, truth, skill
