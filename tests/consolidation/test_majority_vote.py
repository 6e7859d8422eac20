from contextlib import contextmanager

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from consolidation import MajorityVote
from consolidation.synthetic import make_crowd


def test_majority_wins_and_proba_are_vote_fractions():
    mv = MajorityVote().fit(["a", "a", "a", "b"], ["w1", "w2", "w3", "w1"], ["x", "x", "y", "y"])
    result = dict(zip(mv.tasks_, mv.labels_))
    assert result == {"a": "x", "b": "y"}
    assert mv.proba_[0].tolist() == pytest.approx([2 / 3, 1 / 3])
    assert mv.skills_.tolist() == pytest.approx([1.0, 1.0, 0.0])  # w3 disagreed with the majority


def test_first_tie_break_picks_smallest_label():
    mv = MajorityVote().fit([1, 1], ["a", "b"], ["dog", "cat"])
    assert mv.labels_.tolist() == ["cat"]


def test_random_tie_break_is_seeded_and_reaches_every_tied_label():
    tasks = np.repeat(np.arange(200), 2)
    labels = np.tile([0, 1], 200)
    workers = np.tile([0, 1], 200)
    a = MajorityVote(tie_break="random", random_state=3).fit(tasks, workers, labels).labels_
    b = MajorityVote(tie_break="random", random_state=3).fit(tasks, workers, labels).labels_
    assert (a == b).all()
    assert 50 < a.sum() < 150


def test_random_tie_break_never_picks_a_minority_label():
    mv = MajorityVote(tie_break="random", random_state=0).fit([1, 1, 1], ["a", "b", "c"], [0, 0, 1])
    assert mv.labels_.tolist() == [0]


def test_bad_inputs_are_refused_with_a_reason():
    with pytest.raises(ValueError, match="same length"):
        MajorityVote().fit([1, 2], ["a"], [0, 1])
    with pytest.raises(ValueError, match="no votes"):
        MajorityVote().fit([], [], [])
    with pytest.raises(ValueError, match="tie_break"):
        MajorityVote(tie_break="coin").fit([1], ["a"], [0])


def test_int_and_string_ids_are_not_merged():
    mv = MajorityVote().fit([1, "1"], ["a", "a"], [0, 1])
    assert len(mv.tasks_) == 2


def test_weights_let_a_trusted_worker_outvote_two_others():
    mv = MajorityVote().fit([1, 1, 1], ["a", "b", "c"], [1, 0, 0], weights=[5.0, 1.0, 1.0])
    assert mv.labels_.tolist() == [1]


def test_real_crowds_reach_crowd_kit_majority_vote(load_crowd, accuracy_on):
    for name, reference in (("d_sentiment", 0.9320), ("s4_dog", 0.8116)):
        t, w, y, truth = load_crowd(name)
        assert accuracy_on(MajorityVote().fit(t, w, y), truth) >= reference


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_row_order_does_not_matter(seed):
    t, w, y, _, _ = make_crowd(n_tasks=30, n_workers=8, votes_per_task=3, seed=seed)
    perm = np.random.default_rng(seed).permutation(len(t))
    a = MajorityVote().fit(t, w, y)
    b = MajorityVote().fit(t[perm], w[perm], y[perm])
    assert (a.labels_ == b.labels_).all()
    assert np.allclose(a.skills_, b.skills_)


def test_fixed_classes_score_labels_nobody_voted_and_refuse_others():
    mv = MajorityVote().fit(["a", "a", "b"], ["w1", "w2", "w1"], [1, 1, 1], classes=[0, 1])
    assert mv.classes_.tolist() == [0, 1]
    assert mv.proba_.tolist() == [[0.0, 1.0], [0.0, 1.0]]  # a column for 0 although nobody chose it
    assert mv.labels_.tolist() == [1, 1]
    with pytest.raises(ValueError, match="not one of classes"):
        MajorityVote().fit(["a"], ["w1"], [2], classes=[0, 1])


def test_skills_are_the_sums_over_the_counts_so_disjoint_fits_add_up():
    t, w, y, _, _ = make_crowd(n_tasks=40, n_workers=6, votes_per_task=3, seed=4)
    whole = MajorityVote().fit(t, w, y)
    halves = [MajorityVote().fit(t[m], w[m], y[m]) for m in (t < 20, t >= 20)]
    sums, counts = np.zeros(len(whole.workers_)), np.zeros(len(whole.workers_))
    for half in halves:
        index = np.searchsorted(whole.workers_, half.workers_)
        sums[index] += half.skill_sum_
        counts[index] += half.skill_count_
    np.testing.assert_allclose(sums / counts, whole.skills_, rtol=1e-12)


votes = st.integers(1, 60).flatmap(lambda n: st.tuples(
    st.lists(st.integers(0, 9), min_size=n, max_size=n),    # task
    st.lists(st.integers(0, 4), min_size=n, max_size=n),    # worker
    st.lists(st.integers(0, 2), min_size=n, max_size=n),    # label
    st.lists(st.floats(0.0, 3.0), min_size=n, max_size=n),  # weight
))


@settings(max_examples=60, deadline=None)
@given(votes, st.booleans())
def test_counts_and_agreement_a_chunk_at_a_time_equal_the_whole_crowd_at_once(crowd, weighted):
    """The fit counts the votes in chunks (no whole-crowd temporaries): whatever the chunks, the
    counts, labels and skills are those of one pass over every vote."""
    from consolidation import _kernels as majority_vote

    t, w, y, weights = (np.array(v) for v in crowd)
    weights = weights if weighted else None
    expected_counts = np.zeros((10, 3))
    np.add.at(expected_counts, (t, y), 1.0 if weights is None else weights)
    with _chunk_size(majority_vote, 7):
        counts = majority_vote.vote_counts(t, y, 10, 3, weights)
        best = counts.argmax(axis=1)
        agree, cast = majority_vote.agreement_counts(best, t, w, y, 5)
    np.testing.assert_allclose(counts, expected_counts, rtol=1e-12, atol=1e-12)
    assert agree.tolist() == np.bincount(w, weights=best[t] == y, minlength=5).tolist()
    assert cast.tolist() == np.bincount(w, minlength=5).tolist()


def test_agreement_counts_fill_no_more_table_slots_than_votes_and_bins(monkeypatch):
    """Each chunk's count fills a table of two slots a worker: with more workers than a chunk has votes
    (10^7 votes of 10^6 workers) chunks shorter than the table made the work grow with chunks x workers."""
    from support import record_bincount_tables

    from consolidation import _kernels as majority_vote

    rng = np.random.default_rng(0)
    n_votes, n_workers = 100_000, 20_000
    t = np.repeat(np.arange(n_votes // 5), 5)
    w, y = rng.integers(n_workers, size=n_votes), rng.integers(3, size=n_votes)
    best = rng.integers(3, size=n_votes // 5)
    slots = record_bincount_tables(monkeypatch)
    with _chunk_size(majority_vote, 1_000):
        agree, cast = majority_vote.agreement_counts(best, t, w, y, n_workers)
    monkeypatch.undo()
    assert agree.tolist() == np.bincount(w, weights=best[t] == y, minlength=n_workers).tolist()
    assert cast.tolist() == np.bincount(w, minlength=n_workers).tolist()
    assert sum(slots) <= n_votes + 2 * 2 * n_workers, (len(slots), sum(slots))  # 100 passes of 40,000 before


@contextmanager
def _chunk_size(module, size):
    saved, module.CHUNK = module.CHUNK, size
    try:
        yield
    finally:
        module.CHUNK = saved
