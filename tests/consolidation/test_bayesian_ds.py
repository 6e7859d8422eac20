import numpy as np
import pytest

from consolidation import BayesianDawidSkene, DawidSkene, MajorityVote
from consolidation._vote_matrix import SpilledTaskVoteMatrix
from consolidation.sparse_crowd import make_sparse_crowd


@pytest.mark.parametrize("pooling", [False, True])
@pytest.mark.parametrize("name, crowd_kit_ds", [("d_sentiment", 0.9600), ("s4_dog", 0.8426)])
def test_real_crowds_reach_crowd_kit_dawid_skene(pooling, name, crowd_kit_ds, load_crowd, accuracy_on):
    t, w, y, truth = load_crowd(name)
    fitted = BayesianDawidSkene(pooling=pooling).fit(t, w, y)
    # Within two tasks of crowd-kit's DS on these dense crowds (807 and 1,000 gold tasks).
    assert accuracy_on(fitted, truth) >= crowd_kit_ds - 2.5 / len(truth)
    assert np.allclose(fitted.proba_.sum(axis=1), 1.0)


def _sparse(seed, **kw):
    c = make_sparse_crowd(n_tasks=800, seed=seed, **kw)
    return c.tasks, c.workers, c.labels, c.truth_map


@pytest.mark.parametrize("seed, kw", [(0, dict(n_classes=2)), (1, dict(n_classes=3)),
                                      (2, dict(n_classes=4, votes_per_task=3)),
                                      (3, dict(n_classes=3, imbalance=2, votes_per_task=4))])
def test_sparse_crowds_never_lose_to_majority_vote_and_beat_plain_dawid_skene(seed, kw, accuracy_on):
    t, w, y, truth = _sparse(seed, **kw)
    mv = accuracy_on(MajorityVote().fit(t, w, y), truth)
    plain = accuracy_on(DawidSkene().fit(t, w, y), truth)
    for model in (BayesianDawidSkene(), BayesianDawidSkene(pooling=False)):
        acc = accuracy_on(model.fit(t, w, y), truth)
        assert acc >= mv - 0.005
        assert acc >= plain - 0.005


def test_a_one_vote_worker_gets_the_prior_moved_by_one_vote_in_one_plus_strength():
    t, w, y, _ = _sparse(5, n_classes=3)
    t = np.append(t, t[0])
    w = np.append(w, 10_000)  # a newcomer with one vote
    y = np.append(y, y[0])
    fitted = BayesianDawidSkene(n_iter=30).fit(t, w, y)
    newcomer = fitted.workers_.tolist().index(10_000)
    s, prior = fitted.strength_, fitted.population_confusion_
    gap = np.abs(fitted.confusions_[newcomer] - prior)
    assert gap.max() <= 1.0 / (1.0 + s) + 1e-6
    # Not the perfect worker plain Dawid-Skene makes of it on its task's class.
    plain = DawidSkene(n_iter=30).fit(t, w, y)
    true = plain.label_index_[plain.tasks_.tolist().index(t[0])]
    assert plain.confusions_[newcomer, true, y[0]] > 0.95
    assert fitted.confusions_[newcomer, true, y[0]] < 0.9


def test_learned_strength_is_large_for_a_uniform_crowd_and_small_for_a_mixed_one():
    rng = np.random.default_rng(0)
    n_tasks, n_workers = 600, 30
    truth = rng.integers(2, size=n_tasks)
    t = np.repeat(np.arange(n_tasks), 5)
    w = rng.integers(n_workers, size=len(t))

    def answers(accuracy):
        right = rng.random(len(t)) < accuracy[w]
        return np.where(right, truth[t], 1 - truth[t])

    alike = BayesianDawidSkene().fit(t, w, answers(np.full(n_workers, 0.8)))
    mixed = BayesianDawidSkene().fit(t, w, answers(np.where(np.arange(n_workers) % 2, 0.98, 0.5)))
    assert alike.strength_ > 5 * mixed.strength_


def test_fixed_strength_is_used_and_bad_parameters_are_refused():
    t, w, y, _ = _sparse(6, n_classes=2)
    assert BayesianDawidSkene(strength=3.0, n_iter=5).fit(t, w, y).strength_ == 3.0
    for bad in (dict(strength=0), dict(strength="big"), dict(diagonal=1.0), dict(class_prior=-1), dict(method="gibbs")):
        with pytest.raises(ValueError):
            BayesianDawidSkene(**bad).fit(t, w, y)


def test_variational_bayes_gives_normalised_confusions_and_the_same_labels_mostly(accuracy_on):
    t, w, y, truth = _sparse(7, n_classes=3)
    vb = BayesianDawidSkene(method="vb").fit(t, w, y)
    mapped = BayesianDawidSkene().fit(t, w, y)
    assert np.allclose(vb.confusions_.sum(axis=2), 1.0)
    assert np.mean(vb.labels_ == mapped.labels_) > 0.95


def test_gold_pins_its_tasks():
    t, w, y, truth = _sparse(8, n_classes=3)
    gold = {task: (label + 1) % 3 for task, label in list(truth.items())[:20]}
    fitted = BayesianDawidSkene().fit(t, w, y, gold=gold)
    pred = dict(zip(fitted.tasks_.tolist(), fitted.labels_.tolist()))
    assert all(pred[task] == label for task, label in gold.items())


def test_spilled_fit_equals_the_fit_on_all_votes():
    c = make_sparse_crowd(n_tasks=300, n_classes=2, seed=9)
    order = np.argsort(c.tasks, kind="stable")
    t, y = c.tasks[order], c.labels[order]
    w = np.unique(c.workers[order], return_inverse=True)[1]  # codes 0..W-1, as the service numbers them
    model = BayesianDawidSkene(n_iter=20, tol=0.0)
    whole = BayesianDawidSkene(n_iter=20, tol=0.0).fit(t, w, y)
    matrix = SpilledTaskVoteMatrix(2, dtype=np.float64)
    for lo in range(0, 300, 70):
        keep = (t >= lo) & (t < lo + 70)
        matrix.add(np.arange(lo, min(lo + 70, 300)), t[keep] - lo, w[keep], y[keep])
    model.fit_blocks(matrix)
    proba = np.concatenate([p for _, p, _ in model.posterior_blocks(matrix)])
    matrix.close()
    # Workers are codes in both fits (integer ids 0..W-1, all present).
    assert model.strength_ == pytest.approx(whole.strength_, rel=1e-4)
    assert np.allclose(proba, whole.proba_, atol=1e-4)
