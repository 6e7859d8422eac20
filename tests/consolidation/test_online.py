import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from consolidation import MajorityVote, OnlineBinary, OnlineMulticlass, replay
from consolidation.synthetic import make_crowd


def test_task_posterior_of_a_fitted_task_equals_its_proba():
    t, w, y, _, _ = make_crowd(n_tasks=100, n_workers=10, votes_per_task=4, n_classes=3, seed=0)
    model = OnlineMulticlass().fit(t, w, y)
    for task in (0, 17, 99):
        rows = np.flatnonzero(t == task)
        proba, risk = model.task_posterior(w[rows].tolist(), y[rows].tolist())
        j = model.tasks_.tolist().index(task)
        assert np.allclose(proba, model.proba_[j])
        assert risk == pytest.approx(model.risk_[j])


def test_binary_prob_is_p_of_one_and_risk_the_smaller_tail():
    t, w, y, _, _ = make_crowd(n_tasks=80, n_workers=8, votes_per_task=3, n_classes=2, seed=1)
    model = OnlineBinary().fit(t, w, y)
    assert np.allclose(model.prob_, model.proba_[:, 1])
    label = model.labels_.astype(float)
    assert np.allclose(model.risk_, model.prob_ * (1 - label) + (1 - model.prob_) * label)
    prob, risk = model.task_posterior([w[0]], [True])
    assert 0.5 < prob < 1 and risk == pytest.approx(1 - prob)


def test_unknown_worker_counts_at_the_pooled_prior():
    t, w, y, _, _ = make_crowd(n_tasks=100, n_workers=10, n_classes=2, accuracy=(0.8, 0.95), seed=2)
    model = OnlineBinary().fit(t, w, y)
    prob_new, _ = model.task_posterior(["never seen"], [1])
    assert prob_new == pytest.approx(float(model.pooled_[1, 1] / (
        model.pooled_[1, 1] + model.pooled_[0, 1] * np.exp(model.log_prior_[0] - model.log_prior_[1]))), rel=1e-6)
    assert model.worker_record("never seen")["n_votes"] == 0


def test_a_good_record_moves_a_worker_away_from_the_prior():
    rng = np.random.default_rng(3)
    truth = rng.integers(2, size=300)
    tasks = np.repeat(np.arange(300), 3)
    workers = np.tile(["expert", "b", "c"], 300)
    noisy = np.where(rng.random(900) < 0.7, truth[tasks], 1 - truth[tasks])
    labels = np.where(workers == "expert", truth[tasks], noisy)
    model = OnlineBinary().fit(tasks, workers, labels)
    expert = model.worker_record("expert")["accuracy"]
    assert expert > 0.9 > 0.8 > model.worker_record("b")["accuracy"]
    # One vote from the expert now outweighs a pooled-prior stranger disagreeing.
    prob, _ = model.task_posterior(["expert", "stranger"], [1, 0])
    assert prob > 0.5


def test_is_finished_honours_floor_cap_and_risk():
    model = OnlineBinary(min_risk=0.02, min_votes=2, max_votes=5)
    assert not model.is_finished(1, 0.0)  # below the floor
    assert model.is_finished(2, 0.02)
    assert not model.is_finished(4, 0.3)
    assert model.is_finished(5, 0.3)  # at the cap
    assert model.is_finished(np.array([1, 2, 5]), np.array([0.0, 0.01, 0.4])).tolist() == [False, True, True]
    assert not OnlineBinary(max_votes=None).is_finished(100, 0.4)


def test_task_posterior_before_any_fit_uses_the_base_belief():
    model = OnlineBinary(prior_accuracy=0.7)
    prob, risk = model.task_posterior(["a"], [1])
    assert prob == pytest.approx(0.7)
    with pytest.raises(RuntimeError, match="not fitted"):
        OnlineMulticlass().task_posterior(["a"], ["x"])


def test_partial_fit_in_batches_lands_close_to_a_full_fit():
    t, w, y, truth, _ = make_crowd(n_tasks=300, n_workers=15, n_classes=3, seed=4)
    full = OnlineMulticlass().fit(t, w, y)
    online = OnlineMulticlass(partial_iter=20)
    for chunk in np.array_split(np.arange(len(t)), 5):
        online.partial_fit(t[chunk], w[chunk], y[chunk])
    assert (online.labels_ == full.labels_).mean() > 0.98
    assert online.n_votes_.sum() == len(t)


