"""The real crowds of ../shared/data/crowd and a scorer, as fixtures."""
from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

CROWD = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "crowd"


def _load(name: str):
    with open(CROWD / name / "answers.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    with open(CROWD / name / "truth.csv", newline="") as f:
        truth = {int(r["task"]): int(r["true_label"]) for r in csv.DictReader(f)}
    return [int(r["task"]) for r in rows], [r["worker"] for r in rows], [int(r["label"]) for r in rows], truth


def _accuracy(model, truth: dict) -> float:
    pred = dict(zip(model.tasks_.tolist(), np.asarray(model.labels_).tolist()))
    return float(np.mean([pred[t] == y for t, y in truth.items()]))


@pytest.fixture(scope="session")
def crowd_dir() -> Path:
    return CROWD


@pytest.fixture(scope="session")
def load_crowd():
    """`load_crowd(name) -> (tasks, workers, labels, truth)` for d_sentiment / s4_dog."""
    cache = {}

    def load(name):
        if name not in cache:
            cache[name] = _load(name)
        return cache[name]

    return load


@pytest.fixture(scope="session")
def accuracy_on():
    """`accuracy_on(model, truth) -> fraction of gold tasks the fitted model labels right`."""
    return _accuracy
