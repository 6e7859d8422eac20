import argparse
import itertools
import json
import math

import numpy as np
import pytest

from training.movemes import (
    LFA3D,
    LSP_SPORTS,
    PAPER_SETTINGS,
    ClusteredSVDBaseline,
    LogisticRegression,
    add_arguments,
    angle_recovery,
    classifier_features,
    cross_validated_accuracy,
    normalise_bones,
    rotate,
    run_experiment,
    soft_threshold,
)
from training.readers import ExportFormatError, load_co_lsp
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


@pytest.mark.slow
def test_linear_3d_pose_model_is_recovered(tmp_path):
    export, truth = write_co_lsp_export(tmp_path, n=300, n_bases=4, angle_noise_deg=5, seed=1)
    # a signed linear model: the paper's clamp to [0, 1] and bone normalisation would break it
    metrics = run_experiment(load_co_lsp(export), n_bases=4, init_angles="crowd", epochs=6, nonnegative=False,
                             init_bases="svd", normalisation="rms", test_fraction=0.2, seed=0)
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


@pytest.mark.slow
def test_quadrant_initialisation_without_3d_still_fits(tmp_path):
    export, _ = write_co_lsp_export(tmp_path, n=200, n_bases=3, seed=2)
    metrics = run_experiment(load_co_lsp(export), n_bases=3, use_3d=False, epochs=3, init_angles="quadrant",
                             init_bases="svd", nonnegative=False, normalisation="rms", test_fraction=0.2)
    assert metrics["settings"]["mean_pose"] == "flat_2d" and metrics["settings"]["init_angles"] == "quadrant"
    assert metrics["reconstruction_rmse"]["lfa3d_train"] < metrics["reconstruction_rmse"]["svd_test"]
    assert metrics["final_objective"] < metrics["_details"]["model"].loss_history_[0]


@pytest.mark.slow
def test_real_co_lsp_subset_runs_end_to_end(tmp_path, co_lsp_subset, run_hook):
    code, metrics = run_hook(["movemes", "--export", str(co_lsp_subset), "--out", str(tmp_path),
                              "--uv-steps", "60", "--angle-steps", "20"])
    assert code == 0
    raw = json.loads(co_lsp_subset.read_text())["annotations"]
    expected = {s: sum(a["activity"] == s for a in raw) for s in SPORTS}
    assert metrics["classification"]["classes"] == expected
    assert math.isclose(metrics["classification"]["chance"], 1 / 6)
    # the paper fits on the six sports' poses only, every one of them (no hold-out)
    assert metrics["n_poses"] == sum(expected.values()) < metrics["n_annotations"] == 300
    assert metrics["settings"]["mean_pose"] == "svd_3d" and metrics["reconstruction_rmse"]["lfa3d_test"] is None
    per_class = metrics["classification"]["lfa3d"]["per_class"]
    assert set(per_class) == set(SPORTS) and {f"accuracy_lfa3d_{s}" for s in SPORTS} <= set(metrics["summary"])
    assert 0 < metrics["angles"]["aligned_rmse_deg"] < 104  # 104 deg is the RMSE of uniform random angles
    assert {"movemes.png", "angles.png", "classification.png"} <= set(metrics["plots"])


@pytest.mark.slow
def test_lfa3d_sparsity_grows_with_l1(tmp_path):
    export, _ = write_co_lsp_export(tmp_path, n=120, n_bases=4, seed=3)
    data = load_co_lsp(export)
    low = run_experiment(data, n_bases=4, l1=0.0, epochs=2, uv_steps=100)["sparsity"]
    high = run_experiment(data, n_bases=4, l1=50.0, epochs=2, uv_steps=100)["sparsity"]
    assert high > low


def test_defaults_are_the_icdm16_run():
    """The values read from matteorr/rotation_invariant_movemes (run.py, gradient_descent_3d.py)."""
    assert PAPER_SETTINGS["n_bases"] == 10 and PAPER_SETTINGS["init_angles"] == "crowd"
    assert PAPER_SETTINGS["init_bases"] == "random" and PAPER_SETTINGS["nonnegative"] is True
    assert PAPER_SETTINGS["l1"] == 0.002 and PAPER_SETTINGS["l2"] == 2e-5 and PAPER_SETTINGS["epochs"] == 3
    assert PAPER_SETTINGS["normalisation"] == "bones" and PAPER_SETTINGS["fit_on"] == "activities"
    assert PAPER_SETTINGS["n_clusters"] == 8 and PAPER_SETTINGS["cluster_by"] == "angle"
    assert sorted(PAPER_SETTINGS["activities"]) == sorted(
        ["athletics", "badminton", "soccer", "tennis", "volleyball", "baseball"]) == sorted(LSP_SPORTS)
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args([])
    assert (args.bases, args.l1, args.l2, args.epochs) == (10, 0.002, 2e-5, 3)
    assert (args.init_angles, args.init_bases, args.signed, args.normalisation) == ("crowd", "random", False, "bones")
    assert (args.clusters, args.cluster_by, args.fit_on, args.test_fraction) == (8, "angle", "activities", 0.0)
    assert args.activities.split(",") == LSP_SPORTS and args.features == "coefficients"
    model = LFA3D()
    assert (model.n_bases, model.l1, model.l2, model.epochs, model.nonnegative, model.init_bases) == \
        (10, 0.002, 2e-5, 3, True, "random")


