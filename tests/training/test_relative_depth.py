import argparse
import json
import math

import numpy as np
import pytest
import torch

from training.readers import ExportFormatError, load_lsp_relative, load_truth_3d
from training.relative_depth import (
    BMVC_LIMB_LENGTHS,
    BMVCLifter,
    RelativeDepthLifter,
    add_arguments,
    bmvc_pair_error,
    bmvc_proportion_loss,
    bmvc_relative_loss,
    bmvc_reprojection_loss,
    bmvc_root_loss,
    bmvc_skeleton,
    make_model,
    pair_order_error,
    procrustes_mpjpe,
    root_weights,
    run_experiment,
)
from training.synthetic import LSP_JOINTS, LSP_RELEASE_JOINTS, write_lsp_relative_export

torch.set_num_threads(2)


def test_pair_order_error_counts_wrong_orders_and_half_ties():
    depth = np.array([[1.0, 2.0, 2.0]])  # joint 0 nearest
    image = np.zeros(3, int)
    kp0, kp1 = np.array([0, 1, 1]), np.array([1, 0, 2])
    # pair (0,1): kp1 farther -> label 0 right; (1,0): kp1 closer -> label 1 right; (1,2): tie -> half
    assert pair_order_error(depth, image, kp0, kp1, np.array([0, 1, 1])) == 0.5 / 3
    assert pair_order_error(depth, image, kp0, kp1, np.array([1, 0, 0])) == 2.5 / 3


def test_procrustes_mpjpe_ignores_similarity_transforms():
    rng = np.random.default_rng(0)
    truth = rng.normal(size=(3, 14, 3))
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    moved = 2.5 * truth @ q.T + [1, 2, 3]
    np.testing.assert_allclose(procrustes_mpjpe(moved, truth), 0, atol=1e-9)
    assert procrustes_mpjpe(truth[::-1], truth).mean() > 0.1


def test_root_is_mid_hip_for_lsp():
    w = root_weights(LSP_JOINTS)
    assert w[LSP_JOINTS.index("left_hip")] == w[LSP_JOINTS.index("right_hip")] == 0.5 and w.sum() == 1


@pytest.mark.slow
def test_model_trained_on_consistent_pairs_orders_most_held_out_pairs(tmp_path):
    write_lsp_relative_export(tmp_path, n_images=300, pairs_per_image=10, seed=4)
    data = load_lsp_relative(tmp_path)
    model = RelativeDepthLifter(hidden=128, epochs=25, seed=0)
    metrics = run_experiment(data, model, truth=load_truth_3d(tmp_path / "truth_3d.json"))
    assert metrics["split"] == "export" and metrics["n_test_images"] == 90
    assert metrics["majority_label_error"] > 0.4  # labels are balanced: guessing gets ~half wrong
    assert metrics["test_pair_error"] < 0.2
    assert metrics["mpjpe_procrustes_input_xy"] < metrics["mpjpe_procrustes_flat_baseline"]
    assert metrics["n_truth_images"] == 90


@pytest.mark.slow
def test_random_labels_cannot_be_learnt(tmp_path):
    write_lsp_relative_export(tmp_path, n_images=150, pairs_per_image=10, flip_rate=0.5, seed=5)
    metrics = run_experiment(load_lsp_relative(tmp_path), RelativeDepthLifter(hidden=64, epochs=10))
    assert 0.35 < metrics["test_pair_error"] < 0.65


@pytest.mark.slow
def test_cli_without_split_holds_out_images_and_writes_plots(tmp_path, run_hook):
    export = write_lsp_relative_export(tmp_path / "e", n_images=60, test_fraction=0.0)
    code, metrics = run_hook(["relative-depth", "--export", str(export), "--out", str(tmp_path / "out"),
                              "--epochs", "2", "--batch-size", "16", "--hidden", "32", "--test-fraction", "0.25",
                              "--recipe", "normalised"])
    assert code == 0
    assert metrics["split"] == "random" and metrics["n_test_images"] == 15
    assert math.isfinite(metrics["test_pair_error"]) and "mpjpe_procrustes" not in metrics
    assert {"loss.png", "poses_3d.png"} <= set(metrics["plots"])
    assert all((tmp_path / "out" / p).exists() for p in metrics["plots"])
    assert metrics["params"]["alpha"] == 1.0 and metrics["params"]["beta"] == 0.1
    assert metrics["params"]["recipe"] == "normalised"


