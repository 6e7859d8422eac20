import json
import math

import numpy as np

from training.movemes import (LogisticRegression, angle_recovery, cross_validated_accuracy, rotate,
                              run_experiment, soft_threshold)
from training.readers import load_co_lsp
from training.synthetic import SPORTS, write_co_lsp_export


def test_soft_threshold_is_the_l1_proximal_step():
    np.testing.assert_allclose(soft_threshold(np.array([-3.0, -0.5, 0.0, 0.2, 2.0]), 1.0), [-2, 0, 0, 0, 1])


def test_rotation_keeps_heights_and_turns_a_quarter():
    pose = np.array([[[1.0, 2.0, 0.0]]])
    turned = rotate(pose, np.array([np.pi / 2]))
    np.testing.assert_allclose(turned, [[[0.0, 2.0, -1.0]]], atol=1e-12)


def test_angle_recovery_known_cases():
    crowd = np.linspace(0, 350, 36)
    shifted = angle_recovery((crowd + 30) % 360, crowd)
    assert math.isclose(shifted["rmse_deg"], 30, rel_tol=1e-9)
    assert shifted["aligned_rmse_deg"] < 1e-6 and math.isclose(shifted["aligned_cosine"], 1.0)
    mirrored = angle_recovery((-crowd) % 360, crowd)
    assert mirrored["aligned_direction"] == -1 and mirrored["aligned_rmse_deg"] < 1e-6
    assert mirrored["flip_invariant_rmse_deg"] < 1e-6


def test_logistic_regression_separates_separable_classes():
    rng = np.random.default_rng(0)
    centres = np.eye(3) * 5
    y = np.repeat(np.array(["a", "b", "c"]), 40)
    X = centres[np.repeat(np.arange(3), 40)] + rng.normal(size=(120, 3))
    assert (LogisticRegression().fit(X, y).predict(X) == y).mean() > 0.95
    assert cross_validated_accuracy(X, y)["accuracy"] > 0.9
    noise = cross_validated_accuracy(rng.normal(size=(120, 3)), y)["accuracy"]
    assert noise < 0.6


def test_linear_3d_pose_model_is_recovered(tmp_path):
    export, truth = write_co_lsp_export(tmp_path, n=300, n_bases=4, angle_noise_deg=5, seed=1)
    metrics = run_experiment(load_co_lsp(export), n_bases=4, init_angles="crowd", epochs=60, seed=0)
    rec = metrics["reconstruction_rmse"]
    assert rec["lfa3d_test"] < 0.1 < rec["svd_test"]  # a 4-D 3D model explains what a 4-D 2D one cannot
    assert metrics["angles"]["rmse_deg"] < 15 and metrics["angles"]["cosine"] > 0.95
    model = metrics["_details"]["model"]
    # the learned bases span the planted ones (after normalisation): principal angles near zero
    planted = truth["bases"].reshape(4, -1).T
    learned = model.bases_.reshape(4, -1).T
    qa, _ = np.linalg.qr(planted)
    qb, _ = np.linalg.qr(learned)
    assert np.linalg.svd(qa.T @ qb, compute_uv=False).min() > 0.9
    cls = metrics["classification"]
    assert cls["lfa3d"]["accuracy"] > 0.8 > cls["chance"] * 4
    assert set(cls["classes"]) == set(SPORTS)


def test_quadrant_initialisation_without_3d_still_fits(tmp_path):
    export, _ = write_co_lsp_export(tmp_path, n=200, n_bases=3, seed=2)
    metrics = run_experiment(load_co_lsp(export), n_bases=3, use_3d=False, epochs=40)
    assert metrics["init_bases"] == "svd_2d" and metrics["init_angles"] == "quadrant"
    assert metrics["reconstruction_rmse"]["lfa3d_train"] < metrics["reconstruction_rmse"]["svd_test"]
    assert metrics["final_objective"] < metrics["_details"]["model"].loss_history_[0]


def test_real_co_lsp_subset_runs_end_to_end(tmp_path, co_lsp_subset, run_hook):
    code, metrics = run_hook(["movemes", "--export", str(co_lsp_subset), "--out", str(tmp_path), "--epochs", "20"])
    assert code == 0
    raw = json.loads(co_lsp_subset.read_text())["annotations"]
    expected = {s: sum(a["activity"] == s for a in raw) for s in SPORTS}
    assert metrics["classification"]["classes"] == expected
    assert math.isclose(metrics["classification"]["chance"], 1 / 6)
    assert metrics["n_poses"] == 300 and metrics["init_bases"] == "svd_3d"
    assert 0 < metrics["angles"]["aligned_rmse_deg"] < 104  # 104 deg is the RMSE of uniform random angles
    assert {"movemes.png", "angles.png", "classification.png"} <= set(metrics["plots"])


def test_lfa3d_sparsity_grows_with_l1(tmp_path):
    export, _ = write_co_lsp_export(tmp_path, n=120, n_bases=4, seed=3)
    data = load_co_lsp(export)
    low = run_experiment(data, n_bases=4, l1=0.0, epochs=10, init_angles="crowd")["sparsity"]
    high = run_experiment(data, n_bases=4, l1=0.5, epochs=10, init_angles="crowd")["sparsity"]
    assert high > low
