"""The PyTorch datasets give one item per record the readers see, with the reader's values, and batch
through a DataLoader."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from training.datasets import CmdpPortraits, CocoaActions, CoLspOrientations, RelativeDepthPairs
from training.readers import load_cmdp, load_co_lsp, load_cocoa, load_lsp_relative
from training.synthetic import write_cmdp_export, write_co_lsp_export, write_cocoa_export, write_lsp_relative_export


def test_relative_depth_pairs_are_the_readers_pairs_and_split(tmp_path):
    write_lsp_relative_export(tmp_path, n_images=6, pairs_per_image=3)
    data = load_lsp_relative(tmp_path)
    pairs = RelativeDepthPairs(tmp_path)
    assert len(pairs) == sum(len(im.pairs) for im in data.images) == 18
    first = data.images[0]
    item = pairs[0]
    assert item["pair"].tolist() == first.pairs[0].tolist() and int(item["label"]) == int(first.labels[0])
    assert float(item["prob"]) == pytest.approx(first.probs[0])
    assert torch.allclose(item["keypoints"], torch.as_tensor(first.keypoints, dtype=torch.float32))
    train = RelativeDepthPairs(tmp_path, split="train")
    assert len(train) == sum(len(im.pairs) for im in data.images if im.is_train)
    batch = next(iter(DataLoader(pairs, batch_size=4)))
    assert batch["pair"].shape == (4, 2) and batch["keypoints"].shape[0] == 4


def test_orientations_and_portraits_carry_the_crowds_values(tmp_path):
    write_co_lsp_export(tmp_path / "o", n=5)
    co_lsp = load_co_lsp(tmp_path / "o")
    people = CoLspOrientations(tmp_path / "o")
    assert len(people) == 5
    assert [float(people[i]["angle_avg"]) for i in range(5)] == pytest.approx(co_lsp.angle_avg.tolist())
    write_cmdp_export(tmp_path / "c", n_subjects=3, seed=1)
    cmdp = load_cmdp(tmp_path / "c")
    portraits = CmdpPortraits(tmp_path / "c", transform=lambda item: {**item, "seen": True})
    assert len(portraits) == sum(len(s.portraits) for s in cmdp.subjects)
    assert portraits[0]["seen"] and portraits[0]["landmarks"].shape == (55, 2)
    np.testing.assert_allclose(portraits[0]["landmarks"].numpy(), cmdp.subjects[0].portraits[0].landmarks, rtol=1e-6)


def test_cocoa_actions_are_multi_hot_at_the_chosen_level(tmp_path, vvn_vocabulary):
    write_cocoa_export(tmp_path, vvn_vocabulary)
    data = load_cocoa(tmp_path)
    records = CocoaActions(tmp_path, level=2)
    assert len(records) == len(data.levels[2])
    rec, item = data.levels[2][0], records[0]
    chosen = {records.action_ids[i] for i in torch.nonzero(item["actions"]).flatten().tolist()}
    assert chosen == set(rec["visual_actions"]) and item["actions"].shape == (len(data.actions),)
    with pytest.raises(ValueError, match="level 9"):
        CocoaActions(tmp_path, level=9)