def test_new_label_in_a_later_batch_grows_the_classes():
    model = OnlineMulticlass().partial_fit([1, 1], ["a", "b"], ["x", "x"])
    model.partial_fit([2, 2], ["a", "b"], ["y", "y"])
    assert sorted(model.classes_.tolist()) == ["x", "y"]
    assert dict(zip(model.tasks_.tolist(), model.labels_.tolist())) == {1: "x", 2: "y"}


def test_bad_votes_are_refused():
    with pytest.raises(ValueError, match="0/1"):
        OnlineBinary().fit([1], ["a"], ["yes"])
    with pytest.raises(ValueError, match="not one of classes"):
        OnlineMulticlass(classes=["x", "y"]).fit([1], ["a"], ["z"])
    model = OnlineMulticlass().fit([1], ["a"], ["x"])
    with pytest.raises(ValueError, match="not one of the model's classes"):
        model.task_posterior(["a"], ["q"])


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_perfect_workers_give_the_truth(seed):
    t, w, y, truth, _ = make_crowd(n_tasks=40, n_workers=6, votes_per_task=3, n_classes=2, accuracy=(1.0, 1.0),
                                   seed=seed)
    assert OnlineBinary().fit(t, w, y).labels_.tolist() == truth.tolist()


def test_real_crowds_beat_majority_vote(load_crowd, accuracy_on):
    for name, model in (("d_sentiment", OnlineBinary()), ("s4_dog", OnlineMulticlass())):
        t, w, y, truth = load_crowd(name)
        assert accuracy_on(model.fit(t, w, y), truth) > accuracy_on(MajorityVote().fit(t, w, y), truth)


@pytest.mark.slow  # replays whole crowds: ~1.6 s of CPU
def test_replay_saves_votes_without_losing_accuracy(load_crowd):
    t, w, y, truth = load_crowd("d_sentiment")
    result = replay(t, w, y, truth, min_risk=0.02, seed=0)
    assert result.total_votes < 0.5 * len(t)
    assert result.votes_used.min() >= 2
    assert result.online_accuracy > result.mv_accuracy
    capped = replay(t, w, y, truth, min_risk=0.0, max_votes=3, seed=0)
    assert capped.votes_used.max() == 3


_FITTED = ("tasks_", "workers_", "labels_", "proba_", "risk_", "n_votes_", "finished_", "skills_", "soft_counts_")


def _fitted(model) -> list[tuple]:
    return [(k, np.asarray(getattr(model, k)).dtype.str, np.asarray(getattr(model, k)).tobytes()) for k in _FITTED]


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10_000), sorted_tasks=st.booleans(), split=st.floats(0.1, 0.9))
def test_int32_codes_give_the_fit_of_intp_codes_bit_for_bit(seed, sorted_tasks, split):
    """The model keeps its vote codes as int32 (half the bytes a vote): every fitted array, after
    a fit or after partial fits, is the one intp codes give, bit for bit."""
    import consolidation.online as online

    t, w, y, _, _ = make_crowd(n_tasks=60, n_workers=9, votes_per_task=4, n_classes=2, seed=seed)
    if sorted_tasks:  # the vote matrix's other path (tasks already in order)
        order = np.argsort(t, kind="stable")
        t, w, y = t[order], w[order], y[order]
    cut = max(1, int(len(t) * split))

    def fits():
        full = OnlineBinary().fit(t, w, y)
        parts = OnlineBinary().partial_fit(t[:cut], w[:cut], y[:cut]).partial_fit(t[cut:], w[cut:], y[cut:])
        multi = OnlineMulticlass().fit(t, w, np.array(["no", "yes"])[y])
        assert {full._t.dtype, parts._w.dtype, multi._y.dtype} == {np.dtype(online._code_dtype(0))}
        return _fitted(full) + _fitted(parts) + _fitted(multi)

    narrow = fits()
    original = online._code_dtype
    online._code_dtype = lambda n: np.intp
    try:
        wide = fits()
    finally:
        online._code_dtype = original
    assert narrow == wide


def test_partial_fits_keep_int32_codes_and_count_every_vote():
    t, w, y, _, _ = make_crowd(n_tasks=30, n_workers=5, votes_per_task=3, n_classes=2, seed=3)
    model = OnlineBinary().partial_fit(t[:40], w[:40], y[:40]).partial_fit(t[40:], w[40:], y[40:])
    assert model._t.dtype == model._w.dtype == model._y.dtype == np.int32
    assert len(model._t) == len(t) and int(model.n_votes_.sum()) == len(t)
    assert model.worker_record(w[0])["n_votes"] == int(np.count_nonzero(w == w[0]))


