"""PartClicks: recovers planted keypoints from simulated clicks with outliers; risk and stopping."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from consolidation import PartClicks

W, H, K = 640, 480, 17


def simulate(seed=0, n_persons=40, n_workers=12, per_person=5, bad_worker_mistake=0.5):
    rng = np.random.default_rng(seed)
    truth = rng.uniform(100, 400, (n_persons, K, 2))
    vis = rng.choice([0, 1, 2], (n_persons, K), p=[0.1, 0.2, 0.7])
    spread = rng.uniform(0.5, 2.0, n_workers)
    mistake = np.full(n_workers, 0.03)
    mistake[0] = bad_worker_mistake                  # one careless worker
    tasks, workers, clicks = [], [], []
    for t in range(n_persons):
        for w in rng.choice(n_workers, per_person, replace=False):
            c = np.zeros((K, 3))
            for k in range(K):
                v = vis[t, k] if rng.random() > 0.05 else rng.choice([0, 1, 2])
                if v == 0:
                    continue
                if vis[t, k] > 0 and rng.random() > mistake[w]:
                    xy = truth[t, k] + rng.normal(0, 3 * spread[w], 2)
                else:
                    xy = rng.uniform(0, [W, H])
                c[k] = [np.clip(xy[0], 0, W), np.clip(xy[1], 0, H), v]
            tasks.append(f"p{t:03d}")
            workers.append(f"w{w}")
            clicks.append(c)
    return truth, vis, spread, mistake, tasks, workers, np.array(clicks)


def fitted(sim, **params):
    truth, vis, spread, mistake, tasks, workers, clicks = sim
    return PartClicks(**params).fit(tasks, workers, clicks, image_sizes=np.tile([W, H], (len(tasks), 1)),
                                    scales=np.full(len(tasks), 150.0))


def test_planted_keypoints_are_recovered_despite_outliers():
    sim = simulate()
    truth, vis, *_ , tasks, workers, clicks = sim
    model = fitted(sim)
    assert list(model.tasks_) == sorted(set(tasks))
    assert (model.visibility_ == vis).mean() > 0.97
    err = np.linalg.norm(model.location_ - truth, axis=2)[vis > 0]
    assert np.median(err) < 3.0
    assert (err < 7.5).mean() > 0.97
    # better than the per-part median of the clicks, which the careless worker drags around
    med = np.full_like(truth, np.nan)
    codes = {t: i for i, t in enumerate(model.tasks_)}
    for t in codes:
        rows = clicks[[i for i, x in enumerate(tasks) if x == t]]
        for k in range(K):
            sel = rows[:, k, 2] > 0
            if sel.any():
                med[codes[t], k] = np.median(rows[sel, k, :2], axis=0)
    med_err = np.linalg.norm(med - truth, axis=2)[vis > 0]
    assert np.nanmean(err) < np.nanmean(med_err)
    keypoints = model.keypoints_
    assert keypoints.shape == (len(model.tasks_), K, 3)
    assert np.all(keypoints[model.visibility_ == 0][:, :2] == 0)


def test_worker_spread_and_mistakes_are_learned():
    sim = simulate(seed=1)
    model = fitted(sim)
    spread, mistake = sim[2], sim[3]
    order = [int(w[1:]) for w in model.workers_]
    assert np.corrcoef(model.worker_spread_, spread[order])[0, 1] > 0.8
    # The worker planted with the most mistakes is the one the model finds most mistaken.
    assert model.worker_mistake_[order.index(int(np.argmax(mistake)))] == model.worker_mistake_.max()


def test_risk_is_calibrated_and_flags_uncertain_parts():
    sim = simulate(seed=2)
    truth, vis = sim[0], sim[1]
    model = fitted(sim, radius=0.05)
    wrong = (model.visibility_ != vis) | ((np.linalg.norm(model.location_ - truth, axis=2) > 7.5) & (vis > 0))
    assert abs(model.risk_.mean() - wrong.mean()) < 0.03
    if wrong.any():
        assert model.risk_[wrong].mean() > model.risk_[~wrong].mean()


def test_one_click_is_never_sure_and_agreement_makes_it_so():
    one = PartClicks(min_risk=0.05, min_votes=1).fit(["a"], ["w1"], np.array([[[100, 100, 2]] * 3]),
                                                      image_sizes=[[W, H]], scales=[150.0])
    assert np.all(one.risk_ >= one.worker_mistake_[0] - 1e-9)
    assert not one.is_finished()[0]
    clicks = np.array([[[100 + d, 100 - d, 2]] * 3 for d in (0.0, 1.0, -1.0, 0.5)])
    many = PartClicks(min_risk=0.05).fit(["a"] * 4, ["w1", "w2", "w3", "w4"], clicks,
                                          image_sizes=[[W, H]] * 4, scales=[150.0] * 4)
    assert np.all(many.risk_ < 0.05)
    assert many.is_finished()[0]


def test_disagreeing_clicks_keep_the_person_open():
    clicks = np.array([[[100, 100, 2], [50, 50, 2]], [[400, 300, 2], [51, 50, 2]]])
    model = PartClicks(min_risk=0.05, max_votes=None).fit(["a", "a"], ["w1", "w2"], clicks,
                                                           image_sizes=[[W, H]] * 2, scales=[150.0] * 2)
    assert model.risk_[0, 0] > 0.5
    assert model.risk_[0, 1] < model.risk_[0, 0]
    assert not model.is_finished()[0]
    assert model.is_finished(6, [0.01, 0.2]) is False
    assert model.is_finished(6, [0.01, 0.02]) is True


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="shape"):
        PartClicks().fit(["a"], ["w"], np.zeros((1, 17, 2)))
    with pytest.raises(ValueError, match="visibility"):
        PartClicks().fit(["a"], ["w"], np.full((1, 17, 3), 3.0))
    with pytest.raises(ValueError, match="one row per answer"):
        PartClicks().fit(["a", "b"], ["w"], np.zeros((1, 17, 3)))


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10_000), st.permutations(list(range(6))))
def test_the_order_of_answers_does_not_matter(seed, order):
    rng = np.random.default_rng(seed)
    clicks = np.concatenate([rng.uniform(0, 300, (6, 4, 2)), rng.choice([0, 1, 2], (6, 4, 1))], axis=2)
    clicks[clicks[:, :, 2] == 0, :2] = 0
    tasks = ["a", "a", "a", "b", "b", "b"]
    workers = ["x", "y", "z", "x", "y", "z"]
    base = PartClicks().fit(tasks, workers, clicks)
    perm = PartClicks().fit([tasks[i] for i in order], [workers[i] for i in order], clicks[order])
    # The fit sorts the answers first, so every sum, the EM's last iteration and a tie between two
    # visibilities are the same: equal to the bit (before, seed 658 moved a part 0.01 px and other
    # orders flipped a tied visibility).
    np.testing.assert_array_equal(base.risk_, perm.risk_)
    np.testing.assert_array_equal(base.keypoints_, perm.keypoints_)
    assert np.all((base.risk_ >= 0) & (base.risk_ <= 1))
    # per click, in the order the answers were given
    clicked = clicks[:, :, 2] > 0
    per_answer = np.zeros(clicked.shape)
    per_answer[clicked] = base.click_inlier_proba_
    np.testing.assert_array_equal(per_answer[order][clicked[order]], perm.click_inlier_proba_)


@pytest.mark.parametrize("seed, order", [(519, [1, 5, 0, 4, 3, 2]), (658, [4, 1, 2, 3, 5, 0]),
                                         (1223, [0, 4, 3, 1, 2, 5])])
def test_orders_that_once_flipped_a_tied_visibility_give_the_same_fit(seed, order):
    test_the_order_of_answers_does_not_matter.hypothesis.inner_test(seed, order)


def test_answers_from_the_service_become_json_results():
    from consolidation.part_clicks import part_clicks_results

    sim = simulate(seed=3, n_persons=5)
    tasks, workers, clicks = sim[4], sim[5], sim[6]
    answers = [{"keypoints": c.tolist()} for c in clicks]
    results, model = part_clicks_results(tasks, workers, answers, scales=[150.0] * len(tasks))
    assert set(results) == set(tasks)
    first = results[model.tasks_[0]]
    assert len(first["keypoints"]) == 17 and len(first["risk"]) == 17
    assert first["n_votes"] == 5
    assert first["max_risk"] == max(first["risk"])


@pytest.mark.parametrize("seed", [337, 522, 634])
def test_a_click_alone_in_its_group_overflows_nothing(seed):
    """In these fits a click's others have weight 0 and a weighted sum of a rounding residue: their mean,
    over a 1e-300 floor, was 4e256 and overflowed when squared (a RuntimeWarning from the fit)."""
    import warnings

    rng = np.random.default_rng(seed)
    clicks = np.concatenate([rng.uniform(0, 300, (6, 4, 2)), rng.choice([0, 1, 2], (6, 4, 1))], axis=2)
    clicks[clicks[:, :, 2] == 0, :2] = 0
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        model = PartClicks().fit(["a"] * 3 + ["b"] * 3, ["x", "y", "z"] * 2, clicks)
    assert np.all(np.isfinite(model.risk_)) and np.all((model.risk_ >= 0) & (model.risk_ <= 1))