# ------------------------------------------------------------------------------------ BMVC recipe

def test_relative_loss_matches_a_hand_computed_value():
    # pairs: kp1 closer (r=+1), kp0 closer (r=-1), a tie (r=0); z0 - z1 = 2, -1, -0.5, mean |.| = 7/6
    z0, z1 = torch.tensor([2.0, 0.0, 1.0]), torch.tensor([0.0, 1.0, 1.5])
    r = torch.tensor([1.0, -1.0, 0.0])
    d = [2 / (7 / 6), -1 / (7 / 6), -0.5 / (7 / 6)]  # 12/7, -6/7, -3/7
    # log(1 + exp(-r * 2.5 * d)) for the ordered pairs, d^2 for the tie
    expected = (math.log1p(math.exp(-2.5 * 12 / 7)) + math.log1p(math.exp(-2.5 * 6 / 7)) + (3 / 7) ** 2) / 3
    assert math.isclose(expected, (math.log1p(math.exp(-2.5 * d[0])) + math.log1p(math.exp(2.5 * d[1]))
                                   + d[2] ** 2) / 3)
    assert math.isclose(bmvc_relative_loss(z0, z1, r).item(), expected, rel_tol=1e-6)
    # a wrong order costs more than a right one, and the exponent is capped at 85
    assert bmvc_relative_loss(z0, z1, -r).item() > bmvc_relative_loss(z0, z1, r).item()
    huge = bmvc_relative_loss(torch.tensor([100.0, 0.0]), torch.tensor([0.0, 0.0]), torch.tensor([-1.0, -1.0]),
                              distance_multiplier=1e3)
    assert math.isclose(huge.item(), (math.log1p(math.exp(85)) + math.log(2)) / 2, rel_tol=1e-6)


def test_reprojection_root_and_proportion_losses_on_known_poses():
    pose = torch.zeros(1, 2, 3)
    pose[0, 1, :2] = torch.tensor([8.0, 10.0])  # at scale 0.5: (4, 5); the target (1, 1) is 5 away
    target = torch.tensor([[[0.0, 0.0], [1.0, 1.0]]])
    assert math.isclose(bmvc_reprojection_loss(pose, target, torch.tensor([0.5])).item(), 2.5, rel_tol=1e-4)
    assert math.isclose(bmvc_root_loss(pose, 1).item(), math.sqrt(8 ** 2 + 10 ** 2), rel_tol=1e-6)
    root, limbs, lengths, unit, valid = bmvc_skeleton(LSP_RELEASE_JOINTS)
    assert LSP_RELEASE_JOINTS[root] == "neck" and valid.sum() == len(BMVC_LIMB_LENGTHS) - 2
    # a pose built limb by limb (parents first) with the reference's lengths has no proportion loss
    rng = np.random.default_rng(0)
    joints = np.zeros((14, 3))
    placed = {root}
    todo = [(a, b, length) for (a, b), length in zip(limbs.tolist(), lengths)]
    while todo:
        a, b, length = todo.pop(0)
        if a in placed and b not in placed:
            joints[b] = joints[a] + length * (u := rng.normal(size=3)) / np.linalg.norm(u)
            placed.add(b)
        elif b in placed and a not in placed:
            joints[a] = joints[b] + length * (u := rng.normal(size=3)) / np.linalg.norm(u)
            placed.add(a)
        elif not (a in placed and b in placed):
            todo.append((a, b, length))
    args = (torch.as_tensor(limbs), torch.as_tensor(lengths, dtype=torch.float32), unit, torch.as_tensor(valid))
    tree = [i for i, (a, b) in enumerate(BMVC_LIMB_LENGTHS) if (a, b) not in
            {("right_hip", "left_hip"), ("left_hip", "left_shoulder"), ("right_hip", "right_shoulder")}]
    p = torch.as_tensor(joints[None], dtype=torch.float32)
    ratio = (p[0, limbs[:, 0]] - p[0, limbs[:, 1]]).norm(dim=-1) / (p[0, limbs[unit, 0]] - p[0, limbs[unit, 1]]).norm()
    ref = torch.as_tensor(lengths / lengths[unit], dtype=torch.float32)
    assert torch.allclose(ratio[tree], ref[tree], atol=1e-5)  # the limbs placed are at the reference's ratios
    expected = float(np.mean(np.abs((ratio - ref).numpy()[valid])))
    assert math.isclose(bmvc_proportion_loss(p, *args).item(), expected, abs_tol=1e-3)
    with pytest.raises(ExportFormatError, match="head"):
        bmvc_skeleton([n if n != "head" else "nose" for n in LSP_RELEASE_JOINTS])


