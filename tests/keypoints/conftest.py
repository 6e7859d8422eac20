"""Shared data for the keypoints tests: the COCO sample and detections made from it."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

SHARED_DATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "data"
COCO_SAMPLE = SHARED_DATA / "coco_sample" / "test_coco.json"


@pytest.fixture(scope="session")
def coco_gt() -> dict:
    return json.loads(COCO_SAMPLE.read_text())


def perturbed_detections(gt: dict, seed: int) -> list[dict]:
    """Noisy copies of the persons (some with swapped arms, some duplicated), random background
    detections, and tied scores, so that every branch of the matching is exercised."""
    rng = np.random.default_rng(seed)
    dts = []
    for a in gt["annotations"]:
        for _ in range(int(rng.integers(0, 3))):
            k = np.array(a["keypoints"], float).reshape(-1, 3)
            k[:, :2] += rng.normal(0, np.sqrt(max(a["area"], 1)) * rng.uniform(0.01, 0.15), (17, 2))
            k[:, 2] = 1
            if rng.random() < 0.3:
                k[[5, 6, 7, 8]] = k[[6, 5, 8, 7]]
            score = 0.5 if rng.random() < 0.3 else float(rng.random())
            dts.append({"image_id": a["image_id"], "category_id": 1, "keypoints": k.ravel().round(2).tolist(),
                        "score": score})
    for img in gt["images"]:
        if rng.random() < 0.7:
            k = np.c_[rng.uniform(0, img["width"], 17), rng.uniform(0, img["height"], 17), np.ones(17)]
            dts.append({"image_id": img["id"], "category_id": 1, "keypoints": k.ravel().tolist(),
                        "score": float(rng.random())})
    return dts


@pytest.fixture
def make_detections():
    return perturbed_detections
