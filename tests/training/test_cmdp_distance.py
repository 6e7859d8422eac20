import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from training.cmdp_distance import (
    RidgeRegression,
    normalise_shapes,
    per_subject_fit,
    portrait_table,
    position_accuracy,
    procrustes_reference,
    rotate_onto,
    run_experiment,
)
from training.cmdp_landmarks import LANDMARK_GROUPS, N_LANDMARKS
from training.synthetic import face_template_3d, write_cmdp_export


def test_landmark_groups_cover_the_55_points_once():
    indices = sorted(i for g in LANDMARK_GROUPS.values() for i in g)
    assert indices == list(range(N_LANDMARKS))
    assert list(LANDMARK_GROUPS) == ["head_contour", "face_contour", "eyes", "nose", "mouth"]


def test_position_accuracy_known_cases():
    distances = np.array([60, 90, 120, 180, 240, 360, 480] * 2, float)
    groups = np.repeat([0, 1], 7)
    assert position_accuracy(1 / distances, distances, groups) == 1.0
    # reversed order: only the middle portrait of each subject stays in place
    assert math.isclose(position_accuracy(distances, distances, groups), 1 / 7)
    # one swap of neighbours in one subject: 2 of 14 wrong
    scores = 1 / distances
    scores[[0, 1]] = scores[[1, 0]]
    assert math.isclose(position_accuracy(scores, distances, groups), 12 / 14)


def test_per_subject_fit_is_perfect_for_exact_predictions():
    d = np.array([60, 90, 120, 180, 240, 360, 480], float)
    fit = per_subject_fit(d, d, np.zeros(7, int))
    assert math.isclose(fit["pearson_r"], 1.0) and math.isclose(fit["r2"], 1.0)
    fit = per_subject_fit(np.full(7, d.mean()), d, np.zeros(7, int))
    assert math.isclose(fit["r2"], 0.0, abs_tol=1e-12)


@settings(max_examples=40, deadline=None)
@given(angle=st.floats(-math.pi, math.pi), scale=st.floats(0.1, 100), dx=st.floats(-1e3, 1e3),
       dy=st.floats(-1e3, 1e3))
def test_shape_normalisation_removes_similarity_transforms(angle, scale, dx, dy):
    shape = face_template_3d()[:, :2]
    c, s = math.cos(angle), math.sin(angle)
    moved = scale * shape @ np.array([[c, -s], [s, c]]).T + [dx, dy]
    both = normalise_shapes(np.stack([shape, moved]))
    aligned = rotate_onto(both, procrustes_reference(both))
    np.testing.assert_allclose(aligned[0], aligned[1], atol=1e-8)


def test_ridge_recovers_a_linear_function():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(200, 5))
    y = X @ [1.0, -2.0, 0.5, 0, 3] + 4
    model = RidgeRegression(alpha=1e-6).fit(X, y)
    np.testing.assert_allclose(model.predict(X), y, atol=1e-4)
    wide = RidgeRegression(alpha=1e-6).fit(X[:3], y[:3])  # dual form: still interpolates
    np.testing.assert_allclose(wide.predict(X[:3]), y[:3], atol=1e-3)


@pytest.mark.slow  # trains a model: ~2 s of CPU
def test_noiseless_portraits_are_ordered_perfectly(tmp_path):
    write_cmdp_export(tmp_path, n_subjects=20, noise_px=0.0, seed=1)
    metrics = run_experiment(portrait_table(tmp_path), ablation=False)
    assert metrics["holdout"]["reorder_position_accuracy"] == 1.0
    assert metrics["loso"]["reorder_position_accuracy"] == 1.0
    assert metrics["loso"]["regression_position_accuracy"] == 1.0
    assert metrics["loso"]["regression_pearson_r"] > 0.8


@pytest.mark.slow  # trains on several noise levels: ~3 s of CPU
def test_landmark_noise_brings_ordering_towards_chance(tmp_path):
    write_cmdp_export(tmp_path / "a", n_subjects=20, noise_px=1.0, seed=2)
    write_cmdp_export(tmp_path / "b", n_subjects=20, noise_px=30.0, seed=2)
    mild = run_experiment(portrait_table(tmp_path / "a"), ablation=False)["loso"]["reorder_position_accuracy"]
    heavy = run_experiment(portrait_table(tmp_path / "b"), ablation=False)["loso"]["reorder_position_accuracy"]
    assert heavy < mild
    assert heavy < 0.4  # chance is 1/7


@pytest.mark.slow  # trains with ablations and plots: ~3 s of CPU
def test_cli_writes_metrics_ablation_and_plots(tmp_path, run_hook):
    write_cmdp_export(tmp_path / "export", n_subjects=20, noise_px=0.5)
    code, metrics = run_hook(["cmdp-distance", "--export", str(tmp_path / "export"), "--out", str(tmp_path / "out"),
                              "--seed", "3"])
    assert code == 0
    assert set(metrics["ablation"]) == set(LANDMARK_GROUPS)
    assert metrics["holdout"]["n_test_subjects"] == 6  # the export's 70/30 split
    for name in metrics["plots"]:
        assert (tmp_path / "out" / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert math.isclose(metrics["chance_position_accuracy"], 1 / 7)


def test_cli_reports_a_bad_export(tmp_path, run_hook, capsys):
    (tmp_path / "cmdp.json").write_text("{}")
    code, metrics = run_hook(["cmdp-distance", "--export", str(tmp_path), "--out", str(tmp_path / "out")])
    assert code == 2 and metrics is None
    assert "distances_cm" in capsys.readouterr().err
