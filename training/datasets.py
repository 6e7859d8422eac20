"""PyTorch `Dataset`s over exports, one per format, on top of training/readers.py.

Each item is a dict of tensors (and plain ids), so `torch.utils.data.DataLoader`'s default collate
batches it; pass `transform` to change an item (load its image, augment) before it is returned. Like
the readers they take an export directory, its zip, or the dataset file, and need neither the service
nor `exports/`.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from torch.utils.data import Dataset

from training.readers import load_cmdp, load_co_lsp, load_cocoa, load_lsp_relative

__all__ = ["CmdpPortraits", "CocoaActions", "CoLspOrientations", "RelativeDepthPairs"]

Item = dict[str, Any]


class _Export(Dataset):
    def __init__(self, transform: Callable[[Item], Any] | None):
        self.transform = transform
        self._items: list[Item] = []

    def __len__(self) -> int:
        return len(self._items)

    def __getitem__(self, index: int) -> Any:
        item = dict(self._items[index])
        return self.transform(item) if self.transform is not None else item


class RelativeDepthPairs(_Export):
    """One item per labelled pair of an `lsp_relative` export: the pose's 2D `keypoints` (J, 2), `occluded`
    (J,), the `pair` (kp0, kp1), its `label` (1: kp1 is closer to the camera) and `prob` = P(label = 1)."""

    def __init__(self, path: str | Path, *, split: str | None = None,
                 transform: Callable[[Item], Any] | None = None):
        super().__init__(transform)
        data = load_lsp_relative(path)
        self.joint_names = data.joint_names
        for image in data.images:
            if split is not None and image.is_train != (split == "train"):
                continue
            keypoints = torch.as_tensor(image.keypoints, dtype=torch.float32)
            occluded = torch.as_tensor(image.occluded, dtype=torch.bool)
            for pair, label, prob in zip(image.pairs, image.labels, image.probs, strict=True):
                self._items.append({"im_file": image.im_file, "keypoints": keypoints, "occluded": occluded,
                                    "pair": torch.as_tensor(pair, dtype=torch.long),
                                    "label": torch.tensor(int(label)), "prob": torch.tensor(float(prob))})


class CoLspOrientations(_Export):
    """One item per person of a `co_lsp` export: `keypoints_2d` (J, 2), `visibility` (J,), the crowd's
    torso pan `angle_avg` in degrees [0, 360) and its circular spread `angle_dev`."""

    def __init__(self, path: str | Path, *, transform: Callable[[Item], Any] | None = None):
        super().__init__(transform)
        data = load_co_lsp(path)
        self.keypoint_names = data.keypoint_names
        for i, image in enumerate(data.images):
            self._items.append({"id": int(data.ids[i]), "image": image,
                                "keypoints_2d": torch.as_tensor(data.keypoints_2d[i], dtype=torch.float32),
                                "visibility": torch.as_tensor(data.visibility[i], dtype=torch.long),
                                "angle_avg": torch.tensor(float(data.angle_avg[i])),
                                "angle_dev": torch.tensor(float(data.angle_dev[i]))})


class CmdpPortraits(_Export):
    """One item per portrait of a `cmdp` export: its `landmarks` (55, 2) (NaN where the export has
    none), the true `distance_cm`, the subject and its split."""

    def __init__(self, path: str | Path, *, split: str | None = None,
                 transform: Callable[[Item], Any] | None = None):
        super().__init__(transform)
        data = load_cmdp(path)
        n_points = next((p.landmarks.shape[0] for s in data.subjects for p in s.portraits
                         if p.landmarks is not None), 0)
        for subject in data.subjects:
            if split is not None and subject.split != split:
                continue
            for p in subject.portraits:
                landmarks = p.landmarks if p.landmarks is not None else np.full((n_points, 2), np.nan)
                self._items.append({"subject_id": subject.subject_id, "portrait_id": p.portrait_id,
                                    "split": subject.split, "image": p.image,
                                    "landmarks": torch.as_tensor(landmarks, dtype=torch.float32),
                                    "distance_cm": torch.tensor(p.distance_cm)})


class CocoaActions(_Export):
    """One item per (subject, object) record of a `cocoa` export at an agreement `level` (1: chosen by
    at least one worker, ... 3: by three): multi-hot `actions` and `adverbs` over Visual VerbNet's ids
    (`action_ids`, `adverb_ids` give the order), with the COCO image, subject and object ids (-1: alone)."""

    def __init__(self, path: str | Path, *, level: int = 3, transform: Callable[[Item], Any] | None = None):
        super().__init__(transform)
        data = load_cocoa(path)
        if level not in data.levels:
            raise ValueError(f"level {level} is not in the export; it has {sorted(data.levels)}")
        self.action_ids = sorted(data.actions)
        self.adverb_ids = sorted(data.adverbs)
        action_at = {a: i for i, a in enumerate(self.action_ids)}
        adverb_at = {a: i for i, a in enumerate(self.adverb_ids)}
        for rec in data.levels[level]:
            actions = torch.zeros(len(self.action_ids))
            actions[[action_at[a] for a in rec["visual_actions"]]] = 1.0
            adverbs = torch.zeros(len(self.adverb_ids))
            adverbs[[adverb_at[a] for a in rec["visual_adverbs"]]] = 1.0
            self._items.append({"id": rec["id"], "image_id": rec["image_id"], "subject_id": rec["subject_id"],
                                "object_id": rec["object_id"], "actions": actions, "adverbs": adverbs})