def test_bmvc_pair_error_averages_batches_and_calls_equal_depths_plus_one():
    depth = np.array([[0.0, 1.0, 1.0]])
    image = np.zeros(3, int)
    # predicted: (0,1) z0 < z1 -> -1; (1,2) equal -> +1; (1,0) -> +1
    kp0, kp1 = np.array([0, 1, 1]), np.array([1, 2, 0])
    label = np.array([0, 0, 1])  # gt -1, -1, +1: the tie is counted wrong
    assert math.isclose(bmvc_pair_error(depth, image, kp0, kp1, label), 1 / 3)
    assert math.isclose(bmvc_pair_error(depth, image, kp0, kp1, label, batch_size=2), (0.5 + 0.0) / 2)


def test_bmvc_recipe_defaults_are_the_codes():
    """opts/default_lsp.py and src/rel_losses.py of matteorr/rel_3d_pose."""
    m = BMVCLifter()
    assert (m.hidden, m.n_blocks, m.dropout, m.epochs, m.batch_size, m.lr) == (1024, 1, 0.5, 100, 64, 1e-3)
    assert (m.lr_decay_steps, m.lr_gamma, m.output_multiplier, m.scale_range) == (100000, 0.96, 100.0, 1.0)
    assert (m.w_relative, m.w_reproj, m.w_root, m.w_proportion, m.distance_multiplier) == (1.0, 0.1, 1.0, 1.0, 2.5)
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--quiet", action="store_true")
    model = make_model(parser.parse_args([]))
    assert isinstance(model, BMVCLifter) and model.params() == m.params()
    old = make_model(parser.parse_args(["--recipe", "normalised"]))
    assert isinstance(old, RelativeDepthLifter) and (old.epochs, old.dropout, old.scale_max) == (30, 0.25, 2.0)


@pytest.mark.slow  # trains a network: ~6 s of CPU
def test_bmvc_learning_rate_follows_the_codes_step_schedule(tmp_path):
    write_lsp_relative_export(tmp_path, n_images=20, pairs_per_image=8, seed=1)
    data = load_lsp_relative(tmp_path)
    model = BMVCLifter(hidden=16, epochs=3, batch_size=16, lr_decay_steps=4, lr_gamma=0.5)
    run_experiment(data, model)
    steps = 3 * math.ceil(14 * 8 / 16)  # 14 training images of 8 pairs, batches of 16 pairs
    last_decay = steps - steps % 4
    assert math.isclose(model.final_lr_, 1e-3 * 0.5 ** (last_decay / 4))


@pytest.mark.slow
def test_a_skeleton_other_than_lsp_falls_back_to_the_normalised_recipe(tmp_path, run_hook):
    export = write_lsp_relative_export(tmp_path / "e", n_images=12, pairs_per_image=3)
    path = export / "relative_depth_lsp_v1.json"
    raw = json.loads(path.read_text())
    raw["joint_names"] = [n if n != "head" else "nose" for n in raw["joint_names"]]
    path.write_text(json.dumps(raw))
    code, metrics = run_hook(["relative-depth", "--export", str(export), "--out", str(tmp_path / "o"),
                              "--epochs", "1", "--hidden", "16", "--batch-size", "4"])
    assert code == 0 and metrics["params"]["recipe"] == "normalised"
    assert "head" in metrics["warnings"][0]


def test_synthetic_lsp_relative_follows_the_release_conventions(tmp_path):
    export = write_lsp_relative_export(tmp_path, n_images=10, pairs_per_image=2, test_fraction=0.3)
    raw = json.loads((export / "relative_depth_lsp_v1.json").read_text())
    assert raw["joint_names"][12:] == ["neck", "head"] and "nose" not in raw["joint_names"]
    assert [im["is_train"] for im in raw["images"]] == [True] * 7 + [False] * 3  # LSP: train first, then test
    first = raw["images"][0]
    assert first["im_file"] == "images/im0001.jpg"
    assert all(a["original_id"].startswith("0_") for a in first["anns"])  # the 0-based LSP index
