"""Worker spreads must not collapse onto one worker: with equal workers the merge is as good as their mean."""
from __future__ import annotations

import numpy as np

from consolidation.part_clicks import PartClicks


def fit(worker_sd, seed=0, persons=12, parts=17):
    rng = np.random.default_rng(seed)
    truth = rng.uniform(100, 500, (persons, parts, 2))
    tasks, workers, clicks = [], [], []
    for t in range(persons):
        for w, sd in enumerate(worker_sd):
            tasks.append(t)
            workers.append(w)
            clicks.append(np.concatenate([truth[t] + rng.normal(0, sd, (parts, 2)), np.full((parts, 1), 2.0)], 1))
    clicks = np.array(clicks)
    model = PartClicks().fit(tasks, workers, clicks, image_sizes=[(640, 480)] * len(tasks),
                             scales=[150.0] * len(tasks))
    mean = clicks[:, :, :2].reshape(persons, len(worker_sd), parts, 2).mean(1)
    return (np.median(np.linalg.norm(model.location_ - truth, axis=2)),
            np.median(np.linalg.norm(mean - truth, axis=2)), model)


def test_equal_workers_merge_as_well_as_their_mean():
    merged, mean, model = fit([1.5, 1.5, 1.5])
    assert merged <= 1.1 * mean
    assert np.ptp(model.worker_spread_) < 0.3 * np.mean(model.worker_spread_)


def test_unequal_workers_are_weighted_better_than_the_mean():
    merged, mean, model = fit([1.5, 4.5, 7.5])
    assert merged < 0.85 * mean
    assert np.all(np.diff(model.worker_spread_) > 0)