@given(st.lists(st.integers(0, 50), max_size=300), st.integers(0, 60), st.sampled_from([np.int32, np.int64, np.uint16]),
       st.booleans())
def test_chunked_bincount_equals_numpy_bincount(values, minlength, dtype, read_only):
    from consolidation._encoding import bincount

    codes = np.array(values, dtype=dtype)
    codes.flags.writeable = not read_only
    expected = np.bincount(codes, minlength=minlength)
    got = bincount(codes, minlength=minlength, chunk=7)
    assert got.dtype == expected.dtype and got.tolist() == expected.tolist()


def test_chunked_bincount_fills_no_more_table_slots_than_codes_and_bins(monkeypatch):
    """Each pass of the chunked count fills a whole table: with passes shorter than the table (2*10^6
    tasks, chunks of 2^18 votes) the work grew with passes x bins: 3x the time at 10^7 votes."""
    from support import record_bincount_tables

    from consolidation._encoding import bincount, encode_ids

    _, codes = encode_ids(np.repeat(np.arange(20_000), 5))  # read-only, sorted: a fit's task codes
    slots = record_bincount_tables(monkeypatch)
    counts = bincount(codes, minlength=20_000, chunk=1_000)
    assert counts.tolist() == [5] * 20_000
    assert sum(slots) <= len(codes) + 20_000, (len(slots), sum(slots))  # 100 passes of 20,000 slots before


def test_counting_the_read_only_codes_of_an_encoding_copies_a_chunk_at_most():
    """np.bincount copies any input that is not a writeable intp array, and `encode_ids` hands back
    integer ids that are already codes as a read-only view: 8 bytes a vote of fresh memory per count."""
    import tracemalloc

    from consolidation._encoding import bincount, encode_ids

    _, codes = encode_ids(np.arange(1_000_000) % 1_000)
    assert not codes.flags.writeable
    tracemalloc.start()
    try:
        counts = bincount(codes, minlength=1_000)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert counts.tolist() == [1_000] * 1_000
    assert peak < codes.nbytes / 2, peak  # a copy of one chunk of 2^18 codes (2 MB) at a time, not of 8 MB


@settings(max_examples=60, deadline=None)
@given(rows=st.lists(st.tuples(st.one_of(st.integers(-3, 40), st.text(max_size=3)), st.sampled_from("abcde"),
                               st.sampled_from(["x", "y", "z"])), min_size=1, max_size=80),
       split=st.floats(0.0, 1.0))
def test_ids_get_codes_in_order_of_first_appearance_in_a_fit_and_after_it(rows, split):
    """A fit codes its ids in one vectorised pass, a later partial_fit id by id: both in order of first
    appearance, so that the codes, and `tasks_` / `workers_`, are the same however the votes arrive."""
    tasks, workers, labels = (list(column) for column in zip(*rows))
    cut = int(len(rows) * split)
    whole = OnlineMulticlass().fit(tasks, workers, labels)
    assert whole.tasks_.tolist() == list(dict.fromkeys(tasks))
    assert whole.workers_.tolist() == list(dict.fromkeys(workers))
    assert [whole.tasks_[c] for c in whole._t] == tasks and [whole.workers_[c] for c in whole._w] == workers
    if 0 < cut < len(rows):
        parts = OnlineMulticlass().fit(tasks[:cut], workers[:cut], labels[:cut])
        parts.partial_fit(tasks[cut:], workers[cut:], labels[cut:])
        assert parts.tasks_.tolist() == whole.tasks_.tolist() and parts._t.tolist() == whole._t.tolist()
        assert parts.workers_.tolist() == whole.workers_.tolist()


def test_ids_that_end_in_nul_stay_distinct_ids():
    """numpy's fixed-width strings drop trailing NULs: "t" and "t\\x00" must not become one task (hypothesis
    found `"\\x00"` coming back as `""`)."""
    from consolidation._encoding import encode_ids

    uniques, codes = encode_ids(["t", "t\x00", "t"])
    assert uniques.tolist() == ["t", "t\x00"] and codes.tolist() == [0, 1, 0]
    model = OnlineMulticlass().fit(["\x00", "t", "\x00"], ["w0", "w1", "w2"], ["a", "b", "a"])
    assert model.tasks_.tolist() == ["\x00", "t"]