def test_per_class_accuracy_is_consistent_with_overall():
    rng = np.random.default_rng(1)
    y = np.repeat(np.array(["a", "b", "c"]), [30, 50, 20])
    X = np.eye(3)[np.searchsorted(["a", "b", "c"], y)] * np.array([3.0, 0.5, 0.0]) + rng.normal(size=(100, 3))
    res = cross_validated_accuracy(X, y)
    per = res["per_class"]
    assert {c: v["n"] for c, v in per.items()} == {"a": 30, "b": 50, "c": 20}
    assert math.isclose(sum(v["accuracy"] * v["n"] for v in per.values()) / 100, res["accuracy"])
    assert math.isclose(res["balanced_accuracy"], np.mean([v["accuracy"] for v in per.values()]))
    confusion = np.array(res["confusion"])
    assert confusion.sum() == 100 and list(confusion.sum(1)) == [30, 50, 20]
    assert np.allclose(np.diag(confusion) / confusion.sum(1), [per[c]["accuracy"] for c in res["class_order"]])
    assert per["a"]["accuracy"] > 0.8  # the well-separated class is found


def test_bone_normalisation_gives_every_bone_its_mean_length():
    # a chain head(0) - neck(1) - hip(2) in two poses with bones of length 1 and 3, then 3 and 1
    poses = np.array([[[0, 0], [0, 1], [0, 4]], [[0, 0], [3, 0], [3, 1]]], float)
    out, mean = normalise_bones(poses, [(0, 1), (1, 2)], start=0)
    np.testing.assert_allclose(mean, [2, 2])
    np.testing.assert_allclose(out, [[[0, 0], [0, 2], [0, 4]], [[0, 0], [2, 0], [2, 2]]])  # directions kept
    with pytest.raises(ExportFormatError):
        normalise_bones(poses, [(1, 2), (0, 1)], start=0)  # a child listed before its parent


@pytest.mark.slow  # fits movemes: ~2 s of CPU
def test_coefficients_stay_in_the_unit_interval_and_the_objective_falls(tmp_path):
    export, _ = write_co_lsp_export(tmp_path, n=150, n_bases=3, seed=6)
    metrics = run_experiment(load_co_lsp(export), n_bases=5, uv_steps=80, angle_steps=20)
    V = metrics["_details"]["V"]
    assert V.min() >= 0 and V.max() <= 1
    history = metrics["_details"]["model"].loss_history_
    assert history[-1] < history[0] and all(b <= a * (1 + 1e-9) for a, b in itertools.pairwise(history))


def test_angle_buckets_follow_the_crowd_angles():
    rng = np.random.default_rng(0)
    poses = rng.normal(size=(80, 14, 2))
    angles = np.r_[rng.normal(10, 5, 40), rng.normal(190, 5, 40)] % 360
    baseline = ClusteredSVDBaseline(n_bases=3, n_clusters=2, cluster_by="angle").fit(poses, angles)
    cluster = baseline.assign(poses, angles)
    assert len(set(cluster[:40])) == 1 and len(set(cluster[40:])) == 1 and cluster[0] != cluster[-1]


def test_an_export_without_activities_says_so(tmp_path):
    export, _ = write_co_lsp_export(tmp_path, n=40, n_bases=2, seed=7)
    data = load_co_lsp(export)
    data.activity[:] = [""] * len(data.activity)
    metrics = run_experiment(data, uv_steps=5, angle_steps=2)
    assert metrics["classification"] is None and metrics["settings"]["fit_on"] == "all"
    assert "activity" in metrics["warnings"][0] and metrics["n_poses"] == 40


def test_pairwise_features_append_every_product_once():
    X = np.array([[1.0, 2.0, 3.0]])
    np.testing.assert_allclose(classifier_features(X, "pairwise"), [[1, 2, 3, 1, 2, 3, 4, 6, 9]])
    assert classifier_features(X, "coefficients") is X
    with pytest.raises(ValueError):
        classifier_features(X, "cubic")
