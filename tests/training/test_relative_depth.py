import math

import numpy as np
import torch

from training.readers import load_lsp_relative, load_truth_3d
from training.relative_depth import (RelativeDepthLifter, pair_order_error, procrustes_mpjpe, root_weights,
                                     run_experiment)
from training.synthetic import LSP_JOINTS, write_lsp_relative_export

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


def test_random_labels_cannot_be_learnt(tmp_path):
    write_lsp_relative_export(tmp_path, n_images=150, pairs_per_image=10, flip_rate=0.5, seed=5)
    metrics = run_experiment(load_lsp_relative(tmp_path), RelativeDepthLifter(hidden=64, epochs=10))
    assert 0.35 < metrics["test_pair_error"] < 0.65


def test_cli_without_split_holds_out_images_and_writes_plots(tmp_path, run_hook):
    export = write_lsp_relative_export(tmp_path / "e", n_images=60, test_fraction=0.0)
    code, metrics = run_hook(["relative-depth", "--export", str(export), "--out", str(tmp_path / "out"),
                              "--epochs", "2", "--batch-size", "16", "--hidden", "32", "--test-fraction", "0.25"])
    assert code == 0
    assert metrics["split"] == "random" and metrics["n_test_images"] == 15
    assert math.isfinite(metrics["test_pair_error"]) and "mpjpe_procrustes" not in metrics
    assert {"loss.png", "poses_3d.png"} <= set(metrics["plots"])
    assert all((tmp_path / "out" / p).exists() for p in metrics["plots"])
    assert metrics["params"]["alpha"] == 1.0 and metrics["params"]["beta"] == 0.1
