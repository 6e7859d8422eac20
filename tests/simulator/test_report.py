import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import kendalltau

from simulator import report

angles = st.floats(min_value=-1e4, max_value=1e4, allow_nan=False)
perms = st.lists(st.integers(), min_size=2, max_size=9, unique=True)


@given(angles, angles)
def test_circular_difference_is_symmetric_bounded_and_periodic(a, b):
    d = float(report.circular_difference_deg(a, b))
    assert 0 <= d <= 180
    assert d == pytest.approx(float(report.circular_difference_deg(b, a)), abs=1e-6)
    assert d == pytest.approx(float(report.circular_difference_deg(a + 360, b)), abs=1e-6)


def test_circular_error_wraps_around_zero():
    out = report.circular_error({"a": 355.0, "b": 90.0}, {"a": 5.0, "b": 100.0})
    assert out["mean_deg"] == pytest.approx(10.0) and out["within_22.5_deg"] == 1.0


@given(perms)
def test_kendall_tau_is_one_for_the_same_order_and_minus_one_reversed(order):
    assert report.kendall_tau(order, order) == 1.0
    assert report.kendall_tau(order[::-1], order) == -1.0


@settings(deadline=None)
@given(perms, st.randoms())
def test_kendall_tau_matches_scipy(order, rnd):
    shuffled = list(order)
    rnd.shuffle(shuffled)
    rank = {x: i for i, x in enumerate(shuffled)}
    expected = kendalltau([rank[x] for x in order], range(len(order))).statistic
    assert report.kendall_tau(shuffled, order) == pytest.approx(expected)


def test_position_accuracy_counts_each_position():
    truth = {"s1": ["a", "b", "c"], "s2": ["a", "b", "c"]}
    got = report.position_accuracy({"s1": ["a", "c", "b"], "s2": ["a", "b", "c"]}, truth)
    assert got["per_position"] == [1.0, 0.5, 0.5]
    assert got["accuracy"] == pytest.approx(4 / 6)
    with pytest.raises(ValueError):
        report.kendall_tau(["a", "b"], ["a", "c"])


def test_set_precision_recall_is_micro_averaged():
    got = report.set_precision_recall({1: [1, 2], 2: [3]}, {1: [1], 2: [3, 4]})
    assert got["precision"] == pytest.approx(2 / 3) and got["recall"] == pytest.approx(2 / 3)
    empty = report.set_precision_recall({1: []}, {1: []})
    assert empty["precision"] == empty["recall"] == 1.0


def test_binary_accuracy_and_margins():
    labels, truth = {1: 1, 2: 0, 3: 1}, {1: 1, 2: 1, 3: 1}
    assert report.binary_accuracy(labels, truth) == pytest.approx(2 / 3)
    bins = report.accuracy_by_margin(labels, truth, {1: 30, 2: -5, 3: 50}, edges=(0, 20, np.inf))
    assert [b["n"] for b in bins] == [1, 2] and bins[0]["accuracy"] == 0.0 and bins[1]["accuracy"] == 1.0
    with pytest.raises(ValueError, match="share no keys"):
        report.binary_accuracy({1: 1}, {2: 1})


@given(st.lists(st.floats(min_value=0, max_value=359.9), min_size=1, max_size=5), st.floats(0, 360))
def test_circular_mean_turns_with_its_inputs(values, shift):
    t = np.deg2rad(values)
    if np.hypot(np.cos(t).mean(), np.sin(t).mean()) < 1e-3:
        return  # no defined mean direction
    m = report.local_circular_mean(values)
    m2 = report.local_circular_mean([(v + shift) % 360 for v in values])
    assert float(report.circular_difference_deg(m2, m + shift)) < 1e-6 + 1e-4


def test_local_merges_and_summaries():
    assert report.local_borda([["a", "b", "c"], ["b", "a", "c"], ["a", "c", "b"]]) == ["a", "b", "c"]
    assert report.local_k_of_n([[1, 2], [2], [2, 3]], 2) == {2}
    summary = report.summarize("coco_a_interactions", {1: {"interactions": [5], "occluded": False}},
                               {1: {"interactions": [5, 6], "occluded": False}})
    assert summary["precision"] == 1.0 and summary["recall"] == 0.5 and summary["occluded_accuracy"] == 1.0
    with pytest.raises(KeyError, match="no label"):
        report.summarize("pairwise_depth", {1: {"prob": 0.3}}, {1: {"closer": 0, "depth_cm": [1, 2]}})
